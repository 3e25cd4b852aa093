"""Frame-level fault injection for the simulated bridge: drop, delay, corrupt or truncate frames; bus-off.

The rules act where the bridge's CAN controller sits: on frames it receives ("rx") or
sends ("tx"), per bus, optionally only for some identifiers, after skipping a number of
matching frames. Delays count in servo ticks (1 ms), so a fault scenario replays exactly.
The bridge-level faults (a reset, a stuck axis) are methods of the SimBridge itself.
docs/bridge-protocol.md section 10 says what each fault must end in.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Iterable

import can


@dataclasses.dataclass
class _Rule:
    kind: str  # "drop", "corrupt", "truncate", "delay"
    direction: str  # "rx" or "tx"
    ids: frozenset[int] | None
    bus: int | None
    skip: int
    remaining: int | None  # None: until cleared
    delay_ticks: int = 0
    byte: int = 0
    bit: int = 0

    def matches(self, direction: str, bus: int, msg: can.Message) -> bool:
        return (
            self.direction == direction
            and (self.bus is None or self.bus == bus)
            and (self.ids is None or msg.arbitration_id in self.ids)
        )


class FrameFaults:
    """The fault rules of one simulated bridge. Thread-safe; used by the bridge's loop."""

    def __init__(self, bus_count: int) -> None:
        self._rules: list[_Rule] = []
        self._bus_off = [False] * bus_count
        self._lock = threading.Lock()
        self.dropped = 0
        self.corrupted = 0
        self.delayed = 0

    def _add(self, rule: _Rule) -> None:
        if rule.direction not in ("rx", "tx"):
            raise ValueError(f"direction {rule.direction!r}: 'rx' or 'tx'")
        with self._lock:
            self._rules.append(rule)

    @staticmethod
    def _ids(ids: Iterable[int] | int | None) -> frozenset[int] | None:
        if ids is None:
            return None
        return frozenset([ids] if isinstance(ids, int) else ids)

    def drop(self, count: int | None = 1, *, ids=None, direction: str = "rx", bus: int | None = None, skip: int = 0) -> None:  # type: ignore[no-untyped-def]
        """Lose the next ``count`` matching frames (None: all, until :meth:`clear`)."""
        self._add(_Rule("drop", direction, self._ids(ids), bus, skip, count))

    def corrupt(self, count: int | None = 1, *, ids=None, direction: str = "rx", bus: int | None = None, skip: int = 0, byte: int = 0, bit: int = 0) -> None:  # type: ignore[no-untyped-def]
        """Flip one payload bit of the next ``count`` matching frames (what the CAN CRC missed)."""
        self._add(_Rule("corrupt", direction, self._ids(ids), bus, skip, count, byte=byte, bit=bit))

    def truncate(self, count: int | None = 1, *, ids=None, direction: str = "rx", bus: int | None = None, skip: int = 0) -> None:  # type: ignore[no-untyped-def]
        """Cut the last payload byte of the next ``count`` matching frames (a wrong length)."""
        self._add(_Rule("truncate", direction, self._ids(ids), bus, skip, count))

    def delay(self, delay_ms: int, count: int | None = None, *, ids=None, direction: str = "rx", bus: int | None = None, skip: int = 0) -> None:  # type: ignore[no-untyped-def]
        """Hold matching frames back ``delay_ms`` ticks (None: every one until :meth:`clear`)."""
        if delay_ms < 1:
            raise ValueError("delay_ms must be >= 1")
        self._add(_Rule("delay", direction, self._ids(ids), bus, skip, count, delay_ticks=int(delay_ms)))

    def bus_off(self, bus: int = 0) -> None:
        """The bridge's controller on ``bus`` goes bus-off: nothing in or out until :meth:`bus_on`."""
        self._bus_off[bus] = True

    def bus_on(self, bus: int = 0) -> None:
        self._bus_off[bus] = False

    def is_bus_off(self, bus: int) -> bool:
        return self._bus_off[bus]

    def any_bus_off(self) -> bool:
        return any(self._bus_off)

    def first_bus_off(self) -> int:
        return next((i for i, off in enumerate(self._bus_off) if off), -1)

    def clear(self) -> None:
        """Remove every rule and end every bus-off."""
        with self._lock:
            self._rules.clear()
        self._bus_off = [False] * len(self._bus_off)

    def apply(self, direction: str, bus: int, msg: can.Message) -> list[tuple[int, can.Message]]:
        """What becomes of ``msg``: [] when dropped, else [(delay in ticks, frame)]."""
        if not self._rules:
            return [(0, msg)]
        with self._lock:
            delay = 0
            for rule in list(self._rules):
                if not rule.matches(direction, bus, msg):
                    continue
                if rule.skip > 0:
                    rule.skip -= 1
                    continue
                if rule.remaining is not None:
                    rule.remaining -= 1
                    if rule.remaining <= 0:
                        self._rules.remove(rule)
                if rule.kind == "drop":
                    self.dropped += 1
                    return []
                if rule.kind in ("corrupt", "truncate"):
                    data = bytearray(msg.data)
                    if data and rule.kind == "corrupt":
                        data[rule.byte % len(data)] ^= 1 << (rule.bit % 8)
                    elif data:
                        del data[-1]
                    msg = can.Message(
                        arbitration_id=msg.arbitration_id, is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                        bitrate_switch=msg.bitrate_switch, data=bytes(data), timestamp=msg.timestamp, channel=msg.channel,
                    )
                    self.corrupted += 1
                elif rule.kind == "delay":
                    delay = max(delay, rule.delay_ticks)
                    self.delayed += 1
            return [(delay, msg)]
