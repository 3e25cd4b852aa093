"""The daemon as a real subprocess, with the simulated bridge as its own process, over zenoh.

One daemon serves a sequence of sessions (each test leaves it IDLE): a full session, every
illegal command, and the safety faults injected through the test-only controls
(``[daemon] test_controls``): the person moves, the camera is lost, the force goes over the
limit, E-stop. After each the robot ends held or retreated with no position jump, and the
daemon stays alive. Then SIGTERM in the middle of a stroke ends it cleanly (exit 0), and a
second daemon loses its bridge process mid-stroke and holds.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import config
from app.net import keys
from app.daemon.devices import write_config
from app.daemon.testctl import inject
from app.net.operator import CommandRefused, connect_when_ready
from test_daemon_fakes import free_port

K = keys.robot_keys("robot1")  # the default [fleet] robot_id

ONE = ["upper_back"]  # a short stroke (about 250 mm)
TWO = ["upper_back", "lower_back"]


@dataclasses.dataclass
class Telemetry:
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    states: list[dict] = dataclasses.field(default_factory=list)
    joints: list[dict] = dataclasses.field(default_factory=list)
    faults: list[dict] = dataclasses.field(default_factory=list)
    force: list[dict] = dataclasses.field(default_factory=list)
    plans: list[dict] = dataclasses.field(default_factory=list)

    def on(self, key: str, msg: Any) -> None:
        with self.lock:
            {K.state: self.states, K.joints: self.joints, K.faults: self.faults,
             K.force: self.force, K.plan: self.plans}[key].append(msg)  # fmt: skip

    def mark(self) -> tuple[int, int, int]:
        with self.lock:
            return len(self.states), len(self.joints), len(self.faults)


class DaemonProcess:
    """``massage daemon`` in a subprocess on free loopback ports, with an operator client."""

    def __init__(self, tmp: Path, *, name: str) -> None:
        cfg = config.load()
        cfg["zenoh"]["endpoint"] = f"tcp/127.0.0.1:{free_port()}"
        cfg["bridge"]["channels"] = [f"socket://127.0.0.1:{free_port()}"]
        cfg["daemon"].update(test_controls=True)
        # a shared 2-core machine: a deeper look-ahead rides through longer stalls
        cfg["bridge"].update(buffer_capacity=250, horizon_ms=200, watchdog_ms=300)
        # keep the sessions short (the limit on the skin is 120 mm/s; in the air 0.75 m/s)
        cfg["motion"].update(stroke_speed_mm_s=100.0, descend_speed_mm_s=80.0, air_speed_mm_s=300.0, air_acc_mm_s2=1200.0,
                             air_jerk_mm_s3=12000.0, p2p_velocity_fraction=0.9, acceleration_fraction=0.9, jerk_fraction=0.9)  # fmt: skip
        # the default camera timeout (2500 ms): the synthetic camera renders in a thread of the daemon,
        # and a full suite starved it for over 1.5 s during a way home
        # the simulated force sensors sample in threads of the daemon's own process, below the force
        # loop's SCHED_FIFO priority: a loaded machine starves them first (the full suite, with the
        # other worker busy, left one silent for 153 ms right after contact on three runs of three)
        cfg["force_control"].update(sensor_timeout_ms=200.0)  # the hard bound: a lost sensor lifts off within 200 ms
        self.cfg = cfg
        self.log = tmp / f"{name}.log"
        path = write_config(cfg, tmp / f"{name}.toml")
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "app", "daemon", "--config", str(path)],
                                         stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        self.t = Telemetry()
        self.client = None
        gone = lambda: f"daemon exited: {self.log.read_text()[-3000:]}" if self.proc.poll() is not None else None  # noqa: E731
        try:  # a daemon that does not come up is not left running (its bridge and recorder go with it)
            self.client = connect_when_ready(cfg, 120.0, gone=gone)  # a loaded machine starts it in over a minute
        except BaseException:
            self.close()
            raise
        self.client.subscribe([K.state, K.joints, K.faults, K.force, K.plan], self.t.on)

    def cmd(self, name: str, args: dict | None = None) -> dict:
        return self.client.command(name, args)

    def state(self) -> str:
        return self.cmd("status")["state"]

    def wait_state(self, *states: str, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            s = self.state()
            if s in states:
                return s
            time.sleep(0.05)
        raise AssertionError(f"state {self.state()}, wanted {states}; log:\n{self.log_summary()}")

    def log_summary(self) -> str:
        """The daemon log's warnings, errors and state changes (what explains a failure)."""
        lines = [line for line in self.log.read_text().splitlines() if "WARNING" in line or "ERROR" in line or "state " in line]
        return "\n".join(lines[-40:])

    def wait_fault(self, kind: str, since: int, timeout_s: float = 5.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.t.lock:
                for f in self.t.faults[since:]:
                    if f["kind"] == kind:
                        return f
            time.sleep(0.05)
        raise AssertionError(f"no {kind} fault; got {self.t.faults[since:]}")

    def too_busy(self) -> bool:
        """The last run ended because this machine did not give the daemon's process the CPU: the
        bridge's buffer ran dry, or a simulated force sensor or the synthetic camera (threads of this
        same process) fell silent for longer than the tests allow. The daemon then stopped and
        retreated, as it should (tests that inject those faults do not plan through this)."""
        last = self.cmd("status").get("last_run") or {}
        return (last.get("ended_by") == "bridge" and last.get("underruns", 0) > 0) or last.get("ended_by") in ("force_sensor", "camera")

    def retry_if_too_busy(self, attempt: int) -> bool:
        if self.state() in ("RETREAT", "APPROACH", "STROKING"):  # a fault just after contact: its retreat first
            self.wait_state("FAULT", "IDLE")
        if attempt < 3 and self.state() == "FAULT" and self.too_busy():
            print(f"the host was too busy (a bridge underrun or a silent simulated sensor, {self.cmd('status')['last_run']}): again")
            self.cmd("reset")
            return True
        return False

    def run_until_stroking(self, strokes: list[str]) -> dict:
        """Plan and start ``strokes`` until the program is stroking, 0.3 s past the first contact
        (on a loaded machine a run may end at once for want of CPU: then again, up to 4 times)."""
        for attempt in range(4):
            program = self.cmd("plan", {"strokes": strokes})["program"]
            try:
                self.cmd("start", {"program": program["id"]})
            except CommandRefused as e:  # a new daemon's camera not rendering yet on a loaded machine
                if attempt == 3 or "camera" not in str(e):
                    raise
                time.sleep(2.0)
                continue
            if self.wait_state("STROKING", "FAULT") == "STROKING":
                time.sleep(0.3)
                if self.state() == "STROKING":
                    break
            if not self.retry_if_too_busy(attempt):
                break
        assert self.state() == "STROKING", self.log_summary()
        return program

    def close(self) -> int | None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        if self.client is not None:
            self.client.close()
        return self.proc.returncode


def joint_series(t: Telemetry, since: int) -> tuple[np.ndarray, np.ndarray]:
    with t.lock:
        js = [j for j in t.joints[since:] if j.get("ok")]
    return np.array([j["bridge_time_s"] for j in js]), np.array([j["q"] for j in js])


def wait_telemetry(d: DaemonProcess, what: str, ok, timeout_s: float = 10.0) -> None:
    """Until ``ok()`` holds for the telemetry received so far (it arrives asynchronously)."""
    deadline = time.monotonic() + timeout_s
    while not ok():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}; log:\n{d.log_summary()}")
        time.sleep(0.05)


