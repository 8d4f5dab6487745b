"""NASA NESC 6-DOF check cases: reference data and the pass rule (test helper, no tests).

The reference data are the reduced copies in ``tests/data/nesc/`` (see its README.md):
the outputs of several independent simulation tools (SIM 01..06) for NESC atmospheric
cases 01, 02, 03, 06 and 09, every 0.1 s from 0 to 30 s, in the check cases' English
units. Nothing here reads anything outside the repository.

The pass rule (NASA/TM-2015-218675 check cases, as used by this project): at every 0.1 s
output time, our value must lie within ``max(spread, floor)`` of the median of the
reference sims, where ``spread = max - min`` of the reference sims that have that column
at that time. At least two sims must have a value at a time for it to be compared; a
column with no such time is skipped (and says so). In case 02 SIM 02 is left out (it
drifts more than 3 deg in roll from the other sims).

Floors: 0.05 ft for ECEF position and altitude, 0.005 ft/s for NED velocity, 0.01 deg
for Euler angles, 1e-4 deg/s for inertial body rates and 1e-5 relative to the median for
the atmosphere columns. Angles are compared on the circle (differences wrapped to
[-180, 180) deg), so a yaw or roll that differs by a whole turn is the same angle.

Latitude and longitude ARE compared, through their metre equivalents: the 0.05 ft
position floor is turned into degrees with the WGS-84 meridian radius M (latitude) and
the prime-vertical radius N cos(lat) (longitude) at the median latitude, ignoring the
altitude (at most 0.2 % on the floor). This is done because only two or three sims
give ECEF position (none of SIM 02 and SIM 04 do), while all of them give latitude and
longitude, and geodetic latitude checks the ECEF to geodetic conversion as well.

SIM 02 and SIM 04 report position only as latitude, longitude and altitude (SIM 04's ECEF
columns are inertial, not Earth-fixed). Their ECEF position is computed here from those
by the exact WGS-84 formulas, so that the ECEF band is drawn from every sim's position
rather than from two or three of them.

``ours`` uses the simulator's log column names in SI units (see ``COLUMNS``); ``t_s`` gives
its times, and only its samples at multiples of 0.1 s in [0, 30] s are used.
"""

from __future__ import annotations

import csv
import gzip
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import numpy as np

DATA_DIR = Path(__file__).resolve().parent / "data" / "nesc"

CASES = ("01", "02", "03", "06", "09")
EXCLUDED_SIMS = {"02": ("sim_02",)}

DT_S = 0.1
N_TIMES = 301  # 0.0, 0.1, ..., 30.0 s
GRID_TOL = 1e-3  # in units of DT_S: a time is on the grid if within 0.1 ms of k * 0.1 s
MIN_SIMS = 2

FT = 0.3048  # m
SLUG = 14.5939029  # kg
LBF = 4.4482216152605  # N
DEG = math.pi / 180.0  # rad

WGS84_A = 6378137.0  # m
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)

POS_FLOOR_M = 0.05 * FT
VEL_FLOOR_MPS = 0.005 * FT
ANGLE_FLOOR_DEG = 0.01
RATE_FLOOR_RADPS = 1e-4 * DEG
ATMOS_FLOOR_REL = 1e-5


@dataclass(frozen=True)
class Column:
    """How one of our log columns maps to a reference column and how it is judged.

    ``kind`` is one of ``"abs"`` (absolute floor in SI), ``"rel"`` (floor relative to the
    median), ``"angle"`` (absolute floor, compared on the circle), ``"lat"`` / ``"lon"``
    (floor in metres, turned into degrees; longitude also on the circle).
    """

    ours: str
    ref: str
    scale: float  # reference value * scale = SI value
    floor: float
    kind: str


