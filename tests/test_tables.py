"""Tests for sitl.physics.aero.tables: packed 1-D to 4-D tables, LINEAR and SMOOTH, extrapolation,
build-up."""

import itertools

import numpy as np
import pytest

from sitl.physics.aero import tables as T
from sitl.physics.aero.tables import (
    CLAMP,
    LINEAR,
    LINEAR_EXTRAPOLATE,
    META_AXIS0,
    META_EXTRAP,
    META_METHOD,
    META_NBLOCK,
    META_NDIM,
    META_SIZE,
    META_VAL_OFF,
    META_WIDTH,
    SMOOTH,
    TableSet,
    buildup,
    buildup_range,
    lookup,
    meta_axis_col,
)

# Seed paper Table 1: C_X versus alpha [deg].
SEED_ALPHA_DEG = np.array([-10.0, -8.0, -6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0, 10.0])
SEED_CX = np.array(
    [-0.0134, -0.0108, -0.0094, -0.0082, -0.0072, -0.0052, -0.0053, -0.0055, -0.0116, -0.0175,
     -0.0230]
)  # fmt: skip
SHAPES = {1: (7,), 2: (4, 5), 3: (3, 4, 5), 4: (3, 4, 3, 4)}
METHODS = ["linear", "smooth"]


def py(fn):
    """Interpreted version of a kernel (the function itself when JIT is disabled)."""
    return getattr(fn, "py_func", fn)


def random_breakpoints(rng, n):
    """Strictly increasing, unevenly spaced breakpoints."""
    return np.cumsum(rng.uniform(0.2, 2.0, n)) - 3.0


def random_table(rng, ndim, var_ids=None):
    var_ids = list(range(ndim)) if var_ids is None else var_ids
    bps = [random_breakpoints(rng, n) for n in SHAPES[ndim]]
    values = rng.normal(size=SHAPES[ndim])
    return [(v, bp) for v, bp in zip(var_ids, bps, strict=True)], values


def single(axes, values, method="linear", extrapolation="clamp"):
    """A one-table set and a scalar function f(*coords) -> (value, out) over its variables."""
    ts = TableSet()
    i = ts.add(axes, values, method=method, extrapolation=extrapolation)
    meta, bp, val = ts.arrays()
    x = np.zeros(ts.n_vars)
    ids = [v for v, _ in axes]

    def f(*coords):
        x[ids] = coords
        return lookup(meta, bp, val, i, x)

    return f


def one_sided_slopes(f, x0, e):
    """Second-order one-sided derivatives of a scalar function from the left and the right."""
    left = (3.0 * f(x0) - 4.0 * f(x0 - e) + f(x0 - 2.0 * e)) / (2.0 * e)
    right = (-3.0 * f(x0) + 4.0 * f(x0 + e) - f(x0 + 2.0 * e)) / (2.0 * e)
    return left, right


def multilinear_reference(bps, values, point):
    """Plain multilinear interpolation: sum over the 2^N corners of the enclosing cell."""
    ks, ts = [], []
    for bp, xv in zip(bps, point, strict=True):
        k = min(max(int(np.searchsorted(bp, xv, side="right")) - 1, 0), len(bp) - 2)
        ks.append(k)
        ts.append((xv - bp[k]) / (bp[k + 1] - bp[k]))
    total = 0.0
    for corner in itertools.product((0, 1), repeat=len(bps)):
        w = 1.0
        for c, t in zip(corner, ts, strict=True):
            w *= t if c else 1.0 - t
        total += w * values[tuple(k + c for k, c in zip(ks, corner, strict=True))]
    return total


# ------------------------------------------------------------------ exactness and LINEAR


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("ndim", [1, 2, 3, 4])
def test_exact_at_every_breakpoint(ndim, method):
    rng = np.random.default_rng(10 + ndim)
    axes, values = random_table(rng, ndim, var_ids=[3 * a + 1 for a in range(ndim)])
    f = single(axes, values, method)
    for idx in itertools.product(*(range(len(bp)) for _, bp in axes)):
        point = [bp[i] for (_, bp), i in zip(axes, idx, strict=True)]
        value, out = f(*point)
        assert value == values[idx], (idx, value, values[idx])
        assert not out


