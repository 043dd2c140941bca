"""Pure numerics of Yan & Wang (2011): O2 model, injector model, EILC law, criterion, plant.

No I/O and no bus here: everything is a function or a small class on floats (SI units) so it
tests in microseconds. Equation numbers refer to the paper as reconstructed in SPEC.md.
"""
