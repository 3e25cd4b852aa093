"""Opening the daemon's devices from the config: robot model, planners, bridge, camera, force sensor.

The embedded default (no hardware): ``[daemon] sim_bridge = "spawn"`` starts
``massage sim-bridge`` as a child process on the slcan-over-TCP channel of ``[bridge]``
(so the "hardware" is a separate process, as it is on a robot), the synthetic camera
renders the person, and the simulated force sensor reports what the contact model
(app/daemon/contact_model.py) computes from the measured joints. With ``sim_bridge =
"external"`` the daemon only connects: to a real bridge, or to a simulator someone else
runs. Children die with the daemon, even on SIGKILL (Linux parent-death signal).
"""

from __future__ import annotations

import ctypes
import dataclasses
import json
import logging
import os
import queue
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from app.daemon.camera import CameraWatcher
from app.daemon.contact_model import ContactModel, contact_model_config
from app.daemon.hardware import Hardware
from app.daemon.safety import SafetyConfig
from app.daemon.settings import DaemonConfig
from app.errors import AppError, UnavailableError
from app.jobs.warm_up import warm_up
from drivers.bridge.inject import CONTROL_REPLY

log = logging.getLogger("massage.daemon")

_PR_SET_PDEATHSIG = 1


def child_preexec() -> None:
    """In a child process before exec: get SIGTERM when the parent dies (Linux; elsewhere a no-op)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except Exception:
        pass


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, Mapping):  # an inline table (a list of tables, e.g. [strokes] designs)
        return "{" + ", ".join(f"{json.dumps(str(k))} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise AppError(f"cannot write config value {v!r}")


def toml_dumps(data: Mapping[str, Any], prefix: str = "") -> str:
    """TOML text of nested tables of scalars and lists: what config/default.toml holds."""
    out = []
    scalars = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, Mapping)]
    if prefix and (scalars or not any(isinstance(v, Mapping) for v in data.values())):
        out.append(f"[{prefix}]")
    out.extend(scalars)
    for k, v in data.items():
        if isinstance(v, Mapping):
            sub = toml_dumps(v, f"{prefix}.{k}" if prefix else k)
            if sub:
                out.append(sub)
    return "\n".join(out)


def write_config(cfg: Mapping[str, Any], path: Path) -> Path:
    """The merged config as one TOML file (for a child process that takes ``--config``)."""
    path.write_text(toml_dumps(cfg) + "\n", encoding="utf-8")
    return path


def _within_tool_speed(mcfg: Any, cfg: Mapping[str, Any]) -> Any:
    """``[motion] p2p_tool_speed_mm_s`` kept within 95 % of ``[safety] max_tool_speed_m_s``: every
    point-to-point move (a way home from wherever the robot stopped above all) must pass the checks."""
    from app.daemon.safety import safety_config

    limit_mm_s = 0.95 * safety_config(cfg).max_tool_speed_m_s * 1e3
    if mcfg.p2p_tool_speed_mm_s <= limit_mm_s:
        return mcfg
    log.info("[motion] p2p_tool_speed_mm_s %.0f lowered to %.0f (95 %% of [safety] max_tool_speed_m_s)",
             mcfg.p2p_tool_speed_mm_s, limit_mm_s)  # fmt: skip
    return dataclasses.replace(mcfg, p2p_tool_speed_mm_s=limit_mm_s)


class Planner:
    """Perception (planning.perception.pipeline) and motion (planning.motion.program, planning.motion.retreat, planning.motion.online) for the daemon."""

    def __init__(self, cfg: Mapping[str, Any], robot: Any) -> None:
        from app.jobs.labelled_plan import configured_labeller
        from planning.perception.pipeline import pipeline_config
        from planning.motion.settings import motion_config

        self.cfg = cfg
        self.robot = robot
        self.pipeline = pipeline_config(cfg)
        self.motion_cfg = _within_tool_speed(motion_config(cfg), cfg)
        self.labeller = configured_labeller(cfg)  # [camera] labeller, for frames without labels

    def label(self, frame: Any) -> tuple[Any, dict[str, Any]]:
        """The frame to plan from and where its labels came from (app.jobs.labelled_plan): a frame
        without labels goes through ``[camera] labeller``. SceneRefusedError: no prone person in
        view (a refused scan); LabellerError: the labeller broke its contract (a camera fault)."""
        from app.jobs.labelled_plan import label_for_planning

        return label_for_planning(frame, self.labeller)

    def body_frame(self, frame: Any) -> tuple[Any, float, Any]:
        from planning.perception.body_frame import estimate_body_frame

        est = estimate_body_frame(frame, self.pipeline.perception)
        return est.body_frame, float(est.confidence), est

    def plan(self, frame: Any, labels: dict[str, Any] | None = None) -> tuple[Any, Any]:
        """The plan of a labelled frame (from :meth:`label`, whose report ``labels`` the plan then carries)."""
        from app.jobs.labelled_plan import attach_labels
        from planning.perception.pipeline import plan_scan_detailed

        result = plan_scan_detailed(frame, self.pipeline)
        if labels is not None:
            attach_labels(result.plan, labels)
        return result.plan, result.estimate

    def motion(self, plan: Any, start_q: np.ndarray) -> Any:
        from planning.motion.program import plan_motion

        return plan_motion(plan, self.robot, self.motion_cfg, start_q=start_q)

    def runner(self, traj: Any) -> Any:
        from planning.motion.online import ProgramRunner

        return ProgramRunner(traj, self.robot, self.motion_cfg)

    def retreat(self, q_from: np.ndarray, program: Any) -> Any:
        from planning.motion.retreat import plan_retreat

        return plan_retreat(np.asarray(q_from, dtype=np.float64), self.robot, self.motion_cfg)


def _is_local_slcan(bcfg: Any) -> bool:
    return bcfg.interface == "slcan" and all(c.startswith("socket://127.") or c.startswith("socket://localhost") for c in bcfg.channels)


#: how `massage sim-bridge` says where each bus listens (a port 0 in the config is picked there)
_LISTENING = re.compile(r"sim-bridge: bus \d+ listening on (socket://\S+)$")


def _free_port_channels(bcfg: Any) -> bool:
    """Whether a [bridge] channel asks for a free port (socket://HOST:0)."""
    return any(c.startswith("socket://") and c.rsplit(":", 1)[-1] == "0" for c in bcfg.channels)


class SimBridgeProcess:
    """``massage sim-bridge`` as a child process; its output goes to the daemon's log."""

    def __init__(self, cfg: Mapping[str, Any], bcfg: Any, *, control: bool = False) -> None:
        self._tmp = Path(tempfile.mkdtemp(prefix="massage-sim-bridge-"))
        cfg_file = write_config(cfg, self._tmp / "config.toml")
        argv = [sys.executable, "-m", "app", "sim-bridge", "--config", str(cfg_file)] + (["--control"] if control else [])
        log.info("starting the simulated bridge: %s", " ".join(argv[2:]))
        # its own process group: a Ctrl-C in the daemon's terminal must not kill the "hardware"
        # before the daemon has stopped the robot with it
        self.proc = subprocess.Popen(
            argv, stdin=subprocess.PIPE if control else subprocess.DEVNULL, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, start_new_session=True, preexec_fn=child_preexec,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )  # fmt: skip
        self.ready = threading.Event()
        self.channels: list[str] = []  # the socket:// URL of each bus, as the simulator printed it
        self._replies: queue.Queue[dict[str, Any]] = queue.Queue()  # --control's answers
        self._control_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="sim-bridge-output", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            line = line.rstrip()
            log.info("%s", line)
            listening = _LISTENING.match(line)
            if listening:
                self.channels.append(listening.group(1))
            if line.startswith("sim-bridge: ready"):
                self.ready.set()
            if line.startswith(CONTROL_REPLY):  # --control's answer to a request
                try:
                    self._replies.put(json.loads(line[len(CONTROL_REPLY):]))
                except ValueError:
                    self._replies.put({"ok": False, "error": f"unreadable reply: {line}"})

    def control(self, request: Mapping[str, Any], timeout_s: float = 5.0) -> str:
        """Fault injection (test controls): one ``--control`` request; what it did, or AppError."""
        if self.proc.stdin is None:
            raise AppError("the simulated bridge was started without --control ([daemon] test_controls = false)")
        with self._control_lock:
            while not self._replies.empty():
                self._replies.get_nowait()
            try:
                self.proc.stdin.write(json.dumps(dict(request)) + "\n")
                self.proc.stdin.flush()
                reply = self._replies.get(timeout=timeout_s)
            except (OSError, ValueError):
                raise AppError("the simulated bridge is gone") from None
            except queue.Empty:
                raise AppError(f"the simulated bridge did not answer a control request within {timeout_s:g} s") from None
        if not reply.get("ok"):
            raise AppError(f"simulated bridge: {reply.get('error')}")
        return str(reply.get("done", ""))

    def wait_ready(self, deadline: float) -> None:
        """Until the simulator says it listens; UnavailableError if it exits or takes too long."""
        while not self.ready.wait(0.05):
            if not self.alive or time.monotonic() > deadline:
                raise UnavailableError(
                    f"the simulated bridge {'exited with code ' + str(self.proc.returncode) if not self.alive else 'did not start'} "
                    "(is its [bridge] channel already in use? see the log above)"
                )

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        """Fault injection: the bridge process dies."""
        if self.alive:
            self.proc.kill()
            self.proc.wait(timeout=5.0)

    def close(self) -> None:
        if self.alive:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        self._reader.join(timeout=2.0)
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
        for f in self._tmp.iterdir():
            f.unlink()
        self._tmp.rmdir()


def _connect_bridge(bcfg: Any, deadline: float, proc: SimBridgeProcess | None) -> tuple[Any, list[str]]:
    """BridgeClient.open(...).start(), retried until ``deadline`` (a child bridge needs a moment);
    returns it and the channels it is on (a spawned simulator's own ports)."""
    from drivers.bridge import BridgeClient, BridgeError

    last: Exception | None = None
    if proc is not None:
        proc.wait_ready(deadline)
        if len(proc.channels) == len(bcfg.channels):  # the ports it took (port 0 in the config: free ones)
            bcfg = dataclasses.replace(bcfg, channels=list(proc.channels))
    elif _free_port_channels(bcfg):
        raise AppError(
            f"[bridge] channels {', '.join(bcfg.channels)}: port 0 (a free port) works only for a simulated bridge "
            "the daemon starts itself ([daemon] sim_bridge = \"spawn\"); name the bridge's port"
        )
    while time.monotonic() < deadline:
        if proc is not None and not proc.alive:
            raise UnavailableError(f"the simulated bridge exited with code {proc.proc.returncode} while starting")
        try:
            client = BridgeClient.open(bcfg)
        except (BridgeError, OSError) as e:
            last = e
            time.sleep(0.2)
            continue
        try:
            client.start(wait_s=max(0.5, min(5.0, deadline - time.monotonic())))
        except BridgeError as e:
            last = e
            client.close()
            continue
        return client, list(bcfg.channels)
    from drivers.bridge import BridgeTimeout

    raise BridgeTimeout(f"the bridge on {', '.join(bcfg.channels)} did not answer: {last}")


#: what opens the daemon's hardware: ``factory(cfg, settings, safety)`` (the tests pass one of fakes)
HardwareFactory = Callable[[Mapping[str, Any], DaemonConfig, SafetyConfig], Hardware]


def open_hardware(cfg: Mapping[str, Any], settings: DaemonConfig, safety: SafetyConfig) -> Hardware:
    """Everything the daemon drives, from the merged config. Closes what it opened if any step fails."""
    from drivers.bridge import bridge_config
    from drivers.camera.labeller import camera_from_config
    from planning.motion.robot import load_robot

    robot = load_robot(cfg)
    # the planner's compiled loops, loaded (or compiled, once per install) before anything streams
    done = warm_up(cfg, robot)
    log.info("[planner] warmed up in %.2f s%s", done.seconds, "" if done.complete else f": {done.note}")
    hw = Hardware(robot=robot, planner=Planner(cfg, robot), bridge=None)
    try:
        bcfg = bridge_config(cfg.get("bridge", {}))
        mode = settings.sim_bridge
        deadline = time.monotonic() + settings.startup_timeout_s
        proc = None
        if mode == "spawn" and not _is_local_slcan(bcfg):
            log.info("[bridge] is %s on %s, not a local simulator: connecting to it", bcfg.interface, bcfg.channels)
            mode = "external"
        if mode == "spawn":
            proc = SimBridgeProcess(cfg, bcfg, control=settings.test_controls)
            hw.sim["bridge_process"] = proc
            hw.closers.append(("simulated bridge", proc.close))
        elif mode == "in-process":
            from drivers.bridge import SimBridge, close_buses, open_buses

            buses = open_buses(bcfg)
            sim = SimBridge(bcfg, buses, pos_min=robot.pos_min, pos_max=robot.pos_max, vel_max=robot.vel_max,
                            acc_max=robot.acc_max, jerk_max=robot.jerk_max, start_q=_home(robot)).start()  # fmt: skip
            hw.sim["bridge"] = sim
            hw.closers.append(("simulated bridge", lambda: (sim.close(), close_buses(buses))))
        bridge, hw.bridge_channels = _connect_bridge(bcfg, deadline, proc)
        hw.bridge = bridge
        hw.closers.append(("bridge", bridge.close))

        cam_cfg = cfg.get("camera", {})
        driver = cam_cfg.get("driver", "synthetic")
        camera = camera_from_config(cfg, labelled=False)  # the planner labels the frames it plans from
        if driver == "synthetic":
            hw.sim["camera"] = camera
        watcher = CameraWatcher(camera, timeout_ms=safety.camera_timeout_ms, idle_period_s=1.0 / settings.camera_rate_hz)
        watcher.start()
        hw.camera = watcher
        hw.closers.append(("camera", watcher.close))

        _open_force_sensor(cfg, safety, hw)
    except BaseException:
        hw.close()
        raise
    return hw


def _home(robot: Any) -> np.ndarray | None:
    home = getattr(robot, "home_q", None)
    return None if home is None else np.asarray(home, dtype=np.float64)


def _open_force_sensor(cfg: Mapping[str, Any], safety: SafetyConfig, hw: Hardware) -> None:
    """One force sensor per tool of ``[force_sensor] arms``; simulated ones read the contact model."""
    from drivers.force import create_force_sensors, force_sensor_config

    fcfg = force_sensor_config(cfg.get("force_sensor", {}))
    if not fcfg.enabled:
        log.warning("no force sensor ([force_sensor] enabled = false): contact force is not checked")
        return
    models: dict[str, Any] = {}
    if fcfg.driver in ("sim", "sim-tcp"):
        from planning.motion.robot import load_robot

        bridge = hw.bridge

        def measured_q() -> np.ndarray | None:
            try:
                return np.asarray(bridge.latest(max_age_ms=float("inf")).q_measured, dtype=np.float64)
            except Exception:
                return None

        fk_robot = load_robot(cfg)  # its own model: FK in the sensors' threads must not share state
        model = ContactModel(fk_robot.fk, np.asarray(hw.robot.camera_to_base), measured_q, contact_model_config(cfg),
                             clock=time.monotonic)  # fmt: skip
        camera = hw.sim.get("camera")
        if camera is not None and hasattr(camera, "set_breathing"):
            camera.set_breathing(model.breathing)  # one person: the camera shows the breathing the tools feel
        hw.contact_model = model
        hw.sim["force"] = model
        models = {arm: model.model(arm) for arm in fcfg.arms}
    sensors = create_force_sensors(fcfg, models)
    for arm, sensor in sensors.items():
        sensor.open()
        hw.forces[arm] = sensor
        hw.closers.append((f"{arm} force sensor", sensor.close))
    hw.force = next(iter(sensors.values()))