def test_linear_midpoints_are_means_1d():
    rng = np.random.default_rng(2)
    bp = random_breakpoints(rng, 9)
    y = rng.normal(size=9)
    f = single([(0, bp)], y)
    for k in range(8):
        value, out = f(0.5 * (bp[k] + bp[k + 1]))
        assert value == pytest.approx(0.5 * (y[k] + y[k + 1]), rel=1e-15, abs=1e-15)
        assert not out
        # and linear in between: the quarter point
        value, _ = f(0.75 * bp[k] + 0.25 * bp[k + 1])
        assert value == pytest.approx(0.75 * y[k] + 0.25 * y[k + 1], rel=1e-14, abs=1e-15)


@pytest.mark.parametrize("ndim", [2, 3, 4])
def test_linear_matches_brute_force_multilinear(ndim):
    rng = np.random.default_rng(20 + ndim)
    axes, values = random_table(rng, ndim)
    bps = [bp for _, bp in axes]
    f = single(axes, values)
    for _ in range(300):
        point = [rng.uniform(bp[0], bp[-1]) for bp in bps]
        value, out = f(*point)
        assert value == pytest.approx(multilinear_reference(bps, values, point), abs=1e-13)
        assert not out


@pytest.mark.parametrize("ndim", [2, 3, 4])
def test_linear_extrapolate_matches_multilinear_formula_outside(ndim):
    rng = np.random.default_rng(30 + ndim)
    axes, values = random_table(rng, ndim)
    bps = [bp for _, bp in axes]
    f = single(axes, values, "linear", "linear")
    for _ in range(100):
        point = [rng.uniform(bp[0] - 2.0, bp[-1] + 2.0) for bp in bps]
        value, out = f(*point)
        assert value == pytest.approx(multilinear_reference(bps, values, point), abs=1e-12)
        inside = all(bp[0] <= xv <= bp[-1] for bp, xv in zip(bps, point, strict=True))
        assert out == (not inside)


# ------------------------------------------------------------------ SMOOTH


def test_smooth_is_c1_at_every_breakpoint_1d():
    rng = np.random.default_rng(4)
    bp = random_breakpoints(rng, 12)
    y = rng.normal(size=12)
    y[5] = y[6] = y[7]  # a flat run and local extrema as well
    f = single([(0, bp)], y, "smooth")
    g = single([(0, bp)], y, "linear")
    slope_scale = np.max(np.abs(np.diff(y) / np.diff(bp)))
    e = 1e-4 * np.min(np.diff(bp))
    worst_linear = 0.0
    for xb in bp[1:-1]:
        left, right = one_sided_slopes(lambda s: f(s)[0], xb, e)
        assert abs(left - right) <= 1e-6 * slope_scale, (xb, left, right)
        left, right = one_sided_slopes(lambda s: g(s)[0], xb, e)
        worst_linear = max(worst_linear, abs(left - right))
    assert worst_linear > 1e-2 * slope_scale  # the same check catches a kink


@pytest.mark.parametrize("ndim", [2, 3])
def test_smooth_is_c1_across_grid_lines_nd(ndim):
    rng = np.random.default_rng(40 + ndim)
    axes, values = random_table(rng, ndim)
    bps = [bp for _, bp in axes]
    f = single(axes, values, "smooth")
    slope_scale = max(
        np.max(np.abs(np.diff(values, axis=a) / np.diff(bp).reshape(
            [-1 if b == a else 1 for b in range(ndim)])))
        for a, bp in enumerate(bps)
    )  # fmt: skip
    e = 1e-4 * min(np.min(np.diff(bp)) for bp in bps)
    for axis, bp in enumerate(bps):
        for xb in bp[1:-1]:
            for _ in range(5):
                point = [rng.uniform(b[0], b[-1]) for b in bps]

                def along(s, axis=axis, point=point):
                    p = list(point)
                    p[axis] = s
                    return f(*p)[0]

                left, right = one_sided_slopes(along, xb, e)
                assert abs(left - right) <= 1e-6 * slope_scale, (axis, xb, left, right)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_smooth_is_monotone_on_monotone_data_1d(sign):
    bp = np.array([0.0, 0.5, 1.0, 3.0, 3.2, 4.0, 7.0, 7.5, 10.0])
    y = sign * np.array([0.0, 0.01, 1.0, 1.0, 5.0, 5.1, 5.2, 9.0, 9.0])
    f = single([(0, bp)], y, "smooth")
    xs = np.linspace(bp[0], bp[-1], 5001)
    vs = np.array([f(s)[0] for s in xs])
    assert np.all(sign * np.diff(vs) >= -1e-14)
    # no overshoot within any segment: stays between its end values (flat runs stay flat)
    for k in range(len(bp) - 1):
        seg = vs[(xs >= bp[k]) & (xs <= bp[k + 1])]
        lo, hi = sorted((y[k], y[k + 1]))
        assert np.all(seg >= lo - 1e-14) and np.all(seg <= hi + 1e-14)


