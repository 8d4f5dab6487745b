"""Standard atmospheres: U.S. Standard Atmosphere 1976 and the seed paper's fit.

All kernels take geometric altitude ``h_m`` [m], a temperature offset ``dT_K`` [K]
added at every altitude, and ``p_ratio`` [-] = sea-level pressure / 101325 Pa, which
scales the standard pressure at every altitude. They return the tuple
``(T_K, p_pa, rho_kgpm3, a_mps, mu_pas, in_range)``: temperature [K], pressure [Pa],
density [kg/m^3], speed of sound [m/s], dynamic viscosity [Pa s] and whether ``h_m``
was inside the model's range (outside it the altitude is clamped to the nearest bound,
so the values stay finite).
"""

import math

from sitl.physics.jit import kernel
from sitl.physics.units import DEGR_K, FT_M, G0_MPS2, P0_PA, PSF_PA

# --- U.S. Standard Atmosphere 1976 constants (SI) ---
R_STAR_JPMOLK = 8.31432
"""Universal gas constant as used by the 1976 standard [J/(mol K)]."""
M0_KGPMOL = 0.0289644
"""Sea-level mean molar mass of air [kg/mol]."""
R_JPKGK = R_STAR_JPMOLK / M0_KGPMOL
"""Specific gas constant of air, R*/M0 = 287.0531 [J/(kg K)]."""
GAMMA = 1.4
"""Ratio of specific heats [-]."""
R0_M = 6356766.0
"""Earth radius for the geopotential conversion [m]."""
T0_K = 288.15
"""Sea-level standard temperature [K]."""
SUTHERLAND_BETA = 1.458e-6
"""Sutherland constant beta [kg/(m s K^0.5)]."""
SUTHERLAND_S_K = 110.4
"""Sutherland temperature [K]."""

H_MIN_M = -5000.0
"""Lowest geometric altitude of the 1976 model [m]."""
H_MAX_M = 86000.0
"""Highest geometric altitude of the 1976 model (84852 m geopotential) [m]."""

# Base geopotential heights [m] and molecular-scale temperature lapse rates [K/m] of the
# seven layers; the eighth height is the top of the last layer.
_LAYER_HB_M = (0.0, 11000.0, 20000.0, 32000.0, 47000.0, 51000.0, 71000.0, 84852.0)
_LAYER_L_KPM = (-0.0065, 0.0, 0.001, 0.0028, 0.0, -0.0028, -0.002)
_N_LAYERS = 7

"""g0 M0 / R* [K/m], the hydrostatic constant of the standard."""

# --- Seed paper eq. 2-4 fit (imperial constants, converted to SI below) ---
# Paper prints 518.69 degR (= 288.161 K, the old 459.69 degR offset); 518.67 degR = 288.15 K.
_SEED_T0_DEGR = 518.67
# Paper prints 2116.8 psf (= 101352.9 Pa); the standard's value is 2116.22 psf = 101325 Pa.
_SEED_P0_PSF = 2116.22
_SEED_LAPSE_DEGRPFT = 0.003566
# Paper prints 5.262, a misprint: g0 M0/(R* L) for the standard troposphere is 5.2559.
_SEED_EXPONENT = 5.2559
SEED_T0_K = _SEED_T0_DEGR * DEGR_K
"""Seed-fit sea-level temperature [K]."""
SEED_P0_PA = _SEED_P0_PSF * PSF_PA
"""Seed-fit sea-level pressure [Pa]."""
SEED_LAPSE_KPM = _SEED_LAPSE_DEGRPFT * DEGR_K / FT_M
"""Seed-fit temperature lapse rate, positive = cooling with height [K/m]."""
SEED_H_TROP_M = 36000.0 * FT_M
"""Seed-fit validity limit / tropopause, 36000 ft [m]."""
SEED_H_MIN_M = -5000.0
"""Lowest altitude of the seed fit [m]."""
SEED_H_MAX_M = 20000.0
"""Highest altitude of the seed fit (isothermal continuation) [m]."""

ATMOSPHERE_MODELS = {"us1976": 0, "seed_fit": 1}
"""Model name -> integer id for :func:`atmosphere` (used by the scenario loader)."""


@kernel
def sutherland_mu_pas(T_K):
    """Dynamic viscosity [Pa s] of air at temperature ``T_K`` [K], Sutherland's law."""
    return SUTHERLAND_BETA * T_K * math.sqrt(T_K) / (T_K + SUTHERLAND_S_K)


@kernel
def _air_state(T_K, p_pa):
    """Density [kg/m^3], speed of sound [m/s], viscosity [Pa s] from T [K] and p [Pa]."""
    rho_kgpm3 = p_pa / (R_JPKGK * T_K)
    a_mps = math.sqrt(GAMMA * R_JPKGK * T_K)
    return rho_kgpm3, a_mps, sutherland_mu_pas(T_K)


