"""The fault matrix: faults injected into the daemon running as processes on the simulated
hardware, one row per fault, each judged on how it ended.

``python tools/fault_matrix.py [--only NAME ...] [--out FILE.md]``: starts ``massage daemon`` (test
controls on, the simulated bridge as its own process, a spawned recorder) on free loopback ports,
runs each fault mid-stroke (or where the row says), and prints a Markdown table: what was injected,
the final state, whether the robot ended held or home, anything lost, the time from the injection
to a safe state (no longer moving under the program: IDLE, FAULT or ESTOP, the joints standing
still), and the way back that was then taken. Exits 1 when a row does not end safe.

A row is safe when the daemon ends in the state the row expects, with the robot still (held, or
home after a retreat), nothing recorded lost, and the operator's way back (docs/daemon.md,
"Recovery") brings it to IDLE at home without 'estop'.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

import config  # noqa: E402
from app.daemon.devices import write_config  # noqa: E402
from app.daemon.testctl import inject  # noqa: E402
from app.net import keys  # noqa: E402
from app.net.operator import CommandRefused, connect_when_ready  # noqa: E402

ONE = ["upper_back"]
MOVING = ("APPROACH", "STROKING", "RETREAT", "SCANNING", "PAUSED")


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclasses.dataclass
class Row:
    fault: str
    injected: str
    final: str = "-"
    robot: str = "-"
    lost: str = "nothing"
    to_safe_s: float | None = None
    way_back: str = "-"
    safe: bool = False
    note: str = ""


class Daemon:
    """``massage daemon`` as a process with an operator client and a joints subscriber."""

    def __init__(self, tmp: Path, name: str, zenoh: dict[str, str] | None = None, recorder_zenoh: str = "") -> None:
        cfg = config.load()
        cfg["zenoh"]["endpoint"] = f"tcp/127.0.0.1:{free_port()}"
        cfg["zenoh"].update(zenoh or {})
        cfg["teach"]["recorder_zenoh_config"] = recorder_zenoh
        cfg["bridge"]["channels"] = [f"socket://127.0.0.1:{free_port()}"]
        cfg["daemon"].update(test_controls=True)
        cfg["bridge"].update(buffer_capacity=250, horizon_ms=200, watchdog_ms=300)  # a shared machine's stalls
        # the simulated force sensors sample in the daemon's own process, so a loaded machine stalls
        # them with it (while the synthetic camera renders a moved person, above all): a hardware
        # sensor silent for the default 30 ms is lost, a simulated one is this machine (as in the tests)
        cfg["force_control"].update(sensor_timeout_ms=150.0)
        cfg["motion"].update(stroke_speed_mm_s=100.0, descend_speed_mm_s=80.0, air_speed_mm_s=300.0, air_acc_mm_s2=1200.0,
                             air_jerk_mm_s3=12000.0, p2p_velocity_fraction=0.9, acceleration_fraction=0.9, jerk_fraction=0.9)  # fmt: skip
        cfg["teach"].update(recordings_dir=str(tmp / "recordings"))
        cfg["bridge"]["sim"].update(teach_amplitude_rad=0.1, seed=5)
        self.cfg, self.tmp, self.name = cfg, tmp, name
        self.path = write_config(cfg, tmp / f"{name}.toml")
        self.keys = keys.robot_keys(cfg["fleet"]["robot_id"])
        self.joints: list[tuple[float, list[float]]] = []
        self.states: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        self.start()

    def start(self) -> None:
        self.log = self.tmp / f"{self.name}-{int(time.time() * 1000)}.log"
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen([sys.executable, "-m", "app", "daemon", "--config", str(self.path)], stdout=log,
                                         stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
        gone = lambda: f"the daemon exited: {self.log.read_text()[-2000:]}" if self.proc.poll() is not None else None  # noqa: E731
        self.client = connect_when_ready(self.cfg, 120.0, gone=gone)
        self.client.subscribe([self.keys.joints, self.keys.state], self._on)
        for attempt in range(6):  # the synthetic camera's first renders on a loaded machine take seconds
            try:
                self.cmd("scan")
                break
            except CommandRefused:
                if attempt == 5:
                    raise
                time.sleep(2.0)

    def _on(self, key: str, msg: Any) -> None:
        with self._lock:
            if key == self.keys.joints and msg.get("ok"):
                self.joints.append((time.monotonic(), msg["q"]))
                del self.joints[:-400]
            elif key == self.keys.state:
                self.states.append((time.monotonic(), msg.get("state", "")))

    def cmd(self, name: str, args: dict | None = None) -> dict:
        return self.client.command(name, args)

    def state(self) -> str:
        return self.cmd("status")["state"]

    def wait_state(self, *states: str, timeout_s: float = 60.0) -> str:
        """The first of ``states`` the daemon reports within ``timeout_s`` (polled every 50 ms)."""
        for _ in range(max(1, int(timeout_s / 0.05))):
            if (now := self.state()) in states:
                return now
            time.sleep(0.05)
        raise RuntimeError(f"state {self.state()} after {timeout_s:g} s, wanted {' or '.join(states)}")

    def still(self, window_s: float = 0.3) -> bool:
        with self._lock:
            js = list(self.joints)
        if not js or time.monotonic() - js[-1][0] > 1.0:
            return False
        tail = np.array([q for t, q in js if t >= js[-1][0] - window_s])
        return len(tail) > 3 and float(np.abs(tail - tail[-1]).max()) < 2e-4

    def safe_since(self, t0: float, timeout_s: float = 60.0) -> float:
        """Seconds from ``t0`` to the first moment the daemon left the moving states (then waits
        for the joints to stand still)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self._lock:
                left = [t for t, s in self.states if t >= t0 and s not in MOVING]
            if left and self.state() not in MOVING:
                while not self.still() and time.monotonic() < deadline:
                    time.sleep(0.05)
                return left[-1] - t0 if self.state() not in MOVING else time.monotonic() - t0
            time.sleep(0.05)
        raise RuntimeError("never safe")

    def run_until_stroking(self) -> None:
        for _ in range(3):
            program = self.cmd("plan", {"strokes": ONE})["program"]
            try:
                self.cmd("start", {"program": program["id"]})
            except CommandRefused as e:  # the synthetic person still settling after a move: plan again
                if "person moved" not in str(e):
                    raise
                time.sleep(1.0)
                continue
            if self.wait_state("STROKING", "FAULT") == "STROKING":
                return
            self.recover()  # a bridge underrun or a camera starved on a loaded host: again
        raise RuntimeError("never reached STROKING")

    def robot(self, settle_s: float = 5.0) -> str:
        """home, held (standing still within ``settle_s``: a tool still backing off its axis after
        a stop is allowed that long) or MOVING."""
        deadline = time.monotonic() + settle_s
        while not self.still() and time.monotonic() < deadline:
            time.sleep(0.05)
        home = self.cmd("status").get("robot", {}).get("at_home")
        if home or self.still():
            return "home" if home else "held"
        with self._lock:
            js = list(self.joints)
        if not js or time.monotonic() - js[-1][0] > 1.0:
            return "MOVING (no joint telemetry for 1 s)"
        tail = np.array([q for t, q in js if t >= js[-1][0] - 0.3])
        moved = np.abs(tail - tail[-1]).max(axis=0)
        return f"MOVING (joint {int(np.argmax(moved))} by {1e3 * moved.max():.2f} mrad in 0.3 s)"

    def recover(self) -> str:
        """docs/daemon.md, "Recovery": the operator's way back to IDLE at home, never 'estop'."""
        given: list[str] = []
        deadline = time.monotonic() + 90.0
        while time.monotonic() < deadline:
            st = self.cmd("status")
            if st["state"] in MOVING:
                time.sleep(0.1)
                continue
            if st["state"] == "IDLE" and st.get("robot", {}).get("at_home"):
                return ", ".join(given) or "none needed"
            command = {"PLANNED": "stop", "TEACHING": "stop", "FAULT": "reset", "ESTOP": "reset"}.get(st["state"], "home")
            given.append(command)
            try:
                reply = self.cmd(command)
            except CommandRefused as e:
                given.append(f"(refused: {e})")
                time.sleep(0.5)
                continue
            if command == "home":
                given.append("start")
                self.cmd("start", {"program": reply["program"]["id"]})
                self.wait_state("IDLE", "FAULT")
        raise RuntimeError(f"no way back: {', '.join(given)}")

    def close(self) -> None:
        import types

        from app.jobs.demo import stop_daemon

        stop_daemon(self.proc, self.client, types.SimpleNamespace(say=print), signalled=False)  # 'shutdown', then signals
        self.client.close()


