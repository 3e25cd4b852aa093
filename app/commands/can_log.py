"""`massage can-log`: record the bridge's CAN traffic to a candump ``.log`` or a ``.blf`` file.

    massage can-log --out FILE.log|FILE.blf [--can IFACE:CHANNEL ...] [--config FILE]
                    [--seconds S] [--count N] [--decode]

It listens on the ``[bridge]`` buses (or the ``--can`` ones; slcan opens listen-only, so
on the simulated bridge's ``socket://`` bus it sees both directions, like a bus monitor)
and writes every frame with python-can's writers (``CanutilsLogWriter``, ``BLFWriter``),
marked as the robot PC sees it: ``T`` (transmitted) for a frame the host sends, ``R`` for one
the bridge sends (the protocol's identifiers say which), on a channel named after the real
interface (``can0`` for SocketCAN, ``slcan-ttyACM0`` for a CANable, BLF channels 1, 2, ...).
Only ``.log`` and ``.blf`` keep CAN FD frames (python-can's ``.trc`` drops them,
``.csv``/``.db`` lose the FD flag), so other suffixes are refused.

Nothing recorded is lost, and nobody mistakes an unfinished file for a finished one: the
frames go to ``FILE.partial.log`` (``.partial.blf``) next to ``FILE``, flushed to the
operating system every ``FLUSH_S`` (0.1 s; whole frames only, a BLF container each time)
and synced to disk every second. A clean end (Ctrl-C, SIGTERM, ``--seconds``, ``--count``)
renames it to ``FILE``. After a crash or kill -9 the ``.partial`` file stays, readable
with ``can.LogReader`` as it is, holding every frame up to the last flush; can-log will
not start over it (move it away first). ``--decode`` also prints each frame decoded with
the bridge protocol. Exit codes: 0 recorded, 2 bad input (suffix, config, a partial file
in the way), 3 the bus is not there (no adapter, no bridge listening on the URL).
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import sys
import threading
import time
from pathlib import Path
from typing import Any

import config
from app.errors import AppError, UnavailableError
from app.signals import StopSignals

SUFFIXES = (".log", ".blf")
FLUSH_S = 0.1  # the most a kill -9 can take from the recording
FSYNC_S = 1.0  # and a power loss
_FILE_BUFFER = 1 << 22  # bytes reach the file only when flushed: never half a frame


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "can-log",
        help="record the bridge's CAN traffic to a candump .log or .blf file",
        description="Record every frame on the bridge's buses with python-can's Logger until Ctrl-C, "
        "SIGTERM, --seconds or --count. Only .log (candump) and .blf keep CAN FD frames.",
    )
    p.add_argument("--out", required=True, metavar="FILE.log|FILE.blf",
                   help="the recording; until a clean end it grows as FILE.partial.log|.blf, flushed every 0.1 s")  # fmt: skip
    p.add_argument("--can", action="append", metavar="IFACE:CHANNEL", help="bus to listen on, one per bus (default: [bridge])")
    p.add_argument("--config", metavar="FILE", help="config file overriding config/default.toml")
    p.add_argument("--seconds", type=float, help="stop after this many seconds (default: until Ctrl-C or SIGTERM)")
    p.add_argument("--count", type=int, help="stop after this many frames (default: no limit)")
    p.add_argument("--decode", action="store_true", help="also print each frame decoded with the bridge protocol")
    p.set_defaults(func=run)


def _open_listeners(bcfg: Any) -> list[Any]:
    """Every bus of ``bcfg``, slcan listen-only; a bus that is not there is exit 3."""
    from drivers.bridge import open_bus
    from drivers.bridge.buses import close_buses
    from drivers.bridge.errors import BusUnavailable

    buses: list[Any] = []
    try:
        for i in range(len(bcfg.channels)):
            buses.append(open_bus(bcfg, i, listen_only=True))
    except BusUnavailable as e:
        close_buses(buses)
        raise UnavailableError(str(e)) from None
    except BaseException:
        close_buses(buses)
        raise
    return buses


def channel_name(interface: str, channel: str) -> str:
    """A candump interface token for a bus: SocketCAN's own name, else interface and device.

    One word of letters, digits, ``.``, ``_`` and ``-``, as candump tools expect:
    ``can0``; ``slcan-ttyACM0`` for ``/dev/ttyACM0``; ``slcan-127.0.0.1-7500`` for
    ``socket://127.0.0.1:7500``.
    """
    if interface == "socketcan":
        return channel
    device = channel.split("://", 1)[-1]
    device = device.rsplit("/", 1)[-1] or device
    return re.sub(r"[^A-Za-z0-9._-]+", "-", f"{interface}-{device}").strip("-")


class _Recording:
    """python-can's writer for the suffix on ``path``, on a file whose bytes reach the
    operating system only when :meth:`flush` says so (whole frames, never half of one)."""

    def __init__(self, path: Path) -> None:
        import can

        self.path = path
        try:
            if path.suffix.lower() == ".blf":
                self.file: Any = open(path, "xb", buffering=_FILE_BUFFER)  # noqa: SIM115 - the writer closes it
                self.writer: Any = can.BLFWriter(self.file)
            else:
                self.file = open(path, "x", buffering=_FILE_BUFFER, encoding="ascii", newline="\n")  # noqa: SIM115
                self.writer = can.CanutilsLogWriter(self.file)
        except FileExistsError:
            raise AppError(f"{path} exists: it holds a recording that was interrupted; move it away first") from None
        except OSError as e:
            raise AppError(f"{path}: cannot write: {e.strerror}") from None
        self._synced = time.monotonic()

    def flush(self) -> None:
        import can

        if isinstance(self.writer, can.BLFWriter):
            self.writer._flush()  # the frames so far as one compressed container (python-can 4.6.1)
        self.file.flush()
        if time.monotonic() - self._synced >= FSYNC_S:
            os.fsync(self.file.fileno())
            self._synced = time.monotonic()

    def finish(self) -> None:
        self.flush()
        os.fsync(self.file.fileno())
        self.writer.stop()  # BLF: the header gets its counts; closes the file


def run(args: argparse.Namespace) -> int:
    from drivers.bridge import bridge_config
    from drivers.bridge.buses import close_buses

    out = _checked_out(args)
    bcfg = bridge_config(_bridge_table(config.load(args.config), args.can))
    if any(c.startswith("socket://") and c.endswith(":0") for c in bcfg.channels):
        raise AppError(
            f"[bridge] channels {', '.join(bcfg.channels)} name no port (a spawned simulator picks a free one): "
            "give --can slcan:socket://127.0.0.1:PORT ('massage status' shows the bridge bus)"
        )
    partial = out.with_name(f"{out.stem}.partial{out.suffix}")
    if partial.exists():
        raise AppError(f"--out {out}: {partial} holds a recording that was interrupted; move it away first")
    buses = _open_listeners(bcfg)
    stop = threading.Event()  # set by the main loop or a listener (--count, a bus error); never by a signal
    signals = StopSignals().install()
    try:
        rec = _Recording(partial)
        listener = _Listener(rec, bcfg, args, stop, blf=out.suffix.lower() == ".blf")
        try:
            _record(listener, buses, args.seconds, partial, out, signals)
        except BaseException:
            with listener.lock, contextlib.suppress(Exception):
                rec.finish()  # what was recorded stays in the partial file
            raise
        with listener.lock:
            rec.finish()
        os.replace(partial, out)
    finally:
        signals.restore()
        close_buses(buses)
    print(f"can-log: {listener.count} frames written to {out}", flush=True)
    return 0


def _checked_out(args: argparse.Namespace) -> Path:
    """``--out`` (a suffix that keeps CAN FD frames, in a folder that exists), and --count/--seconds checked."""
    out = Path(args.out)
    if out.suffix.lower() not in SUFFIXES:
        raise AppError(f"--out {out}: use .log (candump) or .blf; other python-can formats drop or mangle CAN FD frames")
    if not (out.parent if str(out.parent) else Path(".")).is_dir():
        raise AppError(f"--out {out}: folder {out.parent} does not exist")
    if args.count is not None and args.count < 1 or args.seconds is not None and args.seconds <= 0:
        raise AppError("--count and --seconds must be positive")
    return out


def _bridge_table(cfg: dict[str, Any], can_specs: list[str] | None) -> dict[str, Any]:
    """``[bridge]``, with the buses of ``--can`` instead of its own when given (decoding needs no joint layout)."""
    from drivers import JOINT_COUNT
    from drivers.bridge import parse_can_spec

    table = dict(cfg.get("bridge", {}))
    if not can_specs:
        return table
    specs = [parse_can_spec(s) for s in can_specs]
    if len({i for i, _ in specs}) != 1:
        raise AppError("--can: every bus must use the same interface")
    table.update(interface=specs[0][0], channels=[c for _, c in specs])
    if len(specs) == 1:
        table["profile"] = "fd" if table.get("profile", "fd") == "fd" or len(table.get("classic_groups", [])) != 1 else "classic"
    elif len(table.get("classic_groups", [])) != len(specs):
        table.update(profile="classic", classic_groups=[list(range(JOINT_COUNT))[i::len(specs)] for i in range(len(specs))])
    else:
        table["profile"] = "classic"
    return table


class _Listener:
    """Every frame of the buses into one recording, from one thread per bus, until ``stop``:
    marked T or R by the protocol's identifiers, on the channel named for the real interface."""

    def __init__(self, rec: _Recording, bcfg: Any, args: argparse.Namespace, stop: threading.Event, blf: bool) -> None:
        self.rec, self.bcfg, self.stop = rec, bcfg, stop
        self.decode, self.limit = args.decode, args.count
        self.labels = [channel_name(bcfg.interface, c) for c in bcfg.channels]
        # BLF numbers its channels (its writer adds 1 to an int); candump names them
        self.names: list[Any] = list(range(len(bcfg.channels))) if blf else self.labels
        self.lock = threading.Lock()
        self.count = 0

    def listen(self, index: int, bus: Any) -> None:
        import can

        while not self.stop.is_set():
            try:
                msg = bus.recv(timeout=0.1)
            except can.CanError as e:
                print(f"can-log: bus {index}: {e}", file=sys.stderr)
                self.stop.set()
                return
            if msg is None:
                continue
            with self.lock:
                if self.stop.is_set():
                    return
                self._write(index, msg)

    def _write(self, index: int, msg: Any) -> None:
        from drivers.bridge import protocol as p
        from drivers.bridge.errors import CodecError

        msg.channel = self.names[index]
        msg.is_rx = not p.sent_by_host(msg.arbitration_id)
        self.rec.writer.on_message_received(msg)
        self.count += 1
        if self.decode:
            label = self.labels[index]
            try:
                what = p.decode(msg.arbitration_id, msg.data, fd=self.bcfg.profile == "fd")
                print(f"{msg.timestamp:.6f} {label} 0x{msg.arbitration_id:03X} {what}", flush=True)
            except CodecError as e:
                print(f"{msg.timestamp:.6f} {label} 0x{msg.arbitration_id:03X} undecodable: {e}", flush=True)
        if self.limit is not None and self.count >= self.limit:
            self.stop.set()


def _record(listener: _Listener, buses: list[Any], seconds: float | None, partial: Path, out: Path, signals: StopSignals) -> None:
    """Listen until stopped (a signal, ``--count``, a bus error) or ``seconds`` pass, flushing every FLUSH_S."""
    rec, stop, bcfg = listener.rec, listener.stop, listener.bcfg
    t0 = time.monotonic()
    last_report = t0
    threads = [threading.Thread(target=listener.listen, args=(i, b), daemon=True) for i, b in enumerate(buses)]
    for t in threads:
        t.start()
    print(f"can-log: recording {bcfg.interface}:{','.join(bcfg.channels)} to {partial} "
          f"(renamed to {out.name} at the end)", file=sys.stderr, flush=True)  # fmt: skip
    try:
        while not stop.wait(FLUSH_S) and not signals:
            now = time.monotonic()
            with listener.lock:
                rec.flush()
            if seconds is not None and now - t0 >= seconds:
                stop.set()
            elif now - last_report >= 5.0:
                last_report = now
                print(f"can-log: {listener.count} frames", file=sys.stderr, flush=True)
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=1.0)
