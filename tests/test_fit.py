"""Aerodynamic model identification (sitl/tools/fit.py) and flight-test manoeuvres
(sitl/tools/manoeuvre.py).

- synthetic data from a known polynomial plus white noise, through the CSV path: the
  selected terms are the true ones and the coefficients within 3 standard errors;
- JSBSim c172p flights with 3-2-1-1 inputs (generated here, in-process, with JSBSim's
  own trim): the fit predicts a held-out flight's C_Z and C_m with R^2 > 0.95, and the
  C172 built from it trims within 0.05 deg of JSBSim's alpha at 100 KCAS, 4000 ft;
- the fitted vehicle file loads and flies (`sitl run --manoeuvre`), and a fit of our
  own log (`sitl fit`) recovers c172.toml's pitch derivatives;
- the multipoint strip form (seed eq. 61-62) fitted to c172_multipoint's own flight;
- bad input: missing columns and units, too few samples, non-finite and collinear data.

``pytest -s tests/test_fit.py`` prints the figures.
"""

import csv
import json
import math

import numpy as np
import pytest
from conftest import jsbsim_trim

from sitl import cli
from sitl.physics import environment
from sitl.runtime import trim, vehicle_file
from sitl.tools import fit, manoeuvre

FT_M = 0.3048
ALT_FT = 4000.0
TRAIN = ("3211-elevator", "3211-aileron", "3211-rudder")
HELD_OUT = (
    "doublet-elevator,amplitude=0.15,pulse_s=0.6",
    "3211-elevator,amplitude=0.07,pulse_s=0.4",
    "doublet-rudder",
)


# ------------------------------------------------------------------- manoeuvres
def test_3211_and_doublet_shapes():
    m = manoeuvre.parse("3211-elevator,amplitude=0.1,pulse_s=0.5,start_s=1")
    t = np.arange(0.0, 6.0, 0.01) + 0.005
    v = np.array([m.value(x) for x in t])
    assert m.duration_s == pytest.approx(3.5)
    # +A 1.5 s, -A 1.0 s, +A 0.5 s, -A 0.5 s, then zero.
    assert np.all(v[t < 1.0] == 0.0)
    for lo, hi, want in ((1.0, 2.5, 0.1), (2.5, 3.5, -0.1), (3.5, 4.0, 0.1), (4.0, 4.5, -0.1)):
        assert np.all(v[(t > lo) & (t < hi)] == want), (lo, hi)
    assert np.all(v[t > 4.5] == 0.0)
    d = manoeuvre.parse("doublet-rudder")
    assert (d.amplitude, d.pulse_s, d.start_s) == (0.2, 0.5, manoeuvre.START_S)
    assert d.value(2.2) == 0.2 and d.value(2.7) == -0.2 and d.value(3.1) == 0.0
    chained = manoeuvre.schedule(["3211-elevator", "doublet-aileron"])
    assert chained[1].start_s == pytest.approx(chained[0].end_s + manoeuvre.GAP_S)


@pytest.mark.parametrize(
    "spec, words",
    [
        ("3211-flaps", "AXIS"),
        ("4321-elevator", "KIND"),
        ("3211-elevator,amplitude=2", "amplitude"),
        ("3211-elevator,pulse_s=0", "pulse_s"),
        ("3211-elevator,width=1", "width"),
    ],
)
def test_manoeuvre_errors_name_the_part(spec, words):
    with pytest.raises(ValueError, match=words):
        manoeuvre.parse(spec)


# -------------------------------------------------------------- synthetic data
TRUE_CZ = {(): -0.25, ("alpha",): -5.2, ("q",): -4.0, ("elevator",): -0.43}
TRUE_CZ[("alpha", "alpha")] = -3.0
TRUE_CM = {(): 0.05, ("alpha",): -1.8, ("q",): -12.4, ("alpha_dot",): -7.3}
TRUE_CM[("elevator",)] = -1.1


def _signal(rng, t, scale, bias=0.0):
    """A smooth random multisine (5 components, 0.1 .. 1.5 Hz)."""
    f = rng.uniform(0.1, 1.5, 5)
    ph = rng.uniform(0.0, 2.0 * math.pi, 5)
    x = np.sum(np.sin(2.0 * math.pi * f[:, None] * t[None, :] + ph[:, None]), axis=0)
    return bias + scale * x / np.std(x)


