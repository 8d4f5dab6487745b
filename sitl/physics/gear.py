"""Landing gear and ground contact: seed 4.2 (eq. 77-96), corrected and extended.

Each contact point (a wheel, or a scrape point: tail skid, wing tip, propeller) is one
row of a float64 array ``contacts`` of shape (n_contacts, N_GEAR_FIELDS), laid out by the
``G_*`` offsets below. Forces and moments come from :func:`gear_forces`, a pure function
of the vehicle state and of a small per-contact discrete state (the static-friction
anchors), which :func:`gear_state_step` advances once per physics step.

Frames and units: SI; local NED (the caller's local level frame, origin at height
``h_ref_msl_m`` above MSL, so a point at height h MSL has down coordinate
``h_ref_msl_m - h``); body FRD; ``c_b2n`` is the row-major body -> NED matrix. The
static-friction anchors are stored in that frame's coordinates, so it must stay fixed to
the Earth while the airplane is on the ground: on a round Earth, a local level frame at
a fixed point near the airplane (the airfield, the scenario origin), not one that moves
with the airplane. Velocities and rates are relative to the ground (the Earth).

Model (the seed's, with its misprints corrected; each checked against a derivation):

- Strut (wheels): the seed's assumption, the strut is parallel to body z. The extended
  contact point P (body position r, relative to the CG) is below the ground when
  n . (P - G0) < 0 (n the ground's upward unit normal, G0 a point of the ground plane).
  The compression Delta along the strut moves P up the strut onto the plane:
  Delta = n.(P - G0) / (n . s), s = C e_z the strut direction in NED. On level ground this
  is (z_g^L - z_r^L) / C33, i.e. eq. 78 with the C31 term's sign corrected and the
  missing z_c^B term restored: z_g^B' = z_c^B + (z_r - z_c^L - C31 dx - C32 dy) / C33.
- Compression rate: the exact time derivative of Delta is n . v' / (n . s), v' the NED
  velocity of the body-fixed point at the compressed position r' = r - Delta e_z, i.e.
  C (v + omega x r') (eq. 82-84). Eq. 79 (z_c-dot / C33) leaves out the rotation.
- Strut force F = K Delta + C Delta-dot (eq. 80) never pulls (F >= 0: the damper cannot
  suck the airplane down). The ground normal force is F / (-n . s) (eq. 81, with C33
  generalised to a sloped ground), along n. A wheel whose strut is within 10 deg of the
  ground plane (-n . s < ``MIN_STRUT_COS``) carries nothing; the scrape points take over.
- Tire in series (optional): springs combine in series, K = Ks Kt / (Ks + Kt). The
  compression splits in the ratio of the springs (strut share a = Kt / (Ks + Kt)), and
  the damper is the one dissipating the same power with that split,
  C = Cs a^2 + Ct (1 - a)^2 (quasi-static; no extra state).
- Bottoming: when the strut's stroke a Delta exceeds ``max_compression_m`` a stiff spring
  ``bottom_spring_npm`` (default 10 x the strut spring) is added and a bit is reported.
- Scrape points (not wheels) are compressed along the ground normal (they have no strut).
- Friction: the contact velocity is resolved in the ground plane into the wheel's rolling
  direction f (body x turned by the steering angle about body z, projected on the ground)
  and side direction s = (-n) x f. This replaces the ground-path axes of eq. 85-86 (which
  print u and v swapped: u_G = u_L cos(Psi) + v_L sin(Psi), v_G = -u_L sin(Psi) +
  v_L cos(Psi)). Eq. 87 and 90 print the two cases swapped against the text (and eq. 87's
  condition reads "-v_g > V_k" for |v_g| > V_k); the text is followed: kinetic friction
  -sign(v) mu_k F_n above the threshold V_k, proportional to -v / V_k below it.
- Brakes, eq. 88-89, per brake group (left or right; the parking brake acts on both):
  V_k = V_k,roll + b (V_k,slide - V_k,roll), mu_k = mu_roll + b (mu_kinetic - mu_roll).
- Side-force relief of a rolling tire: the side friction (static limit and kinetic) is
  multiplied by 1 - side_relief * rho, rho = (1 - b) |u| / max(|(u, v)|, V_k): 0 at rest
  or in a sideways skid or with the wheel locked, 1 when rolling straight.
- Static friction (replacing the seed's velocity-proportional friction below V_k, which
  creeps under a steady load): while a contact sticks, a spring-damper
  (``stick_spring_npm``, ``stick_damper_nspm``) ties the contact point to an anchor on the
  ground. An unbraked wheel sticks sideways only: its anchor follows it along its
  rolling direction (the state keeps a reference point that moves with the wheel each
  step and the side deflection there), where only rolling resistance acts. A braked wheel (brake or
  parking brake > ``BRAKE_EPS``) sticks in both directions. The tire lets go (both
  directions, kinetic friction) when the anchor force leaves the ellipse of semi-axes
  mu_s F_n (rolling) and mu_s F_n (1 - relief rho) (side); the brake lets go (the wheel
  rolls, kinetic braking per eq. 89) when the rolling force exceeds
  (mu_roll + b (mu_s - mu_roll)) F_n. A scrape point sticks isotropically up to mu_s F_n.
  A released contact grips again, one step later at the earliest, once its slip speed
  is below V_k (``vk_slide_mps`` for scrape points).
- Rolling tire (optional ``relaxation_m`` = sigma > 0): a tire stuck sideways while it
  rolls is a brush, its side deflection e obeys de/dx = tan(alpha) - e / sigma over the
  distance x rolled, i.e. e' = v - |u| e / sigma. The forces use its exact solution for
  a constant slip angle over the distance rolled since the reference point was set, so
  the relaxation is continuous within a step. The steady side force at slip angle alpha
  is K sigma tan(alpha): a cornering stiffness K sigma per rad. The damper acts on e'
  and fades with speed, C / (1 + C |u| / (K sigma)), as the relaxation takes over the
  damping (and so that C |u| / sigma never exceeds K, which would make the deflection
  feed back positively). At rest nothing relaxes: the tire holds. A sliding rolling
  tire grips again when |v| < V_k + |u| F_kinetic / (K sigma), starting from the steady
  deflection of its slip. With sigma = 0 the tire holds sideways at any speed up to the
  force limit.
- Moments about the CG: r' x F in body axes (eq. 94-96 print -r x F).

Contact parameters ``contacts[k, :]`` (``G_*``; positions in body FRD relative to the
body reference point, m):
    G_POS_B_M (3)           extended contact point (strut fully extended)
    G_KIND                  KIND_WHEEL, KIND_TAIL, KIND_WING_TIP, KIND_PROPELLER or
                            KIND_STRUCTURE (the last four are scrape points)
    G_SPRING_NPM            strut spring along body z (wheels) or along the ground normal
    G_DAMPER_NSPM           strut damper
    G_TIRE_SPRING_NPM       tire spring in series; 0 = rigid tire
    G_TIRE_DAMPER_NSPM      tire damper in series
    G_MU_STATIC, G_MU_KINETIC, G_MU_ROLLING   friction coefficients
    G_BRAKE_GROUP           BRAKE_NONE, BRAKE_LEFT or BRAKE_RIGHT
    G_MAX_STEER_RAD         steering angle at full right pedal (0: not steerable)
    G_SIDE_RELIEF           side-force relief factor of a rolling tire, 0..1
    G_MAX_COMPRESSION_M     strut stroke at bottoming (inf: none)
    G_BOTTOM_SPRING_NPM     spring added beyond the stroke
    G_STICK_SPRING_NPM, G_STICK_DAMPER_NSPM   static-friction anchor spring-damper
    G_VK_ROLL_MPS, G_VK_SLIDE_MPS             threshold velocities of eq. 88
    G_RELAXATION_M          relaxation length of a rolling tire (0: none)

Ground ``ground[k, :]`` (``GR_*``), one local plane per contact, computed by the caller
(a plane from the scenario now, terrain from the scenery later): a point of the ground
near the contact, ``GR_POINT_N_M``, ``GR_POINT_E_M`` (local NED, m) and its height
``GR_H_MSL_M`` (m MSL), and the upward unit normal ``GR_NORMAL_N`` (3, NED; level ground
is (0, 0, -1); the down component must be negative). :func:`plane_ground` fills it for
one plane.

Per-contact discrete state ``gear_state`` (flat float64, length n_contacts *
N_GEAR_STATE_PER_CONTACT, e.g. a slice of the vehicle's state row; zeros at start):
contact k at ``k * N_GEAR_STATE_PER_CONTACT`` + ``GS_REF_N_M``, ``GS_REF_E_M`` (the
anchor's reference point on the ground, local NED m; its down coordinate is on the
ground plane), ``GS_STUCK`` (bits ``STUCK_SIDE`` = 1, ``STUCK_ROLL`` = 2, held as a
float) and ``GS_SIDE_M`` (a wheel's side deflection at the reference point, m). A
contact stuck in both directions (braked wheel, scrape point) has its anchor at the
reference point (side deflection 0 for a scrape point); a wheel stuck sideways only has
its anchor ``GS_SIDE_M`` to the side of it, along -s. All zeros: not stuck.

Vehicle TOML: an array of tables ``[[gear]]`` read by :func:`load_gear`; keys, units in
the names (body FRD, relative to the body reference point)::

    [[gear]]
    name = "LEFT_MAIN"          # optional label
    kind = "wheel"              # wheel | tail | wing_tip | propeller | structure
    position_m = [x, y, z]      # extended contact point; a wheel must be below the CG
    spring_npm = 78807.0        # > 0
    damper_nspm = 23350.0       # >= 0
    mu_static = 0.8             # >= 0
    mu_kinetic = 0.5            # >= 0, <= mu_static
    # wheels only:
    mu_rolling = 0.02           # >= 0, <= mu_static
    brake_group = "left"        # none (default) | left | right
    max_steer_deg = 10.0        # 0 (default) .. 90, angle at full right pedal
    side_relief = 0.0           # 0 (default) .. 1
    tire_spring_npm = ...       # optional, > 0: a tire in series with the strut
    tire_damper_nspm = 0.0      # optional, >= 0, only with tire_spring_npm
    vk_roll_mps = 0.1           # optional (default 0.1), > 0
    relaxation_m = 0.32         # optional (default 0), >= 0: rolling tire's relaxation
    # all kinds, optional:
    vk_slide_mps = 0.05         # default 0.05, > 0
    max_compression_m = 0.25    # > 0; default: no bottoming
    bottom_spring_npm = ...     # > 0, only with max_compression_m; default 10 x spring
    stick_spring_npm = ...      # > 0; default spring_npm
    stick_damper_nspm = ...     # >= 0; default 0.06 s x stick_spring_npm
"""

