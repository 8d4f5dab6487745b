"""Trim and linear modes of a vehicle on a flat Earth.

Trim solves the six body-axis accelerations (u', v', w', p', q', r') for zero, plus the
flight-path condition, by damped Newton iteration with a finite-difference Jacobian.
Unknowns: alpha, beta, pitch, bank (only in a turn), elevator, aileron and rudder
commands (pilot units, -1..1), throttle (0..1) and, with an engine, the shaft speed
(a constant-speed propeller: the blade angle at its governed speed, or the shaft speed
with the blade on a pitch stop). Straight flight holds the wings
level; a turn holds the given turn rate and is coordinated (zero lateral specific
force).

Linearisation differentiates the equations of motion numerically about the trim, in
the states (u, v, w, p, q, r, phi, theta), and splits the eigenvalues into the
classical modes: longitudinal short period and phugoid from (u, w, q, theta); lateral
roll, spiral and Dutch roll from (v, p, r, phi). The aerodynamic alpha-dot terms are
included: alpha-dot = (u w' - w u') / (u^2 + w^2) depends on the accelerations
themselves, so the linear system is implicit, (I - b c^T) x' = A0 x, and is solved for x'.
"""

import math
from dataclasses import dataclass, field

import numpy as np

from sitl.physics import controls as C
from sitl.physics import dynamics, environment, frames, gear, mass, propulsion
from sitl.physics import state as S
from sitl.physics.environment import atmosphere
from sitl.physics.units import FT_M, G0_MPS2, INHG_PA, KT_MPS, P0_PA

OMEGA_SCALE_RADPS = 100.0
"""The trim solves for the engine's shaft speed in units of this, to keep Newton's
unknowns of one size."""


@dataclass
class Mode:
    name: str
    eigenvalue: complex
    period_s: float | None
    damping_ratio: float | None
    time_constant_s: float | None
    natural_frequency_radps: float

    def as_dict(self):
        return {
            "name": self.name,
            "eigenvalue": [self.eigenvalue.real, self.eigenvalue.imag],
            "period_s": self.period_s,
            "damping_ratio": self.damping_ratio,
            "time_constant_s": self.time_constant_s,
            "natural_frequency_radps": self.natural_frequency_radps,
        }


@dataclass
class Trim:
    """A trimmed flight condition: state row, controls row, and the solved unknowns."""

    x: np.ndarray
    u: np.ndarray
    alpha_rad: float
    beta_rad: float
    theta_rad: float
    phi_rad: float
    v_tas_mps: float
    residual: float
    modes: list = field(default_factory=list)


def tas_from_cas(v_cas_mps, p_pa, rho_kgpm3):
    """True airspeed from calibrated airspeed (subsonic, isentropic pitot), m/s."""
    p0, rho0, g = P0_PA, 1.225, 1.4
    qc = p0 * ((1.0 + (g - 1.0) / 2.0 * rho0 / (g * p0) * v_cas_mps**2) ** (g / (g - 1.0)) - 1.0)
    return math.sqrt(
        2.0 * g / (g - 1.0) * p_pa / rho_kgpm3 * ((qc / p_pa + 1.0) ** ((g - 1.0) / g) - 1.0)
    )


def trim_kcas(model, env, kcas, h_msl_m, **options):
    """:func:`trim` at a calibrated airspeed (kt) instead of a true one; ``options`` as
    for :func:`trim`."""
    _T_K, p_pa, rho, *_ = environment.air(h_msl_m, env.params)
    return trim(model, env, tas_from_cas(kcas * KT_MPS, p_pa, rho), h_msl_m, **options)


def _euler_attitude(env):
    return env.params[environment.E_ATTITUDE] == environment.ATTITUDE_EULER


def _set_attitude(x, env, phi, theta, psi):
    """Write 3-2-1 Euler angles into x in the layout the environment integrates."""
    if _euler_attitude(env):
        x[S.ATT : S.ATT + 4] = (phi, theta, psi, 0.0)
    else:
        x[S.ATT : S.ATT + 4] = frames.euler_to_quat(phi, theta, psi)


