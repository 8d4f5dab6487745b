"""Shared fixtures: running the real ``sitl`` command line in a subprocess (to the end,
or in the background while a test talks to it), and small helpers several tests use."""

import csv
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent


def run_sitl(*args, env=None, timeout=600, check=True):
    """Run ``python -m sitl.cli ARGS``; returns the CompletedProcess (text mode)."""
    full_env = dict(os.environ)
    full_env.update(env or {})
    proc = subprocess.run(
        [sys.executable, "-m", "sitl.cli", *map(str, args)],
        cwd=ROOT,
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"sitl {' '.join(map(str, args))} failed:\n{proc.stderr}")
    return proc


def read_log(path):
    """A CSV log as {column: array} (the 'vehicle' column stays a list of strings)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    cols = {}
    for key in rows[0]:
        values = [r[key] for r in rows]
        cols[key] = values if key == "vehicle" else np.array([float(v) for v in values])
    return cols


@pytest.fixture
def sitl():
    return run_sitl


# ------------------------------------------------------------ small shared helpers
def free_port(kind=socket.SOCK_STREAM):
    """A port on 127.0.0.1 that is free now (TCP unless ``kind`` says otherwise)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(predicate, timeout_s, what, period_s=0.1):
    """Call ``predicate`` every ``period_s`` until it returns something true; returns it."""
    t_end = time.monotonic() + timeout_s
    value = None
    while time.monotonic() < t_end:
        value = predicate()
        if value:
            return value
        time.sleep(period_s)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what} (last: {value!r})")


