"""The bridge in its own process: `massage sim-bridge` behind slcan over TCP (loopback, a free
port), the host on python-can's slcan interface with a socket:// URL: stream, E-stop, shut
down cleanly on SIGTERM and SIGINT; CAN FD frames through slcan; `massage can-log`; errors."""

from __future__ import annotations

import contextlib
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from test_bridge_support import smooth_path

from app.commands.sim_bridge import spawn
from drivers.bridge import BridgeClient, BridgeFault, BridgeState, TrajectorySource, bridge_config
from drivers.bridge import protocol as p
from drivers.bridge.buses import BufferedSlcanBus
from drivers.bridge.slcan_server import SlcanServerBus, decode_slcan, encode_slcan

S = BridgeState
# a shared, loaded test machine: more margin than the shipped 150 ms watchdog, and
# SCHED_FIFO for the bridge threads where allowed (else normal priority)
RT = {"horizon_ms": 100, "watchdog_ms": 400, "realtime_priority": 10}


def _config(tmp_path: Path, extra: str = "") -> Path:
    path = tmp_path / "rt.toml"
    path.write_text(
        f"[bridge]\nhorizon_ms = {RT['horizon_ms']}\nwatchdog_ms = {RT['watchdog_ms']}\n"
        f"realtime_priority = {RT['realtime_priority']}\n{extra}[bridge.sim]\nrealtime_priority = {RT['realtime_priority']}\n"
    )
    return path


def _stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> tuple[int, str]:
    proc.send_signal(sig)
    out, _ = proc.communicate(timeout=10)
    return proc.returncode, out


def test_slcan_line_codec_round_trips_fd_and_classic() -> None:
    for msg in (
        can.Message(arbitration_id=0x010, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(range(64))),
        can.Message(arbitration_id=0x7FF, is_extended_id=False, data=b"\x01\x02\x03"),
        can.Message(arbitration_id=0x1ABCDE00, is_extended_id=True, is_fd=True, data=bytes(12)),
    ):
        back = decode_slcan(encode_slcan(msg)[:-1])
        assert back is not None and back.equals(msg, timestamp_delta=None)


