"""Multipoint aerodynamic model (seed 3.2): lifting surfaces and bodies cut into strips.

Each surface (a wing half, a horizontal tail half or whole, a fin, a fuselage element)
is one row of a float64 array ``surfaces`` (n_surfaces, N_SURF_FIELDS), laid out by the
``F_*`` offsets below. The surface is cut into M spanwise strips of equal width (M = 1
is the seed's "separate polynomial model for each lifting surface"). Every strip gets
its own air velocity ``v_air_b + omega_b x r`` at its own point r, so in a spin the
outer wing tip sees more airspeed than the inner one, and its own local angle of attack
in the surface's own frame; the section polynomials times the local dynamic pressure,
chord and strip width give its force, which is resolved in body axes and summed with
its moment r x F. See :func:`multipoint_forces`.

Frames and points: body axes FRD; every position is relative to the body reference
point (the point ``sitl.physics.dynamics`` calls the origin of the body axes, fixed in the
airframe), and the moments returned are about that point (not about the CG, not about
an aerodynamic reference point).

Lifting surface geometry
------------------------
- ``root`` is the quarter-chord point of the root section; the quarter-chord line runs
  from it along the unit ``span`` direction e_s for ``span_m`` (dihedral and sweep are
  in e_s: a right wing half with dihedral G is (0, cos G, -sin G), its left half
  (0, -cos G, -sin G), a fin with its tip up (0, 0, -1)).
- The surface frame: x0 = body x made normal to e_s (unit); n0 = x0 x e_s, negated when
  e_s points left (e_s . y_b < 0) so that mirror-image halves have mirror-image frames:
  n0 is body +z (down) on both halves of a flat wing, +y (right) on a fin pointing up,
  -y on a fin pointing down. Incidence i turns the chord about the lateral axis
  y_l = n0 x x0: chord (forward) x_c = cos i x0 - sin i n0, normal n = sin i x0 + cos i n0
  (positive incidence puts the leading edge away from n: up for horizontal surfaces,
  left for a fin pointing up). (x_c, y_l, n) is right-handed.
- A strip's local angle of attack is alpha = atan2(v . n, v . x_c) with v its local air
  velocity (the point's velocity relative to the air); for the fin pointing up this is
  positive with the sideslip v_a > 0. Only the velocity in the section plane (x_c, n)
  counts (simple sweep theory): V_p^2 = (v . x_c)^2 + (v . n)^2, q = 0.5 rho eta V_p^2.
- Section coefficients, polynomials in the effective angle a = alpha + (control terms)
  (rad), each with up to 6 coefficients (C0 + C1 a + ... + C5 a^5): lift c_l, drag c_d,
  moment c_m (about the quarter chord, positive nose up about y_l, i.e. leading edge
  away from n). The polynomials hold on [alpha_poly_lo, alpha_poly_hi] and continue
  linearly (value and slope at the end) out to the stall limits [alpha_stall_lo,
  alpha_stall_hi], which contain that range (a fitted polynomial need not be trusted
  beyond its data); past the stall limits the coefficients blend (raised cosine over
  ``stall_blend``) into a flat plate:
  c_l = c_N sin a cos a, c_d = D0 + c_N sin^2 a, c_m = -0.25 c_N sin a |sin a| (D0 the
  drag polynomial's constant, c_N the ``normal_force_max`` at 90 deg), so 90 deg and
  flow from behind (180 deg) give finite forces.
- Chord varies linearly from ``chord_root`` to ``chord_tip`` (taper).
- Finite-span factors: ``lift_factor`` k multiplies the whole lift curve (for a 2-D
  section polynomial, k = a_3D / a_2D); ``tip_loss`` t shapes the spanwise lift
  loading f(s) = N max(0, 1 - t s^2), s = y / span (t = 0 uniform, t = 1 parabolic,
  t > 1 no lift outboard of s = 1/sqrt(t)), with N chosen so that the total lift at
  uniform alpha is unchanged (``F_LOADING_NORM``). It moves lift inboard: it lowers
  the roll damping of pure strip theory to the finite wing's. Drag and moment are
  not shaped.
- ``efficiency`` eta multiplies the local dynamic pressure (tail efficiency).
- Downwash (for a tail behind a wing): the local flow of the surface is turned by
  eps = (eps0 + d_eps/d_alpha * alpha_w) * max(0, u_a / V), with alpha_w =
  clamp(alpha - alpha_dot * l / max(V, V_MIN_LAG_MPS), -alpha_w_max, alpha_w_max), alpha
  the airplane's angle of attack atan2(w_a, u_a). l (``downwash_lag_m``, the tail arm)
  lags the downwash by the time the air takes from wing to tail, to first order
  (alpha(t - l/V) ~ alpha - alpha_dot l / V): this is where C_m_alpha_dot comes from.
  l = 0 gives no lag. The factor max(0, u_a / V) removes the downwash when the flow
  comes from the side or from behind; the clamp stands for the wing's stall. Turning
  the flow (rather than only subtracting eps from alpha) also tilts the tail's lift
  back with the downwash.
- Controls: up to ``N_CONTROL_SLOTS`` per surface. Each has a control id (``CONTROLS``),
  an effectiveness tau = d(alpha)/d(delta) (flap effectiveness), a sign (+1 when a
  positive deflection, in the vehicle's convention, increases the local alpha), the
  spanwise fraction [s0, s1] of the surface it covers, a section moment increment
  dcm = d(c_m)/d(delta), a drag increment dcd per delta^2 and a stall shift kappa in
  [0, 1]. With d = sign delta, Delta alpha = tau d and w the part of the strip's lift
  loading inside [s0, s1], the strip's section curves are taken at alpha + kappa
  Delta alpha w, and c_l gains C1 (1 - kappa) Delta alpha w (C1 the section's linear
  coefficient; faded out past the stall limits like the curves), c_d gains
  dcd d^2 w, c_m gains dcm d w. kappa = 1 is the pure effective-alpha model (the
  deflection moves the section along its curve, and toward its stall, by tau
  delta); kappa < 1 moves the stall less than the curve, as a flap does (a flap
  raises c_l,max and lowers the stall angle by only a few degrees).
  ``aileron_left`` takes +aileron, ``aileron_right`` -aileron: the vehicle's aileron
  deflection is the left aileron's (JSBSim's convention) and the right one is assumed
  to move by as much the other way.

Strip force, per strip [y_a, y_b] with weights W_L = integral of c f dy (lift), W_D =
integral of c dy (drag), W_M = integral of c^2 dy (moment), applied at the centroid of the
lift loading (of the chord when W_L = 0), with u, w the in-plane components of the
(downwash-turned) local velocity and V_p = sqrt(u^2 + w^2)::

    F = 0.5 rho eta V_p [k c_l W_L (w x_c - u n) - c_d W_D (u x_c + w n)]
    M = r x F + 0.5 rho eta V_p^2 c_m W_M y_l

Body elements (a fuselage or part of it, non-lifting): ``root`` is the start of its axis,
``span`` the unit axis direction, ``span_m`` its length; the chord fields hold the
diameter d at the start and the end (linear). Per strip, with v its local velocity,
v_x = v . e_s, v_c = v - v_x e_s the cross flow, P = integral of d dy and Delta A the
change of the cross-section area pi d^2 / 4 along the strip::

    F = -0.5 rho eta P (C_D0 |v| v + c_dc |v_c| v_c) + k_M rho eta v_x Delta A v_c

C_D0 (first drag coefficient) is the parasite drag on the planform, c_dc the cross-flow
drag (Allen; 1.2 for a circular cylinder) and the last term the slender-body (Munk)
normal force, rho V^2 sin(a) cos(a) dA/dx, with k_M (``munk_factor``) the apparent-mass
factor (k2 - k1; about 0.9 for a forebody, usually 0 for an afterbody whose flow
separates). The body gives drag and side force (and normal force) but no lift curve.

Analytic strips (seed eq. 61-62): :func:`strip_taylor` gives alpha(y) and q(y) at and
along the root of a lifting surface, :func:`strip_k` the k_i of Z = sum C_i k_i, and
:func:`strip_z` the sum. See :func:`strip_k` for the derivation and truncation order.

The TOML keys read by :func:`load_multipoint` are listed there.

Calling it from the equations of motion (``sitl.physics.dynamics.evaluate``; not wired yet)::

    fx, fy, fz, mx, my, mz = multipoint.multipoint_forces(
        (ua, va, wa),                 # air-relative body velocity, as evaluate builds it
        (p_a, q_a, r_a),              # the rates the vehicle's aerodynamics take
        rho,                          # (relative to the air, or inertial)
        (var[aero.VAR_ELEVATOR], var[aero.VAR_AILERON],
         var[aero.VAR_RUDDER], var[aero.VAR_FLAP]),   # surface_rad(...), flap state
        x[S.ALPHA_DOT_RADPS],
        model.surfaces,
    )
    # moments are about the body reference point: about the CG add (-cg_b) x F

An array of shape (0, N_SURF_FIELDS) gives zero force. Nothing divides by V: the
result is finite at rest and in any attitude, so the aero domain policies have
nothing to guard (they may still guard polynomial terms summed alongside).
"""