import math
from collections import namedtuple

import numpy as np

from sitl.physics.frames import cross, mat_t_vec, mat_vec
from sitl.physics.jit import inline_kernel, kernel

G_POS_B_M = 0
G_KIND = 3
G_SPRING_NPM = 4
G_DAMPER_NSPM = 5
G_TIRE_SPRING_NPM = 6
G_TIRE_DAMPER_NSPM = 7
G_MU_STATIC = 8
G_MU_KINETIC = 9
G_MU_ROLLING = 10
G_BRAKE_GROUP = 11
G_MAX_STEER_RAD = 12
G_SIDE_RELIEF = 13
G_MAX_COMPRESSION_M = 14
G_BOTTOM_SPRING_NPM = 15
G_STICK_SPRING_NPM = 16
G_STICK_DAMPER_NSPM = 17
G_VK_ROLL_MPS = 18
G_VK_SLIDE_MPS = 19
G_RELAXATION_M = 20
N_GEAR_FIELDS = 21

KIND_WHEEL = 0
KIND_TAIL = 1
KIND_WING_TIP = 2
KIND_PROPELLER = 3
KIND_STRUCTURE = 4
KINDS = {
    "wheel": KIND_WHEEL,
    "tail": KIND_TAIL,
    "wing_tip": KIND_WING_TIP,
    "propeller": KIND_PROPELLER,
    "structure": KIND_STRUCTURE,
}