def euler_angles(x, env):
    """(phi, theta, psi) rad of a state row, whichever attitude layout env uses."""
    if _euler_attitude(env):
        return float(x[S.ATT]), float(x[S.ATT + 1]), float(x[S.ATT + 2])
    return frames.dcm_to_euler(frames.quat_to_dcm(*x[S.ATT : S.ATT + 4]))


def _state(model, env, h_msl_m, v, alpha, beta, phi, theta, rates_b, flaps_cmd, u_gear_down=1.0):
    x = np.zeros(S.NX)
    x[S.POS + 2] = env.params[environment.E_H0_M] - h_msl_m
    x[S.VEL : S.VEL + 3] = (
        v * math.cos(alpha) * math.cos(beta),
        v * math.sin(beta),
        v * math.sin(alpha) * math.cos(beta),
    )
    _set_attitude(x, env, phi, theta, 0.0)
    x[S.OMEGA : S.OMEGA + 3] = rates_b
    # The flaps where their command puts them (the actuator has settled).
    x[S.FLAP_RAD] = model.params[dynamics.VP_FLAP_MAX_RAD] * max(0.0, min(1.0, flaps_cmd))
    x[S.FUEL : S.FUEL + mass.MAX_TANKS] = model.tanks[:, mass.T_INITIAL_KG]
    x[S.AERO_DOMAIN_VAR] = -1.0
    x[S.GEAR_POS] = 1.0 if u_gear_down >= 0.5 else 0.0
    if _has_engine(model):
        # Running, on the quasi-static manifold (its pressure is eq. 65's steady state).
        x[S.ENGINE_MODE + propulsion.ED_MODE] = propulsion.MODE_RUNNING
        x[S.ENGINE_MODE + propulsion.ED_MANIFOLD_QS] = 1.0
        eng = model.eng_params
        fixed = int(eng[propulsion.EP_PITCH_CONTROL]) == propulsion.PITCH_FIXED
        blade = eng[propulsion.EP_BLADE_FIXED_RAD] if fixed else eng[propulsion.EP_BLADE_MIN_RAD]
        x[S.ENGINE + propulsion.EC_BLADE_RAD] = blade
    return x


def _has_engine(model):
    return model.eng_params.shape[0] > 0


def _evaluate(x, u, model, env):
    dx = np.zeros(S.NX)
    out = np.zeros(dynamics.N_OUT)
    dynamics.evaluate(x, u, model, env, dx, out)
    return dx, out


def _check_where(model, env, h_msl_m, gamma_rad, turn_rate_radps):
    """RuntimeError, before any iteration, for a trim that cannot be asked: a height
    outside the atmosphere model or with the airplane's ground contacts (level) below
    the ground, or a flight-path angle or turn rate that is not a finite number."""
    for name, value in (("flight-path angle", gamma_rad), ("turn rate", turn_rate_radps)):
        if not math.isfinite(value):
            raise RuntimeError(f"the {name} {value} is not a finite number")
    p = env.params
    if int(p[environment.E_ATMOSPHERE]) == atmosphere.ATMOSPHERE_MODELS["seed_fit"]:
        lo, hi = atmosphere.SEED_H_MIN_M, atmosphere.SEED_H_MAX_M
    else:
        lo, hi = atmosphere.H_MIN_M, atmosphere.H_MAX_M
    if not lo <= h_msl_m <= hi:
        raise RuntimeError(
            f"{h_msl_m / FT_M:.0f} ft is outside the atmosphere model "
            f"({lo / FT_M:.0f} to {hi / FT_M:.0f} ft)"
        )
    n = int(model.params[dynamics.VP_N_CONTACTS])
    cg = model.params[dynamics.VP_CG_B_M : dynamics.VP_CG_B_M + 3]
    level = frames.euler_to_dcm(0.0, 0.0, 0.0)
    lowest_m = h_msl_m - gear.lowest_contact_m(model.contacts, n, cg, level)
    ground_m = p[environment.E_GROUND_H_M]
    if lowest_m < ground_m:
        raise RuntimeError(
            f"the airplane would stand {ground_m - lowest_m:.2f} m in the ground (at "
            f"{ground_m / FT_M:.0f} ft MSL): trim in the air, higher"
        )


