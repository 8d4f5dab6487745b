"""sitl sweep --ray against a real local Ray cluster on loopback: a head node and a second
worker node (each its own raylet and worker processes). The rows must equal a
single-process run's, row for row, also when a worker is killed in the middle."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from sitl.tools import sweep

ray = pytest.importorskip("ray")
from ray import cluster_utils  # noqa: E402

SWEEP = """
name = "ray"
scenario = "default"
start = "air"
runs = 12
seed = 5
duration_s = 6.0
batch_size = 3
[[vary]]
key = "turbulence.w20_mps"
dist = "uniform"
low = 0.0
high = 8.0
[[vary]]
key = "vehicle.controls.payload_kg"
dist = "normal"
mean = 100.0
std = 40.0
min = 0.0
[[metric]]
name = "max_load_factor"
max = "load_factor"
[[metric]]
name = "h_end"
end = "h_agl_m"
"""


@pytest.fixture(scope="module")
def cluster():
    c = cluster_utils.Cluster(
        initialize_head=True,
        head_node_args={
            "num_cpus": 1,
            "object_store_memory": 80 * 2**20,
            "include_dashboard": False,
        },
    )
    c.add_node(num_cpus=1, object_store_memory=80 * 2**20)
    c.wait_for_nodes()
    try:
        yield c
    finally:
        c.shutdown()


def _sweep(tmp_path, *extra, wait=True):
    f = tmp_path / "sweep.toml"
    f.write_text(SWEEP)
    out = tmp_path / f"out{len(list(tmp_path.glob('out*')))}.parquet"
    cmd = [sys.executable, "-m", "sitl.cli", "sweep", str(f), "--out", str(out), "--quiet", *extra]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    return proc, out


def _finish(proc, timeout=900):
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
    finally:
        proc.kill()
    assert proc.returncode == 0, stderr
    return stdout


def _rows(path):
    return pq.read_table(path).to_pylist()


def _same_rows(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert sweep.same_row(x, y), (x, y)


def _batch_workers():
    """Pids of Ray worker processes running a sweep batch now."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            if cmd.startswith(b"ray::_ray_batch"):
                pids.append(int(d.name))
    return pids


@pytest.fixture(scope="module")
def local_rows(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("local")
    proc, out = _sweep(tmp)
    _finish(proc)
    return _rows(out)


def test_a_ray_cluster_gives_the_single_process_rows(cluster, local_rows, tmp_path):
    proc, out = _sweep(tmp_path, "--ray", cluster.address)
    stdout = _finish(proc)
    assert "12 runs" in stdout
    _same_rows(_rows(out), local_rows)
    nodes = [n for n in ray_nodes(cluster) if n["Alive"]]
    assert len(nodes) == 2


def ray_nodes(cluster):
    ray.init(address=cluster.address, log_to_driver=False)
    try:
        return ray.nodes()
    finally:
        ray.shutdown()


def test_a_worker_killed_mid_sweep_loses_no_run(cluster, local_rows, tmp_path):
    proc, out = _sweep(tmp_path, "--ray", cluster.address)
    killed = None
    deadline = time.monotonic() + 300
    while killed is None and proc.poll() is None and time.monotonic() < deadline:
        pids = _batch_workers()
        if pids:
            killed = pids[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.05)
    assert killed is not None, "no batch was seen running"
    _finish(proc)
    _same_rows(_rows(out), local_rows)
