"""Named faults of the simulated bridge, one for each fault flag it can raise on its own.

``inject_fault(sim, name, **args)`` is what a test, the daemon's test controls and
``massage sim-bridge --control`` call; each name provokes one flag of
docs/bridge-protocol.md section 10 the way it happens on a robot, from the bus or from the
bridge itself, never by setting the flag:

========================  ===================================================================
name                      what happens (the flag it raises)
========================  ===================================================================
``crc``                   one setpoint frame arrives with a bit flipped (CRC)
``sequence``              one setpoint frame is lost on the bus (SEQUENCE)
``protocol``              one setpoint frame arrives a byte short (PROTOCOL)
``watchdog``              every host frame is lost until cleared (WATCHDOG)
``late``                  the host's setpoints arrive ``delay_ms`` late until cleared (UNDERRUN)
``bus_off``               the bridge's controller on ``bus`` goes bus-off (BUS_OFF)
``following_error``       ``joint`` is blocked (FOLLOWING_ERROR)
``position_limit``        the bridge's range of ``joint`` is narrower than the host's (POSITION_LIMIT)
``velocity_limit``        the bridge's speed limit of ``joint`` is lower (VELOCITY_LIMIT)
``overflow``              the bridge's buffer is smaller than the host's setting (OVERFLOW)
``correction``            the bridge takes shallower tool-axis maps than the host sends (CORRECTION)
``reset``                 the bridge restarts (RESET)
``clear``                 every injected fault ends (latched flags stay until clear_fault)
========================  ===================================================================

The host's E-stop raises ESTOP. Returns a one-line description; ValueError on a bad name or argument.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from drivers.bridge import protocol as p

#: the setpoint frames of either profile (FD: one; classic: one per joint pair)
SETPOINT_IDS = frozenset(range(p.FrameId.SETPOINT, p.FrameId.SETPOINT + p.MAX_PAIRS))


def _int(args: dict[str, Any], key: str, default: int, lo: int, hi: int) -> int:
    value = args.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{key} must be an integer in [{lo}, {hi}], not {value!r}")
    return value


def _joint(sim: Any, args: dict[str, Any]) -> int:
    return _int(args, "joint", 1, 0, sim.n - 1)


_FAULTS: dict[str, tuple[str, Callable[[Any, dict[str, Any]], None]]] = {
    "crc": ("a setpoint frame with a flipped bit", lambda s, a: s.faults.corrupt(1, ids=SETPOINT_IDS, byte=1, bit=3)),
    "sequence": ("a setpoint frame lost", lambda s, a: s.faults.drop(1, ids=SETPOINT_IDS)),
    "protocol": ("a setpoint frame a byte short", lambda s, a: s.faults.truncate(1, ids=SETPOINT_IDS)),
    "watchdog": ("every host frame lost", lambda s, a: s.faults.drop(None)),
    "late": ("setpoints late", lambda s, a: s.faults.delay(_int(a, "delay_ms", 400, 1, 10_000), None, ids=SETPOINT_IDS)),
    "bus_off": ("bus-off", lambda s, a: s.faults.bus_off(_int(a, "bus", 0, 0, len(s.buses) - 1))),
    "following_error": ("a blocked axis", lambda s, a: s.inject_stuck_axis(_joint(s, a))),
    "position_limit": ("a narrower joint range", lambda s, a: s.inject_mismatch("position", _joint(s, a))),
    "velocity_limit": ("a lower speed limit", lambda s, a: s.inject_mismatch("velocity", _joint(s, a))),
    "overflow": ("a smaller buffer", lambda s, a: s.inject_mismatch("buffer")),
    "correction": ("shallower tool-axis maps", lambda s, a: s.inject_mismatch("correction")),
    "reset": ("a restart", lambda s, a: s.inject_reset()),
    "clear": ("every injected fault ended", lambda s, a: s.clear_injected()),
}

FAULT_NAMES = tuple(_FAULTS)


def inject_fault(sim: Any, name: str, **args: Any) -> str:
    """Provoke fault ``name`` (the table above) in SimBridge ``sim``; returns what was done."""
    entry = _FAULTS.get(name)
    if entry is None:
        raise ValueError(f"unknown bridge fault {name!r} (known: {', '.join(FAULT_NAMES)})")
    what, act = entry
    act(sim, args)
    return what


#: how ``massage sim-bridge --control`` answers a request: this, then one JSON object
CONTROL_REPLY = "sim-bridge: control "
