"""Test-only fault injection over zenoh: ``massage/<robot_id>/test/*`` queryables acting on the simulators.

Declared only when ``[daemon] test_controls = true`` (off by default, never on a robot), so
that tests can drive a daemon running as its own process through the safety faults:
the person moves, the camera is lost, the force goes over the limit, the bridge faults.
Each replies ``{"ok": true, ...}`` or ``{"ok": false, "error": ...}`` like a command.
"""

from __future__ import annotations

import logging
from typing import Any

import numpy as np

from app.daemon.hardware import Hardware
from app.errors import AppError
from app.net.keys import RobotKeys
from app.net.queries import query_args, reply

log = logging.getLogger("massage.daemon")


def _sim(hw: Hardware, name: str) -> Any:
    sim = hw.sim.get(name)
    if sim is None:
        raise AppError(f"no simulated {name.replace('_', ' ')} to inject faults into")
    return sim


def move_body(hw: Hardware, args: dict[str, Any]) -> dict[str, Any]:
    """The synthetic person moves: the camera shows it, and the contact model's skin moves with it."""
    cam = _sim(hw, "camera")
    before = cam.truth.body_frame()
    # the truth moves at once; the camera renders the moved scene in a thread of its own
    cam.move_body(float(args.get("dx_m", 0.0)), float(args.get("dy_m", 0.0)), float(args.get("yaw_deg", 0.0)),
                  wait=False)  # fmt: skip
    after = cam.truth.body_frame()
    model = hw.contact_model
    if model is not None:
        # p_body = R p_cam + T before and after: the camera-frame motion is p' = R2^T (R1 p + T1 - T2)
        (r1, t1), (r2, t2) = before, after
        rot = r2.T @ r1
        model.move_skin(rot, r2.T @ (t1 - t2))
    return {"moved": args}


def scene(hw: Hardware, args: dict[str, Any]) -> dict[str, Any]:
    """Whether the synthetic camera still renders a move (until then its frames may show the old scene)."""
    return {"rendering": bool(_sim(hw, "camera").rendering)}


def camera(hw: Hardware, args: dict[str, Any]) -> dict[str, Any]:
    cam = _sim(hw, "camera")
    cam.set_lost(bool(args.get("lost", True)))
    return {"lost": bool(args.get("lost", True))}


def force(hw: Hardware, args: dict[str, Any]) -> dict[str, Any]:
    model = hw.contact_model
    if model is None:
        raise AppError("no simulated force sensor (contact model) to inject a force into")
    extra = float(args.get("extra_n", 0.0))
    model.extra_force_n = np.array([0.0, 0.0, extra])
    return {"extra_n": extra}


def force_sensor(hw: Hardware, args: dict[str, Any]) -> dict[str, Any]:
    """The simulated force sensors go silent (``lost``, the link up and nothing on it) or speak again;
    ``arm`` picks one tool's sensor (default: every one)."""
    lost = bool(args.get("lost", True))
    arm = args.get("arm")
    sims = {a: getattr(s, "sim", None) for a, s in hw.forces.items() if arm in (None, a)}
    sims = {a: s for a, s in sims.items() if s is not None and hasattr(s, "stall")}
    if not sims:
        raise AppError(f"no simulated force sensor{f' on the {arm} tool' if arm else ''} to silence")
    for s in sims.values():
        s.stall(lost)
    return {"lost": lost, "arms": sorted(sims)}


def bridge(hw: Hardware, args: dict[str, Any]) -> dict[str, Any]:
    """A fault of the simulated bridge: ``kill`` (the spawned process dies) or one of
    drivers.bridge.inject's names, in the process (``--control``) or in-process."""
    from drivers.bridge.inject import FAULT_NAMES, inject_fault

    args = dict(args)
    fault = str(args.pop("fault", ""))
    if fault == "kill":
        _sim(hw, "bridge_process").kill()
        return {"killed": True}
    if fault not in FAULT_NAMES:
        raise AppError(f"unknown bridge fault {fault!r} (kill, {', '.join(FAULT_NAMES)})")
    sim = hw.sim.get("bridge")
    if sim is not None:
        try:
            return {"fault": fault, "done": inject_fault(sim, fault, **args)}
        except ValueError as e:
            raise AppError(f"bridge fault {fault}: {e}") from None
    return {"fault": fault, "done": _sim(hw, "bridge_process").control({"fault": fault, **args})}


CONTROLS = {"move_body": move_body, "scene": scene, "camera": camera, "force": force, "force_sensor": force_sensor, "bridge": bridge}


def install_test_controls(hw: Hardware, session: Any, robot: RobotKeys) -> Any:
    """Declare ``massage/<robot_id>/test/*`` on ``session``, acting on ``hw``'s simulators; returns the queryable."""
    log.warning("TEST CONTROLS ENABLED: %s can inject faults ([daemon] test_controls = true)", robot.test_all)

    def on_query(query: Any) -> None:
        name = robot.name_of(str(query.key_expr), robot.test_prefix)
        try:
            control = CONTROLS.get(name)
            if control is None:
                result = {"ok": False, "error": f"unknown test control '{name}' (known: {', '.join(CONTROLS)})"}
            else:
                args = query_args(query)
                result = {"ok": True, **control(hw, args)}
                log.warning("test control %s: %s", name, args)
        except Exception as e:  # zenoh would swallow it: reply with it
            result = {"ok": False, "error": f"{type(e).__name__}: {e}"}
        reply(query, {**result, "robot_id": robot.robot_id}, robot.test(name) if name in CONTROLS else None)

    return session.declare_queryable(robot.test_all, on_query)


def inject(client: Any, name: str, **args: Any) -> dict[str, Any]:
    """Client side (tests): call test control ``name``; raises AppError if the daemon refuses."""
    reply = client._get(client.keys.test(name), args, 5.0)
    if reply is None:
        raise AppError(f"test control {name}: no reply (is [daemon] test_controls on?)")
    if not reply.get("ok"):
        raise AppError(f"test control {name}: {reply.get('error')}")
    return reply