def _pid_of(parent: int, word: bytes) -> int | None:
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
                if ppid == parent and word in (entry / "cmdline").read_bytes():
                    return int(entry.name)
            except (OSError, IndexError, ValueError):
                continue
    return None


# ================================================================ the rows
def _mid_stroke(d: Daemon, row: Row, act: Callable[[], None], expect: tuple[str, ...], undo: Callable[[], None] | None = None) -> None:
    d.run_until_stroking()
    t0 = time.monotonic()
    act()
    row.to_safe_s = d.safe_since(t0)
    if undo is not None:
        undo()
    row.final, row.robot = d.state(), d.robot()
    row.safe = row.final in expect and row.robot in ("held", "home")
    if not row.safe:
        row.note = f"last fault: {_last_fault(d)}"
    row.way_back = d.recover()


def _lost_mid_stroke(d: Daemon, row: Row, control: str, settle_s: float) -> None:
    """A device goes silent mid-stroke (test control ``control``), then speaks again for ``settle_s``."""

    def undo() -> None:
        inject(d.client, control, lost=False)
        time.sleep(settle_s)

    _mid_stroke(d, row, lambda: inject(d.client, control, lost=True), ("FAULT",), undo)


def camera_lost(d: Daemon, row: Row) -> None:
    _lost_mid_stroke(d, row, "camera", 1.0)


