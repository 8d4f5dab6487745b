"""Fly a real autopilot's AUTO mission on our physics and measure it.

``sitl mission`` starts ``sitl run --ardupilot`` and an ArduPlane SITL binary (or
ArduPlane alone on its built-in physics, ``--model plane``), or with ``--px4`` ``sitl
run --px4`` and a PX4 SITL build, uploads a mission over MAVLink (take-off, a left-hand
rectangular circuit, approach on the extended centre line, landing), arms in AUTO and
records the flight until the airplane has stopped on the runway. It prints the figures
and draws the flight as a PNG.

Frames and units
----------------
Runway frame: origin at the threshold the scenario starts on, x (m) along the runway
heading, y (m) to the right of it, h (m) up from the threshold's height. Positions come
from ArduPlane's SIM_STATE message (the physics' own position and attitude, as
ArduPilot received it; lat/lon in deg, alt m MSL), or for PX4 (which has no such
message) from sitl's own CSV log at PX4's times, converted with ArduPilot's own
flat-Earth scaling about the home, so all physics are measured the same way.
Attitude deg, speeds m/s, times s of simulated time (the autopilot's boot clock).
"""

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from bridge.ardupilot_reply import LOCATION_SCALING_M_PER_DEG
from bridge.autopilot import home_text
from sitl.runtime import scenario, vehicle_file

PLANE_MODE_AUTO = 10
MAV_CMD_NAV_TAKEOFF = 22
MAV_CMD_NAV_WAYPOINT = 16
MAV_CMD_NAV_LAND = 21
MAV_CMD_DO_LAND_START = 189
FRAME_GLOBAL_RELATIVE_ALT_INT = 6
FRAME_MISSION = 2  # the frame of commands without a position (DO_*), as PX4 requires
ARM_TIMEOUT_S = 180.0
"""Simulated seconds within which the autopilot must accept to arm, once it may."""
LIGHT_TURBULENCE_W20_MPS = 7.7
"""MIL-F-8785C low-altitude light turbulence: 15 kt wind speed at 20 ft."""


@dataclass
class Circuit:
    """A left- or right-hand rectangular circuit about the runway (runway frame, m).

    The upwind leg ends ``legs_m - final_m`` past the threshold, the downwind leg is
    ``width_m`` to the circuit side, the approach point is ``final_m`` before the
    threshold on the centre line at ``final_h_m``, and the landing aims ``aim_m`` past
    the threshold."""

    legs_m: float
    width_m: float
    height_m: float
    final_m: float
    final_h_m: float
    takeoff_h_m: float
    aim_m: float
    side: str = "left"
    altitude_tolerance_m: float = 25.0
    final_tolerance_m: float = 60.0

    def corners(self):
        """[(x, y, h)] of the upwind end, the downwind start and end, the approach point."""
        s = -1.0 if self.side == "left" else 1.0
        x_up = self.legs_m - self.final_m
        return [
            (x_up, 0.0, self.height_m),
            (x_up, s * self.width_m, self.height_m),
            (-self.final_m, s * self.width_m, self.height_m),
            (-self.final_m, 0.0, self.final_h_m),
        ]


CIRCUITS = {
    "skywalker_2013": Circuit(
        legs_m=600.0,
        width_m=400.0,
        height_m=60.0,
        final_m=300.0,
        final_h_m=25.0,
        takeoff_h_m=30.0,
        aim_m=100.0,
        altitude_tolerance_m=12.0,
        final_tolerance_m=40.0,
    ),
    "c172": Circuit(
        legs_m=2500.0,
        width_m=1500.0,
        height_m=150.0,
        final_m=1200.0,
        final_h_m=75.0,
        takeoff_h_m=60.0,
        aim_m=150.0,
        altitude_tolerance_m=25.0,
        final_tolerance_m=60.0,
    ),
}
"""The circuits flown (issue 14's table); a vehicle not listed flies the C172's."""


def circuit_for(vehicle):
    base = Path(str(vehicle)).stem
    for name, c in CIRCUITS.items():
        if base == name or base.startswith(name + "_"):
            return c
    return CIRCUITS["c172"]


# ------------------------------------------------------------------ geometry
@dataclass
class Runway:
    """The threshold (deg, deg, m MSL), the heading (deg true) and the runway's size (m)."""

    lat_deg: float
    lon_deg: float
    alt_m: float
    heading_deg: float
    length_m: float = 2042.0
    width_m: float = 45.7

    def to_runway(self, lat_deg, lon_deg):
        """(x, y) in the runway frame (m) of latitudes/longitudes (deg, arrays), by
        ArduPilot's flat-Earth scaling about the threshold."""
        north = (np.asarray(lat_deg) - self.lat_deg) * LOCATION_SCALING_M_PER_DEG
        east = (
            (np.asarray(lon_deg) - self.lon_deg)
            * LOCATION_SCALING_M_PER_DEG
            * np.cos(np.radians((np.asarray(lat_deg) + self.lat_deg) / 2.0))
        )
        h = math.radians(self.heading_deg)
        return north * math.cos(h) + east * math.sin(h), -north * math.sin(h) + east * math.cos(h)

    def to_latlon(self, x_m, y_m):
        """(lat_deg, lon_deg) of a runway-frame point (the inverse of :meth:`to_runway`)."""
        h = math.radians(self.heading_deg)
        north = x_m * math.cos(h) - y_m * math.sin(h)
        east = x_m * math.sin(h) + y_m * math.cos(h)
        lat = self.lat_deg + north / LOCATION_SCALING_M_PER_DEG
        lon = self.lon_deg + east / (
            LOCATION_SCALING_M_PER_DEG * math.cos(math.radians((lat + self.lat_deg) / 2.0))
        )
        return lat, lon


def mission_items(runway, circuit, autopilot="arduplane"):
    """The mission as [(command, x_m, y_m, h_m, param1)] in the runway frame; h above
    the threshold. ArduPlane's item 0 is its home; PX4 has none and climbs out towards
    its take-off item's position, here the upwind end. DO_LAND_START comes before the
    approach point."""
    corners = circuit.corners()
    if autopilot == "px4":
        items = [(MAV_CMD_NAV_TAKEOFF, corners[0][0], 0.0, circuit.takeoff_h_m, 0.0)]
    else:
        items = [(MAV_CMD_NAV_WAYPOINT, 0.0, 0.0, 0.0, 0.0)]  # seq 0: home
        items.append((MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, circuit.takeoff_h_m, 10.0))
    for x, y, h in corners[:3]:
        items.append((MAV_CMD_NAV_WAYPOINT, x, y, h, 0.0))
    items.append((MAV_CMD_DO_LAND_START, 0.0, 0.0, 0.0, 0.0))
    x, y, h = corners[3]
    items.append((MAV_CMD_NAV_WAYPOINT, x, y, h, 0.0))
    items.append((MAV_CMD_NAV_LAND, circuit.aim_m, 0.0, 0.0, 0.0))
    return items


# ------------------------------------------------------------------ the record
FAR_M = 100e3
"""Samples farther than this from the threshold (m) are ArduPlane's boot placeholders
(see :func:`_fly_mission`)."""