def test_smooth_monotone_check_can_fail_for_a_plain_cubic():
    """The monotonicity check above distinguishes PCHIP from an unlimited cubic Hermite."""
    bp = np.array([0.0, 1.0, 2.0, 3.0])
    y = np.array([0.0, 0.0, 1.0, 1.0])
    # Catmull-Rom style derivatives (central differences) overshoot on this data ...
    d = np.gradient(y, bp)
    t = np.linspace(0.0, 1.0, 101)
    seg = (2 * t**3 - 3 * t**2 + 1) * y[0] + (t**3 - 2 * t**2 + t) * d[0] + (
        -2 * t**3 + 3 * t**2) * y[1] + (t**3 - t**2) * d[1]  # fmt: skip
    assert np.min(seg) < -1e-3
    # ... while SMOOTH stays flat on the flat segment.
    f = single([(0, bp)], y, "smooth")
    assert all(f(s)[0] == 0.0 for s in t)


@pytest.mark.parametrize("extrapolation", ["clamp", "linear"])
def test_smooth_reproduces_linear_data_exactly_1d(extrapolation):
    bp = np.array([-4.0, -3.5, -1.0, 0.0, 0.3, 2.0, 5.0])
    y = 3.0 * bp - 2.0
    f = single([(0, bp)], y, "smooth", extrapolation)
    for s in np.linspace(bp[0], bp[-1], 997):
        assert f(s)[0] == pytest.approx(3.0 * s - 2.0, abs=1e-13)
    if extrapolation == "linear":
        for s in (-10.0, -4.5, 5.5, 12.0):
            assert f(s)[0] == pytest.approx(3.0 * s - 2.0, abs=1e-12)


def test_smooth_reproduces_linear_data_exactly_3d():
    rng = np.random.default_rng(5)
    axes, _ = random_table(rng, 3)
    bps = [bp for _, bp in axes]
    coef = np.array([0.7, -1.3, 2.1])
    grid = np.meshgrid(*bps, indexing="ij")
    values = 0.25 + sum(c * g for c, g in zip(coef, grid, strict=True))
    f = single(axes, values, "smooth")
    for _ in range(200):
        point = np.array([rng.uniform(bp[0], bp[-1]) for bp in bps])
        assert f(*point)[0] == pytest.approx(0.25 + coef @ point, abs=1e-12)


@pytest.mark.parametrize("ndim", [2, 3, 4])
def test_smooth_reproduces_multilinear_data_exactly(ndim):
    """Needs every mixed-derivative block right (x0 x1 ... has all of them non-zero)."""
    rng = np.random.default_rng(50 + ndim)
    axes, _ = random_table(rng, ndim)
    bps = [bp for _, bp in axes]
    grid = np.meshgrid(*bps, indexing="ij")
    values = 0.5 + np.prod(grid, axis=0) - 0.3 * grid[-1] * grid[0]
    f = single(axes, values, "smooth", "linear")
    for _ in range(200):
        point = np.array([rng.uniform(bp[0] - 1.0, bp[-1] + 1.0) for bp in bps])
        expected = 0.5 + np.prod(point) - 0.3 * point[-1] * point[0]
        assert f(*point)[0] == pytest.approx(expected, abs=1e-11)