BRAKE_NONE = 0
BRAKE_LEFT = 1
BRAKE_RIGHT = 2
BRAKE_GROUPS = {"none": BRAKE_NONE, "left": BRAKE_LEFT, "right": BRAKE_RIGHT}

GR_POINT_N_M = 0
GR_POINT_E_M = 1
GR_H_MSL_M = 2
GR_NORMAL_N = 3
N_GROUND_FIELDS = 6

GS_REF_N_M = 0
GS_REF_E_M = 1
GS_STUCK = 2
GS_SIDE_M = 3
N_GEAR_STATE_PER_CONTACT = 4
STUCK_SIDE = 1
STUCK_ROLL = 2

GO_COMPRESSION_M = 0
GO_RATE_MPS = 1
GO_NORMAL_N = 2
GO_ROLL_N = 3
GO_SIDE_N = 4
GO_U_MPS = 5
GO_V_MPS = 6
N_GEAR_OUT = 7
"""Per-contact diagnostics written by :func:`gear_forces` into ``contact_out`` (n, 7)
when it has rows (pass an array of shape (0, N_GEAR_OUT) to skip): compression along the
strut (m) and its rate (m/s), ground normal force (N), friction along the rolling and
the side direction (N), contact-point velocity along them (m/s). Zeros when not touching.
"""

MAX_CONTACTS = 62
"""Contacts are bits of an int64 mask."""
MIN_STRUT_COS = math.cos(math.radians(80.0))
"""A wheel whose strut is within 10 deg of the ground plane carries no load."""
BRAKE_EPS = 1e-3
"""Brake (or parking brake) command above which a wheel holds in its rolling direction."""
DEFAULT_VK_ROLL_MPS = 0.1
DEFAULT_VK_SLIDE_MPS = 0.05
DEFAULT_BOTTOM_FACTOR = 10.0
DEFAULT_STICK_DAMPING_S = 0.06
"""Default anchor damper over anchor spring, s: a damping ratio of about 0.6 for the
20 rad/s sideways mode of a light airplane on its wheels, and fast modes that explicit
integrators (AB2 included) take at dt = 1/120 s."""


@inline_kernel
def _ground_normal_as_given(ground, k):
    """(nx, ny, nz, |n|^2): contact k's ground normal (NED) unscaled, or straight up
    (0, 0, -1, 1) when it is zero, not finite, or tilted less than 1e-3 of its length
    above the horizontal. The one decision :func:`_ground_normal` and
    :func:`clear_of_ground` share, in squares (no square root)."""
    nx, ny, nz = ground[k, GR_NORMAL_N], ground[k, GR_NORMAL_N + 1], ground[k, GR_NORMAL_N + 2]
    n2 = nx * nx + ny * ny + nz * nz
    if not (n2 > 0.0 and math.isfinite(n2) and nz < 0.0 and nz * nz >= 1e-6 * n2):
        return 0.0, 0.0, -1.0, 1.0
    return nx, ny, nz, n2


@kernel
def _ground_normal(ground, k):
    """Contact k's unit ground normal (NED, pointing up: nz < 0)."""
    nx, ny, nz, n2 = _ground_normal_as_given(ground, k)
    size = math.sqrt(n2)
    return nx / size, ny / size, nz / size


@kernel
def disc_clearance_m(hub_b_m, axis_b, radius_m, pos, c, cg, h_ref, ground, k):
    """Height (m) above contact k's ground plane of the lowest point of a disc (a
    propeller: centre ``hub_b_m`` and unit axis ``axis_b``, body axes about the body
    reference point, m; ``radius_m``), the vehicle's CG at local NED ``pos`` (m) with
    body -> NED matrix ``c`` and CG ``cg`` (body, m); negative when the disc reaches
    into the ground. The disc's lowest point lies ``radius sqrt(1 - (n . a)^2)`` below
    its centre, n the ground's unit normal and a the axis."""
    px, py, pz = mat_vec(c, hub_b_m[0] - cg[0], hub_b_m[1] - cg[1], hub_b_m[2] - cg[2])
    nx, ny, nz = _ground_normal(ground, k)
    height = (
        nx * (pos[0] + px - ground[k, GR_POINT_N_M])
        + ny * (pos[1] + py - ground[k, GR_POINT_E_M])
        + nz * (pos[2] + pz - (h_ref - ground[k, GR_H_MSL_M]))
    )
    ax, ay, az = mat_vec(c, axis_b[0], axis_b[1], axis_b[2])
    na = nx * ax + ny * ay + nz * az
    return height - radius_m * math.sqrt(max(0.0, 1.0 - na * na))