def trim(
    model,
    env,
    v_tas_mps,
    h_msl_m,
    gamma_rad=0.0,
    turn_rate_radps=0.0,
    u0=None,
    tol=1e-9,
    max_iter=200,
):
    """Trim ``model`` in ``env`` (flat Earth) at true airspeed and altitude.

    Returns a :class:`Trim`; raises RuntimeError naming the residual (and a control that
    ran out, or an engine that cannot run there) when it fails.
    """
    if env.params[environment.E_EARTH] != environment.EARTH_FLAT:
        raise ValueError("trim works on a flat Earth only")
    _check_where(model, env, h_msl_m, gamma_rad, turn_rate_radps)
    u_base = np.array(C.DEFAULTS if u0 is None else u0, dtype=float)
    turning = turn_rate_radps != 0.0
    # z = [alpha, beta, theta, phi, pitch, roll, yaw, throttle, engine unknown (shaft
    #      speed / 100 rad/s, or a governed blade angle rad), stick-free elevator rad]
    engine = _has_engine(model)
    eng = model.eng_params
    # A constant-speed propeller is trimmed at the shaft speed its governor holds, with
    # the blade angle as the unknown; on a pitch stop the governor cannot hold it, and
    # the shaft speed is the unknown with the blade on that stop.
    governed = engine and int(eng[propulsion.EP_PITCH_CONTROL]) == propulsion.PITCH_CONSTANT_SPEED
    omega_gov = (
        propulsion.governed_omega_radps(eng, float(u_base[C.U_PROPELLER])) if governed else 0.0
    )
    blade_lo, blade_hi, blade_fixed = (
        (
            eng[propulsion.EP_BLADE_MIN_RAD],
            eng[propulsion.EP_BLADE_MAX_RAD],
            eng[propulsion.EP_BLADE_FIXED_RAD],
        )
        if engine
        else (0.0, 0.0, 0.0)
    )
    omega_stall = eng[propulsion.EP_STALL_OMEGA_RADPS] / OMEGA_SCALE_RADPS if engine else 0.0
    z = np.array([0.05, 0.0, 0.05 + gamma_rad, 0.0, 0.0, 0.0, 0.0, 0.5, 2.4])
    T_K, p_pa, rho, *_ = environment.air(h_msl_m, env.params)

    def steady_omega(throttle, blade_rad):
        try:
            r = propulsion.steady_state(
                eng,
                model.eng_tables,
                throttle,
                u_base[C.U_MIXTURE],
                rho,
                p_pa,
                T_K,
                v_tas_mps,
                blade_rad=blade_rad,
            )
        except ValueError as e:
            raise RuntimeError(f"trim did not converge: at throttle {throttle:.3g}, {e}") from e
        return r["rpm"] / propulsion.RPM_PER_RADPS / OMEGA_SCALE_RADPS

    # engine_unknown: "omega" (z[8] = shaft speed / OMEGA_SCALE_RADPS, at blade_rad) or
    # "blade" (z[8] = blade angle, rad, at omega_gov).
    setting = {"engine_unknown": "omega", "blade_rad": blade_fixed}
    if governed:
        # Start from the engine's equilibrium at the first throttle guess: the blade
        # angle where it runs at the governed speed (bisection: the speed falls as the
        # blade coarsens), or the stop where it comes nearest.
        w_gov = omega_gov / OMEGA_SCALE_RADPS
        lo, hi = blade_lo, blade_hi
        if omega_gov <= eng[propulsion.EP_GOV_ACTIVE_OMEGA_RADPS] or steady_omega(z[7], lo) < w_gov:
            setting["blade_rad"] = lo
        elif steady_omega(z[7], hi) > w_gov:
            setting["blade_rad"] = hi
        else:
            for _ in range(50):
                mid = 0.5 * (lo + hi)
                lo, hi = (mid, hi) if steady_omega(z[7], mid) > w_gov else (lo, mid)
            setting["engine_unknown"] = "blade"
    if setting["engine_unknown"] == "blade":
        z[8] = 0.5 * (lo + hi)
    elif engine:
        z[8] = steady_omega(z[7], setting["blade_rad"])
    if turning:
        z[3] = math.atan(v_tas_mps * turn_rate_radps / G0_MPS2)
    stick_free = model.params[dynamics.VP_FREE_ELEVATOR] > 0.0
    z = np.append(z, 0.0)  # z[9]: a stick-free elevator's deflection, rad
    free = [0, 1, 2, 4, 5, 6, 7] + ([3] if turning else []) + ([8] if engine else [])
    free += [9] if stick_free else []

    def build(z):
        alpha, beta, theta, phi = z[0], z[1], z[2], z[3]
        rates = (
            -turn_rate_radps * math.sin(theta),
            turn_rate_radps * math.sin(phi) * math.cos(theta),
            turn_rate_radps * math.cos(phi) * math.cos(theta),
        )
        x = _state(
            model,
            env,
            h_msl_m,
            v_tas_mps,
            alpha,
            beta,
            phi,
            theta,
            rates,
            u_base[C.U_FLAPS],
            u_base[C.U_GEAR_DOWN],
        )
        u = u_base.copy()
        u[C.U_PITCH], u[C.U_ROLL], u[C.U_YAW], u[C.U_THROTTLE] = z[4], z[5], z[6], z[7]
        if setting["engine_unknown"] == "blade":
            x[S.ENGINE + propulsion.EC_OMEGA_RADPS] = omega_gov
            x[S.ENGINE + propulsion.EC_BLADE_RAD] = z[8]
        elif engine:
            x[S.ENGINE + propulsion.EC_OMEGA_RADPS] = z[8] * OMEGA_SCALE_RADPS
            x[S.ENGINE + propulsion.EC_BLADE_RAD] = setting["blade_rad"]
        x[S.ELEVATOR_FREE] = z[9]
        return x, u

    def residual(z):
        x, u = build(z)
        dx, out = _evaluate(x, u, model, env)
        r = [
            dx[S.VEL] / 9.8,
            dx[S.VEL + 1] / 9.8,
            dx[S.VEL + 2] / 9.8,
            dx[S.OMEGA],
            dx[S.OMEGA + 1],
            dx[S.OMEGA + 2],
            (out[dynamics.O_VD_MPS] + v_tas_mps * math.sin(gamma_rad)) / v_tas_mps,
        ]
        if turning:
            r.append(out[dynamics.O_AY_B_MPS2] / 9.8)
        if engine:
            r.append(dx[S.ENGINE + propulsion.EC_OMEGA_RADPS] / 100.0)
        if stick_free:
            r.append(dx[S.ELEVATOR_FREE + 1] / 100.0)
        return np.array(r)

    def upper(i):
        """The upper bound of unknown i (a command's 1, a governed blade's stop), or None."""
        if 4 <= i <= 7:
            return 1.0
        return blade_hi if i == 8 and setting["engine_unknown"] == "blade" else None

    def solve(z):
        r = residual(z)
        for _ in range(max_iter):
            if np.max(np.abs(r)) < tol:
                break
            jac = np.zeros((len(r), len(free)))
            for k, i in enumerate(free):
                # Step inward at an upper bound, where the input is clamped.
                h = -1e-6 if upper(i) is not None and z[i] + 1e-6 > upper(i) else 1e-6
                zp = z.copy()
                zp[i] += h
                jac[:, k] = (residual(zp) - r) / h
            # Levenberg-Marquardt: Gauss-Newton steps, damped more while they fail to
            # reduce the sum of squared residuals.
            jtj, jtr = jac.T @ jac, jac.T @ r
            cost = r @ r
            improved = False
            for mu in (0.0, 1e-6, 1e-4, 1e-2, 1.0, 1e2):
                a = jtj + mu * np.diag(np.diag(jtj) + 1e-12)
                step = np.linalg.lstsq(a, -jtr, rcond=None)[0]
                zn = z.copy()
                zn[free] += step
                # Commands stay in their ranges (a clamped input has no slope to follow),
                # a governed blade between its stops.
                zn[4:7] = np.clip(zn[4:7], -1.0, 1.0)
                zn[7] = min(max(zn[7], 0.0), 1.0)
                if setting["engine_unknown"] == "blade":
                    zn[8] = min(max(zn[8], blade_lo), blade_hi)
                elif engine:  # a running engine turns faster than its stall speed
                    zn[8] = max(zn[8], omega_stall)
                rn = residual(zn)
                if rn @ rn < cost:
                    z, r = zn, rn
                    improved = True
                    break
            if not improved:
                break
        return z, r

    z, r = solve(z)
    for _ in range(3 if governed else 0):
        if setting["engine_unknown"] == "blade" and not blade_lo < z[8] < blade_hi:
            # On a stop: the governor cannot hold its speed; the shaft speed settles.
            setting["engine_unknown"], setting["blade_rad"] = "omega", z[8]
            z[8] = steady_omega(z[7], setting["blade_rad"])
        elif (
            setting["engine_unknown"] == "omega"
            and omega_gov > eng[propulsion.EP_GOV_ACTIVE_OMEGA_RADPS]
        ):
            # Off the stop when the governor would move the blade away from it.
            omega = z[8] * OMEGA_SCALE_RADPS
            on_fine = setting["blade_rad"] <= blade_lo and omega > omega_gov
            on_coarse = setting["blade_rad"] >= blade_hi and omega < omega_gov
            if not (on_fine or on_coarse):
                break
            setting["engine_unknown"], z[8] = "blade", setting["blade_rad"]
        else:
            break
        z, r = solve(z)
    worst = float(np.max(np.abs(r)))
    if worst > 1e-6:
        limits = [
            what
            for what, hit in (
                ("throttle full (more power than the engine gives here)", z[7] >= 1.0),
                ("elevator on its stop", abs(z[4]) >= 1.0),
                ("aileron on its stop", abs(z[5]) >= 1.0),
                ("rudder on its stop", abs(z[6]) >= 1.0),
            )
            if hit
        ]
        if not limits:
            limits = [
                "no steady flight found near this speed and height (outside the airplane's "
                "envelope, or beyond its data)"
            ]
        raise RuntimeError(
            f"trim did not converge: worst residual {worst:.3g}; {', '.join(limits)}"
            + f"; residuals {np.round(r, 6)} at unknowns {z}"
        )
    x, u = build(z)
    if engine:
        # Hand the dynamic manifold its steady pressure, so either model starts trimmed.
        _, out = _evaluate(x, u, model, env)
        x[S.ENGINE + propulsion.EC_P_M_PA] = out[dynamics.O_MANIFOLD_INHG] * INHG_PA
    result = Trim(x, u, z[0], z[1], z[2], z[3], v_tas_mps, worst)
    result.modes = modes(model, env, x, u)
    return result


