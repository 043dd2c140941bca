"""Physical constants (SPEC section 0 and appendix A)."""

R_AIR = 287.0
"""Specific gas constant of air and exhaust, J/(kg K)."""

Y_O2_AIR = 0.232
"""O2 mass fraction of dry fresh air, -."""

AFR_ST = 14.5
"""Stoichiometric air/fuel mass ratio of diesel, -."""

LAMBDA_S = Y_O2_AIR * AFR_ST
"""Stoichiometric O2/fuel mass ratio lambda_s = Y_O2,air * AFR_st = 3.364, -."""

M_O2 = 32.0
"""Molar mass of O2, g/mol."""

M_EXHAUST = 28.8
"""Molar mass of lean diesel exhaust, g/mol (SPEC section 7)."""