import math

import numpy as np

from sitl.physics.jit import kernel

# ----------------------------------------------------------------------------- layout
N_POLY = 6
"""Coefficients per section polynomial (up to 5th order)."""
N_CONTROL_SLOTS = 2
N_CTRL_FIELDS = 8

KIND_LIFTING = 0
KIND_BODY = 1

F_KIND = 0
"""KIND_LIFTING or KIND_BODY."""
F_ROOT_B_M = 1
"""Root quarter-chord point (body: start of the axis), body axes, m (3)."""
F_SPAN_B = 4
"""Unit span direction e_s (body: axis direction), body axes (3)."""
F_SPAN_M = 7
F_CHORD_ROOT_M = 8
F_CHORD_TIP_M = 9
"""Chord at root and tip, m (body: diameter at the start and the end of the axis)."""
F_INCIDENCE_RAD = 10
F_CHORD_AXIS_B = 11
"""Derived: unit chord direction x_c (forward), body axes (3)."""
F_NORMAL_B = 14
"""Derived: unit normal n, body axes (3)."""
F_LATERAL_B = 17
"""Derived: unit lateral axis y_l = n x x_c, body axes (3): the section pitch axis."""
F_N_STRIPS = 20
F_CL = 21
F_CD = 27
F_CM = 33
"""Section lift, drag, moment polynomial coefficients C0..C5 (per rad^k), 6 each."""
F_ALPHA_POLY_LO_RAD = 39
F_ALPHA_POLY_HI_RAD = 40
"""Range of the polynomials; between it and the stall limits they continue linearly."""
F_ALPHA_STALL_LO_RAD = 41
F_ALPHA_STALL_HI_RAD = 42
F_STALL_BLEND_RAD = 43
F_CN_MAX = 44
"""Flat-plate normal force coefficient at 90 deg, used past the stall limits."""
F_LIFT_FACTOR = 45
F_TIP_LOSS = 46
F_LOADING_NORM = 47
"""Derived: N of the tip-loss loading (total lift at uniform alpha unchanged)."""
F_EFFICIENCY = 48
F_DW_EPS0_RAD = 49
F_DW_GRADIENT = 50
F_DW_LAG_M = 51
F_DW_ALPHA_MAX_RAD = 52
F_CTRL = 53
"""N_CONTROL_SLOTS slots of N_CTRL_FIELDS: id, tau, sign, s0, s1, dcm (per rad),
stall shift kappa (0..1), dcd (per rad^2)."""
C_ID = 0
C_TAU = 1
C_SIGN = 2
C_S0 = 3
C_S1 = 4
C_DCM = 5
C_STALL_SHIFT = 6
C_DCD = 7
F_CD_CROSSFLOW = F_CTRL + N_CONTROL_SLOTS * N_CTRL_FIELDS
F_MUNK = F_CD_CROSSFLOW + 1
N_SURF_FIELDS = F_MUNK + 1

CTRL_NONE = 0
CTRL_ELEVATOR = 1
CTRL_AILERON_LEFT = 2
CTRL_AILERON_RIGHT = 3
CTRL_RUDDER = 4
CTRL_FLAP = 5
CONTROLS = {
    "none": CTRL_NONE,
    "elevator": CTRL_ELEVATOR,
    "aileron_left": CTRL_AILERON_LEFT,
    "aileron_right": CTRL_AILERON_RIGHT,
    "rudder": CTRL_RUDDER,
    "flap": CTRL_FLAP,
}
"""Deflection each control id takes from ``deflections_rad`` = (elevator, aileron,
rudder, flap): aileron_right takes minus the aileron."""

V_MIN_LAG_MPS = 1.0
"""Airspeed below which the downwash lag time l / V uses this speed instead."""
MAX_STRIPS = 256


# ----------------------------------------------------------------------------- helpers
@kernel
def _poly(s, i, base, a):
    """Polynomial with coefficients s[i, base : base + N_POLY] at a (Horner)."""
    return s[i, base] + a * (
        s[i, base + 1]
        + a * (s[i, base + 2] + a * (s[i, base + 3] + a * (s[i, base + 4] + a * s[i, base + 5])))
    )


@kernel
def _dpoly(s, i, base, a):
    """Derivative of the polynomial at a."""
    return s[i, base + 1] + a * (
        2.0 * s[i, base + 2]
        + a * (3.0 * s[i, base + 3] + a * (4.0 * s[i, base + 4] + a * 5.0 * s[i, base + 5]))
    )


@kernel
def _unstalled(s, i, base, a):
    """A section polynomial inside its range, continued linearly (value and slope at the
    range's end) between the range and the stall limits."""
    lo = s[i, F_ALPHA_POLY_LO_RAD]
    hi = s[i, F_ALPHA_POLY_HI_RAD]
    if a < lo:
        return _poly(s, i, base, lo) + _dpoly(s, i, base, lo) * (a - lo)
    if a > hi:
        return _poly(s, i, base, hi) + _dpoly(s, i, base, hi) * (a - hi)
    return _poly(s, i, base, a)


@kernel
def section_coefficients(surfaces, i, alpha_rad):
    """(c_l, c_d, c_m) of surface i at effective angle alpha_rad in [-pi, pi]: the
    polynomials inside their range, continued linearly up to the stall limits, a flat
    plate past them, blended."""
    cl, cd, cm, _w = _section(surfaces, i, alpha_rad)
    return cl, cd, cm