COLUMNS: tuple[Column, ...] = (
    Column("x_ecef_m", "gePosition_ft_X", FT, POS_FLOOR_M, "abs"),
    Column("y_ecef_m", "gePosition_ft_Y", FT, POS_FLOOR_M, "abs"),
    Column("z_ecef_m", "gePosition_ft_Z", FT, POS_FLOOR_M, "abs"),
    Column("h_msl_m", "altitudeMsl_ft", FT, POS_FLOOR_M, "abs"),
    Column("lat_deg", "latitude_deg", 1.0, POS_FLOOR_M, "lat"),
    Column("lon_deg", "longitude_deg", 1.0, POS_FLOOR_M, "lon"),
    Column("vn_mps", "feVelocity_ft_s_X", FT, VEL_FLOOR_MPS, "abs"),
    Column("ve_mps", "feVelocity_ft_s_Y", FT, VEL_FLOOR_MPS, "abs"),
    Column("vd_mps", "feVelocity_ft_s_Z", FT, VEL_FLOOR_MPS, "abs"),
    Column("roll_deg", "eulerAngle_deg_Roll", 1.0, ANGLE_FLOOR_DEG, "angle"),
    Column("pitch_deg", "eulerAngle_deg_Pitch", 1.0, ANGLE_FLOOR_DEG, "angle"),
    Column("yaw_deg", "eulerAngle_deg_Yaw", 1.0, ANGLE_FLOOR_DEG, "angle"),
    Column("p_i_radps", "bodyAngularRateWrtEi_deg_s_Roll", DEG, RATE_FLOOR_RADPS, "abs"),
    Column("q_i_radps", "bodyAngularRateWrtEi_deg_s_Pitch", DEG, RATE_FLOOR_RADPS, "abs"),
    Column("r_i_radps", "bodyAngularRateWrtEi_deg_s_Yaw", DEG, RATE_FLOOR_RADPS, "abs"),
    Column("T_K", "ambientTemperature_dgR", 5.0 / 9.0, ATMOS_FLOOR_REL, "rel"),
    Column("p_static_pa", "ambientPressure_lbf_ft2", LBF / FT**2, ATMOS_FLOOR_REL, "rel"),
    Column("rho_kgpm3", "airDensity_slug_ft3", SLUG / FT**3, ATMOS_FLOOR_REL, "rel"),
    Column("a_mps", "speedOfSound_ft_s", FT, ATMOS_FLOOR_REL, "rel"),
)
COLUMN_BY_NAME = {c.ours: c for c in COLUMNS}
CIRCULAR_KINDS = ("angle", "lon")


def grid_times() -> np.ndarray:
    """The 301 comparison times 0.0, 0.1, ..., 30.0 s."""
    return np.round(np.arange(N_TIMES) * DT_S, 10)


def wrap_deg(x: np.ndarray | float) -> np.ndarray:
    """Wrap degrees into [-180, 180)."""
    return (np.asarray(x, dtype=float) + 180.0) % 360.0 - 180.0


def _grid_index(t: np.ndarray) -> np.ndarray:
    """Grid index k for each time, or -1 if it is not k * 0.1 s with 0 <= k <= 300."""
    k_float = np.asarray(t, dtype=float) / DT_S
    k = np.rint(k_float)
    ok = np.isfinite(k_float) & (np.abs(k_float - k) <= GRID_TOL) & (k >= 0) & (k < N_TIMES)
    return np.where(ok, k, -1).astype(int)


