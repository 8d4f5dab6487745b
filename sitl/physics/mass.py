"""Mass properties that change in flight: fuel burn and payload (seed 1.2.1, 1.2.3).

The vehicle file's ``[mass]`` is the airplane without the fuel in its tanks and without
the payload control: mass, CG (body axes about the body reference point) and inertia
about that CG. Each fuel tank is a point mass at its position; the fuel masses are
continuous states (``sitl.physics.state.FUEL``), and the payload (``controls.U_PAYLOAD_KG``)
is a point mass at the dry CG. The total mass, CG and inertia about the total CG follow
by the parallel-axis theorem; the body reference point stays fixed.

Tanks are a float64 array (MAX_TANKS, N_TANK_FIELDS): ``T_POS_B_M`` (3), ``T_CAPACITY_KG``,
``T_INITIAL_KG`` (the contents the vehicle file starts with); unused rows are zero.
"""

from sitl.physics.jit import inline_kernel

MAX_TANKS = 4
T_POS_B_M = 0
T_CAPACITY_KG = 3
T_INITIAL_KG = 4
N_TANK_FIELDS = 5


@inline_kernel
def mass_properties(params_mass, tanks, fuel_kg, payload_kg):
    """Total (mass_kg, cg_x, cg_y, cg_z, ixx, iyy, izz, ixy, ixz, iyz).

    ``params_mass`` (10,): dry mass, dry CG (3, body m about the reference point), dry
    inertia about the dry CG (ixx, iyy, izz, ixy, ixz, iyz with products +integral(xy dm));
    ``fuel_kg`` (MAX_TANKS,) the tank contents. The result's inertia is about the total CG.
    """
    m0 = params_mass[0]
    cx0, cy0, cz0 = params_mass[1], params_mass[2], params_mass[3]
    m = m0 + payload_kg
    sx, sy, sz = m * cx0, m * cy0, m * cz0
    for i in range(MAX_TANKS):
        mi = fuel_kg[i]
        m += mi
        sx += mi * tanks[i, T_POS_B_M]
        sy += mi * tanks[i, T_POS_B_M + 1]
        sz += mi * tanks[i, T_POS_B_M + 2]
    cx, cy, cz = sx / m, sy / m, sz / m
    # Dry body (with the payload at its CG) moved to the total CG, then the tanks.
    md = m0 + payload_kg
    dx, dy, dz = cx0 - cx, cy0 - cy, cz0 - cz
    ixx = params_mass[4] + md * (dy * dy + dz * dz)
    iyy = params_mass[5] + md * (dx * dx + dz * dz)
    izz = params_mass[6] + md * (dx * dx + dy * dy)
    ixy = params_mass[7] + md * dx * dy
    ixz = params_mass[8] + md * dx * dz
    iyz = params_mass[9] + md * dy * dz
    for i in range(MAX_TANKS):
        mi = fuel_kg[i]
        rx = tanks[i, T_POS_B_M] - cx
        ry = tanks[i, T_POS_B_M + 1] - cy
        rz = tanks[i, T_POS_B_M + 2] - cz
        ixx += mi * (ry * ry + rz * rz)
        iyy += mi * (rx * rx + rz * rz)
        izz += mi * (rx * rx + ry * ry)
        ixy += mi * rx * ry
        ixz += mi * rx * rz
        iyz += mi * ry * rz
    return m, cx, cy, cz, ixx, iyy, izz, ixy, ixz, iyz
