"""The NESC pass rule itself (tests/nesc.py) can pass and fail; no simulator needed."""

from __future__ import annotations

import math

import nesc
import numpy as np
import pytest

COLUMN_NAMES = [c.ours for c in nesc.COLUMNS]


def _by_column(results: list[nesc.Result]) -> dict[str, nesc.Result]:
    return {r.column: r for r in results}


def test_reference_sims_per_case() -> None:
    expected = {
        "01": ["sim_01", "sim_02", "sim_03", "sim_04", "sim_06"],
        "02": ["sim_01", "sim_04", "sim_06"],
        "03": ["sim_01", "sim_02", "sim_04", "sim_06"],
        "06": ["sim_01", "sim_02", "sim_03", "sim_04", "sim_06"],
        "09": ["sim_01", "sim_02", "sim_03", "sim_04", "sim_06"],
    }
    for case, sims in expected.items():
        ref = nesc.load_reference(case)
        assert sorted(ref) == sims
        for cols in ref.values():
            assert all(v.shape == (nesc.N_TIMES,) for v in cols.values())
            np.testing.assert_allclose(cols["time"], nesc.grid_times(), atol=1e-9)
    # SIM 02 is in the data but left out of case 02 by default
    assert "sim_02" in nesc.load_reference("02", include_excluded=True)


def test_load_reference_returns_copies() -> None:
    ref = nesc.load_reference("01")
    ref["sim_01"]["altitudeMsl_ft"][:] = 0.0
    assert nesc.load_reference("01")["sim_01"]["altitudeMsl_ft"][0] == 30000.0


def test_si_conversions_against_known_values() -> None:
    sea = nesc.reference_median("09")  # cannonball starts at 0 ft MSL on the equator
    assert sea["T_K"][0] == pytest.approx(288.15, rel=1e-6)
    assert sea["p_static_pa"][0] == pytest.approx(101325.0, rel=1e-5)
    assert sea["rho_kgpm3"][0] == pytest.approx(1.225, rel=1e-5)
    assert sea["a_mps"][0] == pytest.approx(340.294, rel=1e-5)
    assert sea["x_ecef_m"][0] == pytest.approx(6378137.0, abs=1e-3)
    assert sea["ve_mps"][0] == pytest.approx(304.8, abs=1e-6)
    assert sea["vd_mps"][0] == pytest.approx(-304.8, abs=1e-6)
    assert sea["yaw_deg"][0] == pytest.approx(90.0, abs=1e-9)
    assert sea["q_i_radps"][0] == pytest.approx(-math.radians(0.004178073), rel=1e-3)
    high = nesc.reference_median("01")
    assert high["h_msl_m"][0] == pytest.approx(9144.0, abs=1e-6)
    assert high["T_K"][0] == pytest.approx(228.799, abs=2e-3)  # US76 at 9144 m
    brick = nesc.reference_median("02")
    rates = [brick[k][0] for k in ("p_i_radps", "q_i_radps", "r_i_radps")]
    np.testing.assert_allclose(rates, np.radians([10.0, 20.0, 30.0]), rtol=1e-9)


@pytest.mark.parametrize("case", nesc.CASES)
def test_median_passes_every_column_with_margin_zero(case: str) -> None:
    results = nesc.compare(case, nesc.reference_median(case))
    assert [r.column for r in results] == COLUMN_NAMES
    for r in results:
        assert r.passed and not r.skipped, r
        assert r.margin == 0.0, r
        assert r.n_times == nesc.N_TIMES, r
        assert len(r.sims) >= 2, r


@pytest.mark.parametrize("case", nesc.CASES)
@pytest.mark.parametrize("column", COLUMN_NAMES)
def test_shift_by_one_and_a_half_bands_fails_that_column_only(case: str, column: str) -> None:
    bands = nesc.reference_bands(case)
    ours = nesc.reference_median(case)
    ours[column] = ours[column] + 1.5 * bands[column].allowed
    by = _by_column(nesc.compare(case, ours))
    assert not by[column].passed
    assert by[column].margin == pytest.approx(1.5, rel=1e-6)
    for name, r in by.items():
        if name != column:
            assert r.passed and r.margin == 0.0, r


