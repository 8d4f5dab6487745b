"""Tabulated functions of 1 to 4 variables for tabular aerodynamic models.

The seed paper (section 3.3, eq. 63-64) writes a coefficient as a sum of smaller tables,
each multiplied by a factor, e.g.

    C_N = T0[beta, alpha] + T1[beta, alpha] * (delta_f / 20) + T2[alpha] * pbar.

Tables are built in plain Python with :class:`TableSet` and packed into three flat
arrays, so that a vehicle with many tables hands only ``(tab_meta, tab_bp, tab_val)`` to
the kernels:

``tab_meta`` int64 (n_tables, META_WIDTH), one row per table:

    ====================  =====================================================
    column                content
    ====================  =====================================================
    META_NDIM             number of dimensions N, 1..MAX_DIM
    META_METHOD           LINEAR or SMOOTH
    META_EXTRAP           CLAMP or LINEAR_EXTRAPOLATE
    META_VAL_OFF          offset of the table's first value in ``tab_val``
    META_SIZE             number of grid points, prod of the axis lengths
    META_NBLOCK           blocks of META_SIZE values stored: 1 (LINEAR), 2**N (SMOOTH)
    axis column(a, f)     META_AXIS0 + AXIS_WIDTH * a + f for axis a < N, f one of
                          AXIS_VAR (variable id: index into ``x``),
                          AXIS_BP_OFF (offset of the breakpoints in ``tab_bp``),
                          AXIS_BP_LEN (number of breakpoints, >= 2),
                          AXIS_STRIDE (step in ``tab_val`` between neighbouring
                          points along the axis: C order, last axis fastest)
    ====================  =====================================================

    Columns of unused axes (a >= N) hold AXIS_VAR = -1, offset 0, length 1, stride 0.

``tab_bp`` float64: all breakpoints, each axis's strictly increasing run at its offset.

``tab_val`` float64: at META_VAL_OFF come META_NBLOCK blocks of META_SIZE values each,
every block in C order. Block 0 is the tabulated values themselves. For SMOOTH, block
``m`` (a bit mask, bit ``a`` set = differentiated along axis ``a``) holds the precomputed
node derivative d^|m| f / prod(dx_a): the PCHIP (Fritsch-Carlson, Fritsch-Butland
weighted harmonic mean, shape-preserving three-point ends, as in SciPy's
``PchipInterpolator``) derivative estimate applied along each axis of ``m`` in turn,
lowest axis first.

Interpolation methods (``META_METHOD``):

* ``LINEAR``: multilinear interpolation in the cell holding the point (2**N corners).
* ``SMOOTH``: tensor-product cubic Hermite interpolation with the PCHIP node
  derivatives above. In 1-D it is exactly the PCHIP interpolant: continuous in value and
  first derivative, monotone on monotone data, exact on linear data. In N-D it is the sum
  over the 2**N cell corners and 2**N derivative masks of node data times products of
  1-D Hermite basis functions, so it is C1 everywhere, exact at the grid points and exact
  on multilinear data.

Extrapolation policies (``META_EXTRAP``), applied axis by axis:

* ``CLAMP`` (the default): the input is clamped to the breakpoint range, so the table
  holds its edge value.
* ``LINEAR_EXTRAPOLATE``: the end segment's slope is extended: for LINEAR the end cell's
  multilinear formula is evaluated outside [0, 1]; for SMOOTH the function continues
  along the tangent at the end breakpoint (still C1 at the edge).

With either policy :func:`lookup` reports ``out_of_range = True`` when any input lies
strictly outside its axis's breakpoint range, or is NaN (a NaN input gives a NaN value),
for the simulator's domain-of-accuracy checker.

Kernels index without bounds checks: ``x`` must have more than the largest variable id
(:attr:`TableSet.n_vars`) elements and ``i_table`` must be a valid row.

Packed tables (the engine's, :mod:`sitl.physics.propulsion`): 1-D and 2-D tables with
their breakpoints in one float64 array, each at an offset the caller keeps, built with
:class:`PackedTables`:

- 1-D: ``[n, x_0 .. x_{n-1}, y_0 .. y_{n-1}]``, x strictly increasing;
- 2-D: ``[n_x, n_y, x_0 .. x_{n_x-1}, y_0 .. y_{n_y-1}, v(x_0, y_0) .. v(x_{n_x-1}, y_0),
  v(x_0, y_1) ..]`` (x fastest); n_y may be 1 (then a 1-D table in x).

:func:`packed1` and :func:`packed2` interpolate them as :func:`lookup` does a LINEAR,
CLAMP table: the same binary search, clamping and weights, summed over the corners in
the same order, so the same data give the same bits in either layout. That is
JSBSim's FGTable: linear between breakpoints, the edge value outside.
"""