def run_interpreted(*args, timeout, input=None):
    """``python ARGS`` with NUMBA_DISABLE_JIT=1 (every kernel in Python); the
    CompletedProcess (text mode), which must have exited 0."""
    proc = subprocess.run(
        [sys.executable, *map(str, args)],
        cwd=ROOT,
        env=dict(os.environ, NUMBA_DISABLE_JIT="1"),
        input=input,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr
    return proc


def jsbsim_model(model):
    """A quiet JSBSim FDM with its aircraft ``model`` (e.g. "c172p", "pa28") loaded, before
    its initial conditions."""
    import jsbsim

    fdm = jsbsim.FGFDMExec(jsbsim.get_default_root_dir())
    fdm.set_debug_level(0)
    fdm.load_model(model)
    return fdm


def jsbsim_trim(model, kcas, alt_ft):
    """JSBSim's ``model`` trimmed (full trim) in level flight at ``kcas`` and ``alt_ft``,
    heading north, its engine running."""
    fdm = jsbsim_model(model)
    fdm["ic/h-sl-ft"] = alt_ft
    fdm["ic/vc-kts"] = kcas
    fdm["ic/gamma-deg"] = 0.0
    fdm["ic/psi-true-deg"] = 0.0
    fdm.run_ic()
    fdm["propulsion/set-running"] = -1  # starts the engine (magnetos, mixture, RPM)
    fdm["simulation/do_simple_trim"] = 1  # full trim
    return fdm


@pytest.fixture
def close_after():
    """close_after(obj) -> obj: every obj given is closed after the test, in order."""
    made = []

    def keep(obj):
        made.append(obj)
        return obj

    yield keep
    for obj in made:
        obj.close()


# ------------------------------------------------------- ``sitl run`` in the background
READY_TIMEOUT_S = 300.0  # a fresh numba cache compiles the kernels first
SUMMARY_LINE = re.compile(r"sitl: (\w+) (\{.*\})\s*$")


def _signal_group(pgid, sig):
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:  # ended meanwhile, children and all
        pass


class SitlProcess:
    """``python -m sitl.cli run ARGS`` in a subprocess, its stdout and stderr in files.

    ``wait_for`` waits for a regular expression in its stdout (a line at a time);
    ``stop`` ends it (``stop_signal`` to its process group, by default SIGINT as a user's
    Ctrl-C, then kill)
    and returns ``(returncode, summary)``, the summary being the ``sitl: <key> {json}``
    lines as ``{key: parsed json}``. ``stop`` may be called again: it returns the same.
    The ``sitl_process`` fixture starts these and stops every one at the end of a test.
    """

    def __init__(
        self,
        *args,
        env=None,
        tmp_path=None,
        name="sitl",
        stop_signal=signal.SIGINT,
        stop_timeout=30.0,
    ):
        self.args = [str(a) for a in args]
        self.name = name
        self.stop_signal, self.stop_timeout = stop_signal, stop_timeout
        self._own_dir = None
        if tmp_path is None:
            tmp_path = self._own_dir = Path(tempfile.mkdtemp(prefix="sitl-"))
        stem, n = name, 1
        while (Path(tmp_path) / f"{stem}.out").exists():  # several with one name
            n += 1
            stem = f"{name}-{n}"
        self.out_path = Path(tmp_path) / f"{stem}.out"
        self.err_path = Path(tmp_path) / f"{stem}.err"
        self._text = None  # (stdout, stderr) once stopped
        self.summary = None
        self.returncode = None
        with open(self.out_path, "w") as out, open(self.err_path, "w") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "sitl.cli", "run", *self.args],
                cwd=ROOT,
                stdout=out,
                stderr=err,
                env={**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})},
                start_new_session=True,  # its own process group, as a shell job
            )

    def stdout(self):
        return self._text[0] if self._text else self.out_path.read_text()

    def stderr(self):
        return self._text[1] if self._text else self.err_path.read_text()

    def log(self):
        """stdout then stderr, for a failure message."""
        return self.stdout() + self.stderr()

    def lines(self):
        """The complete lines of stdout so far (all of them once the process ended)."""
        text = self.stdout()
        if self.proc.poll() is None and not text.endswith("\n"):
            text = text[: text.rfind("\n") + 1]  # a line being written is not there yet
        return text.splitlines()

    def wait_for(self, pattern, count=1, timeout=READY_TIMEOUT_S):
        """The first match of ``pattern`` in a line of stdout (``count`` > 1: a list of
        the first ``count`` matches), waiting at most ``timeout`` s for it; fails if the
        process ends first."""
        end = time.monotonic() + timeout
        while True:
            ended = self.proc.poll() is not None
            found = [m for line in self.lines() if (m := re.search(pattern, line))]
            if len(found) >= count:
                return found[0] if count == 1 else found[:count]
            if ended:
                why = f"sitl {self.name} ended ({self.proc.returncode}) before"
                break
            if time.monotonic() >= end:
                why = f"sitl {self.name} did not print, within {timeout} s,"
                break
            time.sleep(0.05)
        raise AssertionError(
            f"{why} {count} x {pattern!r}\n"
            f"args: {' '.join(self.args)}\n"
            f"stdout:\n{self.stdout()[-4000:]}\nstderr:\n{self.stderr()[-8000:]}"
        )

    def stop(self, sig=None, timeout=None):
        """End it: ``sig`` (default ``stop_signal``), wait ``timeout`` s (default
        ``stop_timeout``), then kill. Returns ``(returncode, summary)``."""
        if self._text is None:
            if self.proc.poll() is None:
                # to the whole group, as a terminal's Ctrl-C: the view process gets it too
                _signal_group(self.proc.pid, self.stop_signal if sig is None else sig)
                try:
                    self.proc.wait(self.stop_timeout if timeout is None else timeout)
                except subprocess.TimeoutExpired:
                    _signal_group(self.proc.pid, signal.SIGKILL)
                    self.proc.wait(10)
            self.returncode = self.proc.returncode
            self._text = (self.out_path.read_text(), self.err_path.read_text())
            self.summary = self._parse_summary(self._text[0])
            if self._own_dir is not None:
                shutil.rmtree(self._own_dir, ignore_errors=True)
        return self.returncode, self.summary

    @staticmethod
    def _parse_summary(text):
        summary = {}
        for line in text.splitlines():
            m = SUMMARY_LINE.match(line)
            if m:
                try:
                    summary[m.group(1)] = json.loads(m.group(2))
                except ValueError:  # not a summary after all (or cut off by a kill)
                    pass
        return summary


@pytest.fixture
def sitl_process(tmp_path):
    """start(*args, **options) -> SitlProcess, its files in the test's tmp_path; every
    process started is stopped after the test (in the order they were started)."""
    started = []

    def start(*args, **options):
        options.setdefault("tmp_path", tmp_path)
        p = SitlProcess(*args, **options)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()