@kernel
def _section(surfaces, i, alpha_rad):
    """(c_l, c_d, c_m, w): :func:`section_coefficients` and the weight w of the unstalled
    curves (1 inside the stall limits, 0 past the blend)."""
    lo = surfaces[i, F_ALPHA_STALL_LO_RAD]
    hi = surfaces[i, F_ALPHA_STALL_HI_RAD]
    if alpha_rad >= lo and alpha_rad <= hi:
        return (
            _unstalled(surfaces, i, F_CL, alpha_rad),
            _unstalled(surfaces, i, F_CD, alpha_rad),
            _unstalled(surfaces, i, F_CM, alpha_rad),
            1.0,
        )
    edge = hi if alpha_rad > hi else lo
    t = abs(alpha_rad - edge) / surfaces[i, F_STALL_BLEND_RAD]
    w = 0.5 * (1.0 + math.cos(math.pi * t)) if t < 1.0 else 0.0
    cn = surfaces[i, F_CN_MAX]
    cd0 = surfaces[i, F_CD]
    sa, ca = math.sin(alpha_rad), math.cos(alpha_rad)
    se, ce = math.sin(edge), math.cos(edge)
    cl = cn * sa * ca
    cd = cd0 + cn * sa * sa
    cm = -0.25 * cn * sa * abs(sa)
    if w > 0.0:
        cl += w * (_unstalled(surfaces, i, F_CL, edge) - cn * se * ce)
        cd += w * (_unstalled(surfaces, i, F_CD, edge) - (cd0 + cn * se * se))
        cm += w * (_unstalled(surfaces, i, F_CM, edge) + 0.25 * cn * se * abs(se))
    return cl, cd, cm, w


@kernel
def _int_c(c0, c1, y):
    return c0 * y + 0.5 * c1 * y * y


@kernel
def _int_cy(c0, c1, y):
    return 0.5 * c0 * y * y + c1 * y * y * y / 3.0


@kernel
def _int_cc(c0, c1, y):
    return c0 * c0 * y + c0 * c1 * y * y + c1 * c1 * y * y * y / 3.0


@kernel
def _int_cf(c0, c1, k, y):
    y2 = y * y
    return c0 * y + 0.5 * c1 * y2 - k * (c0 * y2 * y / 3.0 + 0.25 * c1 * y2 * y2)


@kernel
def _int_cfy(c0, c1, k, y):
    y2 = y * y
    return 0.5 * c0 * y2 + c1 * y2 * y / 3.0 - k * (0.25 * c0 * y2 * y2 + 0.2 * c1 * y2 * y2 * y)


@kernel
def _lift_weight(c0, c1, k, y_max, a, b):
    """Integral of c (1 - k y^2) over [a, b] clipped to y <= y_max (unnormalised)."""
    hi = min(b, y_max)
    if hi <= a:
        return 0.0
    return _int_cf(c0, c1, k, hi) - _int_cf(c0, c1, k, a)


@kernel
def _loading(surfaces, i):
    """(c0, c1, k, y_max): chord c0 + c1 y, loading 1 - k y^2 up to y_max, m."""
    span = surfaces[i, F_SPAN_M]
    c0 = surfaces[i, F_CHORD_ROOT_M]
    c1 = (surfaces[i, F_CHORD_TIP_M] - c0) / span
    t = surfaces[i, F_TIP_LOSS]
    k = t / (span * span)
    y_max = span / math.sqrt(t) if t > 1.0 else span
    return c0, c1, k, y_max


@kernel
def _deflection(ctrl_id, deflections_rad):
    de, da, dr, df = deflections_rad
    if ctrl_id == CTRL_ELEVATOR:
        return de
    if ctrl_id == CTRL_AILERON_LEFT:
        return da
    if ctrl_id == CTRL_AILERON_RIGHT:
        return -da
    if ctrl_id == CTRL_RUDDER:
        return dr
    if ctrl_id == CTRL_FLAP:
        return df
    return 0.0


@kernel
def _downwash(surfaces, i, alpha_b, cos_fwd, v_mps, alpha_dot_radps):
    """(cos eps, sin eps) of the downwash angle eps at surface i."""
    eps0 = surfaces[i, F_DW_EPS0_RAD]
    grad = surfaces[i, F_DW_GRADIENT]
    if eps0 == 0.0 and grad == 0.0:
        return 1.0, 0.0
    a_max = surfaces[i, F_DW_ALPHA_MAX_RAD]
    a_w = alpha_b - alpha_dot_radps * surfaces[i, F_DW_LAG_M] / max(v_mps, V_MIN_LAG_MPS)
    a_w = max(-a_max, min(a_max, a_w))
    eps = (eps0 + grad * a_w) * cos_fwd
    return math.cos(eps), math.sin(eps)


@kernel
def _air(v_air_b):
    """(V, alpha, max(0, u_a / V)) of the air-relative body velocity."""
    ua, va, wa = v_air_b
    v_mps = math.sqrt(ua * ua + va * va + wa * wa)
    if v_mps > 0.0:
        return v_mps, math.atan2(wa, ua), max(0.0, ua / v_mps)
    return 0.0, 0.0, 0.0


@kernel
def _point_velocity(v_air_b, omega_b, rx, ry, rz):
    """v_air + omega x r: the velocity of body point r relative to the air, m/s."""
    p, q, r = omega_b
    return (
        v_air_b[0] + q * rz - r * ry,
        v_air_b[1] + r * rx - p * rz,
        v_air_b[2] + p * ry - q * rx,
    )


@kernel
def _strip_point(surfaces, i, j):
    """Strip j of surface i: (rx, ry, rz, a, b, W_L, W_D, W_M) with [a, b] the strip in m
    along the span, the lift weight W_L including the loading norm N (m^2), W_D (m^2) and
    W_M (m^3); r (m, body) the centroid of the lift loading (of the chord if W_L = 0)."""
    span = surfaces[i, F_SPAN_M]
    m = int(surfaces[i, F_N_STRIPS])
    a = span * j / m
    b = span * (j + 1) / m
    c0, c1, k, y_max = _loading(surfaces, i)
    w_d = _int_c(c0, c1, b) - _int_c(c0, c1, a)
    w_m = _int_cc(c0, c1, b) - _int_cc(c0, c1, a)
    w_l = 0.0
    if surfaces[i, F_KIND] == KIND_LIFTING:
        w_l = _lift_weight(c0, c1, k, y_max, a, b)
    if w_l > 0.0:
        hi = min(b, y_max)
        y_c = (_int_cfy(c0, c1, k, hi) - _int_cfy(c0, c1, k, a)) / w_l
    elif w_d > 0.0:
        y_c = (_int_cy(c0, c1, b) - _int_cy(c0, c1, a)) / w_d
    else:
        y_c = 0.5 * (a + b)
    rx = surfaces[i, F_ROOT_B_M] + y_c * surfaces[i, F_SPAN_B]
    ry = surfaces[i, F_ROOT_B_M + 1] + y_c * surfaces[i, F_SPAN_B + 1]
    rz = surfaces[i, F_ROOT_B_M + 2] + y_c * surfaces[i, F_SPAN_B + 2]
    return rx, ry, rz, a, b, w_l * surfaces[i, F_LOADING_NORM], w_d, w_m


@kernel
def _dot_field(surfaces, i, base, x, y, z):
    return surfaces[i, base] * x + surfaces[i, base + 1] * y + surfaces[i, base + 2] * z


