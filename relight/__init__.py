"""relight: inverse rendering, relighting and intrinsic decomposition with spherical radial bases."""

__version__ = "0.1.0"
