"""Rotations between the simulator's frames (seed 1.3, 2.2).

Conventions, fixed here once:
- A quaternion is a 4-tuple ``(q0, q1, q2, q3)``, scalar first, unit length, rotating
  vectors from the body frame (FRD) to the reference frame P (local NED on a flat
  Earth, ECEF on a round one): ``v_p = q * v_b * conj(q)``.
- A direction cosine matrix is a flat row-major 9-tuple ``(c11, c12, ..., c33)``.
  ``dcm_b2p`` maps body components to reference components, ``v_p = C v_b``; this is
  the seed's eq. 16. The seed's eq. 21 (from quaternions) is printed as the transpose,
  the P -> body matrix; :func:`quat_to_dcm` returns body -> P so both agree.
- Euler angles (roll phi, pitch theta, yaw psi, rad) are the 3-2-1 sequence of seed 2.2.1.
- Vectors are 3-tuples of floats.
"""

import math

from sitl.physics.jit import kernel


@kernel
def quat_normalize(q0, q1, q2, q3):
    """Unit quaternion along (q0, q1, q2, q3); the identity if the input is zero."""
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    if n == 0.0 or not math.isfinite(n):
        return 1.0, 0.0, 0.0, 0.0
    return q0 / n, q1 / n, q2 / n, q3 / n


@kernel
def quat_mul(a0, a1, a2, a3, b0, b1, b2, b3):
    """Hamilton product a * b (scalar first): rotation b followed by rotation a."""
    return (
        a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
        a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
        a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
        a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
    )


@kernel
def quat_derivative(q0, q1, q2, q3, p, q, r):
    """Time derivative of q_b2p for body rates (p, q, r) of body relative to P, rad/s.

    Seed eq. 22-25: q_dot = 0.5 * q * (0, p, q, r).
    """
    return (
        -0.5 * (q1 * p + q2 * q + q3 * r),
        0.5 * (q0 * p - q3 * q + q2 * r),
        0.5 * (q3 * p + q0 * q - q1 * r),
        0.5 * (-q2 * p + q1 * q + q0 * r),
    )


@kernel
def quat_to_dcm(q0, q1, q2, q3):
    """Body -> P direction cosine matrix of a unit quaternion q_b2p (row-major 9-tuple)."""
    return (
        q0 * q0 + q1 * q1 - q2 * q2 - q3 * q3,
        2.0 * (q1 * q2 - q0 * q3),
        2.0 * (q1 * q3 + q0 * q2),
        2.0 * (q1 * q2 + q0 * q3),
        q0 * q0 - q1 * q1 + q2 * q2 - q3 * q3,
        2.0 * (q2 * q3 - q0 * q1),
        2.0 * (q1 * q3 - q0 * q2),
        2.0 * (q2 * q3 + q0 * q1),
        q0 * q0 - q1 * q1 - q2 * q2 + q3 * q3,
    )


@kernel
def dcm_to_quat(c):
    """Unit quaternion of a rotation matrix (row-major 9-tuple), q0 >= 0 (Shepperd)."""
    c11, c12, c13, c21, c22, c23, c31, c32, c33 = c
    tr = c11 + c22 + c33
    if tr >= c11 and tr >= c22 and tr >= c33:
        q0 = 0.5 * math.sqrt(max(1.0 + tr, 0.0))
        k = 0.25 / q0
        q1, q2, q3 = (c32 - c23) * k, (c13 - c31) * k, (c21 - c12) * k
    elif c11 >= c22 and c11 >= c33:
        q1 = 0.5 * math.sqrt(max(1.0 + 2.0 * c11 - tr, 0.0))
        k = 0.25 / q1
        q0, q2, q3 = (c32 - c23) * k, (c12 + c21) * k, (c13 + c31) * k
    elif c22 >= c33:
        q2 = 0.5 * math.sqrt(max(1.0 + 2.0 * c22 - tr, 0.0))
        k = 0.25 / q2
        q0, q1, q3 = (c13 - c31) * k, (c12 + c21) * k, (c23 + c32) * k
    else:
        q3 = 0.5 * math.sqrt(max(1.0 + 2.0 * c33 - tr, 0.0))
        k = 0.25 / q3
        q0, q1, q2 = (c21 - c12) * k, (c13 + c31) * k, (c23 + c32) * k
    if q0 < 0.0:
        q0, q1, q2, q3 = -q0, -q1, -q2, -q3
    return quat_normalize(q0, q1, q2, q3)


@kernel
def euler_to_quat(phi, theta, psi):
    """q_b2n from 3-2-1 Euler angles (rad); seed eq. 26-29."""
    cf, sf = math.cos(0.5 * phi), math.sin(0.5 * phi)
    ct, st = math.cos(0.5 * theta), math.sin(0.5 * theta)
    cp, sp = math.cos(0.5 * psi), math.sin(0.5 * psi)
    return (
        cp * ct * cf + sp * st * sf,
        cp * ct * sf - sp * st * cf,
        sp * ct * sf + cp * st * cf,
        sp * ct * cf - cp * st * sf,
    )