# ------------------------------------------------------------------------------ forces
@kernel
def multipoint_forces(v_air_b, omega_b, rho_kgpm3, deflections_rad, alpha_dot_radps, surfaces):
    """Aerodynamic force (N) and moment (N m) of all surfaces, body axes, about the body
    reference point: (fx, fy, fz, mx, my, mz).

    v_air_b = (u_a, v_a, w_a): the body's velocity relative to the air at the body
    reference point, body axes, m/s. omega_b = (p, q, r): body rates relative to the
    air, rad/s. rho_kgpm3: air density. deflections_rad = (elevator, aileron, rudder,
    flap), rad, in the vehicle's sign convention (the surfaces' control signs map them
    onto local alpha). alpha_dot_radps: d(alpha)/dt, for the downwash lag. surfaces:
    (n, N_SURF_FIELDS) as laid out above. No allocation.
    """
    v_mps, alpha_b, cos_fwd = _air(v_air_b)
    fx = 0.0
    fy = 0.0
    fz = 0.0
    mx = 0.0
    my = 0.0
    mz = 0.0
    for i in range(surfaces.shape[0]):
        m = int(surfaces[i, F_N_STRIPS])
        half_rho = 0.5 * rho_kgpm3 * surfaces[i, F_EFFICIENCY]
        ex, ey, ez = surfaces[i, F_SPAN_B], surfaces[i, F_SPAN_B + 1], surfaces[i, F_SPAN_B + 2]
        if surfaces[i, F_KIND] == KIND_BODY:
            cd0 = surfaces[i, F_CD]
            cdc = surfaces[i, F_CD_CROSSFLOW]
            munk = surfaces[i, F_MUNK]
            d0 = surfaces[i, F_CHORD_ROOT_M]
            d1 = (surfaces[i, F_CHORD_TIP_M] - d0) / surfaces[i, F_SPAN_M]
            for j in range(m):
                rx, ry, rz, a, b, _w_l, w_d, _w_m = _strip_point(surfaces, i, j)
                da = 0.25 * math.pi * ((d0 + d1 * b) ** 2 - (d0 + d1 * a) ** 2)
                vx, vy, vz = _point_velocity(v_air_b, omega_b, rx, ry, rz)
                v_ax = vx * ex + vy * ey + vz * ez
                cx, cy, cz = vx - v_ax * ex, vy - v_ax * ey, vz - v_ax * ez
                v_abs = math.sqrt(vx * vx + vy * vy + vz * vz)
                vc_abs = math.sqrt(cx * cx + cy * cy + cz * cz)
                k_v = -half_rho * w_d * cd0 * v_abs
                k_c = -half_rho * w_d * cdc * vc_abs + 2.0 * half_rho * munk * v_ax * da
                sx, sy, sz = k_v * vx + k_c * cx, k_v * vy + k_c * cy, k_v * vz + k_c * cz
                fx += sx
                fy += sy
                fz += sz
                mx += ry * sz - rz * sy
                my += rz * sx - rx * sz
                mz += rx * sy - ry * sx
            continue

        ce, se = _downwash(surfaces, i, alpha_b, cos_fwd, v_mps, alpha_dot_radps)
        xcx, xcy, xcz = (
            surfaces[i, F_CHORD_AXIS_B],
            surfaces[i, F_CHORD_AXIS_B + 1],
            surfaces[i, F_CHORD_AXIS_B + 2],
        )
        nx, ny, nz = (
            surfaces[i, F_NORMAL_B],
            surfaces[i, F_NORMAL_B + 1],
            surfaces[i, F_NORMAL_B + 2],
        )
        k_lift = surfaces[i, F_LIFT_FACTOR]
        c0, c1, k, y_max = _loading(surfaces, i)
        span = surfaces[i, F_SPAN_M]
        # Control terms of each slot, for a strip wholly inside its span: the
        # deflection delta (times sign), the alpha shift kappa tau delta, the lift
        # increment slope C1 (1 - kappa) tau delta, dcm delta and dcd delta^2.
        a_ref = surfaces[i, F_CL + 1]
        delta_0 = 0.0
        delta_1 = 0.0
        for slot in range(N_CONTROL_SLOTS):
            base = F_CTRL + slot * N_CTRL_FIELDS
            ctrl_id = int(surfaces[i, base + C_ID])
            if ctrl_id == CTRL_NONE:
                continue
            delta = _deflection(ctrl_id, deflections_rad) * surfaces[i, base + C_SIGN]
            if slot == 0:
                delta_0 = delta
            else:
                delta_1 = delta
        for j in range(m):
            rx, ry, rz, a, b, w_l, w_d, w_m = _strip_point(surfaces, i, j)
            vx, vy, vz = _point_velocity(v_air_b, omega_b, rx, ry, rz)
            u0 = xcx * vx + xcy * vy + xcz * vz
            w0 = nx * vx + ny * vy + nz * vz
            u = u0 * ce + w0 * se
            w = w0 * ce - u0 * se
            vp2 = u * u + w * w
            if vp2 == 0.0:
                continue
            alpha = math.atan2(w, u)
            d_cl = 0.0
            d_cd = 0.0
            d_cm = 0.0
            for slot in range(N_CONTROL_SLOTS):
                delta = delta_0 if slot == 0 else delta_1
                if delta == 0.0:
                    continue
                base = F_CTRL + slot * N_CTRL_FIELDS
                lo = max(a, surfaces[i, base + C_S0] * span)
                hi = min(b, surfaces[i, base + C_S1] * span)
                if hi <= lo:
                    continue
                w_all = _lift_weight(c0, c1, k, y_max, a, b)
                if w_all > 0.0:
                    frac = _lift_weight(c0, c1, k, y_max, lo, hi) / w_all
                else:
                    frac = (hi - lo) / (b - a)
                d_alpha = surfaces[i, base + C_TAU] * delta * frac
                kappa = surfaces[i, base + C_STALL_SHIFT]
                alpha += kappa * d_alpha
                d_cl += a_ref * (1.0 - kappa) * d_alpha
                d_cd += surfaces[i, base + C_DCD] * delta * delta * frac
                d_cm += surfaces[i, base + C_DCM] * delta * frac
            if alpha > math.pi:
                alpha -= 2.0 * math.pi
            elif alpha < -math.pi:
                alpha += 2.0 * math.pi
            cl, cd, cm, w_unstalled = _section(surfaces, i, alpha)
            cl += w_unstalled * d_cl
            cd += d_cd
            vp = math.sqrt(vp2)
            k_l = half_rho * vp * k_lift * cl * w_l
            k_d = half_rho * vp * cd * w_d
            # Lift along (w x_c - u n) / V_p, drag along -(u x_c + w n) / V_p.
            a_x = k_l * w - k_d * u
            a_n = -k_l * u - k_d * w
            sx = a_x * xcx + a_n * nx
            sy = a_x * xcy + a_n * ny
            sz = a_x * xcz + a_n * nz
            k_m = half_rho * vp2 * (cm + d_cm) * w_m
            fx += sx
            fy += sy
            fz += sz
            mx += ry * sz - rz * sy + k_m * surfaces[i, F_LATERAL_B]
            my += rz * sx - rx * sz + k_m * surfaces[i, F_LATERAL_B + 1]
            mz += rx * sy - ry * sx + k_m * surfaces[i, F_LATERAL_B + 2]
    return fx, fy, fz, mx, my, mz