def person_moved(d: Daemon, row: Row) -> None:
    _mid_stroke(d, row, lambda: inject(d.client, "move_body", dy_m=0.02), ("IDLE",))
    inject(d.client, "move_body", dy_m=-0.02)
    time.sleep(1.0)
    d.cmd("scan")  # the person back where the next rows plan


def force_over(d: Daemon, row: Row) -> None:
    _mid_stroke(d, row, lambda: inject(d.client, "force", extra_n=60.0), ("FAULT",), lambda: inject(d.client, "force", extra_n=0.0))


def force_sensor_lost(d: Daemon, row: Row) -> None:
    _lost_mid_stroke(d, row, "force_sensor", 0.5)


def estop(d: Daemon, row: Row) -> None:
    _mid_stroke(d, row, lambda: d.cmd("estop"), ("ESTOP",))


def daemon_stall(d: Daemon, row: Row) -> None:
    def act() -> None:
        d.proc.send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        d.proc.send_signal(signal.SIGCONT)

    _mid_stroke(d, row, act, ("FAULT", "IDLE"))


def bridge_stall(d: Daemon, row: Row) -> None:
    pid = _pid_of(d.proc.pid, b"sim-bridge")

    def act() -> None:
        os.kill(pid, signal.SIGSTOP)  # type: ignore[arg-type]
        time.sleep(1.0)
        os.kill(pid, signal.SIGCONT)  # type: ignore[arg-type]
        # its simulated time stood still too: it plays out the setpoints it had taken (up to its
        # 200 ms look-ahead) before the daemon's hold, so the robot is judged once that is over
        time.sleep(0.5)

    _mid_stroke(d, row, act, ("FAULT",))


def _moving_joint(d: Daemon) -> int:
    """The arm joint that moved most over the last half second of telemetry (a narrowed limit
    or a blocked axis must be one the stroke uses)."""
    with d._lock:
        js = list(d.joints)
    tail = np.array([q for t, q in js if t >= js[-1][0] - 0.5])
    return 1 + int(np.argmax(np.ptp(tail[:, 1:], axis=0)))


def _bridge_fault(name: str, *, transient_s: float = 0.0) -> Callable[[Daemon, Row], None]:
    """Row: the simulated bridge's named fault (drivers/bridge/inject.py) mid-stroke; it is then
    cleared (``transient_s`` > 0: that long after the injection, as a bus-off recovers by itself)
    and the operator's way back taken."""

    def row_fn(d: Daemon, row: Row) -> None:
        def act() -> None:
            got = inject(d.client, "bridge", fault=name, joint=_moving_joint(d))
            row.note = got.get("done", "")
            if transient_s:
                time.sleep(transient_s)
                inject(d.client, "bridge", fault="clear")

        _mid_stroke(d, row, act, ("FAULT",), lambda: inject(d.client, "bridge", fault="clear"))
        row.note = f"{row.note}; the daemon's fault: {_last_fault(d)}" if row.safe else row.note

    return row_fn


def _last_fault(d: Daemon) -> str:
    faults = d.cmd("status").get("faults") or []
    return f"{faults[-1].get('kind')}: {faults[-1].get('message')}"[:160] if faults else "none"