def _write_synthetic(path, noise_cz=0.003, noise_cm=0.0008, n=3000, seed=7, dup=False):
    """A CSV in the fit format whose C_Z and C_m are the TRUE_* polynomials plus white
    noise, on c172.toml's mass and geometry (no propulsion)."""
    fr = fit.airframe("c172")
    mass, cg, inertia = fr.mass_properties()
    rng = np.random.default_rng(seed)
    t = np.arange(n) * 0.02
    V = _signal(rng, t, 3.0, 55.0)
    rho = 1.09
    qbar = 0.5 * rho * V * V
    alpha = _signal(rng, t, 0.03, 0.04)
    q = _signal(rng, t, 0.08)
    adot = _signal(rng, t, 0.1)
    de = _signal(rng, t, 0.03)
    var = {
        "alpha": alpha,
        "q": q * 0.5 * fr.c_m / V,
        "alpha_dot": adot * 0.5 * fr.c_m / V,
        "elevator": de,
    }

    def poly(truth):
        return sum(c * fit.regressor(k, var) for k, c in truth.items())

    cz = poly(TRUE_CZ) + noise_cz * rng.standard_normal(n)
    cm = poly(TRUE_CM) + noise_cm * rng.standard_normal(n)
    cx = -0.03 + 0.2 * alpha
    force = np.column_stack([cx, np.zeros(n), cz]) * (qbar * fr.s_m2)[:, None]
    m_ref = np.column_stack([np.zeros(n), cm * qbar * fr.s_m2 * fr.c_m, np.zeros(n)])
    m_cg = m_ref + np.cross(fr.aero_ref_m - cg, force)
    ixx, iyy, izz, ixy, ixz, iyz = inertia
    J = np.array([[ixx, -ixy, -ixz], [-ixy, iyy, -iyz], [-ixz, -iyz, izz]])
    w = np.column_stack([np.zeros(n), q, np.zeros(n)])
    wd = np.linalg.solve(J, (m_cg - np.cross(w, w @ J.T)).T).T
    acc = force / mass
    cols = {
        "t_s": t,
        "airspeed_mps": V,
        "alpha_deg": np.degrees(alpha),
        "beta_deg": np.zeros(n),
        "p_radps": np.zeros(n),
        "q_radps": q,
        "r_radps": np.zeros(n),
        "pdot_radps2": wd[:, 0],
        "qdot_radps2": wd[:, 1],
        "rdot_radps2": wd[:, 2],
        "alpha_dot_radps": adot,
        "ax_b_mps2": acc[:, 0],
        "ay_b_mps2": acc[:, 1],
        "az_b_mps2": acc[:, 2],
        "rho_kgpm3": np.full(n, rho),
        "elevator_deg": np.degrees(de),
        "aileron_deg": np.degrees(de) if dup else _signal(rng, t, 2.0),
        "rudder_deg": _signal(rng, t, 2.0),
        "mass_kg": np.full(n, mass),
    }
    for c in ("prop_fx_b_n", "prop_fy_b_n", "prop_fz_b_n", "prop_l_b_nm", "prop_m_b_nm"):
        cols[c] = np.zeros(n)
    cols["prop_n_b_nm"] = np.zeros(n)
    _write_csv(path, cols)
    return cols


def _write_csv(path, cols, rows=None):
    names = list(cols)
    n = len(cols[names[0]]) if rows is None else rows
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(n):
            w.writerow([repr(float(cols[k][i])) for k in names])


def test_synthetic_polynomial_true_terms_within_3_se(tmp_path):
    path = tmp_path / "synthetic.csv"
    _write_synthetic(path)
    result = fit.fit_logs([path], "c172", outputs=("C_Z", "C_m"))
    print()
    print(fit.report_text(result))
    for out, truth in (("C_Z", TRUE_CZ), ("C_m", TRUE_CM)):
        fo = result.fits[out]
        assert set(fo.terms) == set(truth), (out, [fit.term_name(t) for t in fo.terms])
        for t, c, s in zip(fo.terms, fo.coef, fo.se, strict=True):
            assert abs(c - truth[t]) < 3.0 * s, (out, fit.term_name(t), c, truth[t], s)
        assert fo.condition < 100.0
        assert 0.9 < fo.r2 < 1.0