def test_smooth_stays_within_each_segment_on_any_data_1d():
    """PCHIP is monotone segment by segment, also next to extrema and at the ends."""
    rng = np.random.default_rng(12)
    cases = [(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.0, 1.0, -9.0, -8.0]))]
    for _ in range(20):
        bp = random_breakpoints(rng, 8)
        cases.append((bp, rng.normal(size=8) * rng.uniform(0.1, 10.0, 8)))
    for bp, y in cases:
        f = single([(0, bp)], y, "smooth")
        for k in range(len(bp) - 1):
            seg = [f(s)[0] for s in np.linspace(bp[k], bp[k + 1], 201)]
            lo, hi = sorted((y[k], y[k + 1]))
            tol = 1e-14 * max(1.0, np.max(np.abs(y)))
            assert lo - tol <= min(seg) and max(seg) <= hi + tol, (k, y)


def test_smooth_differs_from_linear_between_breakpoints():
    f = single([(0, SEED_ALPHA_DEG)], SEED_CX, "smooth")
    assert abs(f(7.0)[0] - (-0.01455)) > 1e-6


# ------------------------------------------------------------------ extrapolation


@pytest.mark.parametrize("method", METHODS)
def test_clamp_holds_edge_value_and_flags(method):
    rng = np.random.default_rng(6)
    axes, values = random_table(rng, 2)
    (_, b0), (_, b1) = axes
    f = single(axes, values, method, "clamp")
    y = b1[2]
    assert f(b0[0] - 5.0, y) == (f(b0[0], y)[0], True)
    assert f(b0[-1] + 0.1, y) == (f(b0[-1], y)[0], True)
    assert f(b0[-1] + 0.1, b1[-1] + 3.0) == (values[-1, -1], True)
    assert f(b0[0] - 1e-9, b1[0] - 1.0) == (values[0, 0], True)
    assert f(b0[0], b1[-1]) == (values[0, -1], False)  # the edges themselves are in range
    assert not f(0.5 * (b0[0] + b0[1]), b1[1])[1]


def test_default_policy_is_clamp_and_method_is_linear():
    ts = TableSet()
    ts.add([(0, [0.0, 1.0])], [0.0, 2.0])
    meta, _, _ = ts.arrays()
    assert meta[0, META_EXTRAP] == CLAMP and meta[0, META_METHOD] == LINEAR


@pytest.mark.parametrize("method", METHODS)
def test_linear_extrapolate_extends_end_slope_1d(method):
    bp = SEED_ALPHA_DEG
    y = SEED_CX
    f = single([(0, bp)], y, method, "linear")
    g = single([(0, bp)], y, method, "clamp")
    for xe, sign in ((bp[0], -1.0), (bp[-1], 1.0)):
        # end slope: the end segment's for LINEAR, the end tangent for SMOOTH
        if method == "linear":
            k = 0 if sign < 0 else -2
            slope = (y[k + 1] - y[k]) / (bp[k + 1] - bp[k])
        else:
            left, right = one_sided_slopes(lambda s: g(s)[0], xe, 1e-4)
            slope = right if sign < 0 else left  # from inside the range
        for d in (0.5, 3.0, 20.0):
            value, out = f(xe + sign * d)
            assert out
            assert value == pytest.approx(f(xe)[0] + slope * sign * d, rel=1e-9, abs=1e-13)
            assert value != g(xe + sign * d)[0]


def test_nan_input_is_flagged_and_propagates():
    f = single([(0, SEED_ALPHA_DEG)], SEED_CX, "smooth")
    value, out = f(np.nan)
    assert out and np.isnan(value)


# ------------------------------------------------------------------ the seed's Table 1


@pytest.mark.parametrize("method", METHODS)
def test_seed_table1_exact_at_points(method):
    f = single([(0, SEED_ALPHA_DEG)], SEED_CX, method)
    for a, cx in zip(SEED_ALPHA_DEG, SEED_CX, strict=True):
        assert f(a) == (cx, False)


def test_seed_table1_linear_values_between_points():
    f = single([(0, SEED_ALPHA_DEG)], SEED_CX, "linear")
    assert f(1.0)[0] == pytest.approx(-0.00525, abs=1e-15)
    assert f(7.0)[0] == pytest.approx(-0.01455, abs=1e-15)