import operator

import numpy as np

from sitl.physics.jit import inline_kernel, kernel

LINEAR = 0
"""Interpolation method: multilinear."""
SMOOTH = 1
"""Interpolation method: tensor-product monotone cubic Hermite (PCHIP)."""
CLAMP = 0
"""Extrapolation policy: clamp the input to the breakpoint range (hold the edge value)."""
LINEAR_EXTRAPOLATE = 1
"""Extrapolation policy: extend the end segment's slope."""

MAX_DIM = 4
"""Largest number of dimensions of a table."""

META_NDIM = 0
META_METHOD = 1
META_EXTRAP = 2
META_VAL_OFF = 3
META_SIZE = 4
META_NBLOCK = 5
META_AXIS0 = 6
AXIS_VAR = 0
AXIS_BP_OFF = 1
AXIS_BP_LEN = 2
AXIS_STRIDE = 3
AXIS_WIDTH = 4
META_WIDTH = META_AXIS0 + AXIS_WIDTH * MAX_DIM
"""Number of columns of ``tab_meta`` (22)."""

METHODS = {"linear": LINEAR, "smooth": SMOOTH}
"""Names accepted by :meth:`TableSet.add` for ``method``."""
EXTRAPOLATIONS = {"clamp": CLAMP, "linear": LINEAR_EXTRAPOLATE}
"""Names accepted by :meth:`TableSet.add` for ``extrapolation``."""


def meta_axis_col(axis, field):
    """Column of ``tab_meta`` holding ``field`` (AXIS_VAR, ...) of axis ``axis``."""
    return META_AXIS0 + AXIS_WIDTH * axis + field


# --------------------------------------------------------------------------- kernels


@inline_kernel
def interval(tab_bp, off, n, xv):
    """Segment k in [0, n-2] with bp[k] <= xv < bp[k+1]; end segments for outside points.

    Binary search over ``tab_bp[off:off+n]``; ``xv = bp[n-1]`` gives k = n-2, NaN gives 0.
    """
    lo = 0
    hi = n - 1
    while hi - lo > 1:
        mid = (lo + hi) >> 1
        if xv >= tab_bp[off + mid]:
            lo = mid
        else:
            hi = mid
    return lo


@inline_kernel
def _segment(tab, off, n, xv, clamp):
    """(k, t, h) of ``xv`` over the breakpoints ``tab[off:off+n]``: segment k (as
    :func:`interval`), the fraction t along it and its width h; with ``clamp`` the input
    is first clamped to the range (t in [0, 1]), else t may lie outside."""
    if clamp:
        lo = tab[off]
        hi = tab[off + n - 1]
        if xv < lo:
            xv = lo
        elif xv > hi:
            xv = hi
    k = interval(tab, off, n, xv)
    x0 = tab[off + k]
    h = tab[off + k + 1] - x0
    return k, (xv - x0) / h, h


@inline_kernel
def _pick(c, m, a0, a1, b0, b1):
    """Weight of corner ``c`` (0/1) and derivative order ``m`` (0/1) along one axis."""
    if m == 0:
        return a0 if c == 0 else a1
    return b0 if c == 0 else b1