def move_body(d: DaemonProcess, **move: float) -> None:
    """The person moves, and the test waits until the camera shows the moved scene (a loaded
    machine renders it late, and until then a scan sees the person where they were)."""
    inject(d.client, "move_body", **move)
    deadline = time.monotonic() + 30.0
    while inject(d.client, "scene")["rendering"]:
        assert time.monotonic() < deadline, "the moved scene did not render in 30 s"
        time.sleep(0.05)


def assert_smooth_and_still(d: DaemonProcess, since: int, *, home: bool, still: bool = True) -> None:
    """No position jump (never faster than the joint limits), the robot standing still at the end (held),
    and with ``home`` back home (retreated)."""

    def stood_still() -> bool:  # 0.3 s of samples, all at the last position
        bt, q = joint_series(d.t, since)
        tail = q[bt >= bt[-1] - 0.3] if len(q) else q
        return len(q) > 20 and bt[-1] - bt[0] > 0.3 and np.abs(tail - tail[-1]).max() < 2e-4

    if still:
        wait_telemetry(d, "the robot is still moving", stood_still)
    bt, q = joint_series(d.t, since)
    assert len(q) > 20
    dt = np.diff(bt)
    ok = dt > 0
    speed = np.abs(np.diff(q, axis=0))[ok] / dt[ok, None]
    from planning.motion.robot import load_robot

    robot = load_robot(d.cfg)
    assert (speed <= robot.vel_max * 1.1 + 0.01).all(), f"a joint moved at {speed.max():.3f} (limit {robot.vel_max.max():.3f})"
    if home:
        np.testing.assert_allclose(q[-1], robot.home_q, atol=2e-3)


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = DaemonProcess(tmp_path_factory.mktemp("daemon"), name="daemon")
    yield d
    d.close()