@kernel
def contact_point_n(contacts, k, pos_cg_n_m, c_b2n, cg_b_m):
    """Local NED position (m) of contact k's extended point (e.g. for a terrain query)."""
    dx, dy, dz = mat_vec(
        c_b2n,
        contacts[k, G_POS_B_M] - cg_b_m[0],
        contacts[k, G_POS_B_M + 1] - cg_b_m[1],
        contacts[k, G_POS_B_M + 2] - cg_b_m[2],
    )
    return pos_cg_n_m[0] + dx, pos_cg_n_m[1] + dy, pos_cg_n_m[2] + dz


@kernel
def clear_of_ground(pos, cg, h_ref, ground, contacts):
    """True when no contact can touch its ground: the CG (NED position pos, m) is higher
    above every contact's ground plane than that contact's extended point is from the CG
    (cg: CG in body axes about the reference point, m), whatever the attitude. Then
    :func:`gear_forces` gives nothing and :func:`gear_state_step` only clears."""
    for k in range(contacts.shape[0]):
        rx = contacts[k, G_POS_B_M] - cg[0]
        ry = contacts[k, G_POS_B_M + 1] - cg[1]
        rz = contacts[k, G_POS_B_M + 2] - cg[2]
        # Squared distances against the unscaled normal: no square root or division
        # (this runs twice a step in the air).
        nx, ny, nz, n2 = _ground_normal_as_given(ground, k)
        height_n = (
            nx * (pos[0] - ground[k, GR_POINT_N_M])
            + ny * (pos[1] - ground[k, GR_POINT_E_M])
            + nz * (pos[2] - (h_ref - ground[k, GR_H_MSL_M]))
        )  # the height times |n|
        if not (height_n > 0.0 and height_n * height_n > (rx * rx + ry * ry + rz * rz) * n2):
            return False
    return True


@kernel
def _contact(k, contacts, ground, pos, c, vel, omega, cg, h_ref, steer_cmd):
    """Geometry of contact k. Returns (touching, delta, delta_dot, F_n, bottomed, r' body
    (3), contact point NED (3), rolling dir f (3), side dir s (3), normal n (3), u, v,
    ground point G0 NED (3))."""
    wheel = contacts[k, G_KIND] == KIND_WHEEL
    rx = contacts[k, G_POS_B_M] - cg[0]
    ry = contacts[k, G_POS_B_M + 1] - cg[1]
    rz = contacts[k, G_POS_B_M + 2] - cg[2]
    px, py, pz = mat_vec(c, rx, ry, rz)
    px += pos[0]
    py += pos[1]
    pz += pos[2]
    nx, ny, nz = _ground_normal(ground, k)
    gx = ground[k, GR_POINT_N_M]
    gy = ground[k, GR_POINT_E_M]
    gz = h_ref - ground[k, GR_H_MSL_M]
    height = nx * (px - gx) + ny * (py - gy) + nz * (pz - gz)
    delta = 0.0
    cos_tilt = 1.0
    ux, uy, uz = 0.0, 0.0, -1.0
    ns = -1.0
    touching = height < 0.0
    if touching and wheel:
        ns = nx * c[2] + ny * c[5] + nz * c[8]
        cos_tilt = -ns
        touching = cos_tilt >= MIN_STRUT_COS
        if touching:
            delta = height / ns
    elif touching:
        delta = -height
        ux, uy, uz = mat_t_vec(c, nx, ny, nz)
    if not touching:
        z = 0.0
        return False, z, z, z, False, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z, z
    # the body-fixed point at the compressed position and its velocity (eq. 82-84)
    rpx, rpy, rpz = rx + delta * ux, ry + delta * uy, rz + delta * uz
    wx, wy, wz = cross(omega[0], omega[1], omega[2], rpx, rpy, rpz)
    vnx, vny, vnz = mat_vec(c, vel[0] + wx, vel[1] + wy, vel[2] + wz)
    vn = nx * vnx + ny * vny + nz * vnz
    delta_dot = vn / ns if wheel else -vn
    # strut (and tire in series) force, never pulling
    ks = contacts[k, G_SPRING_NPM]
    kt = contacts[k, G_TIRE_SPRING_NPM]
    share = 1.0
    k_eff = ks
    c_eff = contacts[k, G_DAMPER_NSPM]
    if kt > 0.0:
        share = kt / (ks + kt)
        k_eff = ks * share
        c_eff = c_eff * share * share + contacts[k, G_TIRE_DAMPER_NSPM] * (1.0 - share) ** 2
    f_strut = k_eff * delta + c_eff * delta_dot
    stroke = share * delta
    bottomed = stroke > contacts[k, G_MAX_COMPRESSION_M]
    if bottomed:
        f_strut += contacts[k, G_BOTTOM_SPRING_NPM] * (stroke - contacts[k, G_MAX_COMPRESSION_M])
    if f_strut < 0.0:
        f_strut = 0.0
    f_n = f_strut / cos_tilt
    # rolling and side directions in the ground plane
    hx, hy = 1.0, 0.0
    if wheel:
        steer = contacts[k, G_MAX_STEER_RAD] * max(-1.0, min(1.0, steer_cmd))
        hx, hy = math.cos(steer), math.sin(steer)
    ax, ay, az = mat_vec(c, hx, hy, 0.0)
    d = ax * nx + ay * ny + az * nz
    ax, ay, az = ax - d * nx, ay - d * ny, az - d * nz
    size = math.sqrt(ax * ax + ay * ay + az * az)
    if size > 1e-6:
        fx, fy, fz = ax / size, ay / size, az / size
        sx, sy, sz = cross(-nx, -ny, -nz, fx, fy, fz)
    else:  # heading along the normal: take the side direction from the wheel axle
        ax, ay, az = mat_vec(c, -hy, hx, 0.0)
        d = ax * nx + ay * ny + az * nz
        ax, ay, az = ax - d * nx, ay - d * ny, az - d * nz
        size = math.sqrt(ax * ax + ay * ay + az * az)
        sx, sy, sz = ax / size, ay / size, az / size
        fx, fy, fz = cross(sx, sy, sz, -nx, -ny, -nz)
    u = vnx * fx + vny * fy + vnz * fz
    v = vnx * sx + vny * sy + vnz * sz
    cx, cy, cz = mat_vec(c, delta * ux, delta * uy, delta * uz)
    return (
        True,
        delta,
        delta_dot,
        f_n,
        bottomed,
        rpx,
        rpy,
        rpz,
        px + cx,
        py + cy,
        pz + cz,
        fx,
        fy,
        fz,
        sx,
        sy,
        sz,
        nx,
        ny,
        nz,
        u,
        v,
        gx,
        gy,
        gz,
    )