@kernel
def lookup(tab_meta, tab_bp, tab_val, i_table, x):
    """Value of table ``i_table`` at the point ``x`` (float64 array indexed by variable id).

    Returns ``(value, out_of_range)``; ``out_of_range`` is True when an input lies outside
    its axis's breakpoint range (or is NaN), whatever the extrapolation policy.
    No allocation: binary search per axis, then a sum over the cell's corners. LINEAR
    tables of 1 and 2 dimensions (every JSBSim table) take :func:`_linear_low`, the
    same sum written out (a few times faster alone, a few per cent of a C172 step); the
    others :func:`lookup_general`.
    """
    if tab_meta[i_table, META_METHOD] == LINEAR and tab_meta[i_table, META_NDIM] <= 2:
        return _linear_low(tab_meta, tab_bp, tab_val, i_table, x)
    return lookup_general(tab_meta, tab_bp, tab_val, i_table, x)


@inline_kernel
def _axis(tab_meta, tab_bp, i_table, axis, x, clamp):
    """(k, t, h, out_of_range) of one axis of table ``i_table`` at the point x: its
    segment, the fraction along it and its width (:func:`_segment`), and whether the
    input lies outside the breakpoints (or is NaN)."""
    col = META_AXIS0 + AXIS_WIDTH * axis
    xv = x[tab_meta[i_table, col + AXIS_VAR]]
    off = tab_meta[i_table, col + AXIS_BP_OFF]
    n = tab_meta[i_table, col + AXIS_BP_LEN]
    out = not (xv >= tab_bp[off] and xv <= tab_bp[off + n - 1])
    k, t, h = _segment(tab_bp, off, n, xv, clamp)
    return k, t, h, out


@inline_kernel
def _linear_low(tab_meta, tab_bp, tab_val, i_table, x):
    """:func:`lookup_general` of a LINEAR table of 1 or 2 dimensions: the same weights
    summed over the same corners in the same order, so the same bits."""
    clamp = tab_meta[i_table, META_EXTRAP] == CLAMP
    voff = tab_meta[i_table, META_VAL_OFF]
    k0, t0, _h0, out = _axis(tab_meta, tab_bp, i_table, 0, x, clamp)
    s0 = tab_meta[i_table, META_AXIS0 + AXIS_STRIDE]
    j = voff + k0 * s0
    total = 0.0
    if tab_meta[i_table, META_NDIM] == 1:
        total += (1.0 - t0) * tab_val[j]
        total += t0 * tab_val[j + s0]
        return total, out
    k1, t1, _h1, out1 = _axis(tab_meta, tab_bp, i_table, 1, x, clamp)
    s1 = tab_meta[i_table, META_AXIS0 + AXIS_WIDTH + AXIS_STRIDE]
    j += k1 * s1
    p0, p1 = 1.0 - t0, 1.0 - t1
    total += p0 * p1 * tab_val[j]
    total += t0 * p1 * tab_val[j + s0]
    total += p0 * t1 * tab_val[j + s1]
    total += t0 * t1 * tab_val[j + s0 + s1]
    return total, out or out1