@kernel
def us1976_standard(h_m, r_star_jpmolk):
    """Standard temperature [K] and pressure [Pa] at geometric altitude ``h_m`` [m].

    ``r_star_jpmolk`` is the gas constant of the hydrostatic exponent g0 M0 / R*.
    No clamping: ``h_m`` must lie in [-5 km, 86 km]. Above 80 km the temperature is the
    molecular-scale temperature T_M = T M0/M of the standard (p, rho and a computed from
    it are the standard's; the kinetic temperature differs by up to 0.08 K at 86 km).
    """
    gmr = G0_MPS2 * M0_KGPMOL / r_star_jpmolk
    H_m = R0_M * h_m / (R0_M + h_m)  # geopotential altitude [m]
    Tb_K = T0_K
    pb_pa = P0_PA
    T_K = T0_K
    p_pa = P0_PA
    for i in range(_N_LAYERS):
        Hb_m = _LAYER_HB_M[i]
        L_kpm = _LAYER_L_KPM[i]
        last = i == _N_LAYERS - 1 or H_m < _LAYER_HB_M[i + 1]
        # Within this layer evaluate at H; otherwise at the layer top (next layer's base).
        Hx_m = H_m if last else _LAYER_HB_M[i + 1]
        if L_kpm == 0.0:
            T_K = Tb_K
            p_pa = pb_pa * math.exp(-gmr * (Hx_m - Hb_m) / Tb_K)
        else:
            T_K = Tb_K + L_kpm * (Hx_m - Hb_m)
            p_pa = pb_pa * math.pow(Tb_K / T_K, gmr / L_kpm)
        if last:
            break
        Tb_K = T_K
        pb_pa = p_pa
    return T_K, p_pa


@kernel
def us1976(h_m, dT_K, p_ratio, r_star_jpmolk=R_STAR_JPMOLK):
    """U.S. Standard Atmosphere 1976 from -5 km to 86 km geometric altitude ``h_m`` [m].

    ``dT_K`` [K] is added to the temperature, the standard pressure is multiplied by
    ``p_ratio`` [-]. ``r_star_jpmolk`` is the gas constant in the hydrostatic exponent:
    the standard's 8.31432 by default; the NASA NESC check cases' reference simulations
    use 8.31447 (their pressures sit 2e-5 above the standard's at 9 km, while their
    densities and speeds of sound keep R = 287.0531 J/(kg K)), which a scenario selects.
    Returns ``(T_K, p_pa, rho_kgpm3, a_mps, mu_pas, in_range)``.
    Outside the range (or for NaN) the altitude is clamped and ``in_range`` is False.
    """
    in_range = True
    if not (h_m >= H_MIN_M):
        h_m = H_MIN_M
        in_range = False
    elif h_m > H_MAX_M:
        h_m = H_MAX_M
        in_range = False
    T_std_K, p_std_pa = us1976_standard(h_m, r_star_jpmolk)
    T_K = T_std_K + dT_K
    p_pa = p_std_pa * p_ratio
    rho_kgpm3, a_mps, mu_pas = _air_state(T_K, p_pa)
    return T_K, p_pa, rho_kgpm3, a_mps, mu_pas, in_range


@kernel
def seed_fit(h_m, dT_K, p_ratio):
    """Seed paper eq. 2-4 troposphere fit at geometric altitude ``h_m`` [m], SI out.

    Linear temperature below 36000 ft (10972.8 m), isothermal above it up to 20 km.
    Offsets and return tuple as :func:`us1976`; outside [-5 km, 20 km] the altitude is
    clamped and ``in_range`` is False.
    """
    in_range = True
    if not (h_m >= SEED_H_MIN_M):
        h_m = SEED_H_MIN_M
        in_range = False
    elif h_m > SEED_H_MAX_M:
        h_m = SEED_H_MAX_M
        in_range = False
    if h_m <= SEED_H_TROP_M:
        T_std_K = SEED_T0_K - SEED_LAPSE_KPM * h_m
        p_std_pa = SEED_P0_PA * math.pow(T_std_K / SEED_T0_K, _SEED_EXPONENT)
    else:
        T_std_K = SEED_T0_K - SEED_LAPSE_KPM * SEED_H_TROP_M
        p_trop_pa = SEED_P0_PA * math.pow(T_std_K / SEED_T0_K, _SEED_EXPONENT)
        p_std_pa = p_trop_pa * math.exp(-G0_MPS2 * (h_m - SEED_H_TROP_M) / (R_JPKGK * T_std_K))
    T_K = T_std_K + dT_K
    p_pa = p_std_pa * p_ratio
    rho_kgpm3, a_mps, mu_pas = _air_state(T_K, p_pa)
    return T_K, p_pa, rho_kgpm3, a_mps, mu_pas, in_range


@kernel
def atmosphere(model_id, h_m, dT_K, p_ratio, r_star_jpmolk=R_STAR_JPMOLK):
    """Evaluate atmosphere model ``model_id`` (see ``ATMOSPHERE_MODELS``) at ``h_m`` [m].

    Same arguments and return tuple as :func:`us1976` (the seed fit ignores
    ``r_star_jpmolk``). An unknown id returns NaNs and
    ``in_range`` False.
    """
    if model_id == 0:
        return us1976(h_m, dT_K, p_ratio, r_star_jpmolk)
    if model_id == 1:
        return seed_fit(h_m, dT_K, p_ratio)
    nan = math.nan
    return nan, nan, nan, nan, nan, False


_T11_K = T0_K - 0.0065 * 11000.0
_P11_PA = P0_PA * (_T11_K / T0_K) ** (G0_MPS2 / (R_JPKGK * 0.0065))


@kernel
def pressure_altitude_m(p_pa):
    """Pressure altitude [m, geopotential] of a static pressure [Pa], a scalar: the 1976
    standard's troposphere and tropopause layer (0..20 km) inverted, what an altimeter set
    to 1013.25 hPa reads; 86 km for p <= 0."""
    if p_pa <= 0.0:
        return 86000.0
    if p_pa >= _P11_PA:
        return T0_K / 0.0065 * (1.0 - (p_pa / P0_PA) ** (R_JPKGK * 0.0065 / G0_MPS2))
    return 11000.0 + R_JPKGK * _T11_K / G0_MPS2 * math.log(_P11_PA / p_pa)