@pytest.fixture(autouse=True)
def daemon_idle_after(request):
    """After each test, the shared daemon back at rest (a retreat finished, a fault reset), so
    that one failing test does not leave the next one refused in the wrong state."""
    yield
    if "daemon" not in request.fixturenames:
        return
    d = request.getfixturevalue("daemon")
    if d.proc.poll() is not None:
        return
    try:
        if d.wait_state("IDLE", "FAULT", "PLANNED", timeout_s=30.0) == "FAULT":
            d.cmd("reset")
    except Exception as e:  # the test's own outcome stands; the next test reports what is wrong
        print(f"the daemon did not come to rest after the test: {e}")


def test_full_session(daemon: DaemonProcess):
    d = daemon
    status = d.cmd("status")
    assert status["state"] == "IDLE" and status["extensions"].get("app.teach.service") in ("installed", "not installed")
    s_scan = d.t.mark()[0]
    scan = d.cmd("scan")["scan"]
    assert scan["confidence"] > 0.5
    # the scan's own SCANNING -> IDLE may still be on its way: counted before the session's are
    wait_telemetry(d, "the scan's state changes", lambda: [s["state"] for s in d.t.states[s_scan:]] == ["SCANNING", "IDLE"])
    for attempt in range(3):
        s0, j0, f0 = d.t.mark()
        program = d.cmd("plan", {"strokes": ONE})["program"]
        assert d.state() == "PLANNED" and [s["name"] for s in program["strokes"]] == ONE
        assert d.client.info(K.info_plan)["program"]["id"] == program["id"]
        d.cmd("start", {"program": program["id"]})
        if d.wait_state("IDLE", "FAULT") == "IDLE" or not d.retry_if_too_busy(attempt):
            break
    last = d.cmd("status")["last_run"]
    assert last["ended_by"] == "finished" and last["strokes_done"] == 1 and last["underruns"] == 0
    assert 0 < last["max_tracking_error_mm"] < 5.0
    assert 10.0 < last["peak_force_n"] < 40.0  # the stroke holds its 15 N target (force control)
    session = ["SCANNING", "PLANNED", "APPROACH", "STROKING", "RETREAT", "IDLE"]
    wait_telemetry(d, "the state changes", lambda: len(d.t.states) - s0 >= len(session))
    assert [s["state"] for s in d.t.states[s0:]] == session
    assert d.t.faults[f0:] == []
    assert_smooth_and_still(d, j0, home=True)