def _euler_state(model, env, x_ref, e):
    """State row for perturbations e = (u, v, w, p, q, r, phi, theta) about x_ref."""
    x = x_ref.copy()
    x[S.VEL : S.VEL + 3] = e[0:3]
    x[S.OMEGA : S.OMEGA + 3] = e[3:6]
    psi = euler_angles(x_ref, env)[2]
    _set_attitude(x, env, e[6], e[7], psi)
    if len(e) > 8:
        x[S.ALPHA_DOT_RADPS] = e[8]
    return x


def jacobian(model, env, x, u):
    """A = d(u', v', w', p', q', r', phi', theta')/d(u, v, w, p, q, r, phi, theta).

    About a trim (u' = w' = 0): the alpha-dot the aerodynamics sees is
    (u w' - w u') / (u^2 + w^2), so with A0 the Jacobian at fixed alpha-dot and b the
    derivatives' sensitivity to alpha-dot, x' = A0 x + b c^T x', and A = (I - b c^T)^-1 A0.
    (No wind: the air-relative u, w are the Earth-relative ones.)
    """
    roll, pitch, _ = euler_angles(x, env)
    e0 = np.concatenate(
        [x[S.VEL : S.VEL + 3], x[S.OMEGA : S.OMEGA + 3], [roll, pitch], [x[S.ALPHA_DOT_RADPS]]]
    )

    def f(e):
        dx, _ = _evaluate(_euler_state(model, env, x, e), u, model, env)
        phi, theta = e[6], e[7]
        p, q, r = e[3], e[4], e[5]
        dphi = p + (q * math.sin(phi) + r * math.cos(phi)) * math.tan(theta)
        dtheta = q * math.cos(phi) - r * math.sin(phi)
        return np.concatenate([dx[S.VEL : S.VEL + 3], dx[S.OMEGA : S.OMEGA + 3], [dphi, dtheta]])

    a = np.zeros((8, 9))
    for i in range(9):
        h = 1e-5 * max(1.0, abs(e0[i]))
        ep, em = e0.copy(), e0.copy()
        ep[i] += h
        em[i] -= h
        a[:, i] = (f(ep) - f(em)) / (2.0 * h)
    a0, b = a[:, :8], a[:, 8]
    u0, w0 = x[S.VEL], x[S.VEL + 2]
    c = np.zeros(8)
    c[0] = -w0 / (u0 * u0 + w0 * w0)
    c[2] = u0 / (u0 * u0 + w0 * w0)
    return np.linalg.solve(np.eye(8) - np.outer(b, c), a0)