@inline_kernel
def lookup_general(tab_meta, tab_bp, tab_val, i_table, x):
    """:func:`lookup` for any table: every method, 1 to MAX_DIM dimensions."""
    ndim = tab_meta[i_table, META_NDIM]
    smooth = tab_meta[i_table, META_METHOD] == SMOOTH
    clamp = tab_meta[i_table, META_EXTRAP] == CLAMP
    voff = tab_meta[i_table, META_VAL_OFF]
    size = tab_meta[i_table, META_SIZE]

    # Per axis a: cell k_a, stride s_a and weights; the table's value along the axis is
    # p f[k] + q f[k+1] + r f'[k] + u f'[k+1] (r = u = 0 for LINEAR). Unused axes keep
    # the neutral k = 0, p = 1, q = r = u = 0.
    k0 = k1 = k2 = k3 = 0
    s0 = s1 = s2 = s3 = 0
    p0 = p1 = p2 = p3 = 1.0
    q0 = q1 = q2 = q3 = 0.0
    r0 = r1 = r2 = r3 = 0.0
    u0 = u1 = u2 = u3 = 0.0
    out = False
    for a in range(ndim):
        k, t, h, out_a = _axis(tab_meta, tab_bp, i_table, a, x, clamp)
        out = out or out_a
        if not smooth:
            wp, wq, wr, wu = 1.0 - t, t, 0.0, 0.0
        elif t < 0.0:  # tangent line at the left end (only when extrapolating)
            wp, wq, wr, wu = 1.0, 0.0, h * t, 0.0
        elif t > 1.0:  # tangent line at the right end
            wp, wq, wr, wu = 0.0, 1.0, 0.0, h * (t - 1.0)
        else:  # cubic Hermite basis
            t2 = t * t
            t3 = t2 * t
            wp = 2.0 * t3 - 3.0 * t2 + 1.0
            wq = 3.0 * t2 - 2.0 * t3
            wr = h * (t3 - 2.0 * t2 + t)
            wu = h * (t3 - t2)
        stride = tab_meta[i_table, META_AXIS0 + AXIS_WIDTH * a + AXIS_STRIDE]
        if a == 0:
            k0, s0, p0, q0, r0, u0 = k, stride, wp, wq, wr, wu
        elif a == 1:
            k1, s1, p1, q1, r1, u1 = k, stride, wp, wq, wr, wu
        elif a == 2:
            k2, s2, p2, q2, r2, u2 = k, stride, wp, wq, wr, wu
        else:
            k3, s3, p3, q3, r3, u3 = k, stride, wp, wq, wr, wu
    n_corner = 1 << ndim
    n_block = n_corner if smooth else 1
    total = 0.0
    for c in range(n_corner):
        c0, c1, c2, c3 = c & 1, (c >> 1) & 1, (c >> 2) & 1, (c >> 3) & 1
        j = voff + (k0 + c0) * s0 + (k1 + c1) * s1 + (k2 + c2) * s2 + (k3 + c3) * s3
        for m in range(n_block):
            w = (
                _pick(c0, m & 1, p0, q0, r0, u0)
                * _pick(c1, (m >> 1) & 1, p1, q1, r1, u1)
                * _pick(c2, (m >> 2) & 1, p2, q2, r2, u2)
                * _pick(c3, (m >> 3) & 1, p3, q3, r3, u3)
            )
            total += w * tab_val[j + m * size]
    return total, out


@inline_kernel
def _packed_linear(tab, at, t):
    """(1 - t) tab[at] + t tab[at + 1], summed as :func:`lookup` sums a 1-D cell."""
    total = 0.0
    total += (1.0 - t) * tab[at]
    total += t * tab[at + 1]
    return total


@kernel
def packed1(tab, off, x):
    """Value at ``x`` of the packed 1-D table at ``tab[off]`` (linear, clamped)."""
    n = int(tab[off])
    k, t, _h = _segment(tab, off + 1, n, x, True)
    return _packed_linear(tab, off + 1 + n + k, t)


@kernel
def packed2(tab, off, x, y):
    """Value at (``x``, ``y``) of the packed 2-D table at ``tab[off]`` (bilinear,
    clamped; linear in x when the table has one y)."""
    nx = int(tab[off])
    ny = int(tab[off + 1])
    xs = off + 2
    i, tx, _h = _segment(tab, xs, nx, x, True)
    vs = xs + nx + ny
    if ny < 2:
        return _packed_linear(tab, vs + i, tx)
    k, ty, _h = _segment(tab, xs + nx, ny, y, True)
    r0 = vs + k * nx + i
    r1 = r0 + nx
    total = 0.0
    total += (1.0 - tx) * (1.0 - ty) * tab[r0]
    total += tx * (1.0 - ty) * tab[r0 + 1]
    total += (1.0 - tx) * ty * tab[r1]
    total += tx * ty * tab[r1 + 1]
    return total


@kernel
def buildup_range(terms_int, terms_scale, start, stop, tab_meta, tab_bp, tab_val, x):
    """Sum of the terms ``start`` to ``stop - 1`` of a build-up (seed eq. 64).

    Term ``j`` contributes ``terms_scale[j] * x[terms_int[j, 1]] * T(terms_int[j, 0])``,
    with the factor ``x[...]`` replaced by 1.0 when ``terms_int[j, 1] == -1``.
    Returns ``(value, any_out_of_range)``. Lets several coefficients share one packed
    terms array, each with its own row range.
    """
    total = 0.0
    out = False
    for j in range(start, stop):
        v, o = lookup(tab_meta, tab_bp, tab_val, terms_int[j, 0], x)
        f = terms_scale[j]
        var = terms_int[j, 1]
        if var >= 0:
            f = f * x[var]
        total += f * v
        out = out or o
    return total, out


