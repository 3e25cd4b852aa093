"""`massage sim-bridge`: the simulated servo bridge as its own process, behind slcan over TCP.

    massage sim-bridge [--can slcan:socket://127.0.0.1:PORT ...] [--config FILE]
                       [--profile fd|classic] [--seed N] [--teach-arms left|right|both]
                       [--limits robot|config] [--rt-priority N] [--stats] [--control]

The host then opens ``slcan`` on the printed ``socket://`` URL exactly as it opens a
USB-serial adapter, so the daemon and the "hardware" are separate processes as they are
on the robot. With no ``--can`` it listens on the ``[bridge]`` channels; port 0 picks a
free port. One ``--can`` per bus (classic: one per ``classic_groups`` entry). It prints
``sim-bridge: bus N listening on socket://HOST:PORT`` for each bus, then ``sim-bridge:
ready``, and runs until SIGINT or SIGTERM, when it stops its loop, closes the listening
sockets and exits 0 (with ``--stats``, a summary on stdout first).

Joint limits (and the start pose) come from the robot model (planning.motion.robot, the URDF of
``[robot]``) when that module is installed; ``--limits config`` or its absence uses the
``[bridge.sim]`` defaults. Exit codes: 0 stopped by a signal, 2 bad input (config, a URL
that is not loopback, a port in use).

``--control`` (tests and tools/fault_matrix.py only; the daemon passes it with ``[daemon]
test_controls = true``) takes fault-injection requests on stdin, one JSON object a line,
``{"fault": NAME, ...}`` with a name of drivers/bridge/inject.py, and answers each with a
``sim-bridge: control {"ok": true, "done": ...}`` (or ``"ok": false, "error"``) line.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time
from typing import Any

import config
from app.errors import AppError
from app.signals import StopSignals


# A bridge that was just let go (its daemon killed) runs its controlled stop before it frees its
# port: a new one waits that long for the port rather than failing at once.
PORT_WAIT_S = 5.0


def _listen(server: Any, channel: str, wait_s: float) -> Any:
    """``server(channel)``, tried again while its port is still in use, for at most ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while True:
        try:
            return server(channel)
        except Exception as e:
            if "in use" not in str(e) or time.monotonic() >= deadline:
                raise
            time.sleep(0.1)


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "sim-bridge",
        help="run the simulated CAN servo bridge as a separate process (slcan over TCP)",
        description="Run the simulated servo bridge (13 axes, 1 ms loop, watchdog, limits, faults) behind "
        "an slcan-over-TCP adapter on loopback, for the host to open with "
        "can.Bus(interface='slcan', channel='socket://127.0.0.1:PORT'). Stops on SIGINT/SIGTERM.",
    )
    p.add_argument("--can", action="append", metavar="slcan:socket://127.0.0.1:PORT",
                   help="where to listen, one per bus (default: the [bridge] channels); port 0 picks a free one")  # fmt: skip
    p.add_argument("--config", metavar="FILE", help="config file overriding config/default.toml")
    p.add_argument("--profile", choices=["fd", "classic"], help="bus profile (default: [bridge] profile)")
    p.add_argument("--seed", type=int, help="seed of the encoder noise and the teach-mode hand motion")
    p.add_argument("--teach-arms", choices=["left", "right", "both"], help="arms the scripted hand moves in teach mode")
    p.add_argument("--limits", choices=["robot", "config"], default="robot",
                   help="joint limits from the robot model (URDF, default) or from [bridge.sim]")  # fmt: skip
    p.add_argument("--rt-priority", type=int, metavar="N", help="SCHED_FIFO priority of the simulator's loop (default: [bridge.sim])")
    p.add_argument("--control", action="store_true",
                   help="test only: take fault-injection requests on stdin, one JSON object a line "
                   "({\"fault\": NAME, ...}: drivers/bridge/inject.py), each answered on stdout")  # fmt: skip
    p.add_argument("--stats", action="store_true", help="when stopped, print a summary (ticks, late ticks, bus load) and the time of each E-stop")
    p.set_defaults(func=run)


def spawn(extra_args: list[str], *, buses: int = 1, timeout_s: float = 60.0, **popen: Any) -> tuple[Any, list[str]]:
    """Start ``massage sim-bridge`` (port 0 on loopback unless ``--can`` is in ``extra_args``)
    as a child process; returns it and the ``socket://`` endpoints it printed once ready."""
    import os
    import subprocess
    import time

    argv = [sys.executable, "-m", "app", "sim-bridge", *extra_args]
    if "--can" not in extra_args:
        for _ in range(buses):
            argv += ["--can", "slcan:socket://127.0.0.1:0"]
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"}, **popen
    )  # fmt: skip
    endpoints: list[str] = []
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        if " listening on " in line:
            endpoints.append(line.rsplit(" ", 1)[1].strip())
        if line.startswith("sim-bridge: ready"):
            return proc, endpoints
    proc.kill()
    proc.wait()
    raise AppError(f"massage sim-bridge did not become ready (exit code {proc.returncode})")


