"""Output-feedback UDE tracking control of a piezoelectric nanopositioning stage."""

__version__ = '0.1.0'
