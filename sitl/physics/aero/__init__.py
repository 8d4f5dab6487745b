"""Aerodynamic models: polynomial (seed 3.1), tabular (seed 3.3) and multipoint (seed 3.2)."""