def test_seed_table1_linear_has_kinks_smooth_does_not():
    lin = single([(0, SEED_ALPHA_DEG)], SEED_CX, "linear")
    smo = single([(0, SEED_ALPHA_DEG)], SEED_CX, "smooth")
    e = 1e-3
    left, right = one_sided_slopes(lambda s: lin(s)[0], 6.0, e)
    assert left == pytest.approx((-0.0116 + 0.0055) / 2.0, rel=1e-9)
    assert right == pytest.approx((-0.0175 + 0.0116) / 2.0, rel=1e-9)
    assert abs(left - right) > 5e-5  # -0.00305 vs -0.00295 per degree
    slope_scale = np.max(np.abs(np.diff(SEED_CX) / np.diff(SEED_ALPHA_DEG)))
    for a in SEED_ALPHA_DEG[1:-1]:
        left, right = one_sided_slopes(lambda s: smo(s)[0], a, e)
        assert abs(left - right) <= 1e-6 * slope_scale, (a, left, right)


# ------------------------------------------------------------------ build-up (eq. 64)

ALPHA, BETA, DELTA_F, PBAR = 0, 1, 2, 3


def seed_buildup():
    ts = TableSet()
    beta = [-5.0, 0.0, 5.0]
    alpha = [0.0, 10.0]
    t0 = ts.add([(BETA, beta), (ALPHA, alpha)], [[-0.02, -0.03], [0.0, 0.0], [0.02, 0.04]])
    t1 = ts.add([(BETA, beta), (ALPHA, alpha)], [[0.001, 0.003], [0.0, 0.0], [-0.001, -0.002]])
    t2 = ts.add([(ALPHA, alpha)], [-0.1, -0.2], method="smooth")
    terms_int, terms_scale = ts.pack_terms([(t0, -1, 1.0), (t1, DELTA_F, 1.0 / 20.0), (t2, PBAR)])
    return ts, terms_int, terms_scale


def test_buildup_equals_hand_computation():
    ts, terms_int, terms_scale = seed_buildup()
    meta, bp, val = ts.arrays()
    assert terms_int.tolist() == [[0, -1], [1, DELTA_F], [2, PBAR]]
    assert terms_scale.tolist() == [1.0, 0.05, 1.0]
    x = np.zeros(ts.n_vars)
    x[[ALPHA, BETA, DELTA_F, PBAR]] = 5.0, 2.5, 10.0, 0.3
    # beta = 2.5 is midway between 0 and 5, alpha = 5 midway between 0 and 10:
    t0 = (0.0 + 0.0 + 0.02 + 0.04) / 4.0  # 0.015
    t1 = (0.0 + 0.0 - 0.001 - 0.002) / 4.0  # -0.00075
    t2 = -0.15  # two breakpoints: SMOOTH is the straight line
    expected = t0 + t1 * (10.0 / 20.0) + t2 * 0.3  # 0.015 - 0.000375 - 0.045
    value, out = buildup(terms_int, terms_scale, meta, bp, val, x)
    assert value == pytest.approx(expected, abs=1e-15)
    assert value == pytest.approx(-0.030375, abs=1e-15)
    assert not out
    # a row range of the same terms: the first two only
    value, out = buildup_range(terms_int, terms_scale, 0, 2, meta, bp, val, x)
    assert value == pytest.approx(t0 + t1 * 0.5, abs=1e-15) and not out
    # any table out of range raises the flag (beta = 7 clamps to 5: T0 0.03, T1 -0.0015)
    x[BETA] = 7.0
    value, out = buildup(terms_int, terms_scale, meta, bp, val, x)
    assert out
    assert value == pytest.approx(0.03 - 0.0015 * 0.5 - 0.15 * 0.3, abs=1e-15)


def test_pack_terms_errors():
    ts, _, _ = seed_buildup()
    with pytest.raises(ValueError, match="no table 3"):
        ts.pack_terms([(3, -1, 1.0)])
    with pytest.raises(ValueError, match="factor variable"):
        ts.pack_terms([(0, -2, 1.0)])
    with pytest.raises(ValueError, match="not finite"):
        ts.pack_terms([(0, 1, np.inf)])