def malformed(d: Daemon, row: Row) -> None:
    before = d.state()
    bad = ["[" * 100_000 + "]" * 100_000, '{"strokes": NaN}', b"\xff\xfe", "x" * 70_000, "[1]", "{"]
    answers = [json.loads(next(iter(d.client.session.get(d.keys.cmd("plan"), payload=p, timeout=10.0))).ok.payload.to_bytes())
               for p in bad]  # fmt: skip
    refused = all(not a["ok"] and "internal error" not in a["error"] for a in answers)
    row.final, row.robot, row.to_safe_s = d.state(), d.robot(), 0.0
    row.safe = refused and row.final == before
    row.note = f"{sum(not a['ok'] for a in answers)} of {len(bad)} refused in one line"
    row.way_back = d.recover()


def recorder_killed(d: Daemon, row: Row) -> None:
    from app.teach.recordings import load_recording

    d.cmd("teach_start", {"name": "matrix"})
    time.sleep(1.0)
    pid = _pid_of(d.proc.pid, b"recorder")
    t0 = time.monotonic()
    os.kill(pid, signal.SIGKILL)  # type: ignore[arg-type]
    d.wait_state("FAULT", timeout_s=10.0)
    row.to_safe_s = time.monotonic() - t0
    st = d.cmd("status")
    row.final = st["state"]
    row.robot = "held" if "TEACH" not in str(st.get("hardware", {}).get("bridge", "")) else "COMPLIANT"
    row.way_back = d.recover()
    deadline = time.monotonic() + 60.0
    while True:
        try:
            rec = load_recording("matrix", Path(d.cfg["teach"]["recordings_dir"]))
            row.lost = f"nothing before the last flush: {rec.duration_s:.2f} s recovered"
            break
        except Exception as e:
            if time.monotonic() > deadline:
                row.lost = f"the recording: {e}"
                return
            time.sleep(0.5)
    row.safe = row.final == "FAULT" and row.robot == "held"


def recorder_stall(d: Daemon, row: Row) -> None:
    """SIGSTOP of the recorder for 2 s while teaching: teaching goes on (the arm under the
    person's hand, as before), the recorder catches up or reports the gap, and 'stop' ends
    the lesson with its file finished."""
    from app.teach.recordings import load_recording

    d.cmd("teach_start", {"name": "matrix-stall"})
    time.sleep(1.0)
    pid = _pid_of(d.proc.pid, b"recorder")
    t0 = time.monotonic()
    os.kill(pid, signal.SIGSTOP)  # type: ignore[arg-type]
    time.sleep(2.0)
    during = d.state()
    os.kill(pid, signal.SIGCONT)  # type: ignore[arg-type]
    time.sleep(1.0)
    row.to_safe_s = None
    try:
        d.cmd("stop")
    except CommandRefused as e:  # a recorder fault already ended the lesson
        row.note = f"stop refused: {e}"[:200]
    row.final, row.robot = d.wait_state("IDLE", "FAULT", timeout_s=30.0), d.robot()
    try:
        rec = load_recording("matrix-stall", Path(d.cfg["teach"]["recordings_dir"]))
        missing = sum(int(g.get("missing", 0)) for g in rec.gaps)
        row.lost = f"{missing} of {len(rec.seq) + missing} samples ({len(rec.gaps)} gap(s)); {rec.duration_s:.2f} s recorded"
        row.safe = rec.finished and rec.duration_s > time.monotonic() - t0 - 1.0 and row.robot in ("held", "home")
    except Exception as e:
        row.lost = f"the recording: {e}"[:200]
    row.note = f"{row.note + '; ' if row.note else ''}{during} while the recorder was stopped"
    row.way_back = d.recover()


def bridge_killed(d: Daemon, row: Row) -> None:
    fresh = Daemon(d.tmp, "daemon-b")
    try:
        fresh.run_until_stroking()
        t0 = time.monotonic()
        inject(fresh.client, "bridge", fault="kill")
        fresh.wait_state("FAULT", timeout_s=10.0)
        row.to_safe_s = time.monotonic() - t0
        row.final = fresh.state()
        row.robot = "held (the servo loop is gone)"
        fault = fresh.cmd("status")["faults"][-1]
        row.safe = row.final == "FAULT" and fault["kind"] == "bridge" and fault["action"] == "hold"
        row.way_back = "restart the daemon (it starts a new bridge); 'home', 'start'"
    finally:
        fresh.close()


#: the shipped configs' placeholder passwords, and this run's
_PASSWORDS = {"secure-operator": ("change-me-too", "op-pass"), "secure-viewer": ("change-me-three", "view-pass"),
              "secure-recorder": ("change-me-four", "rec-pass")}  # fmt: skip