@kernel
def euler_to_dcm(phi, theta, psi):
    """Body -> local DCM from 3-2-1 Euler angles (rad); seed eq. 16 (row-major 9-tuple)."""
    cf, sf = math.cos(phi), math.sin(phi)
    ct, st = math.cos(theta), math.sin(theta)
    cp, sp = math.cos(psi), math.sin(psi)
    return (
        ct * cp,
        sf * st * cp - cf * sp,
        cf * st * cp + sf * sp,
        ct * sp,
        sf * st * sp + cf * cp,
        cf * st * sp - sf * cp,
        -st,
        sf * ct,
        cf * ct,
    )


GIMBAL_LOCK_COS = 1e-8
"""|cos(theta)| below which :func:`dcm_to_euler` treats roll and yaw as not separable."""


@kernel
def dcm_to_euler(c):
    """3-2-1 Euler angles (phi, theta, psi) in rad of a body -> local DCM; seed eq. 30-32.

    psi is in (-pi, pi]. Within ``GIMBAL_LOCK_COS`` of theta = +-90 deg roll and yaw are
    not separable (and c32, c33, c11, c21 are rounding noise); roll is then reported as 0
    and the whole rotation about the vertical goes to yaw. theta comes from atan2, which
    keeps full precision near +-90 deg where asin(-c31) does not.
    """
    c11, c12, c13, c21, c22, c23, c31, c32, c33 = c
    ct = math.sqrt(c11 * c11 + c21 * c21)
    theta = math.atan2(-c31, ct)
    if ct < GIMBAL_LOCK_COS:
        phi, psi = 0.0, math.atan2(-c12, c22)
    else:
        phi, psi = math.atan2(c32, c33), math.atan2(c21, c11)
    if psi <= -math.pi:
        psi = math.pi  # atan2 gives -pi for a -0.0 sine
    return phi, theta, psi


@kernel
def mat_vec(c, x, y, z):
    """C v for a row-major 9-tuple C and vector (x, y, z)."""
    return (
        c[0] * x + c[1] * y + c[2] * z,
        c[3] * x + c[4] * y + c[5] * z,
        c[6] * x + c[7] * y + c[8] * z,
    )


@kernel
def mat_t_vec(c, x, y, z):
    """C^T v for a row-major 9-tuple C and vector (x, y, z): the inverse rotation."""
    return (
        c[0] * x + c[3] * y + c[6] * z,
        c[1] * x + c[4] * y + c[7] * z,
        c[2] * x + c[5] * y + c[8] * z,
    )


@kernel
def mat_transpose(c):
    """Transpose of a row-major 9-tuple: the inverse rotation."""
    return (c[0], c[3], c[6], c[1], c[4], c[7], c[2], c[5], c[8])


@kernel
def mat_mul(a, b):
    """Product A B of two row-major 9-tuples."""
    return (
        a[0] * b[0] + a[1] * b[3] + a[2] * b[6],
        a[0] * b[1] + a[1] * b[4] + a[2] * b[7],
        a[0] * b[2] + a[1] * b[5] + a[2] * b[8],
        a[3] * b[0] + a[4] * b[3] + a[5] * b[6],
        a[3] * b[1] + a[4] * b[4] + a[5] * b[7],
        a[3] * b[2] + a[4] * b[5] + a[5] * b[8],
        a[6] * b[0] + a[7] * b[3] + a[8] * b[6],
        a[6] * b[1] + a[7] * b[4] + a[8] * b[7],
        a[6] * b[2] + a[7] * b[5] + a[8] * b[8],
    )


@kernel
def cross(ax, ay, az, bx, by, bz):
    """Cross product a x b of two 3-vectors."""
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@kernel
def dcm_wind_to_body(alpha, beta):
    """Wind -> body DCM for angle of attack alpha and sideslip beta (rad), row-major.

    The transpose of the body -> wind rotation (about y by alpha, then about z by beta).
    The seed's eq. 43 prints sin(alpha) and cos(alpha) swapped in rows 1 and 3.
    """
    ca, sa = math.cos(alpha), math.sin(alpha)
    cb, sb = math.cos(beta), math.sin(beta)
    return (ca * cb, -ca * sb, -sa, sb, cb, 0.0, sa * cb, -sa * sb, ca)


@kernel
def point_body_to_local(c_b2n, xb, yb, zb, cg_b, cg_n):
    """Seed eq. 8: local coordinates of body point (xb, yb, zb) m; cg_b, cg_n 3-tuples."""
    dx, dy, dz = mat_vec(c_b2n, xb - cg_b[0], yb - cg_b[1], zb - cg_b[2])
    return dx + cg_n[0], dy + cg_n[1], dz + cg_n[2]


@kernel
def point_local_to_body(c_b2n, xn, yn, zn, cg_b, cg_n):
    """Seed eq. 9: body coordinates of local point (xn, yn, zn) m; inverse of eq. 8."""
    dx, dy, dz = mat_t_vec(c_b2n, xn - cg_n[0], yn - cg_n[1], zn - cg_n[2])
    return dx + cg_b[0], dy + cg_b[1], dz + cg_b[2]
