"""Benchmark (not a test): the browser view's update rate, and the physics rate with and
without the view attached.

    .venv/bin/python bench/bench_view.py [--seconds 20] [--chromium]

The C172 in trimmed flight over KUNV (the default scenario, ``--start air``):

1. physics alone at ``--speedup max`` (steps per wall second), then with the view
   attached and no browser, with a WebSocket client reading every frame, and (with
   ``--chromium``) with headless Chromium showing the page;
2. in real time (``--speedup 1``), the frames per second a client receives, and the
   view's own counters (frames sent, dropped).
"""

import argparse
import asyncio
import json
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bridge import view as V  # noqa: E402
from sitl.runtime import scenario  # noqa: E402
from sitl.runtime.loop import Loop  # noqa: E402
from sitl.runtime.sim import Simulation  # noqa: E402


class Client:
    def __init__(self, url):
        self.url = url
        self.frames = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        import tornado.websocket

        async def go():
            ws = await tornado.websocket.websocket_connect(self.url, max_message_size=1 << 26)
            while not self.stop.is_set():
                try:
                    m = await asyncio.wait_for(ws.read_message(), 0.5)
                except TimeoutError:
                    continue
                if m is None:
                    break
                if isinstance(m, str) and json.loads(m)["type"] == "frame":
                    self.frames.append(time.monotonic())
            ws.close()

        asyncio.run(go())

    def rate(self, t0, t1):
        f = [t for t in self.frames if t0 <= t <= t1]
        return (len(f) - 1) / (f[-1] - f[0]) if len(f) > 2 else 0.0

    def close(self):
        self.stop.set()
        self.thread.join(10)


def run(seconds, speedup, with_view, client=False, chromium=False):
    sim = Simulation(scenario.load("default", start="air"))
    loop = Loop(sim, rate_hz=50.0, speedup=speedup)
    view = c = browser = None
    if with_view:
        view = V.View(sim, loop, port=0)
        loop.outputs.append(view)
        if client:
            c = Client(view.url.replace("http://", "ws://") + "ws")
    sim.step(0)  # the compiled kernels loaded before the clock starts
    thread = threading.Thread(target=loop.run, args=(None if speedup == float("inf") else 3600.0,))
    thread.daemon = True
    thread.start()
    if chromium:
        sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
        from test_view import Chromium

        browser = Chromium(view.url + "?camera=chase")
        browser.wait_frames(10)
    time.sleep(1.0)  # past the first frames
    s0, w0 = sim.steps, time.monotonic()
    time.sleep(seconds)
    s1, w1 = sim.steps, time.monotonic()
    stats = view.stats() if view is not None else None
    loop.stop().wait(30)
    steps = s1 - s0
    out = {"steps_per_s": steps / (w1 - w0), "x_real_time": steps * sim.dt_s / (w1 - w0)}
    if c is not None:
        out["client_fps"] = c.rate(w0 + 1.0, w1)
        c.close()
    if browser is not None:
        out["page_frames"] = json.loads(browser.eval("JSON.stringify(window.sitl)"))["frames"]
        browser.close()
    if view is not None:
        out["view"] = stats
        view.close()
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=15.0)
    p.add_argument("--chromium", action="store_true", help="also with headless Chromium")
    a = p.parse_args()
    inf = float("inf")
    rows = [
        ("physics alone, --speedup max", run(a.seconds, inf, False)),
        ("with the view, no browser", run(a.seconds, inf, True)),
        ("with the view and a WebSocket client", run(a.seconds, inf, True, client=True)),
    ]
    if a.chromium:
        rows.append(
            ("with the view and headless Chromium", run(a.seconds, inf, True, chromium=True))
        )
    print(f"{'max speed':44s} {'steps/s':>10s} {'x real time':>12s} {'client fps':>11s}")
    for name, r in rows:
        fps = f"{r['client_fps']:11.1f}" if "client_fps" in r else f"{'':11s}"
        print(f"{name:44s} {r['steps_per_s']:10.0f} {r['x_real_time']:12.1f} {fps}")
    base = rows[0][1]["steps_per_s"]
    for name, r in rows[1:]:
        print(f"  {name}: physics at {100 * r['steps_per_s'] / base:.0f} % of alone")
    rt = run(a.seconds, 1.0, True, client=True)
    print(
        f"real time (--speedup 1), one client: {rt['client_fps']:.1f} frames/s received, "
        f"x{rt['x_real_time']:.3f} real time; view {rt['view']}"
    )


if __name__ == "__main__":
    main()
