"""Determinism: batches, seeds, turbulence, and compiled against interpreted physics.

A vehicle's random streams are keyed by (scenario seed, vehicle id, step), and vehicles
of a fleet are stepped independently, so a vehicle flies bit for bit the same whether
alone or in a batch, provided it keeps its id (``id`` in ``[[vehicle]]``; by default
its index in the file).
"""

from pathlib import Path

import numpy as np
import pytest
from conftest import run_interpreted

from sitl.physics import state as S
from sitl.physics.environment import wind
from sitl.runtime import scenario, sim

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data" / "scenarios"
BATCH = DATA / "turbulence_batch.toml"
HEADER = "\n[[vehicle]]\n"
N_STEPS = 2000  # 20 s at dt 0.01 s


def split_batch(text):
    head, *blocks = text.split(HEADER)
    assert len(blocks) == 5
    return head, blocks


def write(tmp_path, name, text):
    path = Path(tmp_path) / name
    path.write_text(text)
    return path


def run(path, n_steps=N_STEPS):
    sc = scenario.load(path)
    s = sim.Simulation(sc)
    s.step(n_steps)
    return s


def states(s):
    """(N, NX) states in vehicle-id order."""
    return np.array([fleet.x[i] for _name, fleet, i in s.vehicles()])


@pytest.fixture(scope="module")
def batch():
    sc = scenario.load(BATCH)
    assert sc.integrator == "ab2" and sc.dt_s == 0.01 and len(sc.vehicles) == 5
    assert len({str(v.vehicle.file) for v in sc.vehicles}) == 1  # one fleet of five
    s = sim.Simulation(sc)
    s.step(N_STEPS)
    return s


def test_batch_vehicle_equals_vehicle_alone(batch, tmp_path):
    """Each of the five, alone in a scenario with its batch id, ends bit for bit equal.

    Given the default id 0 instead, vehicles 1..4 draw another turbulence stream and
    end elsewhere: the equality is not an accident of turbulence being negligible.
    """
    head, blocks = split_batch(BATCH.read_text())
    x_batch = states(batch)
    assert np.array_equal(x_batch[:, S.VEHICLE_ID], np.arange(5.0))
    assert np.isfinite(x_batch).all()
    for i, block in enumerate(blocks):
        alone = write(tmp_path, f"alone_{i}.toml", f"{head}{HEADER}id = {i}\n{block}")
        s = run(alone)
        [x_alone] = states(s)
        assert x_alone[S.VEHICLE_ID] == i
        assert x_alone[S.TIME] == pytest.approx(20.0, abs=1e-9)
        assert np.array_equal(x_alone, x_batch[i]), (i, np.abs(x_alone - x_batch[i]).max())
        if i > 0:
            other = write(tmp_path, f"id0_{i}.toml", f"{head}{HEADER}{block}")
            [x_id0] = states(run(other))
            assert x_id0[S.VEHICLE_ID] == 0
            assert np.abs(x_id0[S.POS : S.POS + 3] - x_batch[i, S.POS : S.POS + 3]).max() > 1e-3


def test_same_seed_is_bit_identical_and_another_seed_differs(batch, tmp_path):
    again = states(run(BATCH))
    assert np.array_equal(again, states(batch))
    text = BATCH.read_text()
    assert text.count("seed = 7\n") == 1
    other = states(run(write(tmp_path, "seed8.toml", text.replace("seed = 7\n", "seed = 8\n"))))
    pos = slice(S.POS, S.POS + 3)
    diff = np.abs(other[:, pos] - states(batch)[:, pos]).max(axis=1)
    assert (diff > 1e-3).all(), diff
    turb = slice(S.TURB, S.TURB + wind.N_TURB_STATES)
    assert not np.array_equal(other[:, turb], states(batch)[:, turb])


def test_turbulence_changes_the_trajectory(batch, tmp_path):
    """Same scenario with w20 = sigma = 0: the mean wind alone. Turbulence of 2 m/s rms
    on a sphere with drag moves it by far more than rounding over 20 s (> 1 cm)."""
    text = BATCH.read_text()
    for key in ("w20_mps = 8.0\n", "sigma_mps = 2.0\n"):
        assert text.count(key) == 1
        text = text.replace(key, key.split("=")[0] + "= 0.0\n")
    calm = states(run(write(tmp_path, "calm.toml", text)))
    assert np.all(calm[:, S.TURB : S.TURB + wind.N_TURB_STATES] == 0.0)
    gusty = states(batch)
    assert np.abs(gusty[:, S.TURB + wind.TS_U_MPS : S.TURB + wind.TS_W_MPS + 1]).max() > 0.1
    pos = slice(S.POS, S.POS + 3)
    diff = np.linalg.norm(calm[:, pos] - gusty[:, pos], axis=1)
    print(f"\nturbulence moved the five by {diff} m")
    assert (diff > 1e-2).all()


INTERPRETED = """
import sys
import numpy as np
from sitl.physics import dynamics
from sitl.runtime import scenario, sim
assert not hasattr(dynamics.evaluate, "py_func"), "JIT is not disabled"
result = {}
for i, path in enumerate(sys.argv[3:]):
    s = sim.Simulation(scenario.load(path))
    s.step(int(sys.argv[2]))
    result[f"x{i}"] = np.concatenate([f.x for f in s.fleets])
    result[f"out{i}"] = np.concatenate([out for _f, out in s.outputs()])
np.savez(sys.argv[1], **result)
"""

COMPARED = [
    BATCH,  # flat Earth, wind, turbulence, drag, AB2
    ROOT / "sitl" / "scenarios" / "nesc_02.toml",  # round Earth, J2, RK4, tumbling
    ROOT / "sitl" / "scenarios" / "nesc_03.toml",  # aerodynamic damping
    ROOT / "sitl" / "scenarios" / "nesc_09.toml",  # round Earth, drag, rotating frame
]


def test_compiled_equals_interpreted(tmp_path):
    """50 steps compiled (here) and with NUMBA_DISABLE_JIT=1 (a subprocess running the
    very same Python functions): final states and outputs agree to 1e-12 relative to
    max(1, |value|) per component. Same IEEE operations in the same order give
    identical bits; 1e-12 leaves room for libm/LLVM differences in sin, exp etc."""
    n = 50
    result = tmp_path / "interpreted.npz"
    run_interpreted("-c", INTERPRETED, result, n, *COMPARED, timeout=300)
    ref = np.load(result)
    for i, path in enumerate(COMPARED):
        s = sim.Simulation(scenario.load(path))
        x_start = np.concatenate([f.x for f in s.fleets]).copy()
        s.step(n)
        x = np.concatenate([f.x for f in s.fleets])
        out = np.concatenate([o for _f, o in s.outputs()])
        assert not np.array_equal(x[:, : S.N_CONT], x_start[:, : S.N_CONT])
        for name, got, want in (("x", x, ref[f"x{i}"]), ("out", out, ref[f"out{i}"])):
            assert got.shape == want.shape
            assert np.isfinite(got).all()
            err = np.abs(got - want) / np.maximum(1.0, np.abs(want))
            print(f"\n{path.name} {name}: max relative difference {err.max():.1e}")
            assert err.max() <= 1e-12, (path.name, name, np.unravel_index(err.argmax(), err.shape))