@kernel
def _brake(contacts, k, brake_left, brake_right, parking_brake):
    """Brake command 0..1 acting on contact k."""
    group = int(contacts[k, G_BRAKE_GROUP])
    if group == BRAKE_LEFT:
        b = max(brake_left, parking_brake)
    elif group == BRAKE_RIGHT:
        b = max(brake_right, parking_brake)
    else:
        return 0.0
    return max(0.0, min(1.0, b))


@kernel
def _friction(k, contacts, gear_state, f_n, pc, fdir, sdir, ndir, g0, u, v, b):
    """Friction along the rolling and side directions (N) and the stuck bits after the
    releases this state calls for. Returns (f_roll, f_side, flags, V_k, relief, e_side),
    e_side the tire's side deflection now (m)."""
    i = k * N_GEAR_STATE_PER_CONTACT
    flags = int(gear_state[i + GS_STUCK])
    ka = contacts[k, G_STICK_SPRING_NPM]
    ca = contacts[k, G_STICK_DAMPER_NSPM]
    mus = contacts[k, G_MU_STATIC]
    muk = contacts[k, G_MU_KINETIC]
    d_f = 0.0  # displacement from the reference point along the rolling direction
    d_s = 0.0  # and along the side direction
    if flags != 0:
        an = gear_state[i + GS_REF_N_M]
        ae = gear_state[i + GS_REF_E_M]
        ad = g0[2] - (ndir[0] * (an - g0[0]) + ndir[1] * (ae - g0[1])) / ndir[2]
        ex, ey, ez = pc[0] - an, pc[1] - ae, pc[2] - ad
        d_f = ex * fdir[0] + ey * fdir[1] + ez * fdir[2]
        d_s = ex * sdir[0] + ey * sdir[1] + ez * sdir[2]
    if contacts[k, G_KIND] != KIND_WHEEL:
        if flags != 0:
            ff = -ka * d_f - ca * u
            fs = -ka * d_s - ca * v
            if ff * ff + fs * fs <= (mus * f_n) ** 2:
                return ff, fs, STUCK_SIDE | STUCK_ROLL, contacts[k, G_VK_SLIDE_MPS], 1.0, d_s
        denom = max(math.sqrt(u * u + v * v), contacts[k, G_VK_SLIDE_MPS])
        return (
            -muk * f_n * u / denom,
            -muk * f_n * v / denom,
            0,
            contacts[k, G_VK_SLIDE_MPS],
            1.0,
            0.0,
        )
    mur = contacts[k, G_MU_ROLLING]
    vk = contacts[k, G_VK_ROLL_MPS] + b * (contacts[k, G_VK_SLIDE_MPS] - contacts[k, G_VK_ROLL_MPS])
    mu_brake = mur + b * (muk - mur)  # eq. 89
    rho = (1.0 - b) * abs(u) / max(math.sqrt(u * u + v * v), vk)
    relief = 1.0 - contacts[k, G_SIDE_RELIEF] * rho
    rolling_stuck = (flags & STUCK_ROLL) != 0
    if b <= BRAKE_EPS or (flags & STUCK_SIDE) == 0:
        flags &= STUCK_SIDE
    ff = 0.0
    fs = 0.0
    e_s = 0.0
    if flags & STUCK_SIDE:
        # side deflection: the one at the reference point plus the sideways displacement;
        # a rolling tire with a relaxation length sigma relaxes it over the distance
        # rolled since then (the brush model e' = v - |u| e / sigma, solved exactly for
        # a constant slip angle)
        e_0 = gear_state[i + GS_SIDE_M]
        relax = contacts[k, G_RELAXATION_M]
        e_s = e_0 + d_s
        a = 0.0
        c_side = ca
        if relax > 0.0 and not rolling_stuck:
            dist = abs(d_f)
            if dist > 1e-9 * relax:
                decay = math.exp(-dist / relax)
                e_s = e_0 * decay + d_s * relax * (1.0 - decay) / dist
            a = abs(u) / relax
            # the relaxation damps a rolling tire; the damper fades so that the
            # deflection never feeds back positively (c a < k)
            c_side = ca / (1.0 + ca * a / ka)
        fs = -ka * e_s - c_side * (v - a * e_s)
        lim_s = mus * relief * f_n
        if flags & STUCK_ROLL:
            ff = -ka * d_f - ca * u
            lim_f = mus * f_n
            if (ff * lim_s) ** 2 + (fs * lim_f) ** 2 > (lim_f * lim_s) ** 2:
                flags = 0
            elif abs(ff) > (mur + b * (mus - mur)) * f_n:
                flags = STUCK_SIDE
        elif abs(fs) > lim_s:
            flags = 0
    if (flags & STUCK_ROLL) == 0:
        ff = -mu_brake * f_n * u / max(abs(u), vk)
    if (flags & STUCK_SIDE) == 0:
        fs = -muk * relief * f_n * v / max(abs(v), vk)
        lim = max(muk, mu_brake) * f_n
        total = math.sqrt(ff * ff + fs * fs)
        if total > lim:
            ff *= lim / total
            fs *= lim / total
    return ff, fs, flags, vk, relief, e_s