@kernel
def strip_air(v_air_b, omega_b, alpha_dot_radps, surfaces, i, j):
    """Diagnostics of strip j of surface i: (rx, ry, rz, V_p, alpha_local): its point (m,
    body), the in-plane airspeed (m/s; for a body the full local airspeed) and the local
    angle of attack after downwash, before control terms (rad; for a body the angle
    between the local velocity and the axis)."""
    v_mps, alpha_b, cos_fwd = _air(v_air_b)
    rx, ry, rz, _a, _b, _w_l, _w_d, _w_m = _strip_point(surfaces, i, j)
    vx, vy, vz = _point_velocity(v_air_b, omega_b, rx, ry, rz)
    if surfaces[i, F_KIND] == KIND_BODY:
        v_abs = math.sqrt(vx * vx + vy * vy + vz * vz)
        v_ax = _dot_field(surfaces, i, F_SPAN_B, vx, vy, vz)
        ang = math.acos(max(-1.0, min(1.0, v_ax / v_abs))) if v_abs > 0.0 else 0.0
        return rx, ry, rz, v_abs, ang
    ce, se = _downwash(surfaces, i, alpha_b, cos_fwd, v_mps, alpha_dot_radps)
    u0 = _dot_field(surfaces, i, F_CHORD_AXIS_B, vx, vy, vz)
    w0 = _dot_field(surfaces, i, F_NORMAL_B, vx, vy, vz)
    u = u0 * ce + w0 * se
    w = w0 * ce - u0 * se
    return rx, ry, rz, math.sqrt(u * u + w * w), math.atan2(w, u)


# ----------------------------------------------------------------- analytic strips (61-62)
@kernel
def strip_taylor(v_air_b, omega_b, rho_kgpm3, alpha_dot_radps, surfaces, i):
    """Root values and span derivatives of alpha(y) and q(y) on lifting surface i (seed
    eq. 61): (alpha0 rad, dalpha/dy rad/m, d2alpha/dy2 rad/m^2, q0 Pa, dq/dy Pa/m,
    d2q/dy2 Pa/m^2), y (m) along e_s from the root.

    The local velocity is v(y) = v_air + omega x (r0 + y e_s) = v0 + y v1, v1 = omega x e_s:
    exactly linear in y. Its in-plane components (after incidence and downwash, a
    rotation) are u = u0 + u1 y, w = w0 + w1 y, so with D = u0^2 + w0^2,
    N = u0 w1 - w0 u1, P = u0 u1 + w0 w1:

        q(y)  = 0.5 rho eta (u^2 + w^2): q0 = 0.5 rho eta D, q' = rho eta P,
                q'' = rho eta (u1^2 + w1^2)   (exact: q is quadratic in y)
        alpha = atan2(w, u): alpha' = N / D, alpha'' = -2 N P / D^2

    Control terms are not included (they are piecewise along the span); a uniform
    shift of alpha only moves alpha0."""
    v_mps, alpha_b, cos_fwd = _air(v_air_b)
    if surfaces[i, F_KIND] != KIND_LIFTING:
        return math.nan, math.nan, math.nan, math.nan, math.nan, math.nan
    ce, se = _downwash(surfaces, i, alpha_b, cos_fwd, v_mps, alpha_dot_radps)
    rx, ry, rz = surfaces[i, F_ROOT_B_M], surfaces[i, F_ROOT_B_M + 1], surfaces[i, F_ROOT_B_M + 2]
    vx, vy, vz = _point_velocity(v_air_b, omega_b, rx, ry, rz)
    p, q, r = omega_b
    ex, ey, ez = surfaces[i, F_SPAN_B], surfaces[i, F_SPAN_B + 1], surfaces[i, F_SPAN_B + 2]
    v1x, v1y, v1z = q * ez - r * ey, r * ex - p * ez, p * ey - q * ex
    a0 = _dot_field(surfaces, i, F_CHORD_AXIS_B, vx, vy, vz)
    b0 = _dot_field(surfaces, i, F_NORMAL_B, vx, vy, vz)
    a1 = _dot_field(surfaces, i, F_CHORD_AXIS_B, v1x, v1y, v1z)
    b1 = _dot_field(surfaces, i, F_NORMAL_B, v1x, v1y, v1z)
    u0, w0 = a0 * ce + b0 * se, b0 * ce - a0 * se
    u1, w1 = a1 * ce + b1 * se, b1 * ce - a1 * se
    d = u0 * u0 + w0 * w0
    rho_eta = rho_kgpm3 * surfaces[i, F_EFFICIENCY]
    if d == 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0, rho_eta * (u1 * u1 + w1 * w1)
    n = u0 * w1 - w0 * u1
    pp = u0 * u1 + w0 * w1
    return (
        math.atan2(w0, u0),
        n / d,
        -2.0 * n * pp / (d * d),
        0.5 * rho_eta * d,
        rho_eta * pp,
        rho_eta * (u1 * u1 + w1 * w1),
    )


_FACT = (1.0, 1.0, 2.0, 6.0, 24.0, 120.0)


@kernel
def _k_moment(i, a0, a1, a2, g0, g1, g2, g3, g4, g5, s_max):
    """Integral over s in [0, s_max] of (a0 + a1 s + a2 s^2)^i (g0 + g1 s + ... + g5 s^5)."""
    total = 0.0
    for nb in range(i + 1):
        for nc in range(i - nb + 1):
            na = i - nb - nc
            coef = _FACT[i] / (_FACT[na] * _FACT[nb] * _FACT[nc])
            coef *= a0**na * a1**nb * a2**nc
            if coef == 0.0:
                continue
            e = nb + 2 * nc
            acc = 0.0
            for jj in range(6):
                g = g0
                if jj == 1:
                    g = g1
                elif jj == 2:
                    g = g2
                elif jj == 3:
                    g = g3
                elif jj == 4:
                    g = g4
                elif jj == 5:
                    g = g5
                if g != 0.0:
                    acc += g * s_max ** (e + jj + 1) / (e + jj + 1)
            total += coef * acc
    return total