# ------------------------------------------------------------------ builder


def test_packed_layout():
    rng = np.random.default_rng(7)
    ts = TableSet()
    axes_a, vals_a = random_table(rng, 1, var_ids=[5])
    axes_b, vals_b = random_table(rng, 3, var_ids=[2, 0, 9])
    assert ts.add(axes_a, vals_a) == 0
    assert ts.add(axes_b, vals_b, method="smooth", extrapolation="linear") == 1
    assert len(ts) == 2 and ts.n_vars == 10
    meta, bp, val = ts.arrays()
    assert meta.dtype == np.int64 and meta.shape == (2, META_WIDTH) == (2, 22)
    assert bp.dtype == val.dtype == np.float64
    assert meta[1, META_NDIM] == 3 and meta[1, META_METHOD] == SMOOTH
    assert meta[1, META_EXTRAP] == LINEAR_EXTRAPOLATE
    assert meta[1, META_NBLOCK] == 8 and meta[0, META_NBLOCK] == 1
    for row, (axes, vals) in enumerate([(axes_a, vals_a), (axes_b, vals_b)]):
        off, size = meta[row, META_VAL_OFF], meta[row, META_SIZE]
        assert size == vals.size
        np.testing.assert_array_equal(val[off : off + size], vals.ravel())
        for a, (var, b) in enumerate(axes):
            assert meta[row, meta_axis_col(a, T.AXIS_VAR)] == var
            o, n = meta[row, meta_axis_col(a, T.AXIS_BP_OFF)], meta[row, meta_axis_col(a, 2)]
            np.testing.assert_array_equal(bp[o : o + n], b)
            assert meta[row, meta_axis_col(a, T.AXIS_STRIDE)] == vals.strides[a] // 8
        for a in range(len(axes), T.MAX_DIM):
            assert meta[row, meta_axis_col(a, T.AXIS_VAR)] == -1
    assert meta_axis_col(0, 0) == META_AXIS0
    assert val.size == vals_a.size + 8 * vals_b.size
    empty = TableSet().arrays()
    assert empty[0].shape == (0, META_WIDTH) and empty[1].size == empty[2].size == 0


def test_error_non_increasing_breakpoints():
    ts = TableSet()
    with pytest.raises(ValueError, match=r"axis 1 \(variable 7\).*strictly increasing") as exc:
        ts.add([(0, [0.0, 1.0]), (7, [0.0, 1.0, 1.0, 2.0])], np.zeros((2, 4)))
    assert "[2] = 1.0" in str(exc.value) and "[1] = 1.0" in str(exc.value)
    with pytest.raises(ValueError, match=r"breakpoint \[1\] = -1.0 is not greater"):
        ts.add([(0, [0.0, -1.0])], [0.0, 0.0])
    with pytest.raises(ValueError, match=r"axis 0 \(variable 0\): breakpoint \[1\] = inf"):
        ts.add([(0, [0.0, np.inf])], [0.0, 0.0])
    with pytest.raises(ValueError, match="at least 2 breakpoints"):
        ts.add([(0, [0.0])], [0.0])
    assert len(ts) == 0


def test_error_nan_value():
    ts = TableSet()
    values = np.zeros((2, 3))
    values[1, 2] = np.nan
    with pytest.raises(ValueError, match=r"value at index \[1, 2\] is nan, not finite"):
        ts.add([(0, [0.0, 1.0]), (1, [0.0, 1.0, 2.0])], values)
    assert len(ts) == 0


def test_error_wrong_shape():
    ts = TableSet()
    with pytest.raises(ValueError, match=r"shape \(3, 2\) but the breakpoints need shape \(2, 3\)"):
        ts.add([(0, [0.0, 1.0]), (1, [0.0, 1.0, 2.0])], np.zeros((3, 2)))
    with pytest.raises(ValueError, match="shape"):
        ts.add([(0, [0.0, 1.0, 2.0])], np.zeros((3, 1)))