def test_illegal_commands_are_rejected(daemon: DaemonProcess):
    d = daemon
    for name in ("start", "pause", "resume", "reset", "confirm"):
        with pytest.raises(CommandRefused, match=rf"'(start|pause|resume|reset)' is not allowed in state IDLE: .*allowed now"):
            d.cmd(name)
    with pytest.raises(CommandRefused, match="unknown command 'dance'"):
        d.cmd("dance")
    with pytest.raises(CommandRefused, match="has no stroke named 'nope'"):
        d.cmd("plan", {"strokes": ["nope"]})
    assert d.state() == "IDLE"
    program = d.cmd("plan", {"strokes": ONE})["program"]
    with pytest.raises(CommandRefused, match="plan waits for confirmation"):
        d.cmd("scan")
    with pytest.raises(CommandRefused, match="is not the one waiting"):
        d.cmd("start", {"program": "00000000"})
    with pytest.raises(CommandRefused, match="not allowed in state PLANNED"):
        d.cmd("resume")
    d.cmd("stop")  # discards the plan
    assert d.state() == "IDLE" and d.cmd("status")["program"] is None
    with pytest.raises(CommandRefused, match="not allowed in state IDLE"):
        d.cmd("start", {"program": program["id"]})


def test_person_moves_between_strokes(daemon: DaemonProcess):
    d = daemon
    _, j0, f0 = d.t.mark()
    program = d.cmd("plan", {"strokes": TWO})["program"]
    d.cmd("start", {"program": program["id"]})
    d.wait_state("APPROACH")
    # the person moves along the spine while the tool comes down (the synthetic camera renders the
    # moved scene in the daemon's own process: inside a force phase it would starve the simulated
    # force sensors' threads); the camera watcher sees it before or during the first stroke
    inject(d.client, "move_body", dy_m=0.02)
    d.wait_state("RETREAT")
    fault = d.wait_fault("person_moved", f0)
    moved_mm = float(re.search(r"moved ([\d.]+) mm", fault["message"]).group(1))
    assert 15.0 < moved_mm < 25.0, fault  # 20 mm, as the perception of a noisy scan sees it
    assert fault["action"] == "retreat"
    d.wait_state("IDLE")
    assert d.cmd("status")["program"] is None  # a new plan is required
    assert_smooth_and_still(d, j0, home=True)
    move_body(d, dy_m=-0.02)
    d.cmd("scan")


def test_start_after_the_person_moved_discards_the_plan(daemon: DaemonProcess):
    d = daemon
    _, j0, f0 = d.t.mark()
    program = d.cmd("plan", {"strokes": ONE})["program"]
    move_body(d, dx_m=0.03)
    try:
        with pytest.raises(CommandRefused, match=r"not starting: the person moved (29|30)\.\d mm"):
            d.cmd("start", {"program": program["id"]})
        assert d.wait_fault("person_moved", f0)["action"] == "plan discarded"
        status = d.cmd("status")
        assert status["state"] == "IDLE" and status["program"] is None
        bt, q = joint_series(d.t, j0)
        assert np.abs(q - q[0]).max() < 1e-4  # the robot never moved
    finally:
        move_body(d, dx_m=-0.03)


def test_host_stall_mid_stroke_bridge_stops_then_the_daemon_retreats(daemon: DaemonProcess):
    d = daemon
    _, j0, f0 = d.t.mark()
    d.run_until_stroking(ONE)
    d.proc.send_signal(signal.SIGSTOP)  # the host stalls far beyond the look-ahead and the watchdog
    time.sleep(1.0)
    d.proc.send_signal(signal.SIGCONT)
    fault = d.wait_fault("bridge", f0, timeout_s=10.0)
    assert fault["action"] == "clear and retreat" and "WATCHDOG" in fault["message"], fault
    d.wait_state("FAULT")
    assert_smooth_and_still(d, j0, home=True)  # the bridge's own stop, then the retreat: no jump
    last = d.cmd("status")["last_run"]
    # the stalled daemon also had no force sample for 1 s (its simulated sensors stalled with it):
    # which of the two ends the run is a race; both end in the same retreat
    assert last["ended_by"] in ("bridge", "force_sensor"), last
    d.cmd("reset")
    assert d.state() == "IDLE"