@kernel
def buildup(terms_int, terms_scale, tab_meta, tab_bp, tab_val, x):
    """A coefficient as a sum of tables times factors (seed eq. 64): all rows of the terms.

    ``terms_int`` int64 (n, 2): table index, factor variable id (-1 for 1.0);
    ``terms_scale`` float64 (n,): constant scale of each term. Returns
    ``(value, any_out_of_range)``.
    """
    return buildup_range(
        terms_int, terms_scale, 0, terms_int.shape[0], tab_meta, tab_bp, tab_val, x
    )


# --------------------------------------------------------------------------- builder


def _pchip_derivatives(bp, y):
    """PCHIP node derivatives along the last axis of ``y`` (shape (..., n)) at ``bp``."""
    h = np.diff(bp)
    delta = np.diff(y, axis=-1) / h
    d = np.empty_like(y)
    if bp.size == 2:
        d[..., 0] = delta[..., 0]
        d[..., 1] = delta[..., 0]
        return d
    dl = delta[..., :-1]
    dr = delta[..., 1:]
    hl = h[:-1]
    hr = h[1:]
    w1 = 2.0 * hr + hl
    w2 = hr + 2.0 * hl
    same_sign = np.sign(dl) * np.sign(dr) > 0.0
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        harmonic = (w1 + w2) / (w1 / dl + w2 / dr)
    d[..., 1:-1] = np.where(same_sign, harmonic, 0.0)
    d[..., 0] = _pchip_end(h[0], h[1], delta[..., 0], delta[..., 1])
    d[..., -1] = _pchip_end(h[-1], h[-2], delta[..., -1], delta[..., -2])
    return d


def _pchip_end(h0, h1, m0, m1):
    """Shape-preserving three-point end derivative (as SciPy's PchipInterpolator)."""
    d = ((2.0 * h0 + h1) * m0 - h0 * m1) / (h0 + h1)
    d = np.where(np.sign(d) != np.sign(m0), 0.0, d)
    limit = (np.sign(m0) != np.sign(m1)) & (np.abs(d) > 3.0 * np.abs(m0))
    return np.where(limit, 3.0 * m0, d)


def _smooth_blocks(bps, values):
    """The 2**N blocks of node data of a SMOOTH table, block m = mixed derivative m."""
    ndim = values.ndim
    blocks = []
    for m in range(2**ndim):
        b = values
        for axis in range(ndim):
            if m >> axis & 1:
                moved = np.moveaxis(b, axis, -1)
                b = np.moveaxis(_pchip_derivatives(bps[axis], moved), -1, axis)
        blocks.append(np.ascontiguousarray(b, dtype=np.float64))
    return blocks


def _option(value, names, what):
    if isinstance(value, str):
        key = value.strip().lower()
        if key in names:
            return names[key]
    elif isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_):
        if int(value) in names.values():
            return int(value)
    choices = ", ".join(repr(k) for k in names)
    raise ValueError(f"unknown {what} {value!r}: expected one of {choices}")


def _var_id(var, axis):
    if isinstance(var, bool | np.bool_):
        raise ValueError(f"axis {axis}: variable id must be an integer, got {var!r}")
    try:
        v = operator.index(var)
    except TypeError:
        raise ValueError(f"axis {axis}: variable id must be an integer, got {var!r}") from None
    if v < 0:
        raise ValueError(f"axis {axis}: variable id must be >= 0, got {v}")
    return v