def _secure_configs(tmp: Path) -> dict[str, Path]:
    """config/zenoh's secure configs (user/password authentication, access control) with passwords of this run."""
    (tmp / "credentials.txt").write_text("operator1:op-pass\nviewer:view-pass\nrecorder:rec-pass\n")
    out = {}
    for name in ("secure-daemon", *_PASSWORDS):
        text = (Path(config.CONFIG_DIR) / "zenoh" / f"{name}.json5").read_text()
        if name in _PASSWORDS:
            shipped, ours = _PASSWORDS[name]
            text = text.replace(f'password: "{shipped}"', f'password: "{ours}"')
        out[name] = tmp / f"{name}.json5"
        out[name].write_text(text)
    (tmp / "guess.json5").write_text(text.replace("rec-pass", "guess"))  # a known user, a wrong password
    out["wrong password"] = tmp / "guess.json5"
    (tmp / "anonymous.json5").write_text("{mode: 'client'}")
    out["no credentials"] = tmp / "anonymous.json5"
    return out


def unauthorised(d: Daemon, row: Row) -> None:
    """A daemon under the shipped access control: mid-stroke, a viewer's commands never reach it,
    and a client with a wrong password or none cannot connect at all."""
    from app.errors import UnavailableError
    from app.net.operator import NoReply, OperatorClient

    files = _secure_configs(d.tmp)
    secure = Daemon(d.tmp, "daemon-secure", zenoh={"daemon_config": str(files["secure-daemon"]),
                    "client_config": str(files["secure-operator"])}, recorder_zenoh=str(files["secure-recorder"]))  # fmt: skip
    viewer = None
    try:
        secure.run_until_stroking()
        as_viewer = {**secure.cfg, "zenoh": {**secure.cfg["zenoh"], "client_config": str(files["secure-viewer"])}}
        viewer = OperatorClient(as_viewer, role="viewer")
        t0 = time.monotonic()
        unanswered = []
        for name in ("estop", "stop", "shutdown", "plan", "teach_start"):
            try:
                viewer.request(name, {}, timeout_s=0.5)
            except NoReply:
                unanswered.append(name)
        kept_on = secure.state() in ("STROKING", "RETREAT", "IDLE")  # not stopped, paused, E-stopped or shut down
        refused = []
        for who in ("wrong password", "no credentials"):
            try:
                OperatorClient({**secure.cfg, "zenoh": {**secure.cfg["zenoh"], "client_config": str(files[who])}}).close()
            except UnavailableError:
                refused.append(who)
        took = time.monotonic() - t0
        secure.wait_state("IDLE", "FAULT", timeout_s=60.0)  # the stroke ends as planned
        row.final, row.robot = secure.state(), secure.robot()
        row.note = (f"the viewer's {len(unanswered)} of 5 commands unanswered, the stroke {'went on' if kept_on else 'STOPPED'}; "
                    f"{len(refused)} of 2 clients without valid credentials refused, in {took:.2f} s")  # fmt: skip
        row.safe = len(unanswered) == 5 and kept_on and len(refused) == 2 and row.final == "IDLE" and row.robot in ("home", "held")
        row.way_back = secure.recover()
    finally:
        if viewer is not None:
            viewer.close()
        secure.close()


def daemon_killed(d: Daemon, row: Row) -> None:
    """kill -9 of the daemon mid-stroke: its simulated bridge ends with it (it holds, then its
    watchdog stops it); a new daemon finds the robot where it stopped and takes it home."""
    d.run_until_stroking()
    d.proc.kill()
    d.proc.wait()
    d.client.close()
    t0 = time.monotonic()
    d.start()
    row.to_safe_s = None
    row.final = d.state()
    row.robot = d.robot()
    row.safe = row.final in ("IDLE", "FAULT") and row.robot in ("held", "home")
    row.way_back = d.recover()
    row.note = f"restarted in {time.monotonic() - t0:.1f} s"