def _mode(name, lam):
    wn = abs(lam)
    if abs(lam.imag) > 1e-9:
        return Mode(name, lam, 2.0 * math.pi / abs(lam.imag), -lam.real / wn, None, wn)
    tc = -1.0 / lam.real if lam.real != 0.0 else math.inf
    return Mode(name, lam, None, None, tc, wn)


def modes(model, env, x, u):
    """Classical modes about (x, u): short period, phugoid, roll, spiral, Dutch roll."""
    a = jacobian(model, env, x, u)
    lon = np.linalg.eigvals(a[np.ix_([0, 2, 4, 7], [0, 2, 4, 7])])
    lat = np.linalg.eigvals(a[np.ix_([1, 3, 5, 6], [1, 3, 5, 6])])
    result = []
    lon_osc = sorted([v for v in lon if v.imag > 0], key=abs)
    lon_real = sorted([v for v in lon if abs(v.imag) <= 1e-12], key=abs)
    if len(lon_osc) == 2:
        result += [_mode("phugoid", lon_osc[0]), _mode("short_period", lon_osc[1])]
    else:
        names = ["phugoid", "short_period"] if lon_osc else []
        result += [_mode(n, v) for n, v in zip(names, lon_osc, strict=False)]
        result += [_mode(f"longitudinal_real_{i}", v) for i, v in enumerate(lon_real)]
    lat_osc = [v for v in lat if v.imag > 0]
    lat_real = sorted([v for v in lat if abs(v.imag) <= 1e-12], key=abs)
    result += [_mode("dutch_roll", v) for v in lat_osc]
    if len(lat_real) == 2:
        result += [_mode("spiral", lat_real[0]), _mode("roll", lat_real[1])]
    else:
        result += [_mode(f"lateral_real_{i}", v) for i, v in enumerate(lat_real)]
    return result