def _breakpoints(bp, axis, var):
    name = f"axis {axis} (variable {var})"
    try:
        arr = np.asarray(bp, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: breakpoints are not numbers ({exc})") from None
    if arr.ndim != 1:
        raise ValueError(f"{name}: breakpoints must be a 1-D list, got shape {arr.shape}")
    if arr.size < 2:
        raise ValueError(f"{name}: needs at least 2 breakpoints, got {arr.size}")
    bad = np.flatnonzero(~np.isfinite(arr))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name}: breakpoint [{i}] = {float(arr[i])!r} is not finite")
    step = np.diff(arr)
    bad = np.flatnonzero(~(step > 0.0))
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(
            f"{name}: breakpoints must be strictly increasing, but breakpoint [{i}] = "
            f"{float(arr[i])!r} is not greater than breakpoint [{i - 1}] = {float(arr[i - 1])!r}"
        )
    return arr


class PackedTables:
    """Builder of packed 1-D and 2-D tables (the module docstring's layout).

    >>> pt = PackedTables()
    >>> off = pt.add1([0.0, 1.0], [0.0, 2.0])
    >>> tab = pt.array()
    """

    def __init__(self):
        self._data = []

    def add1(self, xs, ys):
        """Add a 1-D table; returns its offset (float, for a params slot)."""
        off = len(self._data)
        self._data += [float(len(xs)), *map(float, xs), *map(float, ys)]
        return float(off)

    def add2(self, xs, ys, rows):
        """Add a 2-D table with ``rows[j][i]`` = v(xs[i], ys[j]); returns its offset."""
        off = len(self._data)
        self._data += [float(len(xs)), float(len(ys)), *map(float, xs), *map(float, ys)]
        for r in rows:
            self._data += map(float, r)
        return float(off)

    def array(self):
        return np.array(self._data, dtype=np.float64)