@kernel
def gear_forces(
    pos_cg_n_m,
    c_b2n,
    vel_b_mps,
    omega_b_radps,
    cg_b_m,
    brake_left,
    brake_right,
    parking_brake,
    steer_cmd,
    h_ref_msl_m,
    ground,
    contacts,
    gear_state,
    contact_out,
):
    """Total ground force and moment about the CG, body axes.

    pos_cg_n_m: CG position, local NED, m (3); c_b2n: body -> NED, row-major 9-tuple;
    vel_b_mps: CG velocity relative to the ground, body (u, v, w); omega_b_radps: body
    rates (p, q, r) relative to the ground; cg_b_m: CG in body axes relative to the body
    reference point; brake_left, brake_right, parking_brake: 0..1; steer_cmd: -1..1,
    right pedal positive; h_ref_msl_m: height MSL of the NED origin; ground (n, 6),
    contacts (n, N_GEAR_FIELDS), gear_state (flat, n * N_GEAR_STATE_PER_CONTACT): see the
    module docstring; contact_out (n or 0, N_GEAR_OUT): diagnostics, written if it has rows.

    Returns (fx_b_n, fy_b_n, fz_b_n, l_b_nm, m_b_nm, n_b_nm, wow_mask, scrape_mask,
    bottom_mask): bit k of wow_mask is set when contact k touches the ground, of
    scrape_mask when it is a scrape point (not a wheel) touching, of bottom_mask when its
    strut is beyond its stroke.
    """
    fx = 0.0
    fy = 0.0
    fz = 0.0
    mx = 0.0
    my = 0.0
    mz = 0.0
    wow = 0
    scrape = 0
    bottom = 0
    write = contact_out.shape[0] > 0
    for k in range(contacts.shape[0]):
        if write:
            for j in range(N_GEAR_OUT):
                contact_out[k, j] = 0.0
        (
            touching,
            delta,
            delta_dot,
            f_n,
            bottomed,
            rpx,
            rpy,
            rpz,
            pcx,
            pcy,
            pcz,
            f0,
            f1,
            f2,
            s0,
            s1,
            s2,
            n0,
            n1,
            n2,
            u,
            v,
            gx,
            gy,
            gz,
        ) = _contact(
            k,
            contacts,
            ground,
            pos_cg_n_m,
            c_b2n,
            vel_b_mps,
            omega_b_radps,
            cg_b_m,
            h_ref_msl_m,
            steer_cmd,
        )
        if not touching:
            continue
        wow |= 1 << k
        if contacts[k, G_KIND] != KIND_WHEEL:
            scrape |= 1 << k
        if bottomed:
            bottom |= 1 << k
        b = _brake(contacts, k, brake_left, brake_right, parking_brake)
        ff, fs, _, _, _, _ = _friction(
            k,
            contacts,
            gear_state,
            f_n,
            (pcx, pcy, pcz),
            (f0, f1, f2),
            (s0, s1, s2),
            (n0, n1, n2),
            (gx, gy, gz),
            u,
            v,
            b,
        )
        fbx, fby, fbz = mat_t_vec(
            c_b2n,
            f_n * n0 + ff * f0 + fs * s0,
            f_n * n1 + ff * f1 + fs * s1,
            f_n * n2 + ff * f2 + fs * s2,
        )
        lx, ly, lz = cross(rpx, rpy, rpz, fbx, fby, fbz)
        fx += fbx
        fy += fby
        fz += fbz
        mx += lx
        my += ly
        mz += lz
        if write:
            contact_out[k, GO_COMPRESSION_M] = delta
            contact_out[k, GO_RATE_MPS] = delta_dot
            contact_out[k, GO_NORMAL_N] = f_n
            contact_out[k, GO_ROLL_N] = ff
            contact_out[k, GO_SIDE_N] = fs
            contact_out[k, GO_U_MPS] = u
            contact_out[k, GO_V_MPS] = v
    return fx, fy, fz, mx, my, mz, wow, scrape, bottom


