"""Units and standard constants, defined once: SI values of the imperial units the seed
paper, JSBSim and the avionics use, and the standard gravity and sea-level pressure."""

FT_M = 0.3048
"""One foot [m]."""
IN_M = 0.0254
"""One inch [m]."""
KT_MPS = 1852.0 / 3600.0
"""One knot [m/s]."""
LB_KG = 0.45359237
"""One pound (mass) [kg]."""
LBF_N = 4.4482216152605
"""One pound-force [N]."""
SLUG_KG = 14.59390293720636
"""One slug [kg]."""
SLUGFT2_KGM2 = SLUG_KG * FT_M**2
"""One slug ft^2 (moment of inertia) [kg m^2]."""
SLUGFT3_KGPM3 = SLUG_KG / FT_M**3
"""One slug per cubic foot (density) [kg/m^3]."""
PSF_PA = LBF_N / FT_M**2
"""One pound-force per square foot [Pa]."""
INHG_PA = 3386.38
"""One inch of mercury [Pa]."""
DEGR_K = 5.0 / 9.0
"""One degree Rankine [K]."""
G0_MPS2 = 9.80665
"""Standard gravity [m/s^2]."""
P0_PA = 101325.0
"""Standard sea-level pressure [Pa]."""