@pytest.mark.parametrize("case", nesc.CASES)
def test_shift_within_band_passes(case: str) -> None:
    bands = nesc.reference_bands(case)
    ours = nesc.reference_median(case)
    for name in COLUMN_NAMES:
        ours[name] = ours[name] - 0.9 * bands[name].allowed
    for r in nesc.compare(case, ours):
        assert r.passed, r
        assert r.margin == pytest.approx(0.9, rel=1e-6), r


@pytest.mark.parametrize("case", nesc.CASES)
def test_single_point_shift_of_three_floors_fails_at_that_time(case: str) -> None:
    bands = nesc.reference_bands(case)
    tested = 0
    for name in COLUMN_NAMES:
        band = bands[name]
        floor = band.floor
        # a time where the band is the floor itself, so 3 floors are 3 allowed bands
        (where_floor,) = np.nonzero(band.spread <= floor)
        if where_floor.size == 0:
            continue
        k = int(where_floor[len(where_floor) // 2])
        ours = nesc.reference_median(case)
        ours[name] = ours[name].copy()
        ours[name][k] += 3.0 * floor[k]
        r = _by_column(nesc.compare(case, ours))[name]
        assert not r.passed, r
        assert r.margin == pytest.approx(3.0, rel=1e-6), r
        assert r.t_worst_s == pytest.approx(k * nesc.DT_S), r
        tested += 1
    assert tested >= 15  # nearly every column has floor-limited times


@pytest.mark.parametrize("case", nesc.CASES)
def test_whole_turns_in_angles_pass(case: str) -> None:
    ours = nesc.reference_median(case)
    ours["yaw_deg"] = ours["yaw_deg"] + 360.0
    ours["roll_deg"] = ours["roll_deg"] - 360.0
    ours["pitch_deg"] = ours["pitch_deg"] + 720.0
    ours["lon_deg"] = ours["lon_deg"] - 360.0
    by = _by_column(nesc.compare(case, ours))
    for name in ("yaw_deg", "roll_deg", "pitch_deg", "lon_deg"):
        assert by[name].passed, by[name]
        assert by[name].margin < 1e-6, by[name]


def test_yaw_band_is_not_blown_up_at_the_180_deg_seam() -> None:
    # the tumbling brick's yaw crosses +-180 deg; the sims must still agree on the circle
    for case in ("02", "03"):
        band = nesc.reference_bands(case)["yaw_deg"]
        assert np.nanmax(band.median) > 170.0 and np.nanmin(band.median) < -170.0
        assert np.nanmax(band.spread) < 1.0
    # ours on the other side of the seam from the median, but close on the circle
    bands = nesc.reference_bands("02")
    ours = nesc.reference_median("02")
    ours["yaw_deg"] = nesc.wrap_deg(ours["yaw_deg"] + 0.5 * bands["yaw_deg"].allowed)
    ours["yaw_deg"] = np.where(ours["yaw_deg"] < -179.99, ours["yaw_deg"] + 360.0, ours["yaw_deg"])
    r = _by_column(nesc.compare("02", ours))["yaw_deg"]
    assert r.passed and r.margin == pytest.approx(0.5, rel=1e-6), r


def test_ours_time_stamps_need_not_be_exact_and_may_be_finer() -> None:
    med = nesc.reference_median("06")
    fine_t = np.cumsum(np.full(3000, 0.01))  # 0.01 .. 30.0 s, with float round-off
    fine_t = np.concatenate([[0.0], fine_t])
    ours = {"t_s": fine_t}
    on_grid = np.rint(fine_t / 0.1) * 0.1
    k = np.rint(fine_t / 0.1).astype(int)
    for name in COLUMN_NAMES:
        # on 0.1 s steps the median; between them garbage that must be ignored
        values = np.full(fine_t.shape, 1e9)
        hit = np.abs(fine_t - on_grid) < 1e-6
        values[hit] = med[name][k[hit]]
        ours[name] = values
    for r in nesc.compare("06", ours):
        assert r.passed and r.margin == 0.0 and r.n_times == nesc.N_TIMES, r


def test_missing_reference_columns_and_rows_are_handled() -> None:
    ref = nesc.load_reference("01")
    # leave the ECEF position only in SIM 03: one sim is not enough
    for sim in ("sim_01", "sim_02", "sim_04", "sim_06"):
        for axis in "XYZ":
            del ref[sim][f"gePosition_ft_{axis}"]
    # rows missing in some sims: SIM 01 lacks the first 10 s of altitude, and from 20 s on
    # only SIM 06 has the temperature
    ref["sim_01"]["altitudeMsl_ft"][:100] = np.nan
    for sim in ("sim_01", "sim_02", "sim_03", "sim_04"):
        ref[sim]["ambientTemperature_dgR"][200:] = np.nan
    by = _by_column(nesc.compare("01", nesc.reference_median("01", ref), reference=ref))
    for axis in "xyz":
        r = by[f"{axis}_ecef_m"]
        assert r.skipped and r.passed and r.status == "skip", r
        assert r.sims == ("sim_03",) and "skipped" in r.note
    assert by["h_msl_m"].passed and by["h_msl_m"].n_times == nesc.N_TIMES
    assert by["T_K"].passed and by["T_K"].n_times == 200
    assert "not compared" in by["T_K"].note
    # the reduced reference still judges: a shift fails where it is compared
    ours = nesc.reference_median("01", ref)
    ours["h_msl_m"] = ours["h_msl_m"] + 1.0
    assert not _by_column(nesc.compare("01", ours, reference=ref))["h_msl_m"].passed


def test_ours_missing_column_or_values_fail() -> None:
    ours = nesc.reference_median("03")
    del ours["a_mps"]
    ours["vd_mps"] = ours["vd_mps"].copy()
    ours["vd_mps"][150] = np.nan
    by = _by_column(nesc.compare("03", ours))
    assert not by["a_mps"].passed and not by["a_mps"].skipped
    assert "missing" in by["a_mps"].note
    assert not by["vd_mps"].passed and by["vd_mps"].margin == math.inf
    assert by["vd_mps"].t_worst_s == pytest.approx(15.0)
    with pytest.raises(KeyError):
        nesc.compare("03", {k: v for k, v in ours.items() if k != "t_s"})


def test_format_results_lists_every_column() -> None:
    ours = nesc.reference_median("09")
    ours["T_K"] = ours["T_K"] + 1.0
    results = nesc.compare("09", ours)
    text = nesc.format_results(results)
    for name in COLUMN_NAMES:
        assert name in text
    assert "FAIL" in text
    assert "1 failed" in text


@pytest.mark.parametrize("case", nesc.CASES)
def test_every_reference_sim_passes_against_the_band(case: str) -> None:
    # a member of the band is never more than the spread from the median
    for sim in nesc.load_reference(case):
        ours = nesc.sim_as_ours(case, sim)
        for r in nesc.compare(case, ours):
            if r.column in ours:
                assert r.passed and r.margin <= 1.0, (sim, r)
            else:
                assert not r.passed and "missing" in r.note, (sim, r)


def test_case_02_sim_02_is_left_out_and_would_fail_roll() -> None:
    ref = nesc.load_reference("02", include_excluded=True)
    roll = nesc.wrap_deg(
        ref["sim_02"]["eulerAngle_deg_Roll"] - ref["sim_01"]["eulerAngle_deg_Roll"]
    )
    assert np.nanmax(np.abs(roll)) > 3.0
    r = _by_column(nesc.compare("02", nesc.sim_as_ours("02", "sim_02")))["roll_deg"]
    assert not r.passed and r.margin > 100.0, r
    assert "sim_02" not in r.sims


def test_ecef_of_geodetic_only_sims_is_derived() -> None:
    """SIM 02 and 04 report no ECEF; theirs comes from lat/lon/alt and agrees with the others."""
    ref = nesc.load_reference("09")
    for sim in ("sim_02", "sim_04"):
        assert "gePosition_ft_X" in ref[sim]
    x01 = ref["sim_01"]["gePosition_ft_X"]
    x04 = ref["sim_04"]["gePosition_ft_X"]
    assert abs(x04[0] - x01[0]) < 0.01  # same launch point, 0.01 ft
    assert np.nanmax(np.abs(x04 - x01)) < 10.0  # the sims agree to a few feet in 30 s
