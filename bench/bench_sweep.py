"""Sweep benchmark (not a test): runs per second of `sitl sweep` in one process, on 2
local Ray workers, and on a Ray cluster of a head and a second node on this machine.

    .venv/bin/python bench/bench_sweep.py [--runs 400] [--batch-size 50] [--sweep c172_takeoff]

Each figure is the whole sweep's wall time (start-up of the workers included) over
its runs; the three must give the same rows (checked). For a real multi-machine
cluster, give its address: ``--cluster HOST:6379``.
"""

import argparse
import time

from sitl.tools import sweep


def _same(a, b):
    """The rows of two runs of a sweep are equal, whatever order they came in."""
    key = lambda r: r["run"]  # noqa: E731
    pairs = zip(sorted(a, key=key), sorted(b, key=key), strict=True)
    return all(sweep.same_row(x, y) for x, y in pairs)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sweep", default="c172_takeoff")
    ap.add_argument("--runs", type=int, default=400)
    ap.add_argument("--batch-size", type=int, default=50)
    ap.add_argument(
        "--cluster", help="address of an existing Ray cluster (default: start one here)"
    )
    args = ap.parse_args()
    sw = sweep.load(sweep.resolve(args.sweep))
    sw.batch_size = args.batch_size
    sweep.fly_batch(sw, [0])  # compiled before the clock starts

    t0 = time.perf_counter()
    local = sweep.run_local(sw, args.runs)
    wall = time.perf_counter() - t0
    print(f"1 process:        {args.runs / wall:7.1f} runs/s ({wall:.1f} s)", flush=True)

    t0 = time.perf_counter()
    rows = sweep.run_ray(sw, "local:2", args.runs)
    wall = time.perf_counter() - t0
    same = _same(rows, local)
    print(f"2 local workers:  {args.runs / wall:7.1f} runs/s ({wall:.1f} s), rows equal {same}")

    cluster = None
    address = args.cluster
    if address is None:
        from ray import cluster_utils

        cluster = cluster_utils.Cluster(
            initialize_head=True, head_node_args={"num_cpus": 1, "include_dashboard": False}
        )
        cluster.add_node(num_cpus=1)
        cluster.wait_for_nodes()
        address = cluster.address
    try:
        t0 = time.perf_counter()
        rows = sweep.run_ray(sw, address, args.runs)
        wall = time.perf_counter() - t0
        what = "cluster (2 nodes)" if cluster else f"cluster {address}"
        same = _same(rows, local)
        print(f"{what}: {args.runs / wall:7.1f} runs/s ({wall:.1f} s), rows equal {same}")
    finally:
        if cluster is not None:
            cluster.shutdown()


if __name__ == "__main__":
    main()