class TableSet:
    """Builder of a packed set of tables (plain Python; the kernels see only arrays).

    >>> ts = TableSet()
    >>> i = ts.add([(ALPHA, [-10.0, 0.0, 10.0])], [0.1, 0.0, 0.3], method="smooth")
    >>> tab_meta, tab_bp, tab_val = ts.arrays()
    """

    def __init__(self):
        self._meta = []
        self._bp = []
        self._val = []
        self._n_bp = 0
        self._n_val = 0
        self._max_var = -1

    def __len__(self):
        return len(self._meta)

    @property
    def n_vars(self):
        """Smallest length of ``x``: largest variable id (axes and packed factors) + 1."""
        return self._max_var + 1

    def add(self, axes, values, method="linear", extrapolation="clamp"):
        """Add a table; returns its index (its row in ``tab_meta``).

        ``axes``: sequence of ``(var_id, breakpoints)``, one per dimension (1 to 4), in the
        order of the axes of ``values``; ``var_id`` is the index into the kernels' ``x``.
        ``values``: array of shape ``(len(bp_0), ..., len(bp_N-1))``.
        ``method``: ``"linear"`` or ``"smooth"`` (or LINEAR / SMOOTH).
        ``extrapolation``: ``"clamp"`` or ``"linear"`` (or CLAMP / LINEAR_EXTRAPOLATE).
        Raises ValueError naming the problem; nothing is added then.
        """
        method_id = _option(method, METHODS, "interpolation method")
        extrap_id = _option(extrapolation, EXTRAPOLATIONS, "extrapolation policy")
        if isinstance(axes, str | bytes | np.ndarray) or not hasattr(axes, "__len__"):
            raise ValueError("axes must be a list of (variable id, breakpoints) pairs")
        ndim = len(axes)
        if not 1 <= ndim <= MAX_DIM:
            raise ValueError(f"a table has 1 to {MAX_DIM} dimensions, got {ndim} axes")
        vars_, bps = [], []
        for a, axis in enumerate(axes):
            try:
                var, bp = axis
            except (TypeError, ValueError):
                raise ValueError(
                    f"axis {a}: expected a (variable id, breakpoints) pair, got {axis!r}"
                ) from None
            var = _var_id(var, a)
            if var in vars_:
                raise ValueError(
                    f"axis {a}: variable {var} already used by axis {vars_.index(var)}"
                )
            vars_.append(var)
            bps.append(_breakpoints(bp, a, var))
        try:
            vals = np.asarray(values, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"values are not a numeric array ({exc})") from None
        shape = tuple(bp.size for bp in bps)
        if vals.shape != shape:
            raise ValueError(
                f"values have shape {vals.shape} but the breakpoints need shape {shape}"
            )
        bad = np.argwhere(~np.isfinite(vals))
        if bad.size:
            idx = tuple(int(i) for i in bad[0])
            raise ValueError(f"value at index {list(idx)} is {float(vals[idx])!r}, not finite")

        if method_id == SMOOTH:
            blocks = _smooth_blocks(bps, vals)
            for m, b in enumerate(blocks[1:], start=1):
                if not np.all(np.isfinite(b)):
                    raise ValueError(f"derivative block {m} overflowed: values too large")
        else:
            blocks = [np.ascontiguousarray(vals)]

        size = int(np.prod(shape))
        row = np.zeros(META_WIDTH, dtype=np.int64)
        row[META_NDIM] = ndim
        row[META_METHOD] = method_id
        row[META_EXTRAP] = extrap_id
        row[META_VAL_OFF] = self._n_val
        row[META_SIZE] = size
        row[META_NBLOCK] = len(blocks)
        stride = size
        bp_off = self._n_bp
        for a in range(MAX_DIM):
            col = meta_axis_col(a, 0)
            if a < ndim:
                stride //= shape[a]
                row[col + AXIS_VAR] = vars_[a]
                row[col + AXIS_BP_OFF] = bp_off
                row[col + AXIS_BP_LEN] = shape[a]
                row[col + AXIS_STRIDE] = stride
                bp_off += shape[a]
            else:
                row[col + AXIS_VAR] = -1
                row[col + AXIS_BP_OFF] = 0
                row[col + AXIS_BP_LEN] = 1
                row[col + AXIS_STRIDE] = 0

        self._meta.append(row)
        self._bp.extend(bps)
        self._val.extend(b.ravel() for b in blocks)
        self._n_bp = bp_off
        self._n_val += size * len(blocks)
        self._max_var = max(self._max_var, *vars_)
        return len(self._meta) - 1

    def arrays(self):
        """The packed ``(tab_meta, tab_bp, tab_val)``: int64 (n, META_WIDTH), float64, float64."""
        meta = (
            np.array(self._meta, dtype=np.int64)
            if self._meta
            else np.zeros((0, META_WIDTH), dtype=np.int64)
        )
        bp = np.concatenate(self._bp) if self._bp else np.zeros(0)
        val = np.concatenate(self._val) if self._val else np.zeros(0)
        return meta, np.ascontiguousarray(bp), np.ascontiguousarray(val)

    def pack_terms(self, terms):
        """Terms of a build-up as ``(terms_int, terms_scale)`` for :func:`buildup`.

        ``terms``: sequence of ``(table index, factor variable id or -1 or None, scale)``
        (the scale may be left off: 1.0). Raises ValueError for an unknown table, a bad
        variable id or a non-finite scale.
        """
        ints = np.zeros((len(terms), 2), dtype=np.int64)
        scales = np.ones(len(terms), dtype=np.float64)
        for j, term in enumerate(terms):
            if len(term) not in (2, 3):
                raise ValueError(f"term {j}: expected (table, factor variable, scale)")
            table, var = term[0], term[1]
            scale = term[2] if len(term) == 3 else 1.0
            try:
                table = operator.index(table)
            except TypeError:
                raise ValueError(f"term {j}: table index must be an integer") from None
            if not 0 <= table < len(self):
                raise ValueError(f"term {j}: no table {table} (have {len(self)})")
            if var is None:
                var = -1
            try:
                var = operator.index(var)
            except TypeError:
                raise ValueError(f"term {j}: factor variable id must be an integer") from None
            if var < -1:
                raise ValueError(f"term {j}: factor variable id must be >= -1, got {var}")
            scale = float(scale)
            if not np.isfinite(scale):
                raise ValueError(f"term {j}: scale {scale!r} is not finite")
            ints[j] = table, var
            scales[j] = scale
            self._max_var = max(self._max_var, var)
        return ints, scales