@kernel
def strip_k(
    alpha0_rad,
    dalpha_dy,
    d2alpha_dy2,
    q0_pa,
    dq_dy,
    d2q_dy2,
    span_m,
    chord_root_m,
    chord_tip_m,
    tip_loss,
):
    """The k_0..k_5 of seed eq. 62, Z = sum_i C_i k_i, for a surface of span L with
    chord c(y) linear from root to tip and the tip-loss loading f(y) of the module doc
    (f = 1 for tip_loss = 0, the seed's eq. 61 as printed):

        k_i = integral_0^L alpha(y)^i q(y) c(y) f(y) dy   (N rad^i; the C_i per rad^i)

    with the seed's second-order Taylor forms alpha(y) = alpha0 + alpha' y + alpha'' y^2/2
    and q(y) = q0 + q' y + q'' y^2/2 (exact for q: see :func:`strip_taylor`). With
    s = y / L the integrand is the polynomial (A0 + A1 s + A2 s^2)^i g(s), A1 = alpha' L,
    A2 = alpha'' L^2 / 2, g = q c f of degree 5, integrated term by term (multinomial
    expansion). Truncation: alpha(y) drops its y^3 term, so for a rate Omega (the
    component of omega x e_s in the section plane) Z is in error by
    O((Omega L / V)^3) relative to the strip integral, shrinking by about 8 when the
    rate halves; q, c and f are exact. Z is the force along the surface normal n (body
    +z for a flat wing at zero incidence) for C_i fitted to the normal-force coefficient
    c_z(alpha) = -(c_l cos alpha + c_d sin alpha) (with tip_loss = 0 and lift_factor =
    1, where lift and drag have the same weight), or along x_c for the chordwise
    c_x = c_l sin alpha - c_d cos alpha; the k_i serve any
    coefficient that is a function of the local alpha alone, and being linear in the
    C_i they let the C_i be fitted to data by linear least squares.
    """
    L = span_m
    t = tip_loss
    s_max = 1.0 / math.sqrt(t) if t > 1.0 else 1.0
    cr = chord_root_m
    cs = chord_tip_m - chord_root_m
    # Loading normalisation N: integral of c over [0, 1] / integral of c (1 - t s^2).
    denom = cr * s_max + 0.5 * cs * s_max**2 - t * (cr * s_max**3 / 3.0 + 0.25 * cs * s_max**4)
    norm = (cr + 0.5 * cs) / denom if denom > 0.0 else 0.0
    q0 = q0_pa
    q1 = dq_dy * L
    q2 = 0.5 * d2q_dy2 * L * L
    h0 = q0 * cr
    h1 = q0 * cs + q1 * cr
    h2 = q1 * cs + q2 * cr
    h3 = q2 * cs
    g0 = h0 * norm * L
    g1 = h1 * norm * L
    g2 = (h2 - t * h0) * norm * L
    g3 = (h3 - t * h1) * norm * L
    g4 = -t * h2 * norm * L
    g5 = -t * h3 * norm * L
    a0 = alpha0_rad
    a1 = dalpha_dy * L
    a2 = 0.5 * d2alpha_dy2 * L * L
    return (
        _k_moment(0, a0, a1, a2, g0, g1, g2, g3, g4, g5, s_max),
        _k_moment(1, a0, a1, a2, g0, g1, g2, g3, g4, g5, s_max),
        _k_moment(2, a0, a1, a2, g0, g1, g2, g3, g4, g5, s_max),
        _k_moment(3, a0, a1, a2, g0, g1, g2, g3, g4, g5, s_max),
        _k_moment(4, a0, a1, a2, g0, g1, g2, g3, g4, g5, s_max),
        _k_moment(5, a0, a1, a2, g0, g1, g2, g3, g4, g5, s_max),
    )


@kernel
def surface_k(v_air_b, omega_b, rho_kgpm3, alpha_dot_radps, surfaces, i):
    """k_0..k_5 of lifting surface i in its present state: :func:`strip_taylor` then
    :func:`strip_k` with the surface's span, chords and tip loss."""
    a0, a1, a2, q0, q1, q2 = strip_taylor(v_air_b, omega_b, rho_kgpm3, alpha_dot_radps, surfaces, i)
    return strip_k(
        a0,
        a1,
        a2,
        q0,
        q1,
        q2,
        surfaces[i, F_SPAN_M],
        surfaces[i, F_CHORD_ROOT_M],
        surfaces[i, F_CHORD_TIP_M],
        surfaces[i, F_TIP_LOSS],
    )


@kernel
def strip_z(coefficients, k):
    """Seed eq. 62: Z = sum_i C_i k_i for C_0.. (len <= 6; array or tuple) and k_0..k_5."""
    z = 0.0
    for n in range(min(len(coefficients), 6)):
        z += coefficients[n] * k[n]
    return z


# ------------------------------------------------------------------------------ building
def _unit(v, what):
    v = np.asarray(v, dtype=float)
    n = float(np.linalg.norm(v))
    if not n > 0.0 or not math.isfinite(n):
        raise ValueError(f"{what} must be a nonzero vector")
    return v / n


def _frame(span_dir, incidence_rad):
    """(x_c, n, y_l) of a lifting surface, body axes (module doc)."""
    e = _unit(span_dir, "span direction")
    x_b = np.array([1.0, 0.0, 0.0])
    x0 = x_b - float(x_b @ e) * e
    if np.linalg.norm(x0) < 0.1:
        raise ValueError("span direction within 6 deg of body x: no chord direction")
    x0 /= np.linalg.norm(x0)
    n0 = np.cross(x0, e)
    if e[1] < 0.0:
        n0 = -n0
    n0 /= np.linalg.norm(n0)
    y_l = np.cross(n0, x0)
    ci, si = math.cos(incidence_rad), math.sin(incidence_rad)
    x_c = ci * x0 - si * n0
    n = si * x0 + ci * n0
    return x_c, n, y_l


def _loading_norm(chord_root_m, chord_tip_m, tip_loss):
    cr, cs, t = chord_root_m, chord_tip_m - chord_root_m, tip_loss
    s_max = 1.0 / math.sqrt(t) if t > 1.0 else 1.0
    denom = cr * s_max + 0.5 * cs * s_max**2 - t * (cr * s_max**3 / 3.0 + 0.25 * cs * s_max**4)
    if not denom > 0.0:
        raise ValueError("tip loss leaves no lift")
    return (cr + 0.5 * cs) / denom


def _poly6(values, what):
    values = [float(v) for v in values]
    if not 1 <= len(values) <= N_POLY:
        raise ValueError(f"{what}: 1 to {N_POLY} coefficients")
    return values + [0.0] * (N_POLY - len(values))