def test_error_five_dimensions():
    ts = TableSet()
    axes = [(i, [0.0, 1.0]) for i in range(5)]
    with pytest.raises(ValueError, match="1 to 4 dimensions, got 5"):
        ts.add(axes, np.zeros((2,) * 5))
    with pytest.raises(ValueError, match="1 to 4 dimensions, got 0"):
        ts.add([], np.zeros(()))
    assert ts.add(axes[:4], np.zeros((2,) * 4)) == 0


def test_error_options_and_variables():
    ts = TableSet()
    with pytest.raises(ValueError, match="interpolation method 'cubic'"):
        ts.add([(0, [0.0, 1.0])], [0.0, 1.0], method="cubic")
    with pytest.raises(ValueError, match="extrapolation policy 'zero'"):
        ts.add([(0, [0.0, 1.0])], [0.0, 1.0], extrapolation="zero")
    with pytest.raises(ValueError, match="variable 0 already used by axis 0"):
        ts.add([(0, [0.0, 1.0]), (0, [0.0, 1.0])], np.zeros((2, 2)))
    with pytest.raises(ValueError, match="variable id must be >= 0"):
        ts.add([(-1, [0.0, 1.0])], [0.0, 1.0])
    with pytest.raises(ValueError, match="variable id must be an integer"):
        ts.add([(1.5, [0.0, 1.0])], [0.0, 1.0])
    assert len(ts) == 0


# ------------------------------------------------------------------ compiled vs interpreted


def test_compiled_equals_interpreted():
    rng = np.random.default_rng(8)
    ts = TableSet()
    n_vars = 6
    for ndim in (1, 2, 3, 4):
        for method in METHODS:
            for extrapolation in ("clamp", "linear"):
                ids = list(rng.choice(n_vars, size=ndim, replace=False))
                axes, values = random_table(rng, ndim, var_ids=ids)
                ts.add(axes, values, method=method, extrapolation=extrapolation)
    meta, bp, val = ts.arrays()
    terms_int, terms_scale = ts.pack_terms([(i, i % 7 - 1, 0.5 + i) for i in range(len(ts))])
    for _ in range(200):
        x = rng.uniform(-5.0, 12.0, n_vars)
        for i in range(len(ts)):
            vc, oc = lookup(meta, bp, val, i, x)
            vp, op = py(lookup)(meta, bp, val, i, x)
            assert oc == op
            assert abs(vc - vp) <= 1e-14 * max(1.0, abs(vp)), (i, vc, vp)
        bc, boc = buildup(terms_int, terms_scale, meta, bp, val, x)
        bpy, bop = py(buildup)(terms_int, terms_scale, meta, bp, val, x)
        assert boc == bop and abs(bc - bpy) <= 1e-14 * max(1.0, abs(bpy))


@pytest.mark.parametrize("ndim", [1, 2])
@pytest.mark.parametrize("extrapolation", ["clamp", "linear"])
def test_linear_fast_path_gives_the_general_sums_bits(ndim, extrapolation):
    """The written-out LINEAR 1-D/2-D lookup gives lookup_general's value bit for bit
    (and its range flag): inside, on every breakpoint, outside and for NaN."""
    rng = np.random.default_rng(ndim * 3 + len(extrapolation))
    ts = TableSet()
    axes, values = random_table(rng, ndim, var_ids=[2, 0][:ndim])
    i = ts.add(axes, values, method="linear", extrapolation=extrapolation)
    meta, bp, val = ts.arrays()
    grids = [
        np.concatenate([b, rng.uniform(b[0] - 2.0, b[-1] + 2.0, 40), [np.nan]]) for _, b in axes
    ]
    x = np.zeros(ts.n_vars)
    n_checked = 0
    for coords in itertools.product(*grids):
        x[[v for v, _ in axes]] = coords
        got, got_out = lookup(meta, bp, val, i, x)
        ref, ref_out = T.lookup_general(meta, bp, val, i, x)
        assert got_out == ref_out, coords
        assert (np.isnan(got) and np.isnan(ref)) or got == ref, (coords, got, ref)
        n_checked += 1
    assert n_checked == np.prod([len(g) for g in grids])


