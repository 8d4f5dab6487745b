"""One-off: build the reduced NESC check-case data in this folder.

This script is NOT run by the tests. It was run once by hand to copy a small subset of
the NASA NESC 6-DOF check-case reference outputs (NASA/TM-2015-218675, as redistributed
in NASA simupy-flight under the NASA Open Source Agreement 1.3) into the repository,
because the project must never read the shared reference folder at run time.

It needs the shared reference folder (default ``/work/shared/reference/nesc``)::

    python tests/data/nesc/make_subset.py [SOURCE_DIR]

For cases 01, 02, 03, 06 and 09 and every reference sim present, it keeps only the rows
whose time is a multiple of 0.1 s from 0 to 30 s, and only the columns listed in
``COLUMNS`` that the sim provides. Cell text is copied verbatim (no number reformatting),
so the subset is bit-exact with the source. Output: ``Atmos_NN_sim_MM.csv.gz`` next to
this script (gzip with a zero timestamp and no stored file name, so reruns are
byte-identical). Every sim is written, including SIM 02 of case 02; leaving that one out is
done by the loader in ``tests/nesc.py``.
"""

from __future__ import annotations

import csv
import gzip
import io
import sys
from pathlib import Path

DEFAULT_SOURCE = Path("/work/shared/reference/nesc")
OUT_DIR = Path(__file__).resolve().parent

CASES = ("01", "02", "03", "06", "09")

COLUMNS = (
    "time",
    "gePosition_ft_X",
    "gePosition_ft_Y",
    "gePosition_ft_Z",
    "feVelocity_ft_s_X",
    "feVelocity_ft_s_Y",
    "feVelocity_ft_s_Z",
    "altitudeMsl_ft",
    "latitude_deg",
    "longitude_deg",
    "eulerAngle_deg_Yaw",
    "eulerAngle_deg_Pitch",
    "eulerAngle_deg_Roll",
    "bodyAngularRateWrtEi_deg_s_Roll",
    "bodyAngularRateWrtEi_deg_s_Pitch",
    "bodyAngularRateWrtEi_deg_s_Yaw",
    "airDensity_slug_ft3",
    "ambientPressure_lbf_ft2",
    "ambientTemperature_dgR",
    "speedOfSound_ft_s",
)

DT = 0.1
N_STEPS = 300  # 0 .. 30 s
TIME_TOL = 1e-6  # in units of DT


def _grid_index(text: str) -> int | None:
    """Index k if the time is k * 0.1 s with 0 <= k <= 300, else None."""
    k_float = float(text) / DT
    k = round(k_float)
    if abs(k_float - k) > TIME_TOL or not 0 <= k <= N_STEPS:
        return None
    return k


def subset_file(src: Path, dst: Path) -> tuple[int, list[str]]:
    """Write the reduced copy of one sim file; return (rows kept, columns missing)."""
    with src.open(newline="") as fh:
        reader = csv.reader(fh)
        header = [h.strip() for h in next(reader)]
        keep = [c for c in COLUMNS if c in header]
        missing = [c for c in COLUMNS if c not in header]
        idx = [header.index(c) for c in keep]
        t_col = header.index("time")
        rows: list[list[str]] = []
        seen: set[int] = set()
        for row in reader:
            if not row:
                continue
            k = _grid_index(row[t_col])
            if k is None or k in seen:
                continue
            seen.add(k)
            rows.append([row[i].strip() for i in idx])
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(keep)
    writer.writerows(rows)
    with dst.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", fileobj=raw, mtime=0) as gz:
        gz.write(text.getvalue().encode("ascii"))
    return len(rows), missing


def main(argv: list[str]) -> int:
    source = Path(argv[1]) if len(argv) > 1 else DEFAULT_SOURCE
    total = 0
    for case in CASES:
        (case_dir,) = sorted(source.glob(f"Atmos_{case}_*"))
        for src in sorted(case_dir.glob(f"Atmos_{case}_sim_*.csv")):
            dst = OUT_DIR / (src.name + ".gz")
            n_rows, missing = subset_file(src, dst)
            size = dst.stat().st_size
            total += size
            print(f"{dst.name}: {n_rows} rows, {size} bytes, missing {missing or 'none'}")
    print(f"total {total} bytes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