@dataclass
class Flight:
    """One flight, sampled at the autopilot's SIM_STATE rate (arrays of equal length)."""

    t_s: np.ndarray
    x_m: np.ndarray
    y_m: np.ndarray
    h_m: np.ndarray  # above the threshold
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    groundspeed_mps: np.ndarray
    airspeed_mps: np.ndarray  # the autopilot's estimate (VFR_HUD)
    vd_mps: np.ndarray
    seq: np.ndarray  # mission item being flown
    armed: np.ndarray
    gps_fix: np.ndarray  # the autopilot's GPS fix type (GPS_RAW_INT: 0-1 none, 3 3D)
    messages: list = field(default_factory=list)  # (t_s, text) of STATUSTEXT

    def save(self, path):
        np.savez_compressed(
            path,
            **{k: v for k, v in asdict(self).items() if k != "messages"},
            messages=np.array([f"{t:.2f} {m}" for t, m in self.messages]),
        )


def parked_height(flight):
    """The height (m, above the threshold) the flight starts at, parked on its gear."""
    return float(np.median(flight.h_m[:20]))


def figures(flight, circuit, runway, items):
    """The flight's figures (dict); see the README's "Flying ArduPlane"."""
    f = flight
    agl = f.h_m - parked_height(f)
    out = {"samples": int(len(f.t_s))}
    armed_at = np.flatnonzero(f.armed)
    t_arm = float(f.t_s[armed_at[0]]) if len(armed_at) else float("nan")
    airborne = np.flatnonzero(agl > 1.0)
    if len(airborne) == 0:
        out["airborne"] = False
        return out
    out["airborne"] = True
    i_lift = airborne[0]
    i_arm = armed_at[0] if len(armed_at) else 0
    out["takeoff_roll_m"] = float(
        np.hypot(f.x_m[i_lift] - f.x_m[i_arm], f.y_m[i_lift] - f.y_m[i_arm])
    )
    out["liftoff_airspeed_mps"] = float(f.airspeed_mps[i_lift])
    flown = slice(i_arm, None)  # attitude from arming on (parked, gusts rock a light one)
    out["max_bank_deg"] = float(np.max(np.abs(f.roll_deg[flown])))
    out["pitch_min_deg"] = float(np.min(f.pitch_deg[flown]))
    out["pitch_max_deg"] = float(np.max(f.pitch_deg[flown]))
    out["max_height_m"] = float(np.max(agl))
    seq_land_start = next(i for i, it in enumerate(items) if it[0] == MAV_CMD_DO_LAND_START)
    seq_land = len(items) - 1
    # back on the ground between the climb-out (5 m up) and the landing leg: a scrape
    up = np.flatnonzero(agl > 5.0)
    between = np.zeros_like(f.armed)
    if len(up):
        between[up[0] :] = True
    between &= f.seq < seq_land
    low = between & (agl < 0.5)
    dt = np.diff(f.t_s, prepend=f.t_s[0])
    out["ground_contact_in_flight_s"] = float(np.sum(dt[low]))
    # circuit legs at height: from the first time within 3 m of it until the approach
    legs = f.seq < seq_land_start
    reached = np.flatnonzero(legs & (np.abs(agl - circuit.height_m) < 3.0))
    if len(reached):
        on = np.zeros_like(legs)
        on[reached[0] :] = True
        on &= legs
        err = agl[on] - circuit.height_m
        out["legs_altitude_error_m"] = [float(np.min(err)), float(np.max(err))]
    else:
        out["legs_altitude_error_m"] = None
    # established final: on the landing leg, from half the final to 100 m out
    fin = (f.seq >= seq_land) & (f.x_m > -0.5 * circuit.final_m) & (f.x_m < -100.0)
    fin &= agl > 2.0
    out["final_max_offset_m"] = float(np.max(np.abs(f.y_m[fin]))) if fin.any() else None
    # touch-down: back on the ground in the landing leg
    down = np.flatnonzero((f.seq >= seq_land) & (np.arange(len(agl)) > i_lift) & (agl < 0.15))
    if len(down):
        i = down[0]
        out["touchdown_x_m"] = float(f.x_m[i])
        out["touchdown_y_m"] = float(f.y_m[i])
        out["touchdown_sink_mps"] = float(np.max(f.vd_mps[max(0, i - 5) : i + 1]))
        still = np.flatnonzero((np.arange(len(agl)) > i) & (f.groundspeed_mps < 0.3))
        j = still[0] if len(still) else len(agl) - 1
        out["stopped"] = bool(len(still))
        out["stop_x_m"] = float(f.x_m[j])
        out["stop_y_m"] = float(f.y_m[j])
        out["time_to_stop_s"] = float(f.t_s[j] - t_arm)
        out["on_runway"] = bool(
            0.0 <= out["touchdown_x_m"] <= runway.length_m
            and abs(out["touchdown_y_m"]) <= runway.width_m / 2.0
        )
    else:
        out["touchdown_x_m"] = None
    return out