def test_report_plots_and_vehicle_file(tmp_path):
    from PIL import Image

    path = tmp_path / "synthetic.csv"
    _write_synthetic(path, n=800)
    out = tmp_path / "fitted.toml"
    rc = cli.main(
        [
            "fit",
            "--data",
            str(path),
            "--vehicle",
            "c172",
            "--outputs",
            "C_Z,C_m",
            "--report",
            str(tmp_path / "r.json"),
            "--plots",
            str(tmp_path / "plots"),
            "--out",
            str(out),
        ]
    )
    assert rc == 0
    rep = json.loads((tmp_path / "r.json").read_text())
    cz = rep["outputs"]["C_Z"]
    assert {"r2", "rms", "condition_number", "terms"} <= set(cz)
    # (800 samples: the PSE rule keeps the strong terms; the weak q and alpha^2 of
    # TRUE_CZ need the 3000 of the test above.)
    assert {"1", "alpha", "elevator"} <= {t["term"] for t in cz["terms"]}
    assert all(t["se"] > 0.0 for t in cz["terms"])
    for o in ("C_Z", "C_m"):
        img = Image.open(tmp_path / "plots" / f"fit_{o}.png")
        assert img.size == (900, 420)
        # Both curves drawn: grey measured and red fitted pixels.
        px = np.asarray(img.convert("RGB")).reshape(-1, 3).astype(int)
        for rgb in (fit.FITTED_RGB, fit.MEASURED_RGB):
            assert np.any(np.abs(px - rgb).max(axis=1) <= 2), rgb
    v = vehicle_file.load(out)
    assert v.name == "Cessna 172P (identified)"
    text = out.read_text()
    assert text.count("[[aerodynamics.terms]]") == sum(
        len(rep["outputs"][o]["terms"]) for o in rep["outputs"]
    )
    assert "[propulsion]" in text and "[[gear]]" in text


# --------------------------------------------------------------------- bad input
def test_missing_column_is_named(tmp_path):
    cols = _write_synthetic(tmp_path / "a.csv", n=200)
    del cols["az_b_mps2"]
    _write_csv(tmp_path / "b.csv", cols)
    with pytest.raises(fit.FitError, match=r"b\.csv: missing column.*az_b_mps2"):
        fit.load_samples([tmp_path / "b.csv"], "c172")


def test_column_without_unit_is_named(tmp_path):
    cols = _write_synthetic(tmp_path / "a.csv", n=200)
    cols["alpha"] = cols.pop("alpha_deg")
    _write_csv(tmp_path / "b.csv", cols)
    with pytest.raises(
        fit.FitError, match=r"column alpha has no known unit.*alpha_deg or alpha_rad"
    ):
        fit.load_samples([tmp_path / "b.csv"], "c172")


def test_no_propulsion_columns_with_an_engine_is_an_error(tmp_path):
    cols = _write_synthetic(tmp_path / "a.csv", n=200)
    for k in [k for k in cols if k.startswith("prop_")]:
        del cols[k]
    _write_csv(tmp_path / "b.csv", cols)
    with pytest.raises(fit.FitError, match=r"prop_fx_b_n.*or thrust_n.*engine"):
        fit.load_samples([tmp_path / "b.csv"], "c172")


def test_non_finite_value_is_named(tmp_path):
    cols = _write_synthetic(tmp_path / "a.csv", n=200)
    cols["q_radps"][17] = math.nan
    _write_csv(tmp_path / "b.csv", cols)
    with pytest.raises(fit.FitError, match=r"column q_radps = nan at row 19"):
        fit.load_samples([tmp_path / "b.csv"], "c172")


def test_too_few_samples(tmp_path):
    _write_synthetic(tmp_path / "a.csv", n=30)
    with pytest.raises(fit.FitError, match=r"30 usable samples for C_Z, need at least"):
        fit.fit_logs([tmp_path / "a.csv"], "c172", outputs=("C_Z",))


def test_a_flight_that_excites_nothing_is_refused_not_written(tmp_path):
    """Every row the same but the time: nothing to identify; the fit says so instead of
    writing a vehicle file of noise."""
    cols = _write_synthetic(tmp_path / "a.csv", n=400)
    flat = {k: (v if k == "t_s" else np.full_like(v, v[0])) for k, v in cols.items()}
    _write_csv(tmp_path / "flat.csv", flat)
    with pytest.raises(fit.FitError, match=r"C_Z is constant in the data"):
        fit.fit_logs([tmp_path / "flat.csv"], "c172", outputs=("C_Z",))


def test_a_repeated_timestamp_breaks_the_log_into_segments_and_fits(tmp_path):
    """A row's time repeated (a logger's glitch) splits the log there; the fit goes on
    (its coloured-residual covariance once failed on the short segment)."""
    cols = _write_synthetic(tmp_path / "a.csv", n=600)
    cols["t_s"][301] = cols["t_s"][300]
    _write_csv(tmp_path / "dup.csv", cols)
    r = fit.fit_logs([tmp_path / "dup.csv"], "c172", outputs=("C_Z",))
    assert r.fits["C_Z"].r2 > 0.9 and np.isfinite(r.fits["C_Z"].se_coloured).all()