def _on_grid(t: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Place samples on the 0.1 s grid (first sample wins); NaN where there is none."""
    out = np.full(N_TIMES, np.nan)
    k = _grid_index(t)
    values = np.asarray(values, dtype=float)
    if values.shape != k.shape:
        raise ValueError(f"{values.shape[0]} values for {k.shape[0]} time stamps")
    (on,) = np.nonzero(k >= 0)
    k_unique, first = np.unique(k[on], return_index=True)
    out[k_unique] = values[on[first]]
    return out


@cache
def _read_case(case: str) -> dict[str, dict[str, np.ndarray]]:
    """All sims of a case (excluded ones included), raw columns on the 0.1 s grid.

    Cached: callers must copy before handing arrays out.
    """
    if case not in CASES:
        raise ValueError(f"unknown NESC case {case!r}; have {CASES}")
    files = sorted(DATA_DIR.glob(f"Atmos_{case}_sim_*.csv.gz"))
    if not files:
        raise FileNotFoundError(f"no reference data for case {case} in {DATA_DIR}")
    sims: dict[str, dict[str, np.ndarray]] = {}
    for path in files:
        sim = "sim_" + path.name.split("_sim_")[1].split(".")[0]
        with gzip.open(path, "rt", newline="") as fh:
            reader = csv.reader(fh)
            header = [h.strip() for h in next(reader)]
            rows = [r for r in reader if r]
        table = np.full((len(rows), len(header)), np.nan)
        for i, row in enumerate(rows):
            for j, cell in enumerate(row[: len(header)]):
                if cell.strip():
                    table[i, j] = float(cell)
        t = table[:, header.index("time")]
        cols = {name: _on_grid(t, table[:, j]) for j, name in enumerate(header)}
        if "gePosition_ft_X" not in cols and "altitudeMsl_ft" in cols:
            cols.update(_ecef_from_geodetic_ft(cols))
        sims[sim] = cols
    return sims


def _ecef_from_geodetic_ft(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """ECEF position (ft) of a sim that reports only geodetic position (WGS-84, exact)."""
    lat = np.radians(cols["latitude_deg"])
    lon = np.radians(cols["longitude_deg"])
    h = cols["altitudeMsl_ft"] * FT
    n = WGS84_A / np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
    x = (n + h) * np.cos(lat) * np.cos(lon)
    y = (n + h) * np.cos(lat) * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + h) * np.sin(lat)
    return {"gePosition_ft_X": x / FT, "gePosition_ft_Y": y / FT, "gePosition_ft_Z": z / FT}


def load_reference(
    case: str, *, include_excluded: bool = False
) -> dict[str, dict[str, np.ndarray]]:
    """Reference outputs of one case: ``{"sim_01": {"altitudeMsl_ft": array, ...}, ...}``.

    Columns keep their reference names and English units, as in the files. Every array has
    301 entries, one per 0.1 s from 0 to 30 s, NaN where the sim has no row at that time;
    ``time`` holds the sim's own time stamps. SIM 02 is left out of case 02 unless
    ``include_excluded`` is true.
    """
    excluded = () if include_excluded else EXCLUDED_SIMS.get(case, ())
    return {
        sim: {name: values.copy() for name, values in cols.items()}
        for sim, cols in _read_case(case).items()
        if sim not in excluded
    }


@dataclass(frozen=True)
class Band:
    """The reference band of one column, in our units, per 0.1 s grid time.

    ``median`` and ``allowed`` are NaN where fewer than two sims have a value.
    """

    column: Column
    sims: tuple[str, ...]  # sims that have the column at all
    n_sims: np.ndarray  # per time, number of sims with a value
    median: np.ndarray
    spread: np.ndarray
    floor: np.ndarray  # the floor in our units (relative and lat/lon floors vary)
    allowed: np.ndarray  # max(spread, floor), in our units


def _floor_in_our_units(col: Column, median: np.ndarray, lat_deg: np.ndarray) -> np.ndarray:
    """The floor per time in our units; ``lat_deg`` is the median latitude (for lat/lon)."""
    if col.kind == "rel":
        return col.floor * np.abs(median)
    if col.kind in ("lat", "lon"):
        lat = np.radians(np.where(np.isfinite(lat_deg), lat_deg, 0.0))
        w = np.sqrt(1.0 - WGS84_E2 * np.sin(lat) ** 2)
        if col.kind == "lat":
            metres_per_rad = WGS84_A * (1.0 - WGS84_E2) / w**3  # meridian radius M
        else:
            metres_per_rad = WGS84_A / w * np.cos(lat)  # N cos(lat)
        return col.floor / (metres_per_rad * DEG)
    return np.full(N_TIMES, col.floor)


def _band(col: Column, reference: dict[str, dict[str, np.ndarray]], lat_deg: np.ndarray) -> Band:
    sims = tuple(s for s, cols in reference.items() if col.ref in cols)
    stack = np.full((max(len(sims), 1), N_TIMES), np.nan)
    for i, s in enumerate(sims):
        stack[i] = np.asarray(reference[s][col.ref], dtype=float) * col.scale
    n = np.sum(np.isfinite(stack), axis=0)
    ok = n >= MIN_SIMS
    if col.kind in CIRCULAR_KINDS:
        # unwrap every sim to within half a turn of the first sim that has a value
        first = np.full(N_TIMES, np.nan)
        for row in stack[::-1]:
            first = np.where(np.isfinite(row), row, first)
        stack = first + wrap_deg(stack - first)
    median = np.full(N_TIMES, np.nan)
    spread = np.full(N_TIMES, np.nan)
    if ok.any():
        median[ok] = np.nanmedian(stack[:, ok], axis=0)
        spread[ok] = np.nanmax(stack[:, ok], axis=0) - np.nanmin(stack[:, ok], axis=0)
    if col.kind in CIRCULAR_KINDS:
        median = wrap_deg(median)
    if col.kind == "lat":
        lat_deg = median
    floor = _floor_in_our_units(col, median, lat_deg)
    return Band(col, sims, n, median, spread, floor, np.maximum(spread, floor))


def reference_bands(
    case: str, reference: dict[str, dict[str, np.ndarray]] | None = None
) -> dict[str, Band]:
    """The band of every column of ``COLUMNS`` for a case, keyed by our column name.

    With the default reference the bands are computed once and their arrays are read-only.
    """
    if reference is None:
        return dict(_default_bands(case))
    return _bands(reference)


def _bands(reference: dict[str, dict[str, np.ndarray]]) -> dict[str, Band]:
    lat_band = _band(COLUMN_BY_NAME["lat_deg"], reference, np.full(N_TIMES, np.nan))
    return {c.ours: _band(c, reference, lat_band.median) for c in COLUMNS}


@cache
def _default_bands(case: str) -> dict[str, Band]:
    bands = _bands(load_reference(case))
    for band in bands.values():
        for arr in (band.n_sims, band.median, band.spread, band.floor, band.allowed):
            arr.setflags(write=False)
    return bands


def reference_median(
    case: str, reference: dict[str, dict[str, np.ndarray]] | None = None
) -> dict[str, np.ndarray]:
    """The per-time median of the reference sims, in our log format (``t_s`` + SI columns)."""
    bands = reference_bands(case, reference)
    out = {"t_s": grid_times()}
    out.update({name: band.median.copy() for name, band in bands.items()})
    return out


def sim_as_ours(case: str, sim: str) -> dict[str, np.ndarray]:
    """One reference sim in our log format (``t_s`` + SI columns it has), e.g. to judge a
    reference sim against the others. Works for excluded sims too (SIM 02 of case 02).
    """
    cols = load_reference(case, include_excluded=True)[sim]
    out = {"t_s": grid_times()}
    for c in COLUMNS:
        if c.ref in cols:
            out[c.ours] = cols[c.ref] * c.scale
    return out


@dataclass(frozen=True)
class Result:
    """Outcome of the rule for one column.

    ``margin`` is the largest ``|ours - median| / allowed`` over the compared times (<= 1
    passes; ``inf`` if ours lacks a value at a compared time), ``t_worst_s`` the time of
    that point. A skipped column (fewer than two reference sims at every time) has
    ``skipped`` true, ``passed`` true and NaN numbers; ``note`` says why. A column missing
    from ours fails with margin ``inf``.
    """

    column: str
    ref_column: str
    passed: bool
    margin: float
    t_worst_s: float
    diff_worst: float  # ours - median at the worst point, our units
    allowed_worst: float  # max(spread, floor) at the worst point, our units
    n_times: int  # number of times compared
    sims: tuple[str, ...]
    skipped: bool = False
    note: str = ""

    @property
    def status(self) -> str:
        return "skip" if self.skipped else ("pass" if self.passed else "FAIL")


def _not_compared(
    col: Column, sims: tuple[str, ...], note: str, *, skipped: bool, passed: bool
) -> Result:
    nan = float("nan")
    margin = nan if skipped else float("inf")
    return Result(col.ours, col.ref, passed, margin, nan, nan, nan, 0, sims, skipped, note)


def _compare_column(band: Band, ours: dict[str, np.ndarray], t_ours: np.ndarray) -> Result:
    col = band.column
    compared = band.n_sims >= MIN_SIMS
    if not compared.any():
        most = int(band.n_sims.max()) if band.n_sims.size else 0
        note = f"skipped: at most {most} reference sim(s) have {col.ref} at any time"
        return _not_compared(col, band.sims, note, skipped=True, passed=True)
    if col.ours not in ours:
        note = f"column {col.ours} missing from ours"
        return _not_compared(col, band.sims, note, skipped=False, passed=False)
    values = _on_grid(t_ours, ours[col.ours])
    diff = values - band.median
    if col.kind in CIRCULAR_KINDS:
        diff = wrap_deg(diff)
    ratio = np.full(N_TIMES, np.nan)
    err, allowed = np.abs(diff[compared]), band.allowed[compared]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio[compared] = np.where(allowed > 0, err / allowed, np.where(err == 0, 0.0, np.inf))
    ratio[compared & ~np.isfinite(values)] = np.inf
    n_missing = int(np.sum(compared & ~np.isfinite(values)))
    k = int(np.nanargmax(ratio))
    margin = float(ratio[k])
    notes = []
    if n_missing:
        notes.append(f"ours has no finite value at {n_missing} compared time(s)")
    n_thin = int(np.sum(~compared & (band.n_sims > 0)))
    if n_thin:
        notes.append(f"{n_thin} time(s) with < {MIN_SIMS} reference sims not compared")
    return Result(
        column=col.ours,
        ref_column=col.ref,
        passed=bool(margin <= 1.0),
        margin=margin,
        t_worst_s=round(k * DT_S, 1),
        diff_worst=float(diff[k]),
        allowed_worst=float(band.allowed[k]),
        n_times=int(compared.sum()),
        sims=band.sims,
        note="; ".join(notes),
    )


def compare(
    case: str,
    ours: dict[str, np.ndarray],
    *,
    reference: dict[str, dict[str, np.ndarray]] | None = None,
) -> list[Result]:
    """Apply the NESC pass rule to every column of ``COLUMNS``; one ``Result`` per column.

    ``ours`` maps our log column names (SI) to arrays, with ``t_s`` the sample times; only
    samples at multiples of 0.1 s in [0, 30] s are used. ``reference`` defaults to
    ``load_reference(case)``; pass another one (same layout) to judge against it.
    """
    if "t_s" not in ours:
        raise KeyError("ours needs a 't_s' column with the sample times")
    t_ours = np.asarray(ours["t_s"], dtype=float)
    bands = reference_bands(case, reference)
    return [_compare_column(bands[c.ours], ours, t_ours) for c in COLUMNS]


def format_results(results: list[Result]) -> str:
    """A printable table of results, one line per column."""
    header = (
        f"{'column':<12} {'status':<6} {'margin':>9} {'t_worst':>7} {'ours-median':>12} "
        f"{'allowed':>10} {'n_t':>4}  sims / note"
    )
    lines = [header, "-" * len(header)]
    for r in results:
        sims = ",".join(s.removeprefix("sim_") for s in r.sims) or "-"
        text = sims + (f"  {r.note}" if r.note else "")
        lines.append(
            f"{r.column:<12} {r.status:<6} {r.margin:>9.3g} {r.t_worst_s:>7.1f} "
            f"{r.diff_worst:>12.4g} {r.allowed_worst:>10.4g} {r.n_times:>4d}  {text}"
        )
    n_fail = sum(1 for r in results if not r.passed)
    n_skip = sum(1 for r in results if r.skipped)
    lines.append(f"{len(results)} columns: {n_fail} failed, {n_skip} skipped")
    return "\n".join(lines)