def lifting_row(
    root_m,
    span_direction,
    span_m,
    chord_root_m,
    chord_tip_m=None,
    incidence_rad=0.0,
    cl=(0.0, 2.0 * math.pi),
    cd=(0.0,),
    cm=(0.0,),
    alpha_stall_rad=(-0.26, 0.26),
    alpha_poly_rad=None,
    stall_blend_rad=0.1,
    normal_force_max=1.2,
    lift_factor=1.0,
    tip_loss=0.0,
    efficiency=1.0,
    strips=1,
    downwash=(0.0, 0.0, 0.0, 0.3),
    controls=(),
):
    """One lifting-surface row (N_SURF_FIELDS,), SI and rad, derived fields filled.

    downwash = (eps0_rad, d_eps/d_alpha, lag_m, alpha_w_max_rad); controls = up to
    N_CONTROL_SLOTS tuples (control name or id, tau, sign, s0, s1, dcm_per_rad[,
    stall_shift[, dcd_per_rad2]]), stall_shift 1 and dcd 0 when left out."""
    row = np.zeros(N_SURF_FIELDS)
    chord_tip_m = chord_root_m if chord_tip_m is None else chord_tip_m
    if not (span_m > 0.0 and chord_root_m > 0.0 and chord_tip_m >= 0.0):
        raise ValueError("span and root chord must be > 0, tip chord >= 0")
    if not 1 <= int(strips) <= MAX_STRIPS:
        raise ValueError(f"strips must be in [1, {MAX_STRIPS}]")
    lo, hi = alpha_stall_rad
    if not (-0.5 * math.pi <= lo < hi <= 0.5 * math.pi):
        raise ValueError("stall limits must satisfy -90 deg <= lo < hi <= 90 deg")
    plo, phi = alpha_stall_rad if alpha_poly_rad is None else alpha_poly_rad
    if not (lo <= plo < phi <= hi):
        raise ValueError("the polynomial range must lie within the stall limits")
    if not stall_blend_rad > 0.0:
        raise ValueError("stall blend must be > 0")
    if not (tip_loss >= 0.0 and lift_factor >= 0.0 and efficiency >= 0.0):
        raise ValueError("tip loss, lift factor and efficiency must be >= 0")
    if len(controls) > N_CONTROL_SLOTS:
        raise ValueError(f"at most {N_CONTROL_SLOTS} controls per surface")
    x_c, n, y_l = _frame(span_direction, incidence_rad)
    row[F_KIND] = KIND_LIFTING
    row[F_ROOT_B_M : F_ROOT_B_M + 3] = root_m
    row[F_SPAN_B : F_SPAN_B + 3] = _unit(span_direction, "span direction")
    row[F_SPAN_M] = span_m
    row[F_CHORD_ROOT_M] = chord_root_m
    row[F_CHORD_TIP_M] = chord_tip_m
    row[F_INCIDENCE_RAD] = incidence_rad
    row[F_CHORD_AXIS_B : F_CHORD_AXIS_B + 3] = x_c
    row[F_NORMAL_B : F_NORMAL_B + 3] = n
    row[F_LATERAL_B : F_LATERAL_B + 3] = y_l
    row[F_N_STRIPS] = int(strips)
    row[F_CL : F_CL + N_POLY] = _poly6(cl, "lift polynomial")
    row[F_CD : F_CD + N_POLY] = _poly6(cd, "drag polynomial")
    row[F_CM : F_CM + N_POLY] = _poly6(cm, "moment polynomial")
    row[F_ALPHA_POLY_LO_RAD] = plo
    row[F_ALPHA_POLY_HI_RAD] = phi
    row[F_ALPHA_STALL_LO_RAD] = lo
    row[F_ALPHA_STALL_HI_RAD] = hi
    row[F_STALL_BLEND_RAD] = stall_blend_rad
    row[F_CN_MAX] = normal_force_max
    row[F_LIFT_FACTOR] = lift_factor
    row[F_TIP_LOSS] = tip_loss
    row[F_LOADING_NORM] = _loading_norm(chord_root_m, chord_tip_m, tip_loss)
    row[F_EFFICIENCY] = efficiency
    eps0, grad, lag_m, a_max = downwash
    if not (lag_m >= 0.0 and a_max > 0.0):
        raise ValueError("downwash lag must be >= 0 and its alpha limit > 0")
    row[F_DW_EPS0_RAD] = eps0
    row[F_DW_GRADIENT] = grad
    row[F_DW_LAG_M] = lag_m
    row[F_DW_ALPHA_MAX_RAD] = a_max
    for slot, spec in enumerate(controls):
        ctrl, tau, sign, s0, s1, dcm = spec[:6]
        kappa = spec[6] if len(spec) > 6 else 1.0
        dcd = spec[7] if len(spec) > 7 else 0.0
        if not 0.0 <= kappa <= 1.0:
            raise ValueError("stall shift must be in [0, 1]")
        ctrl_id = CONTROLS[ctrl] if isinstance(ctrl, str) else int(ctrl)
        if sign not in (-1, 1, -1.0, 1.0):
            raise ValueError("control sign must be +1 or -1")
        if not 0.0 <= s0 < s1 <= 1.0:
            raise ValueError("control span fraction must satisfy 0 <= s0 < s1 <= 1")
        base = F_CTRL + slot * N_CTRL_FIELDS
        row[base + C_ID] = ctrl_id
        row[base + C_TAU] = tau
        row[base + C_SIGN] = sign
        row[base + C_S0] = s0
        row[base + C_S1] = s1
        row[base + C_DCM] = dcm
        row[base + C_STALL_SHIFT] = kappa
        row[base + C_DCD] = dcd
    return row


def body_row(
    root_m,
    axis,
    length_m,
    diameter_start_m,
    diameter_end_m,
    cd0=0.0,
    cd_crossflow=1.2,
    munk_factor=0.0,
    efficiency=1.0,
    strips=1,
):
    """One body-element row (N_SURF_FIELDS,): a non-lifting body along ``axis``."""
    if not (length_m > 0.0 and diameter_start_m >= 0.0 and diameter_end_m >= 0.0):
        raise ValueError("length must be > 0, diameters >= 0")
    if not 1 <= int(strips) <= MAX_STRIPS:
        raise ValueError(f"strips must be in [1, {MAX_STRIPS}]")
    row = np.zeros(N_SURF_FIELDS)
    row[F_KIND] = KIND_BODY
    row[F_ROOT_B_M : F_ROOT_B_M + 3] = root_m
    row[F_SPAN_B : F_SPAN_B + 3] = _unit(axis, "body axis")
    row[F_SPAN_M] = length_m
    row[F_CHORD_ROOT_M] = diameter_start_m
    row[F_CHORD_TIP_M] = diameter_end_m
    row[F_N_STRIPS] = int(strips)
    row[F_CD] = cd0
    row[F_CD_CROSSFLOW] = cd_crossflow
    row[F_MUNK] = munk_factor
    row[F_EFFICIENCY] = efficiency
    row[F_LOADING_NORM] = 1.0
    row[F_DW_ALPHA_MAX_RAD] = 1.0
    return row