@kernel
def gear_state_step(
    gear_state,
    pos_cg_n_m,
    c_b2n,
    vel_b_mps,
    omega_b_radps,
    cg_b_m,
    brake_left,
    brake_right,
    parking_brake,
    steer_cmd,
    h_ref_msl_m,
    ground,
    contacts,
):
    """Advance the static-friction anchors once per physics step, in place.

    Same arguments as :func:`gear_forces` after gear_state (and without contact_out).
    Call it on the state at the start of each step, before the integrator's derivative
    evaluations, which then see fixed anchors. A contact off the
    ground is cleared; a stuck contact whose anchor force exceeds its limit is released
    (kinetic friction); a slipping contact grips again, anchored where it is, when its
    slip speed is below V_k (not in the step that released it); the anchor of a wheel
    stuck only sideways follows it along its rolling direction (and relaxes toward it
    when the tire has a relaxation length). Returns the wow mask.
    """
    wow = 0
    for k in range(contacts.shape[0]):
        i = k * N_GEAR_STATE_PER_CONTACT
        (
            touching,
            _delta,
            _delta_dot,
            f_n,
            _bottomed,
            _rpx,
            _rpy,
            _rpz,
            pcx,
            pcy,
            pcz,
            f0,
            f1,
            f2,
            s0,
            s1,
            s2,
            n0,
            n1,
            n2,
            u,
            v,
            gx,
            gy,
            gz,
        ) = _contact(
            k,
            contacts,
            ground,
            pos_cg_n_m,
            c_b2n,
            vel_b_mps,
            omega_b_radps,
            cg_b_m,
            h_ref_msl_m,
            steer_cmd,
        )
        if not touching:
            for j in range(N_GEAR_STATE_PER_CONTACT):
                gear_state[i + j] = 0.0
            continue
        wow |= 1 << k
        before = int(gear_state[i + GS_STUCK])
        b = _brake(contacts, k, brake_left, brake_right, parking_brake)
        _ff, _fs, flags, vk, relief, e_s = _friction(
            k,
            contacts,
            gear_state,
            f_n,
            (pcx, pcy, pcz),
            (f0, f1, f2),
            (s0, s1, s2),
            (n0, n1, n2),
            (gx, gy, gz),
            u,
            v,
            b,
        )
        side_released = (before & STUCK_SIDE) != 0 and (flags & STUCK_SIDE) == 0
        roll_released = (before & STUCK_ROLL) != 0 and (flags & STUCK_ROLL) == 0
        an = gear_state[i + GS_REF_N_M]
        ae = gear_state[i + GS_REF_E_M]
        e_0 = gear_state[i + GS_SIDE_M]
        if contacts[k, G_KIND] != KIND_WHEEL:
            speed = math.sqrt(u * u + v * v)
            if flags == 0 and not side_released and speed < contacts[k, G_VK_SLIDE_MPS]:
                flags = STUCK_SIDE | STUCK_ROLL
                an, ae = pcx, pcy
            e_0 = 0.0
        else:
            relax = contacts[k, G_RELAXATION_M]
            ka = contacts[k, G_STICK_SPRING_NPM]
            f_kin = contacts[k, G_MU_KINETIC] * relief * f_n
            if (flags & STUCK_SIDE) == 0 and not side_released:
                # grip again below V_k, or (a rolling tire with a relaxation length)
                # below the slip at which its steady side force is the kinetic one
                slip_grip = vk
                if relax > 0.0:
                    slip_grip += abs(u) * f_kin / (ka * relax)
                if abs(v) < slip_grip:
                    flags = STUCK_SIDE
                    e_s = 0.0
                    if relax > 0.0 and abs(u) > vk:
                        # rolling: start from the steady deflection of this slip
                        e_s = relax * v / abs(u)
                        e_s = max(-f_kin / ka, min(f_kin / ka, e_s))
            if (flags & STUCK_SIDE) != 0 and (flags & STUCK_ROLL) == 0:
                # stuck sideways only: the reference point rolls along with the wheel,
                # carrying the side deflection
                an, ae, e_0 = pcx, pcy, e_s
                if b > BRAKE_EPS and not roll_released and abs(u) < vk:
                    flags |= STUCK_ROLL
        if flags == 0:
            an, ae, e_0 = 0.0, 0.0, 0.0
        gear_state[i + GS_REF_N_M] = an
        gear_state[i + GS_REF_E_M] = ae
        gear_state[i + GS_STUCK] = float(flags)
        gear_state[i + GS_SIDE_M] = e_0
    return wow


def new_gear_state(n_contacts):
    """Zeroed per-contact discrete state (nothing stuck), flat float64."""
    return np.zeros(n_contacts * N_GEAR_STATE_PER_CONTACT)


def slope_normal(slope_rad, downhill_azimuth_rad):
    """Upward unit normal (NED) of a plane sloping down by slope_rad toward an azimuth."""
    s = math.sin(slope_rad)
    return (
        s * math.cos(downhill_azimuth_rad),
        s * math.sin(downhill_azimuth_rad),
        -math.cos(slope_rad),
    )