def track_distance(a, b):
    """(largest horizontal, largest vertical) distance (m) between two flights' tracks,
    both ways: each point's horizontal distance to the nearest point of the other track
    flying the same mission item (so that the take-off and the landing over the same
    runway are not compared), and the height difference to that point."""
    worst_h = worst_v = 0.0
    for p, q in ((a, b), (b, a)):
        for seq in np.unique(p.seq):
            mine, theirs = np.flatnonzero(p.seq == seq), np.flatnonzero(q.seq == seq)
            if len(theirs) == 0:
                continue
            for block in np.array_split(mine, max(1, len(mine) // 256)):
                dx = p.x_m[block, None] - q.x_m[None, theirs]
                dy = p.y_m[block, None] - q.y_m[None, theirs]
                d2 = dx * dx + dy * dy
                j = np.argmin(d2, axis=1)
                worst_h = max(worst_h, float(np.sqrt(d2[np.arange(len(j)), j].max())))
                dh = np.abs(p.h_m[block] - q.h_m[theirs[j]])
                worst_v = max(worst_v, float(dh.max()))
    return worst_h, worst_v


def verdict(fig, circuit):
    """[(criterion, passed)] of the mission criteria (issues 14 and 15)."""
    legs = fig.get("legs_altitude_error_m")
    return [
        ("airborne", bool(fig.get("airborne"))),
        (
            "no ground contact from the climb-out to the landing",
            fig.get("ground_contact_in_flight_s", 99.0) == 0.0,
        ),
        ("bank within 65 deg", fig.get("max_bank_deg", 99.0) <= 65.0),
        (
            "pitch within -30..+35 deg",
            fig.get("pitch_min_deg", -99.0) >= -30.0 and fig.get("pitch_max_deg", 99.0) <= 35.0,
        ),
        (
            f"altitude on the legs within +-{circuit.altitude_tolerance_m:g} m",
            legs is not None and max(abs(legs[0]), abs(legs[1])) <= circuit.altitude_tolerance_m,
        ),
        (
            f"final within {circuit.final_tolerance_m:g} m of the centre line",
            fig.get("final_max_offset_m") is not None
            and fig["final_max_offset_m"] <= circuit.final_tolerance_m,
        ),
        ("touch-down on the runway", bool(fig.get("on_runway"))),
        (
            "stopped within 25 m of the centre line",
            bool(fig.get("stopped")) and abs(fig.get("stop_y_m", 99.0)) <= 25.0,
        ),
    ]


def plot(flights, runway, circuit, path, title):
    """Track over the runway, and height and airspeed against time, of one or more
    flights ({label: Flight}) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(12, 8.5))
    gs = fig.add_gridspec(2, 2, height_ratios=[1.3, 1])
    ax = fig.add_subplot(gs[0, :])
    w = runway.width_m / 2.0
    ax.fill([0, runway.length_m, runway.length_m, 0], [-w, -w, w, w], color="0.6", label="runway")
    cx = [0.0] + [c[0] for c in circuit.corners()] + [circuit.aim_m]
    cy = [0.0] + [c[1] for c in circuit.corners()] + [0.0]
    ax.plot(cx, cy, "k:", lw=1, label="mission")
    for label, f in flights.items():
        ax.plot(f.x_m, f.y_m, lw=1.2, label=label)
    ax.set_xlabel("x along the runway heading from the threshold (m)")
    ax.set_ylabel("y right of the centre line (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.invert_yaxis()
    ax.grid(True, lw=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    a1 = fig.add_subplot(gs[1, 0])
    a2 = fig.add_subplot(gs[1, 1])
    for label, f in flights.items():
        h0 = parked_height(f)
        armed = np.flatnonzero(f.armed)
        t0 = f.t_s[armed[0]] if len(armed) else f.t_s[0]
        keep = f.t_s >= t0 - 5.0  # before that, the autopilot's boot
        a1.plot(f.t_s[keep] - t0, f.h_m[keep] - h0, lw=1, label=label)
        a2.plot(f.t_s[keep] - t0, f.airspeed_mps[keep], lw=1, label=label)
    a1.axhline(circuit.height_m, color="k", ls=":", lw=0.8, label="circuit height")
    a1.set_xlabel("time from arming (s)")
    a1.set_ylabel("height above the runway (m)")
    a2.set_xlabel("time from arming (s)")
    a2.set_ylabel("airspeed, autopilot estimate (m/s)")
    for a in (a1, a2):
        a.grid(True, lw=0.3)
        a.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ------------------------------------------------------------------ processes
def param_file(vehicle):
    """The vehicle's own ArduPlane parameter file (absolute path)."""
    path = vehicle_file.load(vehicle).autopilot_params("arduplane")
    if path is None:
        raise ValueError(f"{vehicle_file.resolve(vehicle)}: no ArduPlane parameter file beside it")
    return path


def _scenario_text(wind_mps, wind_from_deg, turbulence_w20_mps, seed):
    """A scenario file: the default KUNV runway-24 start with this wind."""
    base = (scenario.SCENARIO_DIR / "default.toml").read_text()
    head, _, rest = base.partition("[wind]")
    _, _, vehicles = rest.partition("[[vehicle]]")
    return (
        head.replace("[simulation]", f"[simulation]\nseed = {int(seed)}")
        + f"[wind]\nspeed_mps = {wind_mps!r}\nfrom_deg = {wind_from_deg!r}\n\n"
        + f"[turbulence]\nw20_mps = {turbulence_w20_mps!r}\n\n[[vehicle]]"
        + vehicles
    )


class Procs:
    """The processes of one flight, ended (process group) on close."""

    def __init__(self):
        self.procs = []

    def start(self, argv, log_path, cwd=None, env=None):
        out = open(log_path, "w")  # noqa: SIM115 - closed with the process
        p = subprocess.Popen(
            argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            cwd=cwd,
            env=env,
            start_new_session=True,
        )
        p._log = out
        self.procs.append(p)
        return p

    def kill(self, p):
        """End one process now (SIGKILL to its group), as a crash would."""
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        p._log.close()
        self.procs.remove(p)

    def close(self):
        for p in reversed(self.procs):
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGINT)
        deadline = time.monotonic() + 5.0
        for p in reversed(self.procs):
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()
            p._log.close()
        self.procs = []


def _wait_for_lines(path, text, proc, n, timeout_s):
    """The first n lines of the log at ``path`` that hold ``text``, once there are n."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[0]} exited ({proc.returncode}); see {path}")
        lines = [ln for ln in Path(path).read_text(errors="replace").splitlines() if text in ln]
        if len(lines) >= n:
            return lines[:n]
        time.sleep(0.1)
    raise TimeoutError(f"fewer than {n} lines with {text!r} in {path} after {timeout_s:g} s")


@dataclass
class Options:
    arduplane: str | None = None  # the ArduPlane binary, or
    px4_build: str | None = None  # a PX4 px4_sitl_default build folder
    vehicle: str = "c172"
    builtin_model: str | None = None  # e.g. "plane": ArduPilot's own physics
    params: list = field(default_factory=list)  # parameter files, loaded in order
    sim_rate_hz: int | None = None
    """ArduPlane's SIM_RATE_HZ (physics frames per simulated second; sitl's
    --ardupilot-rate with it, one physics step a frame); None: the parameter files'
    own (ArduPilot's 1200 when they set none), which sitl follows too."""
    wind_mps: float = 2.5
    wind_from_deg: float = 240.0
    turbulence_w20_mps: float = 0.0
    seed: int = 1
    speedup: float = 20.0
    instance: int = 0
    vehicles: int = 1  # airplanes flying at once (sitl run --vehicles), one ArduPlane each
    restart_after_s: float | None = None
    """Kill the (first) ArduPlane this long after arming and start a new one, which flies
    the mission again from the start (sitl resets the airplane on ArduPlane's restart)."""
    restart_sim_after_s: float | None = None
    """Kill sitl this long after ArduPlane's boot (before the mission) and start it
    again under the running ArduPlane."""
    failures: list = field(default_factory=list)
    """[(t_s after arming, {cmd/fail arguments})], injected through sitl's Zenoh endpoint
    into the first airplane, e.g. (60.0, {"failure": "sensor", "sensor": "gps"})."""
    timeout_s: float = 900.0  # simulated
    workdir: str | None = None


def fly(opt, runway=None, circuit=None, log=print):
    """Fly the mission once; returns (Flight, figures, runway, circuit, items) of the
    first airplane. With ``opt.vehicles`` > 1, see :func:`fly_all`."""
    flights, figs, runway, circuit, items = fly_all(opt, runway, circuit, log)
    return flights[0], figs[0], runway, circuit, items


def fly_all(opt, runway=None, circuit=None, log=print):
    """Fly the mission with ``opt.vehicles`` airplanes at once, one ArduPlane each (each
    from its own home: the airplanes behind the first start 30 m apart behind it);
    returns ([Flight], [figures], runway, circuit, items), runway the first's home."""
    from pymavlink import mavutil

    circuit = circuit or circuit_for(opt.vehicle)
    if opt.px4_build:
        return _fly_all_px4(opt, circuit, log)
    work = Path(opt.workdir or tempfile.mkdtemp(prefix="sitl-mission-"))
    work.mkdir(parents=True, exist_ok=True)
    procs = Procs()
    inject = None
    try:
        if opt.builtin_model is None:
            rate = [] if opt.sim_rate_hz is None else ["--ardupilot-rate", str(opt.sim_rate_hz)]
            argv, zenoh_at = _sitl_argv(opt, work, ["--ardupilot", *rate])
            sim = procs.start(argv, work / "sitl.log")
            lines = _wait_for_lines(
                work / "sitl.log", "arduplane --model JSON", sim, opt.vehicles, 180.0
            )
            homes = [line.split("--home ")[1].split()[0] for line in lines]
            model = "JSON:127.0.0.1"
        else:
            if runway is None:
                raise ValueError("a built-in model needs the runway (home) given")
            if opt.failures:
                raise ValueError("failures are injected through sitl, not a built-in model")
            zenoh_at = None
            threshold = (runway.lat_deg, runway.lon_deg, runway.alt_m, runway.heading_deg)
            homes = [home_text(threshold)] * opt.vehicles
            model = opt.builtin_model
        lat, lon, alt, hdg = (float(v) for v in homes[0].split(","))
        runway = runway or Runway(lat, lon, alt, hdg)
        params = [str(Path(p).resolve()) for p in opt.params] or [str(param_file(opt.vehicle))]
        if opt.sim_rate_hz is not None:
            from bridge.ardupilot import write_sim_rate

            params.append(str(write_sim_rate(work, opt.sim_rate_hz)))
        items = mission_items(runway, circuit)

        def start_arduplane(k, suffix=""):
            i = opt.instance + k
            cwd = work / f"arduplane{i}"  # its eeprom.bin and logs
            cwd.mkdir(exist_ok=True)
            ap = procs.start(
                [opt.arduplane, "--model", model, f"-I{i}", "--home", homes[k]]
                + ["--defaults", ",".join(params), "--speedup", f"{opt.speedup:g}", "-w"]
                + [f"--sysid={k + 1}"],
                work / f"arduplane{i}{suffix}.log",
                cwd=cwd,
            )
            return i, ap

        # all started before any is connected: lockstep waits for every one
        aps = [start_arduplane(k) for k in range(len(homes))]
        links = [_connect(mavutil, 5760 + 10 * i, ap, work / f"arduplane{i}.log") for i, ap in aps]
        links = [_heartbeat(m, 5760 + 10 * i) for m, (i, _) in zip(links, aps, strict=True)]
        if opt.restart_sim_after_s is not None and opt.builtin_model is None:
            # sitl dies under a running ArduPlane and is started again: ArduPlane sees
            # the physics time go back ("Detected physics reset") and flies on
            _wait_boot(links[0], opt.restart_sim_after_s)
            procs.kill(sim)
            sim = procs.start(argv, work / "sitl-restarted.log")
            _wait_for_lines(
                work / "sitl-restarted.log", "arduplane --model JSON", sim, opt.vehicles, 180.0
            )
            log(
                f"  sitl killed {opt.restart_sim_after_s:g} s after ArduPlane's boot, started again"
            )
        inject = _Injector(zenoh_at, f"mission{os.getpid()}", log) if zenoh_at else None

        def one(k):
            say = log if opt.vehicles == 1 else (lambda text: log(f"[{k}] {text}"))
            fail = inject if k == 0 else None
            if opt.restart_after_s is not None and k == 0:
                # ArduPlane dies in flight: sitl puts the airplane back where it
                # started, and a new ArduPlane flies the whole mission from there
                _fly_mission(links[k], mavutil, runway, items, opt, say, fail, opt.restart_after_s)
                links[k].close()
                procs.kill(aps[k][1])
                i, ap = start_arduplane(k, "-restarted")
                say(f"  ArduPlane {i} killed and started again")
                log_path = work / f"arduplane{i}-restarted.log"
                links[k] = _heartbeat(_connect(mavutil, 5760 + 10 * i, ap, log_path), 5760 + 10 * i)
            return _fly_mission(links[k], mavutil, runway, items, opt, say, fail)

        results = _each(len(links), one)
        for k, flight in enumerate(results):
            flight.save(work / f"flight{k}.npz")
        figs = [figures(f, circuit, runway, items) for f in results]
        return results, figs, runway, circuit, items
    finally:
        if inject is not None:
            inject.close()
        procs.close()


PX4_TECS_SLEW_MPS = 3.0
"""The rate PX4 v1.17's TECS altitude reference was seen to slew at from boot, with the
c172 and skywalker_2013 parameter files (FW_T_CLMB_MAX 3 and 5, FW_T_CLMB_R_SP 2.5 and 3)."""
PX4_LINE = "PX4_SYS_AUTOSTART="
PX4_CLOCK_OFFSET_S = 1.0
"""PX4's boot clock in lockstep is the HIL_SENSOR time_usec, T0_US (1 s) + sitl's time."""


def px4_command(build, instance):
    """argv of PX4 SITL instance ``instance`` from a px4_sitl_default build folder (run
    in a working folder of its own: its parameters.bson, logs and dataman live there)."""
    build = Path(build)
    return [str(build / "bin" / "px4"), "-i", str(instance), "-d", str(build / "etc")]


def px4_ready_s(params, field_elevation_m):
    """PX4's boot time (s) from which it may take off: its TECS altitude reference starts
    at 0 m MSL at boot, before the estimator has its origin, and slews to the airplane's
    altitude (PX4 issue 25473; v1.17 does not reset it in AUTO modes), at no more than
    FW_T_CLMB_MAX, FW_T_CLMB_R_SP and :data:`PX4_TECS_SLEW_MPS`. Taking off before then,
    PX4 dives after the climb-out towards that reference."""
    v = {p.name: p.value for p in params}
    rate = min(v.get("FW_T_CLMB_MAX", 5.0), v.get("FW_T_CLMB_R_SP", 3.0), PX4_TECS_SLEW_MPS)
    return 5.0 + 1.2 * max(0.0, field_elevation_m) / max(rate, 0.5)


def _px4_start(line):
    """(SYS_AUTOSTART, SIM_MODEL, params file) of a ``sitl run --px4`` start line."""
    fields = dict(f.split("=", 1) for f in line.split(": ", 2)[-1].split())
    return fields["PX4_SYS_AUTOSTART"], fields["PX4_SIM_MODEL"], fields["params"]


def _fly_all_px4(opt, circuit, log):
    """:func:`fly_all` with PX4: sitl run --px4, one PX4 per airplane with its
    parameter file loaded over MAVLink, the truth track from sitl's log."""
    from pymavlink import mavutil

    from bridge import px4_params

    work = Path(opt.workdir or tempfile.mkdtemp(prefix="sitl-mission-"))
    work.mkdir(parents=True, exist_ok=True)
    procs = Procs()
    inject = None
    links = []
    try:
        argv, zenoh_at = _sitl_argv(opt, work, ["--px4", "--no-mavlink", "--log-rate", "20"])
        sim = procs.start(argv, work / "sitl.log")
        starts = _wait_for_lines(work / "sitl.log", PX4_LINE, sim, opt.vehicles, 180.0)
        homes = _wait_for_lines(work / "sitl.log", ": --home ", sim, opt.vehicles, 10.0)
        names = [ln.split("(")[1].split(")")[0] for ln in starts]
        lat, lon, alt, hdg = (float(v) for v in homes[0].split("--home ")[1].split(","))
        runway = Runway(lat, lon, alt, hdg)
        autostart, model, default_params = _px4_start(starts[0])
        params = [Path(p).resolve() for p in opt.params] or [Path(default_params)]
        entries = [e for path in params for e in px4_params.read(path)]
        items = mission_items(runway, circuit, "px4")
        arm_after_s = px4_ready_s(entries, runway.alt_m)

        def start_px4(k, suffix=""):
            i = opt.instance + k
            cwd = work / f"px4_{i}"
            cwd.mkdir(exist_ok=True)
            env = dict(os.environ, PX4_SYS_AUTOSTART=autostart, PX4_SIM_MODEL=model)
            return procs.start(
                px4_command(opt.px4_build, i), work / f"px4_{i}{suffix}.log", cwd, env
            )

        def link_to(k):
            i = opt.instance + k
            port = px4_params.ONBOARD_PORT + i
            link = px4_params.connect(f"udpin:127.0.0.1:{port}", timeout_s=120.0)
            refused = px4_params.load(link, entries)
            if refused:
                raise RuntimeError(f"PX4 {i} refused parameters: {refused}")
            log(f"  PX4 {i}: {len(entries)} parameters from {', '.join(map(str, params))}")
            return link

        pxs = [start_px4(k) for k in range(opt.vehicles)]
        links = [link_to(k) for k in range(opt.vehicles)]
        inject = _Injector(zenoh_at, f"mission{os.getpid()}", log) if zenoh_at else None

        def one(k):
            say = log if opt.vehicles == 1 else (lambda text: log(f"[{k}] {text}"))
            fail = inject if k == 0 else None
            if opt.restart_after_s is not None and k == 0:
                # PX4 dies in flight; a new one (the same parameters, kept in its
                # parameters.bson) flies the whole mission from where sitl resets. Its
                # clock starts where the old one stopped (lockstep holds the time) and
                # it is ready arm_after_s after that start, not after time zero
                before = _fly_mission(
                    links[k],
                    mavutil,
                    runway,
                    items,
                    opt,
                    say,
                    fail,
                    opt.restart_after_s,
                    "px4",
                    arm_after_s,
                )
                links[k].close()
                procs.kill(pxs[k])
                pxs[k] = start_px4(k, "-restarted")
                say(f"  PX4 {opt.instance + k} killed and started again")
                links[k] = link_to(k)
                restart_s = float(before.t_s[-1]) if len(before.t_s) else 0.0
                ready_s = restart_s + arm_after_s
            else:
                ready_s = arm_after_s
            return _fly_mission(
                links[k], mavutil, runway, items, opt, say, fail, None, "px4", ready_s
            )

        results = _each(len(links), one)
    finally:
        if inject is not None:
            inject.close()
        for link in links:
            link.close()
        procs.close()
    truth = _read_log(work / "sitl.csv")
    flights = [
        _truth_flight(est, truth.get(name, truth.get(None)), runway)
        for est, name in zip(results, names, strict=True)
    ]
    for k, (flight, est) in enumerate(zip(flights, results, strict=True)):
        flight.save(work / f"flight{k}.npz")
        est.save(work / f"estimate{k}.npz")  # PX4's own estimate, for comparison
    figs = [figures(f, circuit, runway, items) for f in flights]
    return flights, figs, runway, circuit, items


def _read_log(path):
    """{vehicle name (None with one vehicle): {column: array}} of a sitl CSV log."""
    import csv

    with open(path, newline="") as f:
        rows = csv.reader(f)
        head = next(rows)
        data = {}
        multi = "vehicle" in head
        for row in rows:
            key = row[1] if multi else None
            data.setdefault(key, []).append(row)
    out = {}
    for key, rows in data.items():
        cols = {}
        for j, name in enumerate(head):
            if name != "vehicle":
                cols[name] = np.array([float(r[j]) for r in rows])
        out[key] = cols
    return out


def _truth_flight(est, log, runway):
    """The Flight of sitl's own state (``log``: the CSV columns of this airplane) at the
    autopilot's record ``est`` times: positions, attitude and speeds from the physics,
    airspeed, mission item, armed and GPS fix from the autopilot."""
    t_sim = est.t_s - PX4_CLOCK_OFFSET_S
    keep = (log["t_s"] >= t_sim[0]) & (log["t_s"] <= t_sim[-1])
    t = log["t_s"][keep]
    j = np.clip(np.searchsorted(t_sim, t, side="right") - 1, 0, len(t_sim) - 1)
    x, y = runway.to_runway(log["lat_deg"][keep], log["lon_deg"][keep])
    return Flight(
        t_s=t + PX4_CLOCK_OFFSET_S,
        x_m=x,
        y_m=y,
        h_m=log["h_msl_m"][keep] - runway.alt_m,
        roll_deg=log["roll_deg"][keep],
        pitch_deg=log["pitch_deg"][keep],
        groundspeed_mps=np.hypot(log["vn_mps"][keep], log["ve_mps"][keep]),
        airspeed_mps=est.airspeed_mps[j],
        vd_mps=log["vd_mps"][keep],
        seq=est.seq[j],
        armed=est.armed[j],
        gps_fix=est.gps_fix[j],
        messages=est.messages,
    )


def _sitl_argv(opt, work, autopilot_args):
    """(argv of ``sitl run`` for the mission, its Zenoh endpoint or None): the scenario
    written to ``work`` with the options' wind, the vehicles, the CSV log, Zenoh only
    when failures are to be injected, plus ``autopilot_args`` (e.g. ["--px4"])."""
    scen = work / "scenario.toml"
    scen.write_text(
        _scenario_text(opt.wind_mps, opt.wind_from_deg, opt.turbulence_w20_mps, opt.seed)
    )
    argv = [sys.executable, "-m", "sitl.cli", "run", "--scenario", str(scen), *autopilot_args]
    argv += ["--vehicle", opt.vehicle, "--instance", str(opt.instance)]
    argv += ["--vehicles", str(opt.vehicles), "--no-view", "--no-progress"]
    argv += ["--log", str(work / "sitl.csv")]
    if not opt.failures:
        return argv + ["--no-zenoh"], None
    zenoh_at = f"tcp/127.0.0.1:{_free_tcp_port()}"
    return argv + ["--zenoh-listen", zenoh_at, "--sim-name", f"mission{os.getpid()}"], zenoh_at


def _each(n, fly_one):
    """[fly_one(k) for k = 0..n-1], each run in a thread of its own, all at once; raises
    the first exception (in k order) any of them raised."""
    results = [None] * n

    def run(k):
        try:
            results[k] = fly_one(k)
        except Exception as exc:  # noqa: BLE001 - raised below, in the caller's thread
            results[k] = exc

    threads = [threading.Thread(target=run, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for r in results:
        if isinstance(r, Exception):
            raise r
    return results


def _free_tcp_port():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Injector:
    """Sends cmd/fail to sitl's first vehicle over Zenoh, off the caller's thread."""

    def __init__(self, endpoint, sim_name, log):
        from bridge import zenoh_client

        self.client = zenoh_client.Client([endpoint], timeout_s=10.0)
        self.sim_name, self.log = sim_name, log
        self.threads = []

    def __call__(self, t_s, args):
        def send():
            try:
                names = [v for s, v in self.client.vehicles(self.sim_name) if s == self.sim_name]
                reply = self.client.command(self.sim_name, names[0], "fail", **args)
                self.log(f"  {t_s:7.1f} s  injected {args}: {reply.get('failures')}")
            except Exception as exc:  # noqa: BLE001 - reported, the flight goes on
                self.log(f"  {t_s:7.1f} s  could not inject {args}: {exc}")

        t = threading.Thread(target=send, daemon=True)
        t.start()
        self.threads.append(t)

    def close(self):
        for t in self.threads:
            t.join(15.0)
        self.client.close()


def _connect(mavutil, port, ap, log_path):
    """A MAVLink link to ArduPlane's SERIAL0 (TCP), once it accepts the connection."""
    end = time.monotonic() + 60.0
    while True:
        if ap.poll() is not None:
            raise RuntimeError(f"ArduPlane exited ({ap.returncode}); see {log_path}")
        try:
            return mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=250, retries=0)
        except OSError:
            if time.monotonic() > end:
                raise TimeoutError(f"ArduPlane accepts no connection on TCP {port}") from None
            time.sleep(0.5)


def _wait_boot(m, boot_s, timeout_s=300.0):
    """Read link m until the autopilot's boot clock (SYSTEM_TIME) passes boot_s."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        msg = m.recv_match(type="SYSTEM_TIME", blocking=True, timeout=1)
        if msg is not None and msg.time_boot_ms >= 1000.0 * boot_s:
            return
    raise TimeoutError(f"the autopilot's clock did not reach {boot_s:g} s")


def _heartbeat(m, port, timeout_s=120.0):
    """Wait for the first heartbeat on link m (lockstep: only once every ArduPlane runs)."""
    if m.wait_heartbeat(timeout=timeout_s) is None:
        raise TimeoutError(f"no heartbeat from ArduPlane on TCP {port} in {timeout_s:g} s")
    return m


def _interval(m, mavutil, msg_id, hz):
    m.mav.command_long_send(
        m.target_system,
        m.target_component,
        mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
        0,
        msg_id,
        1e6 / hz,
        0,
        0,
        0,
        0,
        0,
    )


def _upload(m, mavutil, runway, items, timeout_s=120.0):
    """Upload the mission (MISSION_COUNT, then each item the autopilot asks for); the
    count is sent again while the autopilot asks for nothing (a busy one may miss it),
    and the upload starts again when the autopilot gives up on one (an error ACK before
    the last item), up to 3 times."""
    sent = set()
    end = time.monotonic() + timeout_s
    quiet_since = -math.inf
    errors = 0
    while time.monotonic() < end:
        if not sent and time.monotonic() - quiet_since > 5.0:
            m.mav.mission_count_send(m.target_system, m.target_component, len(items), 0)
            quiet_since = time.monotonic()
        msg = m.recv_match(
            type=["MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK"], timeout=1
        )
        if msg is None:
            continue
        if msg.get_type() == "MISSION_ACK":
            if msg.type == 0 and len(sent) == len(items):
                return
            if msg.type != 0:
                errors += 1
                if errors > 3:
                    raise RuntimeError(f"mission upload refused: MISSION_ACK type {msg.type}")
                sent.clear()
                quiet_since = -math.inf  # start again
            continue
        cmd, x, y, h, p1 = items[msg.seq]
        lat, lon = runway.to_latlon(x, y)
        m.mav.mission_item_int_send(
            m.target_system,
            m.target_component,
            msg.seq,
            FRAME_MISSION if cmd == MAV_CMD_DO_LAND_START else FRAME_GLOBAL_RELATIVE_ALT_INT,
            cmd,
            0,
            1,
            p1,
            0,
            0,
            0,
            int(round(lat * 1e7)),
            int(round(lon * 1e7)),
            h,
            0,
        )
        sent.add(msg.seq)
    raise TimeoutError("mission upload: no MISSION_ACK")


STREAMS = {
    # SIM_STATE (the physics as ArduPlane received it), VFR_HUD, MISSION_CURRENT,
    # SYSTEM_TIME, GPS_RAW_INT (message id, Hz)
    "arduplane": ((108, 20), (74, 10), (42, 5), (2, 5), (24, 2)),
    # GLOBAL_POSITION_INT and ATTITUDE (PX4's estimate: the truth comes from sitl's log)
    "px4": ((33, 20), (30, 20), (74, 10), (42, 5), (2, 5), (24, 2)),
}
PX4_AUTO_MISSION = (4 << 16) | (4 << 24)  # PX4 custom mode: main AUTO, sub MISSION


def _fly_mission(
    m,
    mavutil,
    runway,
    items,
    opt,
    log,
    inject=None,
    stop_after_s=None,
    autopilot="arduplane",
    arm_after_s=5.0,
):
    """Upload, arm in AUTO (from the autopilot's boot time ``arm_after_s``) and record
    until stopped after landing (or ``stop_after_s`` after arming, or the timeout);
    returns the Flight (for PX4, of its estimate)."""
    for msg_id, hz in STREAMS[autopilot]:
        _interval(m, mavutil, msg_id, hz)
    rows = []
    messages = []
    state = {"t": 0.0, "seq": 0, "armed": False, "air": 0.0, "fix": 0, "att": (0.0, 0.0)}
    phase = "wait"
    t_next_try = 0.0
    landed_since = None
    said = set()  # messages printed once
    beat_wall = 0.0
    end_wall = time.monotonic() + opt.timeout_s + 120.0  # at least real time
    while time.monotonic() < end_wall:
        if autopilot == "px4" and time.monotonic() > beat_wall:
            # PX4 wants a ground station to arm, and takes it for lost after 10 s of its
            # own time without a heartbeat: 1 Hz of simulated time at the speed-up asked
            # (PX4 ran 10 s ahead of a 1 Hz wall-clock beat on a loaded machine).
            beat_wall = time.monotonic() + 1.0 / max(1.0, opt.speedup)
            m.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, 8, 0, 0, 0)
        msg = m.recv_match(blocking=True, timeout=1)
        if msg is None:
            continue
        kind = msg.get_type()
        if hasattr(msg, "time_boot_ms"):  # SYSTEM_TIME and the rest
            state["t"] = msg.time_boot_ms / 1000.0
        if (
            kind == "HEARTBEAT"
            and msg.get_srcSystem() == m.target_system
            and msg.get_srcComponent() == 1  # MAV_COMP_ID_AUTOPILOT1, not a camera etc.
        ):
            if msg.type != mavutil.mavlink.MAV_TYPE_GCS:
                state["armed"] = bool(msg.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "MISSION_CURRENT":
            state["seq"] = msg.seq
        elif kind == "VFR_HUD":
            state["air"] = msg.airspeed
        elif kind == "GPS_RAW_INT":
            state["fix"] = msg.fix_type
        elif kind == "STATUSTEXT":
            messages.append((state["t"], msg.text))
            if msg.text not in said:
                said.add(msg.text)
                log(f"  {state['t']:7.1f} s  {msg.text}")
        elif kind == "SIM_STATE":
            lat = msg.lat_int / 1e7 if getattr(msg, "lat_int", 0) else msg.lat
            lon = msg.lon_int / 1e7 if getattr(msg, "lon_int", 0) else msg.lon
            rows.append(
                (
                    state["t"],
                    lat,
                    lon,
                    msg.alt,
                    math.degrees(msg.roll),
                    math.degrees(msg.pitch),
                    math.hypot(msg.vn, msg.ve),
                    state["air"],
                    msg.vd,
                    state["seq"],
                    state["armed"],
                    state["fix"],
                )
            )
        elif kind == "ATTITUDE":
            state["att"] = (math.degrees(msg.roll), math.degrees(msg.pitch))
        elif kind == "GLOBAL_POSITION_INT":
            rows.append(
                (
                    state["t"],
                    msg.lat / 1e7,
                    msg.lon / 1e7,
                    msg.alt / 1000.0,
                    *state["att"],
                    math.hypot(msg.vx, msg.vy) / 100.0,
                    state["air"],
                    msg.vz / 100.0,
                    state["seq"],
                    state["armed"],
                    state["fix"],
                )
            )
        if kind in ("SIM_STATE", "GLOBAL_POSITION_INT") and state["t"] > opt.timeout_s:
            log("  timeout")
            break
        if phase == "wait" and state["t"] >= t_next_try and state["t"] > arm_after_s:
            # until the autopilot accepts: upload, AUTO, arm (pre-arm checks as they are)
            t_next_try = state["t"] + 5.0
            if state["seq"] == 0 and not getattr(m, "_uploaded", False):
                _upload(m, mavutil, runway, items)
                m._uploaded = True
                log(f"  {state['t']:7.1f} s  mission of {len(items)} items uploaded")
            m.mav.set_mode_send(
                m.target_system,
                mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                PX4_AUTO_MISSION if autopilot == "px4" else PLANE_MODE_AUTO,
            )
            m.mav.command_long_send(
                m.target_system,
                m.target_component,
                mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                0,
                1,
                0,
                0,
                0,
                0,
                0,
                0,
            )
        if phase == "wait" and state["t"] > arm_after_s + ARM_TIMEOUT_S:
            refusals = [t for _, t in messages if t.startswith(("PreArm", "Arm", "Preflight"))]
            refusals = refusals[-3:]
            raise RuntimeError(f"not armed after {ARM_TIMEOUT_S:g} s: {refusals}")
        if phase == "wait" and state["armed"]:
            phase = "flying"
            t_armed = state["t"]
            due = sorted(opt.failures, key=lambda f: f[0]) if inject else []
            log(f"  {state['t']:7.1f} s  armed in AUTO")
        if phase == "flying" and stop_after_s is not None and state["t"] >= t_armed + stop_after_s:
            log(f"  {state['t']:7.1f} s  stopped recording {stop_after_s:g} s after arming")
            break
        if phase == "flying" and due and state["t"] >= t_armed + due[0][0]:
            inject(state["t"], dict(due.pop(0)[1]))
        if phase == "flying" and rows and state["seq"] >= len(items) - 1:
            gs = rows[-1][6]
            if gs < 0.3 and not state["armed"] or gs < 0.05:
                landed_since = landed_since if landed_since is not None else state["t"]
                if state["t"] - landed_since > 3.0:
                    log(f"  {state['t']:7.1f} s  stopped")
                    break
            else:
                landed_since = None
    if not rows:
        raise RuntimeError(f"no position received from the autopilot ({autopilot})")
    a = np.array(rows, dtype=float)
    x, y = runway.to_runway(a[:, 1], a[:, 2])
    # While ArduPlane boots its SIM_STATE holds placeholders: about (0, 0) deg before
    # its home is set, then a sample or two at the home at 0 m MSL. Neither is this
    # flight's (a runway more than 10 m above the sea cannot be flown 0 m MSL at).
    here = np.hypot(x, y) < FAR_M
    if abs(runway.alt_m) > 10.0:
        here &= np.abs(a[:, 3]) > 1.0
    a, x, y = a[here], x[here], y[here]
    if not len(a):
        raise RuntimeError(f"no position within {FAR_M:g} m of the runway from {autopilot}")
    return Flight(
        t_s=a[:, 0],
        x_m=x,
        y_m=y,
        h_m=a[:, 3] - runway.alt_m,
        roll_deg=a[:, 4],
        pitch_deg=a[:, 5],
        groundspeed_mps=a[:, 6],
        airspeed_mps=a[:, 7],
        vd_mps=a[:, 8],
        seq=a[:, 9].astype(int),
        armed=a[:, 10].astype(bool),
        gps_fix=a[:, 11].astype(int),
        messages=messages,
    )


# ------------------------------------------------------------------ command line
def add_command(sub):
    p = sub.add_parser(
        "mission",
        help="fly an ArduPlane or PX4 AUTO mission (take-off, circuit, landing) and measure it",
    )
    p.add_argument("--arduplane", default=os.environ.get("ARDUPLANE"), help="binary ($ARDUPLANE)")
    p.add_argument(
        "--px4",
        metavar="BUILD",
        nargs="?",
        const=os.environ.get("PX4_BUILD") or "",
        help="fly PX4 instead: its px4_sitl_default build folder (default $PX4_BUILD)",
    )
    p.add_argument("--vehicle", default="c172", help="vehicle file or name (default c172)")
    p.add_argument(
        "--builtin",
        metavar="MODEL",
        help="fly ArduPilot's own physics (e.g. plane) instead of sitl's, for comparison",
    )
    p.add_argument(
        "--anchor",
        metavar="MODEL",
        help="fly the mission on sitl's physics and on ArduPilot's MODEL (e.g. plane), and "
        "compare: each flight's figures and the largest distances between the tracks",
    )
    p.add_argument(
        "--params",
        action="append",
        default=[],
        metavar="FILE",
        help="ArduPlane parameter file(s) in order (default: the vehicle's own)",
    )
    p.add_argument(
        "--sim-rate",
        type=int,
        metavar="HZ",
        help="ArduPlane's SIM_RATE_HZ, physics frames per simulated second (default: the "
        "parameter file's, else 1200)",
    )
    p.add_argument("--wind", type=float, default=2.5, metavar="MPS", help="wind speed")
    p.add_argument("--wind-from", type=float, default=240.0, metavar="DEG", help="true")
    p.add_argument(
        "--turbulence",
        choices=("none", "light"),
        default="none",
        help="Dryden turbulence (light: W20 = 15 kt)",
    )
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--speedup", type=float, default=20.0)
    p.add_argument("--instance", type=int, default=0)
    p.add_argument(
        "--vehicles", type=int, default=1, metavar="N", help="N airplanes at once (sitl's swarm)"
    )
    p.add_argument(
        "--fail",
        action="append",
        default=[],
        type=_failure_arg,
        metavar="T,WHAT",
        help="inject a failure T s after arming through sitl's Zenoh endpoint: WHAT = engine "
        "or a sensor (gps, airspeed, mag, baro, imu, rangefinder); repeatable",
    )
    p.add_argument(
        "--restart-after",
        type=float,
        metavar="S",
        help="kill the autopilot S s after arming and start a new one, which flies it all again",
    )
    p.add_argument(
        "--restart-sim-after",
        type=float,
        metavar="S",
        help="kill sitl S s after ArduPlane's boot and start it again under the same ArduPlane",
    )
    p.add_argument("--timeout", type=float, default=900.0, help="simulated seconds")
    p.add_argument("--workdir", help="keep the logs here (default: a temporary folder)")
    p.add_argument("--png", help="draw the flight here")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.set_defaults(func=main)


def failure(what):
    """cmd/fail arguments of a failure named ``what``: engine, or a sensor (dead)."""
    if what == "engine":
        return {"failure": "engine"}
    return {"failure": "sensor", "sensor": what, "mode": "dead"}


def _failure_arg(text):
    t, _, what = text.partition(",")
    try:
        t_s = float(t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--fail {text!r}: expected T,WHAT") from None
    if what not in ("engine", "gps", "airspeed", "mag", "baro", "imu", "rangefinder"):
        raise argparse.ArgumentTypeError(f"--fail {text!r}: unknown failure {what!r}")
    return (t_s, failure(what))


DEFAULT_HOME = (40.8543, -77.8391, 378.0, 236.0)
"""The default scenario's start, runway 24's threshold at KUNV (lat, lon deg, m, deg)."""


def fly_anchor(opt, model):
    """Fly the mission on sitl's physics, then on ArduPilot's built-in ``model`` from the
    same home (its logs in ``<workdir>/<model>``); returns (ours, our figures, theirs,
    their figures, runway, circuit, (largest horizontal, vertical) track distance, m)."""
    ours, fig_ours, runway, circuit, _ = fly(opt)
    theirs_opt = Options(**{**asdict(opt), "builtin_model": model})
    if opt.workdir:
        theirs_opt.workdir = str(Path(opt.workdir) / model)
    theirs, fig_theirs, _, _, _ = fly(theirs_opt, runway=runway, circuit=circuit)
    distances = track_distance(ours, theirs)
    return ours, fig_ours, theirs, fig_theirs, runway, circuit, distances


def anchor(opt, model, png=None, as_json=False):
    """:func:`fly_anchor`, printed (both flights' figures and the largest track
    distances) and drawn. Returns the exit status (0 when both pass their checks)."""
    ours, fig_ours, theirs, fig_theirs, runway, circuit, distances = fly_anchor(opt, model)
    horizontal_m, vertical_m = distances
    names = (f"sitl {opt.vehicle}", f"ArduPilot --model {model}")
    checks = [verdict(fig_ours, circuit), verdict(fig_theirs, circuit)]
    if as_json:
        print(
            json.dumps(
                {
                    "figures": dict(zip(names, (fig_ours, fig_theirs), strict=True)),
                    "checks": dict(zip(names, map(dict, checks), strict=True)),
                    "track_distance_m": {"horizontal": horizontal_m, "vertical": vertical_m},
                }
            )
        )
    else:
        print(f"{'':28s} {names[0]:>22s} {names[1]:>26s}")
        for key in fig_ours:
            a, b = fig_ours.get(key), fig_theirs.get(key)
            fmt = (lambda v: f"{v:.1f}") if isinstance(a, float) else str
            print(f"{key:28s} {fmt(a):>22s} {fmt(b) if b is not None else '-':>26s}")
        print(f"largest horizontal distance between the tracks: {horizontal_m:.1f} m")
        print(f"largest vertical distance between the tracks:   {vertical_m:.1f} m")
        for name, check in zip(names, checks, strict=True):
            failed = [c for c, ok in check if not ok]
            print(f"{name}: {'all checks pass' if not failed else 'FAIL ' + '; '.join(failed)}")
    if png:
        title = f"ArduPlane AUTO mission: {names[0]} against {names[1]}"
        plot(dict(zip(names, (ours, theirs), strict=True)), runway, circuit, png, title)
    return 0 if all(ok for check in checks for _, ok in check) else 1


def main(args):
    if args.px4 is not None:
        if not args.px4 or not (Path(args.px4) / "bin" / "px4").is_file():
            print(
                f"sitl: error: no PX4 build at {args.px4!r}: build one with `make px4` and "
                "pass --px4 BUILD or set PX4_BUILD",
                file=sys.stderr,
            )
            return 2
        if args.builtin or args.anchor or args.restart_sim_after is not None or args.sim_rate:
            print(
                "sitl: error: --builtin, --anchor, --restart-sim-after and --sim-rate are "
                "ArduPlane's",
                file=sys.stderr,
            )
            return 2
    elif not args.arduplane or not shutil.which(args.arduplane):
        print(
            "sitl: error: no ArduPlane binary: build one with `make arduplane` and pass "
            "--arduplane or set ARDUPLANE",
            file=sys.stderr,
        )
        return 2
    from bridge.ardupilot import RATE_VALID

    if args.sim_rate is not None and not RATE_VALID[0] <= args.sim_rate <= RATE_VALID[1]:
        print(
            f"sitl: error: --sim-rate {args.sim_rate}: must be {RATE_VALID[0]}..{RATE_VALID[1]} Hz",
            file=sys.stderr,
        )
        return 2
    opt = Options(
        arduplane=None if args.px4 is not None else args.arduplane,
        px4_build=args.px4,
        vehicle=args.vehicle,
        builtin_model=args.builtin,
        params=args.params,
        sim_rate_hz=args.sim_rate,
        wind_mps=args.wind,
        wind_from_deg=args.wind_from,
        turbulence_w20_mps=LIGHT_TURBULENCE_W20_MPS if args.turbulence == "light" else 0.0,
        seed=args.seed,
        speedup=args.speedup,
        instance=args.instance,
        vehicles=args.vehicles,
        failures=args.fail,
        restart_after_s=args.restart_after,
        restart_sim_after_s=args.restart_sim_after,
        timeout_s=args.timeout,
        workdir=args.workdir,
    )
    if args.anchor:
        return anchor(opt, args.anchor, args.png, args.json)
    runway = None
    if args.builtin:
        runway = Runway(*DEFAULT_HOME)
    flights, figs, runway, circuit, _items = fly_all(opt, runway=runway)
    checks = [verdict(fig, circuit) for fig in figs]
    who = "PX4" if args.px4 is not None else "ArduPlane"
    if args.json:
        out = [{"figures": f, "checks": dict(c)} for f, c in zip(figs, checks, strict=True)]
        print(json.dumps(out[0] if len(out) == 1 else out))
    else:
        for k, (fig, check) in enumerate(zip(figs, checks, strict=True)):
            if len(figs) > 1:
                print(f"--- airplane {k} ({who} instance {args.instance + k})")
            for key, v in fig.items():
                print(f"{key:28s} {v}")
            for name, ok in check:
                print(f"{'pass' if ok else 'FAIL'}  {name}")
    if args.png:
        label = args.builtin and f"ArduPilot --model {args.builtin}" or f"sitl {args.vehicle}"
        tracks = {
            label if len(flights) == 1 else f"{label} [{k}]": f for k, f in enumerate(flights)
        }
        plot(tracks, runway, circuit, args.png, f"{who} AUTO mission: {label}")
    return 0 if all(ok for check in checks for _, ok in check) else 1
