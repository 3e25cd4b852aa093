"""`massage recorder`: the teach recorder as its own process (a zenoh client of the daemon).

Set ``[teach] recorder = "process"`` so that the daemon does not record as well. The
recorder first recovers any unfinished recording in its folder, then writes every teach
session it hears about until SIGINT or SIGTERM, which finish the open file cleanly.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import config
from app.errors import UnavailableError
from app.net.fleet import check_robot_arg, fleet_config
from app.signals import StopSignals


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("recorder", help="record teach sessions into MCAP files (own process)")
    p.add_argument("--config", metavar="FILE", help="config file overriding config/default.toml")
    p.add_argument("--dir", metavar="DIR", help="recordings folder (default: [teach] recordings_dir)")
    p.add_argument("--robot", metavar="ID", help="the robot whose teach sessions it records (default: [fleet] robot_id)")
    p.add_argument("--wait", metavar="S", type=float, default=30.0, help="seconds to wait for the daemon (default 30)")
    p.add_argument("--quiet", action="store_true", help="print only errors")
    p.set_defaults(func=run)


def robot_fk(cfg: dict[str, Any]) -> tuple[Any, str | None]:
    """The forward kinematics of the configured robot for the TCP channels, or (None, why not)."""
    try:
        from planning.motion.robot import load_robot
    except ImportError:
        return None, "no robot model module (planning.motion.robot)"
    from app.teach.writer import fk_function

    try:
        robot = load_robot(cfg)
    except Exception as e:
        return None, f"robot model: {e}"
    return fk_function(robot), None


def _open_client(cfg: dict[str, Any], wait_s: float) -> Any:
    from app.net.session import open_session

    deadline = time.monotonic() + wait_s
    while True:
        try:
            return open_session(cfg, "recorder")
        except UnavailableError:
            if time.monotonic() >= deadline:
                raise
            time.sleep(0.5)


def run(args: argparse.Namespace) -> int:
    from app.teach.recorder import Recorder, use_realtime
    from app.teach.recordings import older_recordings
    from app.teach.settings import teach_config

    import logging

    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stderr)
    cfg = config.load(args.config)
    robot_id = check_robot_arg(args.robot) if args.robot else fleet_config(cfg).robot_id
    tc = teach_config(cfg, robot_id)
    folder = Path(args.dir).expanduser() if args.dir else tc.folder
    fk, why = robot_fk(cfg)
    say = (lambda *a: None) if args.quiet else (lambda *a: print(*a, flush=True))
    if why:
        say(f"recorder: TCP poses will not be recorded ({why})")
    # before zenoh starts its threads, so that they and the writer inherit the priority
    why = use_realtime(tc.realtime_priority)
    if why:
        print(f"recorder: warning: {why}", file=sys.stderr, flush=True)
    stop = StopSignals().install()
    session = _open_client(cfg, args.wait)
    recorder = Recorder(
        session,
        folder,
        flush_interval_ms=tc.flush_interval_ms,
        fsync_interval_ms=tc.fsync_interval_ms,
        tcp_rate_hz=tc.tcp_rate_hz,
        fk=fk,
        robot_id=robot_id,
    )

    def on_report(sample: Any) -> None:
        try:
            body = json.loads(sample.payload.to_bytes())
            event = body.get("event")
            if event == "recording":
                say(f"recorder: recording '{body['name']}'")
            elif event == "finished":
                say(
                    f"recorder: finished '{body['name']}': {body['messages']} samples, "
                    f"{body['duration_s']:.3f} s, {body['gaps']} gap(s) -> {body['path']}"
                )
            elif event == "gap":
                say(f"recorder: '{body['name']}': {body['missing']} feedback frame(s) missing after seq {body['after_seq']}")
            elif event == "error":
                print(f"recorder: error: {body.get('error')}", file=sys.stderr, flush=True)
        except Exception:
            pass

    try:
        recorder.start()
        for rep in recorder.recovered:
            say(f"recorder: {rep['message']}")
        older = older_recordings(tc) if not args.dir else []
        if older:
            print(f"recorder: note: {len(older)} recording(s) made before robot ids are in {older[0].parent}; "
                  f"move them into {folder} to list and play them on robot {robot_id}", file=sys.stderr, flush=True)  # fmt: skip
        listener = session.declare_subscriber(recorder.keys.teach_recorded, on_report)
        say(f"recorder: ready, recording robot {robot_id} into {folder}")
        stop.sleep_until_signalled()
        listener.undeclare()
    finally:
        recorder.close()
        try:
            session.close()
        except Exception:
            pass
        stop.restore()
    say("recorder: stopped")
    return 0