def test_a_smoothing_window_longer_than_the_log_is_named(tmp_path):
    cols = _write_synthetic(tmp_path / "a.csv", n=400)
    del cols["pdot_radps2"], cols["qdot_radps2"], cols["rdot_radps2"]
    _write_csv(tmp_path / "b.csv", cols)
    with pytest.raises(fit.FitError, match=r"window 100 s \(--smooth-s\) is not shorter"):
        fit.load_samples([tmp_path / "b.csv"], "c172", smooth_s=100.0)
    with pytest.raises(SystemExit):
        cli.main(["fit", "--data", str(tmp_path / "b.csv"), "--vehicle", "c172", "--smooth-s=-1"])


def test_collinear_and_constant_regressors_warn_by_name(tmp_path):
    # aileron_deg is a copy of elevator_deg; flap_deg absent (0), beta always 0.
    _write_synthetic(tmp_path / "a.csv", n=600, dup=True)
    r = fit.fit_logs(
        [tmp_path / "a.csv"],
        "c172",
        outputs=("C_Z",),
        candidates={"C_Z": ["alpha", "q", "elevator", "aileron", "beta", "alpha^2"]},
    )
    warnings = r.fits["C_Z"].warnings
    collinear = [w for w in warnings if "is collinear with" in w]
    assert len(collinear) == 1 and "aileron" in collinear[0] and "elevator" in collinear[0]
    assert any("candidate beta is constant" in w for w in warnings)
    chosen = {fit.term_name(t) for t in r.fits["C_Z"].terms}
    assert len(chosen & {"aileron", "elevator"}) == 1


@pytest.fixture(scope="module")
def jsbsim_flights(tmp_path_factory):
    d = tmp_path_factory.mktemp("jsbsim")
    train = []
    for kcas in (80.0, 100.0, 120.0):
        p = d / f"c172p_{kcas:.0f}.csv"
        manoeuvre.jsbsim_flight(p, manoeuvre.schedule(TRAIN), kcas=kcas, alt_ft=ALT_FT)
        train.append(p)
    held = d / "c172p_95_held_out.csv"
    manoeuvre.jsbsim_flight(held, manoeuvre.schedule(HELD_OUT), kcas=95.0, alt_ft=ALT_FT)
    return train, held


@pytest.fixture(scope="module")
def jsbsim_fit(jsbsim_flights):
    train, held = jsbsim_flights
    result = fit.fit_logs(train, "c172")
    scores = result.scores(fit.load_samples([held], result.airframe))
    return result, scores


def test_jsbsim_held_out_r2_and_derivatives(jsbsim_fit):
    result, scores = jsbsim_fit
    print()
    print(fit.report_text(result, scores))
    assert scores["C_Z"][0] > 0.95, scores["C_Z"]
    assert scores["C_m"][0] > 0.95, scores["C_m"]
    # JSBSim c172p's C_m is linear in these terms (aircraft/c172p/c172p.xml: Cmo 0.1,
    # Cmalpha -1.8, Cmq -12.4, Cmadot -7.27, Cmde -1.122 on qbar-induced).
    cm = {
        fit.term_name(t): c
        for t, c in zip(result.fits["C_m"].terms, result.fits["C_m"].coef, strict=True)
    }
    for term, want in (("alpha", -1.8), ("q", -12.4), ("elevator*slipstream", -1.122)):
        assert cm.get(term) == pytest.approx(want, rel=0.02), (term, cm)


def test_fitted_c172_trims_within_0_05_deg_of_jsbsim(jsbsim_fit, tmp_path):
    result, _ = jsbsim_fit
    out = fit.write_vehicle(result, "c172", tmp_path / "c172_fit.toml")
    v = vehicle_file.load(out)
    t = trim.trim_kcas(v.model, environment.standard_env(), 100.0, ALT_FT * FT_M)
    ours = math.degrees(t.alpha_rad)
    theirs = jsbsim_trim("c172p", 100.0, ALT_FT)["aero/alpha-deg"]
    print(f"\ntrim alpha at 100 KCAS, 4000 ft: fitted {ours:.4f} deg, JSBSim {theirs:.4f} deg")
    assert abs(ours - theirs) < 0.05  # measured 0.003 deg