def lowest_contact_m(contacts, n_contacts, cg_b_m, c_b2n):
    """How far (m, down) the lowest of the first n_contacts ground contacts (rows of
    ``contacts``, positions about the body reference) is below the CG ``cg_b_m`` (body
    FRD, m) at the body -> NED rotation c_b2n (row-major 9-tuple); 0 with none."""
    depth = 0.0
    for k in range(n_contacts):
        x, y, z = contacts[k, G_POS_B_M : G_POS_B_M + 3] - cg_b_m
        depth = max(depth, c_b2n[6] * x + c_b2n[7] * y + c_b2n[8] * z)
    return depth


def plane_ground(n_contacts, h_msl_m, normal_up_n=(0.0, 0.0, -1.0), point_ne_m=(0.0, 0.0)):
    """Ground rows (n_contacts, N_GROUND_FIELDS) for one plane through the point
    (north, east) = point_ne_m (local NED, m) at height h_msl_m, with upward normal
    normal_up_n (NED, normalised here; its down component must be negative)."""
    n = np.asarray(normal_up_n, dtype=float)
    size = float(np.linalg.norm(n))
    if not (size > 0.0) or not n[2] < -1e-3 * size:
        raise ValueError(f"ground normal {tuple(normal_up_n)} must point up (down part < 0)")
    ground = np.empty((n_contacts, N_GROUND_FIELDS))
    ground[:, GR_POINT_N_M] = point_ne_m[0]
    ground[:, GR_POINT_E_M] = point_ne_m[1]
    ground[:, GR_H_MSL_M] = h_msl_m
    ground[:, GR_NORMAL_N : GR_NORMAL_N + 3] = n / size
    return ground


GearSet = namedtuple("GearSet", ["contacts", "names"])
"""Loaded gear: contacts (n, N_GEAR_FIELDS) float64 and the contacts' names."""


def load_gear(sections, cg_b_m=(0.0, 0.0, 0.0)):
    """Read the vehicle file's ``[[gear]]`` tables (a list of sitl.runtime.config.Section, e.g.
    ``top.sections("gear")``) into a GearSet. ``cg_b_m`` is the vehicle's CG in body axes
    relative to the body reference point: a wheel must be below it. Errors are
    ConfigError naming the file, the key and the value."""
    if len(sections) > MAX_CONTACTS:
        raise sections[MAX_CONTACTS].error("(table)", len(sections), f"more than {MAX_CONTACTS}")
    contacts = np.zeros((len(sections), N_GEAR_FIELDS))
    names = []
    for k, sec in enumerate(sections):
        row = contacts[k]
        names.append(sec.string("name", f"gear{k}"))
        kind = sec.choice("kind", KINDS)
        row[G_KIND] = KINDS[kind]
        pos = sec.vector("position_m", 3)
        row[G_POS_B_M : G_POS_B_M + 3] = pos
        row[G_SPRING_NPM] = sec.number("spring_npm", lo=0.0, lo_open=True)
        row[G_DAMPER_NSPM] = sec.number("damper_nspm", lo=0.0)
        row[G_MU_STATIC] = sec.number("mu_static", lo=0.0)
        row[G_MU_KINETIC] = sec.number("mu_kinetic", lo=0.0, hi=row[G_MU_STATIC])
        row[G_VK_SLIDE_MPS] = sec.number("vk_slide_mps", DEFAULT_VK_SLIDE_MPS, lo=0.0, lo_open=True)
        row[G_VK_ROLL_MPS] = row[G_VK_SLIDE_MPS]
        if kind == "wheel":
            if not pos[2] > cg_b_m[2]:
                raise sec.error(
                    "position_m",
                    list(pos),
                    f"a wheel must be below the CG (z > {cg_b_m[2]} m, body FRD)",
                )
            row[G_MU_ROLLING] = sec.number("mu_rolling", lo=0.0, hi=row[G_MU_STATIC])
            row[G_BRAKE_GROUP] = BRAKE_GROUPS[sec.choice("brake_group", BRAKE_GROUPS, "none")]
            row[G_MAX_STEER_RAD] = math.radians(sec.number("max_steer_deg", 0.0, lo=0.0, hi=90.0))
            row[G_SIDE_RELIEF] = sec.number("side_relief", 0.0, lo=0.0, hi=1.0)
            row[G_VK_ROLL_MPS] = sec.number(
                "vk_roll_mps", DEFAULT_VK_ROLL_MPS, lo=0.0, lo_open=True
            )
            row[G_RELAXATION_M] = sec.number("relaxation_m", 0.0, lo=0.0)
            if sec.has("tire_spring_npm"):
                row[G_TIRE_SPRING_NPM] = sec.number("tire_spring_npm", lo=0.0, lo_open=True)
                row[G_TIRE_DAMPER_NSPM] = sec.number("tire_damper_nspm", 0.0, lo=0.0)
        if sec.has("max_compression_m"):
            row[G_MAX_COMPRESSION_M] = sec.number("max_compression_m", lo=0.0, lo_open=True)
            row[G_BOTTOM_SPRING_NPM] = sec.number(
                "bottom_spring_npm", DEFAULT_BOTTOM_FACTOR * row[G_SPRING_NPM], lo=0.0, lo_open=True
            )
        else:
            row[G_MAX_COMPRESSION_M] = math.inf
        row[G_STICK_SPRING_NPM] = sec.number(
            "stick_spring_npm", row[G_SPRING_NPM], lo=0.0, lo_open=True
        )
        row[G_STICK_DAMPER_NSPM] = sec.number(
            "stick_damper_nspm", DEFAULT_STICK_DAMPING_S * row[G_STICK_SPRING_NPM], lo=0.0
        )
        sec.close()
    return GearSet(contacts, tuple(names))