def test_python_can_slcan_carries_fd_frames_over_socket() -> None:
    """python-can 4.6.1's slcan speaks the CANable 2.0 FD extension (d/b frames, Y5)."""
    server = SlcanServerBus("socket://127.0.0.1:0")
    try:
        for cls in (BufferedSlcanBus, can.interfaces.slcan.slcanBus):
            host = cls(channel=server.endpoint, sleep_after_open=0)
            try:
                assert server.wait_for_client(2.0)
                host.set_bitrate(1_000_000, 5_000_000)
                fd = can.Message(arbitration_id=0x010, is_extended_id=False, is_fd=True, bitrate_switch=True, data=bytes(range(64)))
                host.send(fd)
                got = server.recv(2.0)
                assert got is not None and got.is_fd and got.bitrate_switch and bytes(got.data) == bytes(range(64))
                server.send(fd)
                back = host.recv(2.0)
                assert back is not None and back.is_fd and bytes(back.data) == bytes(range(64))
                assert "S8" in server.commands and "Y5" in server.commands
            finally:
                host.shutdown()
    finally:
        server.shutdown()


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_stream_estop_and_clean_shutdown_across_processes(tmp_path: Path, sig: int) -> None:
    proc, (endpoint,) = spawn(["--config", str(_config(tmp_path)), "--stats"])
    try:
        cfg = bridge_config({}, interface="slcan", channels=[endpoint], **RT)
        with BridgeClient.open(cfg) as client:
            q0 = client.enable().q_measured
            stream = client.stream(TrajectorySource(smooth_path(q0, 1500, amp=0.2)))
            assert stream.join(10.0) and stream.error is None and stream.underruns == 0
            assert client.wait_for(lambda fb: fb.state is S.HOLDING, 2.0).setpoint_seq == stream.first_seq + 1499
            long = client.stream(TrajectorySource(smooth_path(client.latest().q_measured, 5000, amp=0.3)))
            client.wait_for(lambda fb: fb.setpoint_seq >= long.first_seq + 500, 5.0)
            sent = client.estop()
            fb = client.wait_for(lambda f: f.state is S.ESTOP, 1.0)
            assert fb.faults & BridgeFault.ESTOP and fb.host_time_s > sent
            applied = fb.setpoint_seq
            time.sleep(0.05)
            now = time.monotonic()
            later = client.wait_for(lambda f: f.host_time_s >= now, 5.0)
            assert later.setpoint_seq == applied and later.state is S.ESTOP  # nothing consumed after the E-stop
            assert long.join(2.0) and long.error is not None
            client.clear_fault()
            client.disable()
        code, out = _stop(proc, sig)
        assert code == 0 and "sim-bridge: stopped" in out and " 0 underrun(s)" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_classic_profile_across_processes_two_buses(tmp_path: Path) -> None:
    cfg_file = _config(tmp_path, "classic_groups = [[0, 1, 2, 3, 4, 5, 6], [7, 8, 9, 10, 11, 12]]\n")
    proc, endpoints = spawn(["--config", str(cfg_file), "--profile", "classic"], buses=2)
    try:
        assert len(endpoints) == 2
        cfg = bridge_config(
            {"classic_groups": [[0, 1, 2, 3, 4, 5, 6], [7, 8, 9, 10, 11, 12]]}, profile="classic", interface="slcan",
            channels=endpoints, **RT,
        )  # fmt: skip
        with BridgeClient.open(cfg) as client:
            q0 = client.enable().q_measured
            stream = client.stream(TrajectorySource(smooth_path(q0, 1000, amp=0.2)))
            assert stream.join(10.0) and stream.error is None and stream.underruns == 0
            assert np.max(stream.tracking_error_max) < 0.01
            client.disable()
        assert _stop(proc)[0] == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_can_log_records_fd_frames_as_blf(tmp_path: Path) -> None:
    proc, (endpoint,) = spawn([])
    try:
        out = tmp_path / "x.blf"
        log = subprocess.run(
            [sys.executable, "-m", "app", "can-log", "--can", f"slcan:{endpoint}", "--out", str(out), "--count", "50"],
            capture_output=True, text=True, timeout=20,
        )  # fmt: skip
        assert log.returncode == 0, log.stderr
        msgs = list(can.LogReader(str(out)))
        assert len(msgs) == 50 and sum(m.is_fd and len(m.data) == 64 for m in msgs) >= 40  # 1 kHz FD feedback
        assert not list(tmp_path.glob("*partial*"))
    finally:
        _stop(proc)


