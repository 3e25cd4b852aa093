"""The simulated bridge, stepped tick by tick (no threads): one setpoint per tick, stop/hold/
E-stop before any further buffered setpoint, CRC/sequence/limit rejection, the watchdog,
underrun, stream end, teach mode, and each injected fault ending in a controlled stop."""

from __future__ import annotations

import numpy as np
import pytest
from test_bridge_support import (
    assert_no_jump,
    peak_acc,
    ramp_path,
    run,
    shutdown,
    sim_and_host,
    stream_run,
    smooth_path,
)

from drivers.bridge import TrajectorySource
from drivers.bridge import protocol as p
from drivers.bridge.correction import AxisMap
from drivers.bridge.inject import FAULT_NAMES, inject_fault
from drivers.bridge.sim import SimBridge

S, F, C = p.BridgeState, p.BridgeFault, p.Command


@pytest.fixture(params=["fd", "classic"])
def rig(request):  # type: ignore[no-untyped-def]
    cfg, sim, host, buses = sim_and_host(request.param)
    yield cfg, sim, host
    shutdown(*buses)


@pytest.fixture
def fd_rig():  # type: ignore[no-untyped-def]
    cfg, sim, host, buses = sim_and_host("fd")
    yield cfg, sim, host
    shutdown(*buses)


def start_stream(sim: SimBridge, host, path: np.ndarray, *, seq0: int = 1, prefill: int = 10, send: int | None = None) -> None:  # type: ignore[no-untyped-def]
    host.command(C.STREAM_START, seq0, prefill)
    host.setpoints(seq0, path[: len(path) if send is None else send])