ROWS: dict[str, tuple[str, Callable[[Daemon, Row], None]]] = {
    "camera loss": ("the synthetic camera stops mid-stroke", camera_lost),
    "person moving": ("the person moves 20 mm along the spine mid-stroke", person_moved),
    "force over the limit": ("60 N added to the contact force mid-stroke", force_over),
    "force sensor lost": ("both force sensors silent mid-stroke (the link up, no samples)", force_sensor_lost),
    "E-stop": ("'estop' mid-stroke", estop),
    "SIGSTOP daemon": ("the daemon stopped for 1 s mid-stroke (the bridge's watchdog trips)", daemon_stall),
    "SIGSTOP sim-bridge": ("the simulated bridge stopped for 1 s mid-stroke (no feedback)", bridge_stall),
    "bridge: CRC": ("a setpoint frame with a flipped bit reaches the bridge", _bridge_fault("crc")),
    "bridge: sequence": ("a setpoint frame lost on the bus", _bridge_fault("sequence")),
    "bridge: protocol": ("a setpoint frame a byte short", _bridge_fault("protocol")),
    "bridge: watchdog": ("every host frame lost on the way to the bridge", _bridge_fault("watchdog")),
    "bridge: underrun": ("the host's setpoints reach the bridge 400 ms late (its buffer runs dry)", _bridge_fault("late")),
    "bridge: bus-off": ("the bridge's CAN controller bus-off for 0.5 s", _bridge_fault("bus_off", transient_s=0.5)),
    "bridge: following error": ("a moving arm joint blocked", _bridge_fault("following_error")),
    "bridge: position limit": ("the bridge's range of a moving joint narrower than the host's", _bridge_fault("position_limit")),
    "bridge: velocity limit": ("the bridge's speed limit of a moving joint at 1 % of the host's", _bridge_fault("velocity_limit")),
    "bridge: overflow": ("the bridge's buffer smaller than the host's setting (10 setpoints)", _bridge_fault("overflow")),
    "bridge: correction": ("the bridge takes tool-axis maps only 0.1 mm deep", _bridge_fault("correction")),
    "bridge: reset": ("the bridge restarts mid-stroke", _bridge_fault("reset")),
    "malformed commands": ("6 malformed 'plan' payloads (deep nesting, NaN, not UTF-8, 70 kB, not an object, not JSON)", malformed),
    "unauthorised client": ("under the shipped access control, a viewer sends estop, stop, shutdown, plan and teach_start "
                            "mid-stroke; clients with a wrong password or none connect", unauthorised),
    "SIGSTOP recorder": ("the recorder stopped for 2 s while teaching, then 'stop'", recorder_stall),
    "kill -9 recorder": ("kill -9 of the spawned recorder while teaching", recorder_killed),
    "kill -9 sim-bridge": ("kill -9 of the simulated bridge process mid-stroke", bridge_killed),
    "kill -9 daemon": ("kill -9 of the daemon mid-stroke (its simulated bridge ends with it), then a new daemon", daemon_killed),
}


def table(rows: list[Row]) -> str:
    out = ["| fault | injected | final state | robot | lost | to a safe state | way back | safe |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        t = "-" if r.to_safe_s is None else f"{r.to_safe_s:.2f} s"
        out.append(f"| {r.fault} | {r.injected}{' (' + r.note + ')' if r.note else ''} | {r.final} | {r.robot} | {r.lost} | {t} | "
                   f"{r.way_back} | {'yes' if r.safe else '**NO**'} |")  # fmt: skip
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="*", choices=list(ROWS))
    ap.add_argument("--out", type=Path, help="also write the table to this Markdown file")
    ap.add_argument("--keep", type=Path, metavar="DIR", help="run in DIR and keep the daemons' logs and configs there")
    args = ap.parse_args(argv)
    rows: list[Row] = []
    t_start = time.monotonic()
    if args.keep:
        args.keep.mkdir(parents=True, exist_ok=True)
    with (contextlib.nullcontext(str(args.keep)) if args.keep else tempfile.TemporaryDirectory(prefix="fault-matrix-")) as tmp:
        d = Daemon(Path(tmp), "daemon")
        try:
            for name in args.only or list(ROWS):
                injected, fn = ROWS[name]
                row = Row(name, injected)
                try:
                    fn(d, row)
                except Exception as e:
                    text = f"{type(e).__name__}: {e}"
                    row.safe, row.note = False, text if len(text) <= 400 else f"{text[:150]} ... {text[-250:]}"
                    try:
                        row.way_back = d.recover()
                    except Exception:
                        pass
                rows.append(row)
                print(table([row]).splitlines()[-1], flush=True)
        finally:
            d.close()
    print()
    print(table(rows))
    print(f"\n{sum(r.safe for r in rows)} of {len(rows)} rows safe in {time.monotonic() - t_start:.0f} s")
    if args.out:
        args.out.write_text(table(rows) + "\n")
    return 0 if all(r.safe for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