def test_can_log_marks_direction_and_names_the_real_interface(tmp_path: Path) -> None:
    """A host streams through the simulated bridge while can-log records the bus: what the host
    sent is T, what the bridge sent is R, on a channel named after the interface; python-can's
    LogReader and the candump tools (can-utils' log2asc, where installed) read it."""
    import re
    import shutil

    proc, (endpoint,) = spawn(["--config", str(_config(tmp_path))])
    out = tmp_path / "run.log"
    log = subprocess.Popen([sys.executable, "-m", "app", "can-log", "--can", f"slcan:{endpoint}", "--out", str(out),
                            "--seconds", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while not (tmp_path / "run.partial.log").exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # listening
        cfg = bridge_config({}, interface="slcan", channels=[endpoint], **RT)
        with BridgeClient.open(cfg) as client:
            q0 = client.enable().q_measured
            stream = client.stream(TrajectorySource(smooth_path(q0, 300, amp=0.1)))
            assert stream.join(10.0) and stream.error is None
            client.disable()
        time.sleep(0.3)
        log.send_signal(signal.SIGINT)
        assert log.wait(timeout=20) == 0, log.stderr.read()
    finally:
        if log.poll() is None:
            log.kill()
            log.wait()
        _stop(proc)
    port = endpoint.rsplit(":", 1)[1]
    msgs = list(can.LogReader(str(out)))
    assert {m.channel for m in msgs} == {f"slcan-127.0.0.1-{port}"}
    for m in msgs:
        assert m.is_rx is not p.sent_by_host(m.arbitration_id)
    ids_t = {m.arbitration_id for m in msgs if not m.is_rx}
    ids_r = {m.arbitration_id for m in msgs if m.is_rx}
    assert {p.FrameId.SETPOINT, p.FrameId.COMMAND, p.FrameId.HOST_HEARTBEAT} <= ids_t
    assert {p.FrameId.FEEDBACK, p.FrameId.BRIDGE_HEARTBEAT} <= ids_r
    line = re.compile(r"^\(\d+\.\d{6}\) [A-Za-z0-9._-]+ [0-9A-F]{3}#(#[0-9A-F])?([0-9A-F]{2})* [RT]$")
    assert all(line.match(s) for s in out.read_text().splitlines())  # candump -l, with its direction field
    if shutil.which("log2asc"):
        asc = subprocess.run(["log2asc", "-I", str(out), f"slcan-127.0.0.1-{port}"], capture_output=True, text=True, timeout=30)
        assert asc.returncode == 0 and asc.stdout.count("CANFD") >= len([m for m in msgs if m.is_fd]) > 0


def _frames_in(path: Path) -> int:
    """Frames readable so far in a file can-log is still writing (a half-read tail is not counted)."""
    n = 0
    with contextlib.suppress(Exception):
        for _ in can.LogReader(str(path)):
            n += 1
    return n


@pytest.mark.parametrize("suffix", [".log", ".blf"])
def test_can_log_killed_keeps_what_it_recorded(tmp_path: Path, suffix: str) -> None:
    """kill -9 mid-recording: FILE.partial.* holds every frame flushed so far, each whole
    (python-can reads it to the end, every CRC checks), no FILE appears, and a new can-log
    refuses to start over the partial file."""
    proc, (endpoint,) = spawn([])
    out = tmp_path / f"run{suffix}"
    partial = tmp_path / f"run.partial{suffix}"
    argv = [sys.executable, "-m", "app", "can-log", "--can", f"slcan:{endpoint}", "--out", str(out)]
    log = None
    try:
        log = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        seen = 0
        while seen < 1000 and time.monotonic() < deadline and log.poll() is None:
            time.sleep(0.1)
            seen = _frames_in(partial) if partial.exists() else 0
        first = seen
        while seen < first + 500 and time.monotonic() < deadline and log.poll() is None:  # it keeps flushing
            time.sleep(0.1)
            seen = _frames_in(partial)
        assert first >= 1000 and seen >= first + 500, (first, seen, log.poll())
        log.kill()
        log.wait(timeout=10)
        msgs = list(can.LogReader(str(partial)))  # raises on a half-written frame
        assert len(msgs) >= seen and not out.exists()
        for m in msgs:
            p.decode(m.arbitration_id, m.data, fd=True)  # raises CodecError on a mangled frame
        assert sum(m.is_fd and m.bitrate_switch for m in msgs) > 500
        again = subprocess.run(argv + ["--count", "1"], capture_output=True, text=True, timeout=30)
        assert again.returncode == 2 and "interrupted" in again.stderr and len(list(can.LogReader(str(partial)))) == len(msgs)
    finally:
        if log is not None and log.poll() is None:
            log.kill()
            log.wait()
        _stop(proc)


def test_cli_refusals_are_one_line_exit_2(tmp_path: Path) -> None:
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen(1)
    bad = tmp_path / "bad.toml"
    bad.write_text("[bridge]\nwatchdog_ms = 20\n")
    closed = socket.socket()
    closed.bind(("127.0.0.1", 0))
    nobody = closed.getsockname()[1]  # a free port nothing listens on
    closed.close()
    log = str(tmp_path / "x.log")
    cases = [
        (["can-log", "--out", str(tmp_path / "x.trc"), "--can", "virtual:x"], "use .log (candump) or .blf", 2),
        (["can-log", "--out", log, "--can", "nosuch:x"], "Unknown interface type", 2),
        (["can-log", "--out", log, "--can", f"slcan:socket://127.0.0.1:{nobody}"], "Connection refused", 3),
        (["sim-bridge", "--can", "slcan:socket://10.1.2.3:5000"], "loopback", 2),
        (["sim-bridge", "--can", "virtual:abc"], "inside one process only", 2),
        (["sim-bridge", "--can", f"slcan:socket://127.0.0.1:{busy.getsockname()[1]}"], "cannot listen", 2),
        (["sim-bridge", "--config", str(bad)], "watchdog_ms 20 must exceed", 2),
        (["sim-bridge", "--can", "slcan:socket://127.0.0.1:0", "--seed", "-1"], "'bridge.sim.seed' = -1 is outside its range", 2),
        (["sim-bridge", "--can", "slcan:socket://127.0.0.1:0", "--rt-priority", "200"], "'bridge.sim.realtime_priority' = 200 is outside its range", 2),
    ]
    procs: list[subprocess.Popen] = []
    try:
        procs += [subprocess.Popen([sys.executable, "-m", "app", *a], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for a, _, _ in cases]
        for proc, (args, message, code) in zip(procs, cases):
            _, err = proc.communicate(timeout=60)
            assert proc.returncode == code and message in err and len(err.strip().splitlines()) == 1, (args, err)
    finally:
        busy.close()
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert not list(tmp_path.glob("x*"))


def test_a_new_sim_bridge_waits_for_the_port_its_predecessor_still_holds():
    """After a kill -9 of the daemon its simulated bridge runs a controlled stop before it lets
    go of its port: the new daemon's bridge tries the port again, a while, on 'in use' alone."""
    import can

    from app.commands.sim_bridge import _listen

    calls: list[str] = []

    def busy_twice(channel: str) -> str:
        calls.append(channel)
        if len(calls) <= 2:
            raise can.CanInitializationError("cannot listen on 127.0.0.1:1: Address already in use")
        return "bus"

    assert _listen(busy_twice, "socket://127.0.0.1:1", 5.0) == "bus" and len(calls) == 3

    def not_loopback(channel: str) -> str:
        calls.append(channel)
        raise can.CanInitializationError("cannot listen on 10.0.0.1:1: Cannot assign requested address")

    calls.clear()
    with pytest.raises(can.CanInitializationError, match="assign"):
        _listen(not_loopback, "socket://10.0.0.1:1", 5.0)
    assert len(calls) == 1  # no waiting for what waiting cannot fix

    def always_busy(channel: str) -> str:
        raise can.CanInitializationError("cannot listen on 127.0.0.1:1: Address already in use")

    with pytest.raises(can.CanInitializationError, match="in use"):
        _listen(always_busy, "socket://127.0.0.1:1", 0.3)


def test_sim_bridge_control_injects_named_faults_and_answers_each_request(tmp_path: Path) -> None:
    """`massage sim-bridge --control` as the daemon starts it (test controls on): a named fault
    reaches the running bridge, a bad request is a one-line refusal, and the bridge goes on."""
    import config
    from app.daemon.devices import SimBridgeProcess
    from app.errors import AppError

    cfg = config.load()
    cfg["bridge"].update(channels=["socket://127.0.0.1:0"], **RT)
    bcfg = bridge_config(cfg["bridge"])
    sim = SimBridgeProcess(cfg, bcfg, control=True)
    try:
        sim.wait_ready(time.monotonic() + 60.0)
        with BridgeClient.open(bridge_config(cfg["bridge"], channels=sim.channels)) as client:
            client.enable()
            with pytest.raises(AppError, match="unknown bridge fault 'melt'"):
                sim.control({"fault": "melt"})
            with pytest.raises(AppError, match="joint must be an integer"):
                sim.control({"fault": "following_error", "joint": 99})
            assert client.latest().state is S.HOLDING  # refused requests change nothing
            assert sim.control({"fault": "reset"}) == "a restart"
            fb = client.wait_for(lambda f: f.state is S.BOOT, 5.0)
            assert fb.faults & BridgeFault.RESET
            assert sim.control({"fault": "clear"}) == "every injected fault ended"
    finally:
        sim.close()
    assert not sim.alive
    quiet = SimBridgeProcess(cfg, bcfg)  # no --control: no requests taken
    try:
        with pytest.raises(AppError, match="without --control"):
            quiet.control({"fault": "reset"})
    finally:
        quiet.close()