def _serve_control(sim: Any, lines: Any) -> None:
    """``--control``: each stdin line a request ``{"fault": NAME, ...args}``; each answered with one
    ``sim-bridge: control {"ok": ..., "done" | "error": ...}`` line. Ends at end of input."""
    from drivers.bridge.inject import CONTROL_REPLY, inject_fault

    for line in lines:
        try:
            request = json.loads(line)
            if not isinstance(request, dict) or not isinstance(request.get("fault"), str):
                raise ValueError('a request is a JSON object with a "fault" name')
            name = request.pop("fault")
            answer = {"ok": True, "done": inject_fault(sim, name, **request)}
            print(f"sim-bridge: injected {name} {json.dumps(request)}", file=sys.stderr, flush=True)
        except (ValueError, TypeError) as e:
            answer = {"ok": False, "error": str(e)}
        print(CONTROL_REPLY + json.dumps(answer), flush=True)


def _limits(cfg: dict[str, Any], which: str) -> tuple[dict[str, Any], str]:
    """Joint limits and start pose for the SimBridge, and where they came from."""
    if which == "robot":
        try:
            from planning.motion.robot import load_robot
        except ImportError:
            return {}, "[bridge.sim] (planning.motion.robot is not installed)"
        robot = load_robot(cfg)
        limits = {k: getattr(robot, k) for k in ("pos_min", "pos_max", "vel_max", "acc_max", "jerk_max")}
        home = getattr(robot, "home_q", None)
        if home is not None:
            limits["start_q"] = home
        return limits, f"robot model {getattr(robot, 'urdf_path', '[robot]')}"
    return {}, "[bridge.sim]"


def run(args: argparse.Namespace) -> int:
    from drivers.bridge import SimBridge, bridge_config, parse_can_spec
    from drivers.bridge.errors import BusError
    from drivers.bridge.profiles import profile_load
    from drivers.bridge.slcan_server import SlcanServerBus

    cfg = config.load(args.config)
    table = dict(cfg.get("bridge", {}))
    if args.profile:
        table["profile"] = args.profile
    if args.can:
        specs = [parse_can_spec(s) for s in args.can]
        if len({i for i, _ in specs}) != 1:
            raise AppError("--can: every bus must use the same interface")
        table.update(interface=specs[0][0], channels=[c for _, c in specs])
    sim_over = {"seed": args.seed, "teach_arms": args.teach_arms, "realtime_priority": args.rt_priority}
    sim_over = {k: v for k, v in sim_over.items() if v is not None}
    if sim_over:  # checked like the config file's own values (a negative seed, priority 200...)
        table["sim"] = {**table.get("sim", {}), **sim_over}
    bcfg = bridge_config(table)
    if bcfg.interface != "slcan" or not all(c.startswith("socket://") for c in bcfg.channels):
        raise AppError(
            f"sim-bridge serves slcan over TCP (slcan:socket://127.0.0.1:PORT), not {bcfg.interface}:{','.join(bcfg.channels)}; "
            "a 'virtual' bus works inside one process only (use drivers.bridge.SimBridge there)"
        )
    limits, source = _limits(cfg, args.limits)

    buses: list[Any] = []
    try:
        for i, channel in enumerate(bcfg.channels):
            try:
                buses.append(_listen(SlcanServerBus, channel, PORT_WAIT_S))
            except Exception as e:  # can.CanInitializationError: port in use, not loopback
                raise BusError(f"bus {i}: {e}") from None
        sim = SimBridge(bcfg, buses, **limits)
        stop = StopSignals().install()
        try:
            sim.start()
            if args.control:
                threading.Thread(target=_serve_control, args=(sim, sys.stdin), name="sim-bridge-control", daemon=True).start()
            for i, bus in enumerate(buses):
                print(f"sim-bridge: bus {i} listening on {bus.endpoint}", flush=True)
            load = ", ".join(f"bus {b.bus} {100 * b.worst:.1f} %" for b in profile_load(bcfg))
            print(
                f"sim-bridge: profile {bcfg.profile}, {len(buses)} bus(es), worst-case load at 1 kHz: {load}; "
                f"limits from {source}; watchdog {bcfg.watchdog_ms} ms, buffer {bcfg.buffer_capacity}",
                file=sys.stderr, flush=True,
            )  # fmt: skip
            print("sim-bridge: ready", flush=True)
            stop.sleep_until_signalled()
        finally:
            sim.close()
            stop.restore()
        if args.stats:
            st = sim.stats
            loads = " ".join(f"{100 * n:.1f}%/{100 * w:.1f}%" for n, w in sim.bus_load())
            print(
                f"sim-bridge: {st.ticks} ticks, {st.late_ticks} late (max {st.max_late_ms:.1f} ms), "
                f"{st.slipped_ms} ms paused in {st.slips} stall(s) of its own, "
                f"{st.consumed} setpoints in {st.streams} stream(s), {st.underruns} underrun(s), "
                f"{st.crc_errors} CRC error(s), bus load nominal/worst {loads}",
                flush=True,
            )
            # [received, applied] time.monotonic() of each E-stop: tools/bench_bridge.py's one-way latency
            print(f"sim-bridge: estops {json.dumps([list(e) for e in st.estops])}", flush=True)
        print("sim-bridge: stopped", flush=True)
        return 0
    finally:
        for bus in buses:
            bus.shutdown()