def test_exactly_one_setpoint_per_tick(rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    path = smooth_path(sim.snapshot()["q_cmd"], 40)
    start_stream(sim, host, path, seq0=300, prefill=10)
    sim.step(1)
    for k in range(1, 30):
        s = sim.snapshot()
        assert s["state"] is S.RUNNING and s["applied_seq"] == 300 + k - 1 and s["buffer_level"] == 40 - k
        np.testing.assert_allclose(s["q_cmd"], path[k - 1], atol=1e-6)
        sim.step(1)


def test_priming_waits_for_the_prefill(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    path = smooth_path(sim.snapshot()["q_cmd"], 40)
    start_stream(sim, host, path, prefill=20, send=15)
    sim.step(5)
    assert sim.snapshot()["applied_seq"] == 0 and sim.snapshot()["buffer_level"] == 15  # nothing consumed yet
    host.setpoints(16, path[15:20], t0=15)
    sim.step(1)
    assert sim.snapshot()["applied_seq"] == 1


@pytest.mark.parametrize("code, final", [(C.ESTOP, S.ESTOP), (C.STOP, S.STOPPED), (C.HOLD, S.HOLDING)])
def test_stop_hold_estop_act_before_any_buffered_setpoint(rig, code, final) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    path = smooth_path(sim.snapshot()["q_cmd"], 400)
    start_stream(sim, host, path, send=60)
    sim.step(40)
    applied = sim.snapshot()["applied_seq"]
    assert applied == 40 and sim.snapshot()["buffer_level"] == 20
    host.drain()
    host.command(code)
    sim.step(1)  # the very next tick
    s = sim.snapshot()
    assert s["applied_seq"] == applied and s["buffer_level"] == 0  # nothing more consumed, buffer dropped
    assert s["state"] in (final, S.STOPPING)
    fb = [r for r in host.drain() if isinstance(r, (p.FdFeedback, p.ClassicStatus))]
    assert fb[0].state is not S.RUNNING  # the first feedback after the command already says so
    host.setpoints(61, path[60:70], t0=60)  # late setpoints of the ended stream are ignored
    run(sim, host, 300)
    s = sim.snapshot()
    assert s["state"] is final and s["applied_seq"] == applied
    h = assert_no_jump(sim)
    scale = cfg.sim.estop_decel_scale if code is C.ESTOP else 1.0
    assert np.all(peak_acc(h["q_cmd"][-300:]) <= sim.acc_max * scale * 1.02)
    if code is C.ESTOP:
        assert s["faults"] & F.ESTOP


def test_controlled_stop_is_jerk_limited(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    path = ramp_path(sim.snapshot()["q_cmd"], 800, v=1.0)
    start_stream(sim, host, path, send=120, prefill=100)
    for k in range(6):  # keep it fed while it reaches cruise speed
        run(sim, host, 100)
        host.setpoints(121 + 100 * k, path[120 + 100 * k : 220 + 100 * k], t0=120 + 100 * k)
    host.command(C.HOLD)
    run(sim, host, 1200)
    assert sim.state is S.HOLDING
    h = assert_no_jump(sim)
    stop = h["q_cmd"][-1100:]
    assert np.all(peak_acc(stop) <= sim.acc_max * 1.02)
    jerk = np.max(np.abs(np.diff(stop, n=3, axis=0)), axis=0) / p.TICK_S**3
    assert np.all(jerk <= sim.jerk_max * 1.05)


def test_crc_error_is_rejected_and_stops(rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    path = smooth_path(sim.snapshot()["q_cmd"], 200)
    start_stream(sim, host, path, send=50)
    sim.step(20)
    sim.faults.corrupt(1, ids=[p.FrameId.SETPOINT], direction="rx", byte=3, bit=5)
    host.setpoints(51, path[50:55], t0=50)
    sim.step(1)
    s = sim.snapshot()
    assert s["faults"] & F.CRC and s["state"] in (S.STOPPING, S.FAULT)
    run(sim, host, 500)
    assert sim.state is S.FAULT and sim.stats.crc_errors == 1
    assert sim.snapshot()["applied_seq"] < 51  # the corrupted setpoint was never applied
    assert_no_jump(sim)
    assert any(e.arg == F.CRC.bit_length() - 1 for e in host.events(p.EventCode.FAULT))


def test_sequence_gap_is_rejected(rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    path = smooth_path(sim.snapshot()["q_cmd"], 200)
    start_stream(sim, host, path, send=30)
    sim.step(10)
    host.setpoints(32, path[31:40], t0=31)  # seq 31 lost
    run(sim, host, 400)
    assert sim.state is S.FAULT and sim.snapshot()["faults"] & F.SEQUENCE
    assert sim.snapshot()["applied_seq"] <= 30
    assert_no_jump(sim)


def test_fd_setpoint_for_the_wrong_time_is_rejected(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    path = smooth_path(sim.snapshot()["q_cmd"], 50)
    start_stream(sim, host, path, send=20)
    host.setpoints(21, path[20:21], t0=25)  # right sequence number, wrong t_ms
    run(sim, host, 300)
    assert sim.state is S.FAULT and sim.snapshot()["faults"] & F.PROTOCOL


@pytest.mark.parametrize("kind", ["position", "velocity"])
def test_limit_violations_are_rejected(rig, kind) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    q0 = sim.snapshot()["q_cmd"]
    path = smooth_path(q0, 100)
    bad = path[30].copy()
    if kind == "position":
        q0c = q0.copy()
        q0c[3] = sim.pos_max[3] - 1e-4  # start next to the limit, then step over it
        host.command(C.HOLD)
        path = np.repeat(q0[None], 100, axis=0)
        bad = path[30].copy()
        bad[3] = sim.pos_max[3] + 0.001
        sim.pos_max[3] = q0[3] + 0.0005  # a tight limit just above the hold position
    else:
        bad[5] += 10 * sim.vel_max[5] * p.TICK_S  # a step ten times what vel_max allows
    path[30] = bad
    start_stream(sim, host, path, send=60)
    run(sim, host, 400)
    flag = F.POSITION_LIMIT if kind == "position" else F.VELOCITY_LIMIT
    s = sim.snapshot()
    assert s["state"] is S.FAULT and s["faults"] & flag
    assert s["applied_seq"] < 31  # rejected on arrival: the bad setpoint never reached the axes
    ev = [e for e in host.events(p.EventCode.FAULT) if e.arg == flag.bit_length() - 1]
    assert ev and ev[0].joint == (3 if kind == "position" else 5)
    assert_no_jump(sim)


def test_watchdog_faults_without_host_frames_and_not_with_heartbeats(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    run(sim, host, 500)  # 500 ms of heartbeats every 10 ms: no fault
    assert sim.state is S.HOLDING and not sim.snapshot()["faults"]
    host.heartbeat()
    sim.step(cfg.watchdog_ms)  # exactly the limit since the last frame: still fine
    assert sim.state is S.HOLDING
    sim.step(1)
    assert sim.snapshot()["faults"] & F.WATCHDOG
    sim.step(5)
    assert sim.state is S.FAULT
    host.command(C.CLEAR_FAULT)
    sim.step(1)
    assert sim.state is S.HOLDING


def test_a_host_that_dies_mid_stream_ends_in_a_hold_then_the_watchdog(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    path = ramp_path(sim.snapshot()["q_cmd"], 2000, v=0.2)
    lead = cfg.buffer_capacity - 2
    assert lead < cfg.watchdog_ms  # shipped: the buffer drains before the watchdog runs out
    start_stream(sim, host, path, send=lead, prefill=lead)
    sim.step(lead + 1)
    assert sim.snapshot()["faults"] == F.UNDERRUN and sim.state in (S.STOPPING, S.HOLDING)
    sim.step(cfg.watchdog_ms)
    assert sim.snapshot()["faults"] & F.WATCHDOG
    sim.step(2000)
    assert sim.state is S.FAULT
    assert_no_jump(sim)


def test_the_watchdog_stops_before_the_buffer_runs_dry_when_shorter() -> None:
    cfg, sim, host, buses = sim_and_host("fd", horizon_ms=40, watchdog_ms=60)
    try:
        path = ramp_path(sim.snapshot()["q_cmd"], 2000, v=0.2)
        start_stream(sim, host, path, send=110, prefill=110)
        sim.step(cfg.watchdog_ms + 2)  # 110 buffered outlast the 60 ms watchdog
        s = sim.snapshot()
        assert s["faults"] & F.WATCHDOG and not s["faults"] & F.UNDERRUN and s["buffer_level"] == 0
        run(sim, host, 2000)
        assert sim.state is S.FAULT
        assert_no_jump(sim)
    finally:
        shutdown(*buses)


def test_underrun_decelerates_smoothly_to_a_hold(rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    path = ramp_path(sim.snapshot()["q_cmd"], 400, v=0.8)
    stream_run(sim, host, path, 400, end=False, prefill=10)  # a stream that never announces its end
    assert sim.snapshot()["applied_seq"] == 400 and sim.state is S.RUNNING  # all consumed; the next tick has none
    run(sim, host, 1500)
    s = sim.snapshot()
    assert s["state"] is S.HOLDING and s["faults"] & F.UNDERRUN  # a warning, not a latched fault
    assert sim.stats.underruns == 1 and host.events(p.EventCode.UNDERRUN)[0].value == 401
    h = assert_no_jump(sim)
    assert np.all(peak_acc(h["q_cmd"][-1200:]) <= sim.acc_max * 1.02)
    host.command(C.STREAM_START, 401, 5)  # a new stream from the hold clears the warning
    sim.step(1)
    assert sim.state is S.RUNNING and not sim.snapshot()["faults"] & F.UNDERRUN


def test_stream_end_at_rest_and_moving(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    q0 = sim.snapshot()["q_cmd"]
    path = smooth_path(q0, 2000)  # out and back: ends at rest where it began
    stream_run(sim, host, path, 2100)
    s = sim.snapshot()
    assert s["state"] is S.HOLDING and s["applied_seq"] == 2000 and not s["faults"]
    assert sim.stats.underruns == 0 and host.events(p.EventCode.STREAM_DONE)[0].value == 2000
    moving = ramp_path(s["q_cmd"], 300, v=0.5)
    stream_run(sim, host, moving, 1300, seq0=2001)
    assert sim.state is S.HOLDING and sim.stats.underruns == 0 and sim.snapshot()["applied_seq"] == 2300
    h = assert_no_jump(sim)
    assert np.all(peak_acc(h["q_cmd"][-990:]) <= sim.acc_max * 1.02)  # the stop after the moving end


def test_commands_rejected_in_the_wrong_state(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    host.command(C.ESTOP)
    sim.step(2)
    for code in (C.ENABLE, C.STREAM_START, C.TEACH_ON):
        host.command(code, 1, 10)
        sim.step(1)
    rejected = {(e.arg, e.joint) for e in host.events(p.EventCode.REJECTED)}
    assert {(C.ENABLE, p.Reject.FAULT_ACTIVE), (C.STREAM_START, p.Reject.FAULT_ACTIVE), (C.TEACH_ON, p.Reject.FAULT_ACTIVE)} <= rejected
    host.command(C.CLEAR_FAULT)
    sim.step(1)
    assert sim.state is S.DISABLED  # after an E-stop: clear, then enable
    host.command(C.ENABLE)
    sim.step(1)
    host.command(C.STREAM_START, 1, 0)  # a prefill of 0 is a bad argument
    sim.step(1)
    assert (C.STREAM_START, p.Reject.BAD_ARGUMENT) in {(e.arg, e.joint) for e in host.events(p.EventCode.REJECTED)}
    assert sim.state is S.HOLDING


def test_commands_sent_on_every_classic_bus_act_once() -> None:
    cfg, sim, host, buses = sim_and_host("classic")
    try:
        host.command(C.TEACH_ON)  # copies on both buses, one counter
        sim.step(1)
        assert sim.state is S.TEACH and sim._teach_sessions == 1
    finally:
        shutdown(*buses)


def test_teach_mode_is_feedback_only_smooth_and_seeded() -> None:
    runs = []
    for _ in range(2):
        cfg, sim, host, buses = sim_and_host("fd")
        try:
            q0 = sim.snapshot()["q_true"]
            host.command(C.TEACH_ON)
            host.command(C.STREAM_START, 1, 5)  # no stream in teach mode
            host.setpoints(1, smooth_path(q0, 10))
            for _ in range(400):
                host.heartbeat()
                sim.step(10)
            assert sim.state is S.TEACH and sim.stats.consumed == 0
            h = sim.history()
            moved = np.max(np.abs(h["q_true"] - q0), axis=0)
            assert moved[0] == 0.0 and np.all(moved[1:] > 0.01)  # the lift stays, both arms move
            assert np.all(moved <= cfg.sim.teach_amplitude_rad + 1e-9)
            assert_no_jump_steps = np.max(np.abs(np.diff(h["q_true"], axis=0)), axis=0)
            assert np.all(assert_no_jump_steps <= 0.4 * sim.vel_max * p.TICK_S * 1.01)
            fb = [r for r in host.drain() if isinstance(r, p.FdFeedback)]
            runs.append(np.array([r.counts for r in fb[-3000:]]))
            host.command(C.TEACH_OFF)
            run(sim, host, 1500)
            assert sim.state is S.HOLDING
            assert_no_jump(sim)
        finally:
            shutdown(*buses)
    np.testing.assert_array_equal(runs[0], runs[1])  # same seed, same guided motion and encoder noise


def test_teach_arms_option_moves_one_arm() -> None:
    cfg, sim, host, buses = sim_and_host("fd")
    try:
        sim.cfg.sim.teach_arms = "right"
        q0 = sim.snapshot()["q_true"]
        host.command(C.TEACH_ON)
        for _ in range(200):
            host.heartbeat()
            sim.step(10)
        moved = np.max(np.abs(sim.history()["q_true"] - q0), axis=0)
        assert np.all(moved[:7] == 0.0) and np.all(moved[7:] > 1e-4) and np.max(moved[7:]) > 0.05
    finally:
        shutdown(*buses)


# ----------------------------------------------------------------------------- injected faults


def _stream_then(sim, host, fault, ticks_before: int = 150):  # type: ignore[no-untyped-def]
    path = ramp_path(sim.snapshot()["q_cmd"], 3000, v=0.6)
    start_stream(sim, host, path, send=60, prefill=40)
    sent = 60
    for _ in range(ticks_before // 10):
        sim.step(10)
        host.setpoints(sent + 1, path[sent : sent + 10], t0=sent)
        sent += 10
    fault()
    for _ in range(200):  # the host carries on as if nothing happened
        sim.step(10)
        host.heartbeat()
        host.setpoints(sent + 1, path[sent : sent + 10], t0=sent)
        sent += 10
    return sim.snapshot()


@pytest.mark.parametrize(
    "name, expect",
    [
        ("drop_setpoint", F.SEQUENCE),
        ("corrupt_setpoint", F.CRC),
        ("corrupt_estop", F.CRC),
        ("bus_off", F.BUS_OFF),
        ("stuck_axis", F.FOLLOWING_ERROR),
    ],
)
def test_each_fault_ends_in_a_controlled_stop(rig, name, expect) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    actions = {
        "drop_setpoint": lambda: sim.faults.drop(1, ids=[p.FrameId.SETPOINT], direction="rx"),
        "corrupt_setpoint": lambda: sim.faults.corrupt(1, ids=[p.FrameId.SETPOINT + 1] if cfg.profile == "classic" else [p.FrameId.SETPOINT], byte=1),
        "corrupt_estop": lambda: (sim.faults.corrupt(1, ids=[p.FrameId.ESTOP], byte=7), host.command(C.ESTOP)),
        "bus_off": lambda: sim.faults.bus_off(0),
        "stuck_axis": lambda: sim.inject_stuck_axis(4),
    }
    s = _stream_then(sim, host, actions[name])
    assert s["faults"] & expect, s["faults"]
    # a corrupted copy of an E-stop on one classic bus: the intact copy on the other still acts
    assert s["state"] is S.FAULT or (name == "corrupt_estop" and s["state"] is S.ESTOP)
    h = assert_no_jump(sim, skip_cmd=[4] if name == "stuck_axis" else ())
    if name == "stuck_axis":
        sim.inject_stuck_axis(4, stuck=False)
        host.command(C.CLEAR_FAULT)
        sim.step(50)
        assert sim.state is S.HOLDING
        after = sim.history()["q_true"][-60:, 4]
        assert np.ptp(after) < 1e-6 and abs(after[-1] - h["q_true"][-1, 4]) < 1e-6  # held where it stood
    if name == "bus_off":
        host.command(C.CLEAR_FAULT)
        sim.step(2)
        assert sim.state is S.FAULT  # still bus-off: the cause persists
        sim.faults.bus_on(0)
        host.command(C.CLEAR_FAULT)
        sim.step(2)
        assert sim.state is S.HOLDING


#: each named fault (drivers/bridge/inject.py) and the flag it must raise (the tool-axis map: below)
NAMED_FAULTS = {
    "crc": F.CRC, "sequence": F.SEQUENCE, "protocol": F.PROTOCOL, "watchdog": F.WATCHDOG, "late": F.UNDERRUN,
    "bus_off": F.BUS_OFF, "following_error": F.FOLLOWING_ERROR, "position_limit": F.POSITION_LIMIT,
    "velocity_limit": F.VELOCITY_LIMIT, "overflow": F.OVERFLOW, "reset": F.RESET,
}  # fmt: skip


def test_every_named_fault_has_a_case():
    assert set(FAULT_NAMES) == set(NAMED_FAULTS) | {"correction", "clear"}


@pytest.mark.parametrize("name", list(NAMED_FAULTS))
def test_each_named_fault_raises_its_flag_then_clear_and_clear_fault_bring_it_back(rig, name) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    built = (sim.pos_min.copy(), sim.pos_max.copy(), sim._step_max.copy(), sim.cfg)
    s = _stream_then(sim, host, lambda: inject_fault(sim, name, joint=3))
    assert s["faults"] & NAMED_FAULTS[name], (name, s["faults"])
    assert s["state"] is not S.RUNNING  # stopped, in a controlled way
    inject_fault(sim, "clear")
    assert_no_jump(sim, skip_cmd=[3] if name == "following_error" else ())  # within the limits it was built with
    np.testing.assert_array_equal(sim.pos_min, built[0])
    np.testing.assert_array_equal(sim.pos_max, built[1])
    np.testing.assert_array_equal(sim._step_max, built[2])
    assert sim.cfg is built[3] and not sim.faults.any_bus_off()
    for command in (C.CLEAR_FAULT, C.ENABLE):  # a restarted bridge boots disabled: enable it
        host.command(command)
        for _ in range(50):
            sim.step(2)
            host.heartbeat()
    assert sim.state is S.HOLDING, (name, sim.state, sim.active_faults)


def test_a_shallower_map_limit_makes_the_hosts_tool_axis_map_a_correction_fault(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    inject_fault(sim, "correction")
    amap = AxisMap(seq=-1, valid=True, depth_max_m=0.005, height_max_m=0.005, u=np.ones(6), w=np.zeros(6))
    assert sim._corr.on_axis(p.decode(*amap.frame(1, 0), fd=True), 1)[0] is F.CORRECTION
    inject_fault(sim, "clear")
    assert sim._corr.on_axis(p.decode(*amap.frame(2, 0), fd=True), 2) is None


def test_named_faults_refuse_bad_names_and_arguments(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    with pytest.raises(ValueError, match="unknown bridge fault 'melt'.*crc"):
        inject_fault(sim, "melt")
    for bad in (13, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="joint must be an integer in"):
            inject_fault(sim, "following_error", joint=bad)
    with pytest.raises(ValueError, match="bus must be"):
        inject_fault(sim, "bus_off", bus=1)
    assert sim.state is S.HOLDING and not sim.active_faults


def test_bridge_reset_ends_in_a_controlled_stop(rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = rig
    old_boot = sim.boot_id
    s = _stream_then(sim, host, sim.inject_reset)
    assert s["state"] is S.BOOT and s["faults"] & F.RESET and sim.boot_id != old_boot
    assert s["tick"] < 2100  # its tick restarted
    assert_no_jump(sim)
    host.command(C.ENABLE)
    sim.step(1)
    assert sim.state is S.BOOT  # a reset must be acknowledged first
    host.command(C.CLEAR_FAULT)
    host.command(C.ENABLE)
    sim.step(1)
    assert sim.state is S.HOLDING


def test_delay_within_the_horizon_is_harmless_beyond_it_an_underrun(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    path = smooth_path(sim.snapshot()["q_cmd"], 3000)
    start_stream(sim, host, path, send=50, prefill=50)
    sent = 50
    sim.faults.delay(30, count=None, ids=[p.FrameId.SETPOINT])  # every setpoint 30 ms late
    for _ in range(100):
        sim.step(10)
        host.heartbeat()
        host.setpoints(sent + 1, path[sent : sent + 10], t0=sent)
        sent += 10
    assert sim.state is S.RUNNING and sim.stats.underruns == 0  # the 50 setpoints ahead absorb it
    sim.faults.clear()
    sim.faults.delay(80, count=None, ids=[p.FrameId.SETPOINT])  # now beyond what is buffered
    for _ in range(100):
        sim.step(10)
        host.heartbeat()
        host.setpoints(sent + 1, path[sent : sent + 10], t0=sent)
        sent += 10
    assert sim.stats.underruns == 1 and sim.state is S.HOLDING
    assert_no_jump(sim)


def test_dropped_heartbeats_are_tolerated_until_the_watchdog(fd_rig) -> None:  # type: ignore[no-untyped-def]
    cfg, sim, host = fd_rig
    sim.faults.drop(5, ids=[p.FrameId.HOST_HEARTBEAT])  # 5 beats = 50 ms lost
    for _ in range(30):
        host.heartbeat()
        sim.step(cfg.heartbeat_period_ms)
    assert sim.state is S.HOLDING
    sim.faults.drop(None, ids=[p.FrameId.HOST_HEARTBEAT])
    for _ in range(30):
        host.heartbeat()
        sim.step(cfg.heartbeat_period_ms)
    assert sim.state is S.FAULT and sim.snapshot()["faults"] & F.WATCHDOG


@pytest.mark.parametrize("kff", [1.0, 0.0])
def test_servo_tracking_lag_known_answer(kff: float) -> None:
    """At constant speed v the axis trails its command by v (2 (1 - kff) / w - tick / 2): the
    critically damped servo's lag less the half tick by which a command held over the tick
    leads the ramp (full velocity feed-forward: no lag; without it, 2 / w = 12.7 ms)."""
    cfg, sim, host, buses = sim_and_host("fd", sim={"velocity_feedforward": kff, "encoder_noise_counts": 0.0})
    try:
        v = 0.6
        stream_run(sim, host, ramp_path(sim.snapshot()["q_cmd"], 1500, v=v), 1400, end=False)
        h = sim.history()
        lag = (h["q_cmd"] - h["q_true"])[-200:, 1:] * np.where(np.arange(1, 13) % 2 == 0, 1.0, -1.0)  # signed by direction
        w = 2 * np.pi * cfg.sim.servo_bandwidth_hz
        np.testing.assert_allclose(lag, v * (2 * (1 - kff) / w - p.TICK_S / 2), atol=2e-6)
        assert sim.state is S.RUNNING and not sim.snapshot()["faults"]
    finally:
        shutdown(*buses)


def test_encoder_quantisation_and_noise() -> None:
    cfg, sim, host, buses = sim_and_host("fd")
    try:
        for _ in range(20):
            host.heartbeat()
            sim.step(10)
        fb = np.array([r.counts for r in host.drain() if isinstance(r, p.FdFeedback)], float)
        q = fb[-150:] / p.COUNTS_PER_UNIT
        res = 2 * np.pi / cfg.sim.encoder_counts_per_rev
        steps = np.round(q[:, 1:] / res)
        np.testing.assert_allclose(q[:, 1:], steps * res, atol=1.01e-6)  # on the encoder grid (to 1 count of the wire)
        assert np.all(np.std(q[:, 1:], axis=0) > 0) and np.all(np.std(q[:, 1:], axis=0) < 3 * res)  # a little noise
        truth = sim.snapshot()["q_true"]
        assert np.all(np.abs(q[-1] - truth) < 4 * res)
    finally:
        shutdown(*buses)


def test_the_planners_program_streams_through_the_bridge_limits() -> None:
    """The motion planner's program for the bundled example frame, stepped tick by tick
    through a bridge with the robot model's limits: every setpoint passes the bridge's
    checks and is applied in order, one per tick, with zero underruns."""
    from test_bridge_support import RawHost, make_cfg, open_pair

    import config
    from drivers.camera.frame_file import load_frame
    from planning.perception.pipeline import pipeline_config, plan_scan
    from planning.motion.program import plan_motion
    from planning.motion.settings import motion_config
    from planning.motion.robot import load_robot

    cfg = config.load()
    robot = load_robot(cfg)
    frame = load_frame(__import__("pathlib").Path(__file__).parent.parent / "app" / "data" / "example.frame.npz")
    prog = TrajectorySource.from_trajectory(
        plan_motion(plan_scan(frame, pipeline_config(cfg)), robot, motion_config(cfg), start_q=robot.home_q)
    ).q  # its t is on the bridge's 1 ms tick grid
    bcfg = make_cfg("fd")
    bcfg.sim.history_s = 1.0
    host_buses, bridge_buses = open_pair(bcfg)
    try:
        sim = SimBridge(bcfg, bridge_buses, pos_min=robot.pos_min, pos_max=robot.pos_max, vel_max=robot.vel_max,
                        acc_max=robot.acc_max, jerk_max=robot.jerk_max, start_q=robot.home_q)  # fmt: skip
        host = RawHost(bcfg, host_buses)
        sim.faults.drop(None, direction="tx")  # its feedback is not looked at here: spare the copies
        host.command(C.ENABLE)
        host.command(C.STREAM_START, 1, 50)
        sent, done, last = 0, False, 0
        sim.step(1)
        while not done:
            applied = max(0, sim.snapshot()["applied_seq"])
            assert sim.state is S.RUNNING or applied == len(prog), (sim.state, sim.snapshot()["faults"])
            n = min(len(prog) - sent, applied + 50 - sent)
            if n > 0:
                host.setpoints(1 + sent, prog[sent : sent + n], t0=sent)
                sent += n
                if sent == len(prog):
                    host.command(C.STREAM_END, len(prog))
            host.heartbeat()
            sim.step(10)
            assert sim.snapshot()["applied_seq"] - last <= 10  # one setpoint per tick, never more
            last = sim.snapshot()["applied_seq"]
            done = sim.state is S.HOLDING and last == len(prog)
        assert sim.stats.underruns == 0 and sim.stats.consumed == len(prog) and not sim.snapshot()["faults"]
    finally:
        shutdown(host_buses, bridge_buses)