# ------------------------------------------------------------------------------- loading
def load_multipoint(section):
    """Read ``[[aerodynamics.surfaces]]`` from ``section`` (the ``[aerodynamics]``
    :class:`sitl.runtime.config.Section`); returns (surfaces (n, N_SURF_FIELDS), names). Each
    surface table is closed (unknown keys are errors); ``section`` itself is not. Every
    error is a ConfigError naming the file, the key and the value.

    Keys of a lifting surface (``kind = "lifting"``, the default)::

        name = "wing_right"            # required, unique
        root_m = [x, y, z]             # root quarter-chord point, body axes, m
        span_direction = [0, 1, 0]     # along the quarter-chord line, root -> tip
                                       # (normalised; dihedral and sweep live here)
        span_m = 5.46                  # > 0
        chord_root_m = 1.48            # > 0
        chord_tip_m = 1.48             # >= 0, default chord_root_m
        incidence_deg = 0.0            # leading edge away from the normal
        cl_poly_rad = [C0, C1, ...]    # c_l(alpha) = sum C_k alpha^k, alpha in rad,
        cd_poly_rad = [D0, ...]        #   1 to 6 coefficients each; c_d and c_m
        cm_poly_rad = [M0, ...]        #   (quarter chord, nose up) likewise
        alpha_stall_deg = [-15, 15]    # stall limits; default [-15, 15]
        alpha_poly_deg = [-5, 16]      # where the polynomials hold, within the stall
                                       # limits (linear between); default the limits
        stall_blend_deg = 6.0          # > 0; blend into the flat plate, default 6
        normal_force_max = 1.2         # flat-plate c_N at 90 deg, default 1.2
        lift_factor = 1.0              # finite-span factor on c_l, >= 0, default 1
        tip_loss = 0.0                 # loading 1 - t s^2 (normalised), >= 0, default 0
        efficiency = 1.0               # dynamic pressure ratio eta, >= 0, default 1
        strips = 8                     # M, 1..256, default 1
        downwash_eps0_deg = 0.0        # downwash at alpha_w = 0, default 0
        downwash_gradient = 0.0        # d(eps)/d(alpha), default 0
        downwash_lag_m = 0.0           # tail arm l of the lag l / V, >= 0, default 0
        downwash_alpha_max_deg = 17.0  # alpha_w clamp, > 0, default 17
        [[aerodynamics.surfaces.controls]]   # 0 to 2 per surface
        control = "elevator"           # elevator | aileron_left | aileron_right |
                                       # rudder | flap
        effectiveness = 0.5            # tau = d(alpha)/d(delta), 0..2
        sign = 1                       # +1: positive deflection raises local alpha
        span_fraction = [0.0, 1.0]     # part of the span it covers, default all
        cm_per_rad = 0.0               # d(c_m)/d(delta), default 0
        stall_shift = 1.0              # kappa, 0..1: part of tau delta that moves the
                                       # section toward stall, default 1
        cd_per_rad2 = 0.0              # drag increment per delta^2, >= 0, default 0

    Keys of a body element (``kind = "body"``)::

        name = "fuselage_fore"
        root_m = [x, y, z]             # start of the axis, body axes, m
        axis = [-1, 0, 0]              # direction of the axis (normalised)
        length_m = 1.5                 # > 0
        diameter_start_m = 0.5         # >= 0, at root_m
        diameter_end_m = 1.1           # >= 0, at the other end
        cd0 = 0.05                     # parasite drag on the planform d x length
        cd_crossflow = 1.2             # cross-flow drag coefficient, default 1.2
        munk_factor = 0.0              # slender-body apparent-mass factor, default 0
        efficiency = 1.0
        strips = 4
    """
    rows, names = [], []
    tables = section.sections("surfaces")
    if not tables:
        raise section.error("surfaces", section.data.get("surfaces"), "no surfaces")
    for s in tables:
        name = s.string("name")
        if name in names:
            raise s.error("name", name, "duplicate surface name")
        kind = s.choice("kind", ("lifting", "body"), "lifting")
        try:
            row = _lifting_from(s) if kind == "lifting" else _body_from(s)
        except ValueError as e:
            if hasattr(e, "file"):
                raise
            raise s.error("(surface)", name, str(e)) from None
        s.close()
        rows.append(row)
        names.append(name)
    return np.array(rows, dtype=np.float64), names


def _direction(s, key):
    v = s.vector(key, 3)
    if not math.sqrt(sum(c * c for c in v)) > 0.0:
        raise s.error(key, list(v), "must be a nonzero vector")
    return v


def _poly_key(s, key, default):
    value = s.raw(key, default)
    if not isinstance(value, list) or not 1 <= len(value) <= N_POLY:
        raise s.error(key, value, f"expected a list of 1 to {N_POLY} numbers")
    return s.vector(key, len(value), default)


def _strips(s):
    return s.integer("strips", 1, lo=1, hi=MAX_STRIPS)


def _lifting_from(s):
    span_dir = _direction(s, "span_direction")
    e = np.array(span_dir) / np.linalg.norm(span_dir)
    if math.sqrt(max(0.0, 1.0 - e[0] * e[0])) < 0.1:
        raise s.error("span_direction", list(span_dir), "within 6 deg of body x")
    chord_root = s.number("chord_root_m", lo=0.0, lo_open=True)
    lo, hi = s.vector("alpha_stall_deg", 2, [-15.0, 15.0])
    if not -90.0 <= lo < hi <= 90.0:
        raise s.error("alpha_stall_deg", [lo, hi], "need -90 <= lo < hi <= 90")
    plo, phi = s.vector("alpha_poly_deg", 2, [lo, hi])
    if not lo <= plo < phi <= hi:
        raise s.error("alpha_poly_deg", [plo, phi], f"need {lo} <= lo < hi <= {hi}")
    tip_loss = s.number("tip_loss", 0.0, lo=0.0, hi=100.0)
    controls = []
    for c in s.sections("controls"):
        name = c.choice("control", [k for k in CONTROLS if k != "none"])
        sign = c.integer("sign")
        if sign not in (-1, 1):
            raise c.error("sign", sign, "must be +1 or -1")
        s0, s1 = c.vector("span_fraction", 2, [0.0, 1.0])
        if not 0.0 <= s0 < s1 <= 1.0:
            raise c.error("span_fraction", [s0, s1], "need 0 <= s0 < s1 <= 1")
        tau = c.number("effectiveness", lo=0.0, hi=2.0)
        controls.append(
            (
                name,
                tau,
                sign,
                s0,
                s1,
                c.number("cm_per_rad", 0.0),
                c.number("stall_shift", 1.0, lo=0.0, hi=1.0),
                c.number("cd_per_rad2", 0.0, lo=0.0),
            )
        )
        c.close()
    if len(controls) > N_CONTROL_SLOTS:
        raise s.error("controls", len(controls), f"at most {N_CONTROL_SLOTS} per surface")
    return lifting_row(
        root_m=s.vector("root_m", 3),
        span_direction=span_dir,
        span_m=s.number("span_m", lo=0.0, lo_open=True),
        chord_root_m=chord_root,
        chord_tip_m=s.number("chord_tip_m", chord_root, lo=0.0),
        incidence_rad=math.radians(s.number("incidence_deg", 0.0, lo=-30.0, hi=30.0)),
        cl=_poly_key(s, "cl_poly_rad", [0.0, 2.0 * math.pi]),
        cd=_poly_key(s, "cd_poly_rad", [0.0]),
        cm=_poly_key(s, "cm_poly_rad", [0.0]),
        alpha_stall_rad=(math.radians(lo), math.radians(hi)),
        alpha_poly_rad=(math.radians(plo), math.radians(phi)),
        stall_blend_rad=math.radians(s.number("stall_blend_deg", 6.0, lo=0.0, lo_open=True)),
        normal_force_max=s.number("normal_force_max", 1.2, lo=0.0, hi=3.0),
        lift_factor=s.number("lift_factor", 1.0, lo=0.0, hi=2.0),
        tip_loss=tip_loss,
        efficiency=s.number("efficiency", 1.0, lo=0.0, hi=3.0),
        strips=_strips(s),
        downwash=(
            math.radians(s.number("downwash_eps0_deg", 0.0, lo=-30.0, hi=30.0)),
            s.number("downwash_gradient", 0.0, lo=-1.0, hi=1.0),
            s.number("downwash_lag_m", 0.0, lo=0.0),
            math.radians(s.number("downwash_alpha_max_deg", 17.0, lo=0.0, lo_open=True)),
        ),
        controls=controls,
    )


def _body_from(s):
    return body_row(
        root_m=s.vector("root_m", 3),
        axis=_direction(s, "axis"),
        length_m=s.number("length_m", lo=0.0, lo_open=True),
        diameter_start_m=s.number("diameter_start_m", lo=0.0),
        diameter_end_m=s.number("diameter_end_m", lo=0.0),
        cd0=s.number("cd0", lo=0.0),
        cd_crossflow=s.number("cd_crossflow", 1.2, lo=0.0),
        munk_factor=s.number("munk_factor", 0.0, lo=0.0, hi=1.0),
        efficiency=s.number("efficiency", 1.0, lo=0.0, hi=3.0),
        strips=_strips(s),
    )
