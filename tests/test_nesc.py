"""NASA NESC check cases 01, 02, 03, 06, 09 flown by `sitl run` and judged by the rule.

Each case is a scenario file in sitl/scenarios/; the simulator runs it through the real
command line and writes its CSV log, which is compared at every 0.1 s for 30 s with the
reference simulations (tests/nesc.py holds the rule and the floors).
"""

import nesc
import pytest
from conftest import read_log


@pytest.mark.parametrize("case", nesc.CASES)
def test_nesc_case_passes_rule(case, sitl, tmp_path):
    log = tmp_path / f"nesc_{case}.csv"
    sitl("run", "--scenario", f"nesc_{case}", "--speedup", "max", "--log", log, "--log-rate", 10)
    ours = read_log(log)
    assert len(ours["t_s"]) == nesc.N_TIMES
    results = nesc.compare(case, ours)
    print(f"\nNESC case {case}:\n{nesc.format_results(results)}")
    worst = max(results, key=lambda r: r.margin)
    print(f"case {case}: worst margin {worst.margin:.3f} ({worst.column} at {worst.t_worst_s} s)")
    compared = [r for r in results if not r.skipped]
    assert len(compared) == len(results), [r.column for r in results if r.skipped]
    failed = [r.column for r in results if not r.passed]
    assert not failed, f"case {case} fails {failed}"