def test_fitted_vehicle_flies_with_a_manoeuvre(jsbsim_fit, tmp_path):
    result, _ = jsbsim_fit
    path = fit.write_vehicle(result, "c172", tmp_path / "c172_fit.toml")
    log = tmp_path / "fly.csv"
    rc = cli.main(
        [
            "run",
            "--vehicle",
            str(path),
            "--start",
            "air",
            "--duration",
            "20",
            "--speedup",
            "max",
            "--no-mavlink",
            "--no-view",
            "--no-zenoh",
            "--no-progress",
            "--manoeuvre",
            "3211-elevator",
            "--manoeuvre",
            "doublet-aileron",
            "--log",
            str(log),
            "--log-rate",
            "20",
        ]
    )
    assert rc == 0
    cols = fit.read_log(log).columns
    assert all(np.all(np.isfinite(v)) for v in cols.values())
    h, v = cols["h_msl_m"], cols["airspeed_mps"]
    assert np.ptp(h) < 60.0 and np.ptp(v) < 8.0, (np.ptp(h), np.ptp(v))
    # The 3-2-1-1 on top of the trim: stick_pitch takes trim +- 0.1 in 0.9 s, 0.6 s ...
    sp, t = cols["stick_pitch"], cols["t_s"]
    trim_sp = sp[0]
    assert np.allclose(sp[(t > 2.05) & (t < 2.85)], trim_sp + 0.1)
    assert np.allclose(sp[(t > 2.95) & (t < 3.45)], trim_sp - 0.1)
    assert np.allclose(sp[t > 4.2], trim_sp)
    assert np.ptp(cols["roll_deg"]) > 1.0  # the aileron doublet rolled it


# -------------------------------------------------------------- our own logs
def test_fit_of_our_own_log_recovers_pitch_derivatives(tmp_path):
    log = tmp_path / "own.csv"
    rc = cli.main(
        "run --vehicle c172 --start air --duration 26 --speedup max --no-mavlink --no-view "
        f"--no-zenoh --no-progress --manoeuvre 3211-elevator --manoeuvre 3211-rudder --log {log} "
        "--log-rate 60".split()
    )
    assert rc == 0
    r = fit.fit_logs([log], "c172", outputs=("C_Z", "C_m"))
    print()
    print(fit.report_text(r))
    assert r.fits["C_Z"].r2 > 0.999 and r.fits["C_m"].r2 > 0.99
    cm = {fit.term_name(t): c for t, c in zip(r.fits["C_m"].terms, r.fits["C_m"].coef, strict=True)}
    # vehicles/c172.toml: Cmo 0.1, Cmalpha -1.8, Cmde -1.122 (on the slipstream).
    assert cm["1"] == pytest.approx(0.1, abs=0.01)
    assert cm["alpha"] == pytest.approx(-1.8, rel=0.05)
    assert cm["elevator*slipstream"] == pytest.approx(-1.122, rel=0.05)


# -------------------------------------------------------------- multipoint 61-62
def test_multipoint_strip_coefficients_from_flight(tmp_path):
    log = tmp_path / "mp.csv"
    rc = cli.main(
        "run --vehicle c172_multipoint --start air --duration 14 --speedup max --no-mavlink "
        "--no-view --no-zenoh --no-progress --manoeuvre 3211-elevator --manoeuvre "
        f"doublet-elevator,amplitude=0.15,pulse_s=0.5 --log {log} --log-rate 60".split()
    )
    assert rc == 0
    strip = fit.fit_multipoint([log], "c172_multipoint")
    print()
    print(json.dumps(strip.as_dict(), indent=None))
    assert strip.r2 > 0.999
    for g in ("wing", "htail"):
        # The fitted section c_z is the vehicle file's, where the data are.
        lo, hi = strip.alpha_range[g]
        a = np.linspace(lo, hi, 50)
        got = np.polyval(strip.coef[g][::-1], a)
        want = np.polyval(strip.prior[g][::-1], a)
        assert np.max(np.abs(got - want)) < 0.01, g
        assert strip.coef[g][1] == pytest.approx(strip.prior[g][1], rel=0.02)
    out = fit.write_multipoint(strip, "c172_multipoint", tmp_path / "mp_fit.toml")
    v = vehicle_file.load(out)
    t = trim.trim_kcas(v.model, environment.standard_env(), 100.0, ALT_FT * FT_M)
    t0 = trim.trim_kcas(
        vehicle_file.load("c172_multipoint").model, environment.standard_env(), 100.0, ALT_FT * FT_M
    )
    assert abs(t.alpha_rad - t0.alpha_rad) < math.radians(0.1)