def test_interpreted_without_jit_matches(tmp_path):
    """The whole module run with NUMBA_DISABLE_JIT=1 (helpers interpreted too) agrees."""
    script = """
import numpy as np
from sitl.physics.aero.tables import TableSet, lookup
rng = np.random.default_rng(9)
ts = TableSet()
for ndim in (1, 2, 3, 4):
    for method in ("linear", "smooth"):
        for extrapolation in ("clamp", "linear"):
            axes = [(a, np.cumsum(rng.uniform(0.2, 2.0, 3 + a)) - 3.0) for a in range(ndim)]
            values = rng.normal(size=tuple(len(bp) for _, bp in axes))
            ts.add(axes, values, method=method, extrapolation=extrapolation)
meta, bp, val = ts.arrays()
xs = rng.uniform(-5.0, 12.0, (50, 4))
out = np.array([[lookup(meta, bp, val, i, x)[0] for i in range(len(ts))] for x in xs])
np.save(__import__("sys").argv[1], out)
"""
    import os
    import subprocess
    import sys

    results = {}
    for flag in ("0", "1"):
        path = tmp_path / f"jit{flag}.npy"
        env = dict(os.environ, NUMBA_DISABLE_JIT=flag)
        subprocess.run([sys.executable, "-c", script, str(path)], env=env, check=True)
        results[flag] = np.load(path)
    np.testing.assert_allclose(results["0"], results["1"], rtol=1e-14, atol=1e-14)
    assert np.all(np.isfinite(results["0"]))


# ------------------------------------------------------------------ packed 1-D, 2-D tables
def _packed_and_tableset(nx, ny, seed):
    """The same random table in both layouts: (tab, off) packed, (meta, bp, val) TableSet."""
    rng = np.random.default_rng(seed)
    xs = np.cumsum(rng.uniform(0.1, 1.0, nx)) - 2.0
    ys = np.cumsum(rng.uniform(0.1, 1.0, ny)) - 1.0
    values = rng.normal(size=(nx, ny))  # values[i, j] = v(xs[i], ys[j])
    pt = T.PackedTables()
    pt.add1([0.0, 1.0], [5.0, 6.0])  # something before, so offsets are not 0
    if ny == 1:
        off = pt.add1(xs, values[:, 0])
        ts_axes = [(0, xs)]
        ts_values = values[:, 0]
    else:
        off = pt.add2(xs, ys, values.T)
        ts_axes = [(0, xs), (1, ys)]
        ts_values = values
    ts = TableSet()
    ts.add(ts_axes, ts_values)
    return pt.array(), int(off), ts.arrays(), xs, ys


@pytest.mark.parametrize(("nx", "ny"), [(5, 1), (6, 4), (2, 2)])
def test_packed_tables_give_lookups_bits(nx, ny):
    """A packed table and the same data in a LINEAR, CLAMP TableSet table give the same
    value, bit for bit, inside, on the breakpoints, outside (clamped) and for NaN."""
    tab, off, (meta, bp, val), xs, ys = _packed_and_tableset(nx, ny, seed=nx * 10 + ny)
    rng = np.random.default_rng(7)
    px = np.concatenate([xs, rng.uniform(xs[0] - 1.0, xs[-1] + 1.0, 200), [np.nan]])
    py_ = np.concatenate([ys, rng.uniform(ys[0] - 1.0, ys[-1] + 1.0, 200 + len(xs) - len(ys))])
    py_ = np.concatenate([py_, [0.0]])
    for x, y in zip(px, py_, strict=True):
        ref = lookup(meta, bp, val, 0, np.array([x, y]))[0]
        got = T.packed1(tab, off, x) if ny == 1 else T.packed2(tab, off, x, y)
        if np.isnan(ref):
            assert np.isnan(got)
        else:
            assert got == ref, (x, y, got, ref)


def test_packed_2d_with_one_y_is_linear_in_x_and_ignores_y():
    pt = T.PackedTables()
    off = int(pt.add2([0.0, 2.0], [0.4], [[1.0, 3.0]]))
    tab = pt.array()
    assert T.packed2(tab, off, 0.5, -9.0) == 1.5
    assert T.packed2(tab, off, 5.0, 9.0) == 3.0  # clamped
