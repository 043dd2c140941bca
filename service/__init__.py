"""railcal: on-line injector calibration from the exhaust O2 fraction (Yan & Wang 2011, EILC)."""

__version__ = "0.1.0"