def test_camera_lost(daemon: DaemonProcess):
    d = daemon
    _, j0, f0 = d.t.mark()
    d.run_until_stroking(ONE)
    inject(d.client, "camera", lost=True)
    d.wait_fault("camera", f0)
    assert d.wait_state("RETREAT", "FAULT") in ("RETREAT", "FAULT")
    d.wait_state("FAULT")
    assert_smooth_and_still(d, j0, home=True)
    with pytest.raises(CommandRefused, match="camera is still lost"):
        d.cmd("reset")
    inject(d.client, "camera", lost=False)
    deadline = time.monotonic() + 10.0
    while True:  # until the camera delivers again
        try:
            d.cmd("reset")
            break
        except CommandRefused as e:
            assert "camera is still lost" in str(e) and time.monotonic() < deadline, e
            time.sleep(0.1)
    assert d.state() == "IDLE"


def test_force_over_the_limit(tmp_path):
    """On a daemon of its own: in four full-suite runs of four, the shared daemon's next contact
    after this trip found its left simulated force sensor silent (not seen with this module alone;
    the cause is not found yet, see docs/daemon.md), and the tests after it need a stroke under way."""
    d = DaemonProcess(tmp_path, name="daemon-f")
    try:
        _, j0, f0 = d.t.mark()
        d.run_until_stroking(ONE)
        inject(d.client, "force", extra_n=60.0)
        fault = d.wait_fault("force", f0)
        assert "over the 40 N limit" in fault["message"]
        inject(d.client, "force", extra_n=0.0)
        d.wait_state("FAULT")
        assert_smooth_and_still(d, j0, home=True)
        d.cmd("reset")
    finally:
        d.close()


def test_estop_holds(daemon: DaemonProcess):
    d = daemon
    _, j0, _ = d.t.mark()
    d.run_until_stroking(ONE)
    d.cmd("estop")
    assert d.state() == "ESTOP"
    assert_smooth_and_still(d, j0, home=False)
    with pytest.raises(CommandRefused, match="emergency stop holds the robot"):
        d.cmd("plan", {"strokes": ONE})
    d.cmd("estop")  # never rejected
    d.cmd("reset")
    assert d.state() == "IDLE"
    # the tool was held on the skin: the way home is planned from there, and confirmed
    home = d.cmd("home")["program"]
    assert d.state() == "PLANNED" and home["source"] == "home"
    d.cmd("start", {"program": home["id"]})
    d.wait_state("IDLE")
    assert_smooth_and_still(d, j0, home=True)


def test_sigterm_mid_stroke_retreats_and_exits_cleanly(daemon: DaemonProcess):
    d = daemon
    _, j0, _ = d.t.mark()
    d.run_until_stroking(ONE)
    d.proc.send_signal(signal.SIGTERM)
    assert d.proc.wait(timeout=60) == 0
    states = [s["state"] for s in d.t.states]
    assert states[-2:] == ["RETREAT", "IDLE"]
    assert_smooth_and_still(d, j0, home=True, still=False)  # the daemon is gone: its last samples reach home
    text = d.log.read_text()
    assert "shutdown requested: signal SIGTERM" in text and "sim-bridge: stopped" in text


def test_bridge_process_dies_mid_stroke(tmp_path):
    d = DaemonProcess(tmp_path, name="daemon-b")
    try:
        _, j0, f0 = d.t.mark()
        d.run_until_stroking(ONE)
        inject(d.client, "bridge", fault="kill")
        fault = d.wait_fault("bridge", f0)
        assert fault["action"] == "hold"
        assert d.wait_state("FAULT") == "FAULT"
        deadline = time.monotonic() + 5.0
        while "bridge feedback" not in d.cmd("status")["hardware"]["bridge"] and time.monotonic() < deadline:
            time.sleep(0.1)  # the daemon stays alive and says why
        assert "bridge feedback" in d.cmd("status")["hardware"]["bridge"]
        with pytest.raises(CommandRefused, match="bridge"):
            d.cmd("reset")
    finally:
        code = d.close()
    assert code == 4  # shut down with the robot held where the bridge left it
