"""BridgeClient and Streamer against the simulated bridge in real time (in-process, virtual
bus): commands and their confirmation, a stroke program with zero underruns, host stalls
within and beyond the horizon, E-stop, cancel, resets, teach-mode feedback at 1 kHz."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
from test_bridge_support import make_cfg, open_pair, ramp_path, shutdown, smooth_path

from drivers.bridge import (
    BridgeClient,
    BridgeError,
    BridgeFault,
    BridgeFeedback,
    BridgeState,
    CommandRejected,
    FeedbackTimeout,
    SimBridge,
    StreamError,
    TrajectorySource,
)
from drivers.bridge import protocol as p

S = BridgeState


# Real-time tests share two cores with whatever else runs: a longer horizon and watchdog
# than the shipped ones, and SCHED_FIFO for the bridge threads where allowed, keep them about
# logic, not about this machine's stalls (tools/bench_bridge.py measures those).
RT = {"horizon_ms": 100, "watchdog_ms": 400, "realtime_priority": 10}


class Rig:
    def __init__(self, profile: str = "fd", **over) -> None:  # type: ignore[no-untyped-def]
        self.cfg = make_cfg(profile, **{**RT, **over})
        self.cfg.sim.realtime_priority = RT["realtime_priority"]
        self.host_buses, self.bridge_buses = open_pair(self.cfg)
        self.sim = SimBridge(self.cfg, self.bridge_buses).start()
        self.client = BridgeClient(self.cfg, self.host_buses).start()

    def close(self) -> None:
        self.client.close()
        self.sim.close()
        shutdown(self.host_buses, self.bridge_buses)


@pytest.fixture(params=["fd", "classic"])
def rig(request):  # type: ignore[no-untyped-def]
    r = Rig(request.param)
    yield r
    r.close()


@pytest.fixture
def fd_rig():  # type: ignore[no-untyped-def]
    r = Rig("fd")
    yield r
    r.close()


def fresh(c: BridgeClient) -> BridgeFeedback:
    """The first feedback the host receives from now on (however loaded the machine)."""
    t = time.monotonic()
    return c.wait_for(lambda fb: fb.host_time_s >= t, 5.0)


def stroke_program(q0: np.ndarray, seconds: float) -> np.ndarray:
    """A stroke-like program on the 1 ms grid: approach, strokes back and forth, retreat.
    Starts and ends at rest at q0, smooth (quintic blends of 0.5 s), well inside the limits."""
    n = int(seconds * 1000)
    t = np.arange(n) * 1e-3
    out = np.repeat(q0[None], n, axis=0)
    blend = np.clip(np.minimum(t, t[-1] - t) / 0.5, 0, 1)
    blend = blend**3 * (10 - 15 * blend + 6 * blend**2)
    strokes = np.sin(2 * np.pi * t)  # one stroke per second
    for j in range(1, 13):
        out[:, j] += blend * (0.25 * ((-1) ** j) + 0.12 * strokes * (1 if j % 3 else -1))
    out[:, 0] += blend * 0.02  # the lift: 0.1 m/s at most
    return out


def test_trajectory_source_takes_a_timed_trajectory_on_the_tick_grid() -> None:
    class Traj:  # the motion planner's Trajectory: t [N] s, q [N, 13]
        t = np.arange(5) * 1e-3
        q = np.zeros((5, 13))

    src = TrajectorySource.from_trajectory(Traj())
    assert [src.next_setpoint() is not None for _ in range(6)] == [True] * 5 + [False]
    Traj.t = np.array([0.0, 0.001, 0.002, 0.004, 0.005])
    with pytest.raises(BridgeError, match="sample 3 is 2.000 ms after"):
        TrajectorySource.from_trajectory(Traj())
    with pytest.raises(BridgeError, match=r"shape \(5, 12\)"):
        TrajectorySource(np.zeros((5, 12)))


def test_start_waits_for_feedback_and_says_when_there_is_none() -> None:
    cfg = make_cfg()
    host, bridge = open_pair(cfg)
    try:
        with pytest.raises(FeedbackTimeout, match="no feedback from the bridge"):
            BridgeClient(cfg, host).start(wait_s=0.2)
        sim = SimBridge(cfg, bridge).start()
        with BridgeClient(cfg, host) as client:
            fb = client.latest()
            assert fb.state is S.BOOT and fb.q_measured.shape == (13,) and fb.info & p.Info.SIMULATED
            sim.close()
            time.sleep(0.25)
            with pytest.raises(FeedbackTimeout, match="ms old"):
                client.latest(max_age_ms=100)
    finally:
        shutdown(host, bridge)


def test_commands_are_confirmed_or_refused(rig) -> None:  # type: ignore[no-untyped-def]
    c = rig.client
    assert c.enable().state is S.HOLDING
    assert c.teach_mode(True).state is S.TEACH
    assert c.teach_mode(False).state is S.HOLDING
    c.estop(timeout_s=1.0)
    with pytest.raises(CommandRejected, match="refused enable: FAULT_ACTIVE"):
        c.enable()
    assert c.clear_fault().state is S.DISABLED
    assert c.enable().state is S.HOLDING
    assert c.disable().state is S.DISABLED
    with pytest.raises(BridgeError, match="must be HOLDING"):
        c.stream(TrajectorySource(np.zeros((5, 13))))


class Starvation:
    """How long the host was kept from the bridge during one stream, from what it measured
    itself: the streamer's longest gap between wake-ups, and the furthest its view of the
    bridge fell behind the bridge's own clock (a feedback sample's host-minus-bridge time
    above the lowest of the 100 ms before it: a reader behind its queue, or the simulated
    bridge's own stall, since the in-process bridge shares this process and its CPU)."""

    def __init__(self, client: BridgeClient) -> None:
        self.samples: list[tuple[float, float]] = []
        self._remove = client.on_feedback(lambda fb: self.samples.append((fb.bridge_time_s, fb.host_time_s)))

    def measure_ms(self, stream) -> float:  # type: ignore[no-untyped-def]
        self._remove()
        wake = np.frombuffer(stream._wake_times, dtype=float)
        gap = float(np.diff(wake).max()) if len(wake) > 1 else 0.0
        bridge, host = np.array(self.samples).T if self.samples else (np.zeros(1), np.zeros(1))
        offset = host - bridge
        start = np.searchsorted(bridge, bridge - 0.1)
        lag = max((offset[i] - offset[start[i]:i + 1].min() for i in range(len(offset))), default=0.0)
        return (gap + lag) * 1000.0


def test_stroke_program_streams_with_zero_underruns(rig) -> None:  # type: ignore[no-untyped-def]
    c, sim = rig.client, rig.sim
    q0 = c.enable().q_measured
    for attempt in range(5):
        prog = stroke_program(q0, 2.0)
        underruns = sim.stats.underruns
        starved = Starvation(c)
        stream = c.stream(TrajectorySource(prog))
        assert stream.join(15.0)
        starved_ms = starved.measure_ms(stream)
        if stream.error is None or attempt == 4:
            break
        # an underrun (or a stream start that timed out) is this machine's only if the host was
        # kept from the bridge for about the whole look-ahead (sim and host share one process
        # and a loaded core); else it is a bug. A stream that ran dry before its first setpoint
        # went out was starved before the measurement began (a full suite's other worker)
        if "after 0 of" not in str(stream.error):
            assert starved_ms >= RT["horizon_ms"] - 10, (stream.error, f"starved only {starved_ms:.0f} ms")
        print(f"the host was starved {starved_ms:.0f} ms (look-ahead {RT['horizon_ms']} ms): {stream.error}; again")
        fresh(c)
        q0 = c.wait_for(lambda f: f.state is S.HOLDING, 5.0).q_measured
        c.clear_fault(timeout_s=5.0)
    assert stream.error is None, (stream.error, f"starved {starved_ms:.0f} ms")
    assert sim.stats.underruns == underruns
    assert stream.sent == len(prog) and stream.underruns == 0
    fb = c.wait_for(lambda f: f.state is S.HOLDING, 2.0)
    assert not fb.faults
    # every setpoint was applied, once, in order, one per tick
    h = sim.history()
    new = np.flatnonzero(np.diff(h["applied_seq"]) != 0) + 1
    new = new[h["applied_seq"][new] >= stream.first_seq]  # the ticks that applied a setpoint
    assert len(new) == len(prog) and np.all(np.diff(h["applied_seq"][new]) == 1) and np.all(np.diff(h["tick"][new]) == 1)
    np.testing.assert_allclose(h["q_cmd"][new], prog, atol=1.01e-6)
    assert np.max(stream.tracking_error_max) < 0.01 and stream.min_buffer > 0
    assert sum(1 for _ in c.events()) >= 1 and any(e.code is p.EventCode.STREAM_DONE for _, e in c.events())


def test_host_stall_within_the_horizon_costs_nothing_beyond_it_an_underrun(fd_rig) -> None:  # type: ignore[no-untyped-def]
    c, sim = fd_rig.client, fd_rig.sim
    q0 = c.enable().q_measured
    prog = smooth_path(q0, 1500)

    class Stalling(TrajectorySource):
        def __init__(self, q, at: int, stall_s: float) -> None:  # type: ignore[no-untyped-def]
            super().__init__(q)
            self.at, self.stall_s = at, stall_s

        def next_setpoint(self):  # type: ignore[no-untyped-def]
            if self.index == self.at:
                time.sleep(self.stall_s)  # the host's thread stops, as in a GC pause or a VM stall
            return super().next_setpoint()

    stream = c.stream(Stalling(prog, 600, 0.040))  # 40 ms < the 100 ms horizon
    assert stream.join(10.0) and stream.error is None and stream.underruns == 0
    q1 = c.wait_for(lambda f: f.state is S.HOLDING, 2.0).q_measured
    prog = ramp_path(q1, 1500, v=0.5)
    stream = c.stream(Stalling(prog, 600, 0.3))  # 300 ms: far beyond the horizon
    assert stream.join(10.0)
    assert isinstance(stream.error, StreamError) and "underrun" in str(stream.error) and stream.underruns == 1
    fb = c.wait_for(lambda f: f.state is S.HOLDING, 2.0)
    assert fb.faults & BridgeFault.UNDERRUN and sim.stats.underruns == 1
    steps = np.abs(np.diff(sim.history()["q_true"], axis=0))
    assert np.all(steps <= sim.vel_max * p.TICK_S * 1.05)  # it decelerated; nothing jumped


def test_flow_control_follows_the_reported_buffer_level(fd_rig) -> None:  # type: ignore[no-untyped-def]
    """The bridge stops consuming (its process stalls 300 ms): by the clock the host would
    send 300 more setpoints; by the level the bridge last reported it sends only what the
    buffer holds. No overflow, no underrun, the stream completes."""
    c, sim = fd_rig.client, fd_rig.sim
    prog = smooth_path(c.enable().q_measured, 3000)
    stream = c.stream(TrajectorySource(prog))
    c.wait_for(lambda f: f.state is S.RUNNING and f.setpoint_seq >= stream.first_seq + 500, 5.0)
    with sim._lock:  # the simulator cannot tick or take frames: it consumes nothing
        time.sleep(0.3)
    assert stream.join(15.0) and stream.error is None, stream.error
    levels = sim.history()["buffer_level"]
    cap = c.cfg.buffer_capacity - 2
    assert c.cfg.horizon_ms < levels.max() <= cap  # sent ahead of the horizon by the clock, never beyond the level
    assert sim.stats.underruns == 0 and not fresh(c).faults and sim.stats.slips >= 1


def test_a_bridge_gone_silent_ends_the_stream(fd_rig) -> None:  # type: ignore[no-untyped-def]
    """The bridge's feedback stops (its transmitter, a cable): the host stops sending when the
    reported level says the buffer is full, the bridge runs dry into a smooth hold, and the
    stream ends with an error instead of waiting for ever."""
    c, sim = fd_rig.client, fd_rig.sim
    stream = c.stream(TrajectorySource(smooth_path(c.enable().q_measured, 6000)))
    c.wait_for(lambda f: f.setpoint_seq >= stream.first_seq + 300, 5.0)
    sim.faults.drop(None, direction="tx")
    assert stream.join(10.0) and "no bridge feedback" in str(stream.error)
    last = c.latest(max_age_ms=math.inf)  # the last feedback before the silence
    assert stream.sent <= last.setpoint_seq - stream.first_seq + 1 + c.cfg.buffer_capacity - 2  # it stopped sending
    assert sim.snapshot()["state"] is S.HOLDING and sim.stats.underruns == 1  # the bridge stopped on its own
    steps = np.abs(np.diff(sim.history()["q_cmd"], axis=0))
    assert np.all(steps <= sim.vel_max * p.TICK_S * 1.05)


def test_estop_during_a_stream_holds_before_the_next_setpoint(rig) -> None:  # type: ignore[no-untyped-def]
    c, sim = rig.client, rig.sim
    prog = ramp_path(c.enable().q_measured, 4000, v=0.5)
    stream = c.stream(TrajectorySource(prog))
    c.wait_for(lambda f: f.state is S.RUNNING and f.setpoint_seq >= stream.first_seq + 300, 5.0)
    c.estop()
    fb = c.wait_for(lambda f: f.state is S.ESTOP, 1.0)
    applied = fb.setpoint_seq
    time.sleep(0.1)
    assert sim.snapshot()["applied_seq"] & 0xFFFF == applied & 0xFFFF  # nothing consumed after the E-stop
    assert stream.join(2.0) and ("E-stop" in str(stream.error) or "cancelled" in str(stream.error))
    assert fresh(c).faults & BridgeFault.ESTOP


def test_cancel_holds_and_a_failing_source_stops_the_stream(fd_rig) -> None:  # type: ignore[no-untyped-def]
    c = fd_rig.client
    q0 = c.enable().q_measured
    stream = c.stream(TrajectorySource(ramp_path(q0, 5000, v=0.3)))
    c.wait_for(lambda f: f.setpoint_seq >= stream.first_seq + 200, 5.0)
    stream.cancel()
    assert stream.done and "cancelled" in str(stream.error)
    c.wait_for(lambda f: f.state is S.HOLDING, 2.0)

    class Broken:
        n = 0

        def next_setpoint(self):  # type: ignore[no-untyped-def]
            self.n += 1
            if self.n > 300:
                raise RuntimeError("planner lost the path")
            return q_hold

    q_hold = fresh(c).q_measured.copy()
    stream = c.stream(Broken())
    assert stream.join(5.0) and "planner lost the path" in str(stream.error)
    assert c.wait_for(lambda f: f.state is S.HOLDING, 2.0)


def test_bad_setpoints_are_refused_by_the_host_or_the_bridge(fd_rig) -> None:  # type: ignore[no-untyped-def]
    c = fd_rig.client
    q0 = c.enable().q_measured
    prog = smooth_path(q0, 400)
    prog[200, 3] = np.nan
    rows = iter(prog)  # a plain online source: no checks of its own
    stream = c.stream(type("Online", (), {"next_setpoint": lambda self: next(rows, None)})())
    assert stream.join(5.0) and "finite" in str(stream.error)
    q1 = c.wait_for(lambda f: f.state is S.HOLDING, 2.0).q_measured
    far = np.repeat(q1[None], 100, axis=0)
    far[:, 2] += 0.5  # starts half a radian away: a jump
    stream = c.stream(TrajectorySource(far))
    assert stream.join(5.0) and "VELOCITY_LIMIT after 0 of" in str(stream.error) and "(joint 2" in str(stream.error)
    assert c.wait_for(lambda f: f.state is S.FAULT, 2.0)
    with pytest.raises(BridgeError, match="1..116"):
        c.stream(TrajectorySource(far), horizon_ms=500)


def test_bridge_reset_mid_stream_is_reported(fd_rig) -> None:  # type: ignore[no-untyped-def]
    c, sim = fd_rig.client, fd_rig.sim
    stream = c.stream(TrajectorySource(ramp_path(c.enable().q_measured, 5000, v=0.3)))
    c.wait_for(lambda f: f.setpoint_seq >= stream.first_seq + 200, 5.0)
    old_boot = c.boot_id
    sim.inject_reset()
    assert stream.join(3.0) and "restarted" in str(stream.error)
    fb = c.wait_for(lambda f: f.boot_id != old_boot, 5.0)  # the new boot id comes with the next heartbeat
    assert c.bridge_resets == 1 and fb.state is S.BOOT and fb.faults & BridgeFault.RESET
    assert any(e.code is p.EventCode.BOOTED and e.value == sim.boot_id for _, e in c.events())


def test_teach_feedback_reaches_callbacks_every_tick(rig) -> None:  # type: ignore[no-untyped-def]
    c = rig.client
    c.enable()
    got: list = []
    remove = c.on_feedback(got.append)
    c.on_feedback(lambda fb: 1 / 0)  # a broken callback must not stop the others
    c.teach_mode(True)
    deadline = time.monotonic() + 20.0
    while sum(fb.state is S.TEACH for fb in got) < 1000 and time.monotonic() < deadline:
        time.sleep(0.05)
    c.teach_mode(False)
    remove()
    teach = [fb for fb in got if fb.state is S.TEACH]
    assert len(teach) > 300
    ticks = np.array([fb.seq for fb in got])
    assert np.all(np.diff(ticks) == 1)  # every tick, in order, none lost
    q = np.array([fb.q_measured for fb in teach])
    assert np.max(np.ptp(q[:, 1:], axis=0)) > 1e-3 and np.ptp(q[:, 0]) < 1e-5  # the arms move, the lift stays
    assert all(fb.bridge_time_s == fb.tick * 1e-3 for fb in teach[:10])


def test_bus_load_measured_by_the_host_matches_the_arithmetic(fd_rig) -> None:  # type: ignore[no-untyped-def]
    from drivers.bridge.profiles import profile_load

    c, sim = fd_rig.client, fd_rig.sim
    prog = stroke_program(c.enable().q_measured, 1.5)
    c.meter.__init__(1, c.cfg.bitrate_hz, c.cfg.data_bitrate_hz)
    ticks0 = sim.stats.ticks
    stream = c.stream(TrajectorySource(prog))
    assert stream.join(10.0) and stream.error is None
    bus_time_s = (sim.stats.ticks - ticks0) * p.TICK_S  # the bridge's time, not this machine's wall clock
    nominal, worst = c.meter.busy_nominal_s[0] / bus_time_s, c.meter.busy_worst_s[0] / bus_time_s
    expect = profile_load(c.cfg)[0]
    assert 0.8 * expect.nominal < nominal < 1.1 * expect.nominal and worst < 0.5


def test_a_stall_of_the_simulator_pauses_simulated_time(fd_rig) -> None:  # type: ignore[no-untyped-def]
    c, sim = fd_rig.client, fd_rig.sim
    c.enable()
    with sim._lock:  # the simulator's own thread cannot run: as if its process stalled
        time.sleep(0.2)
    deadline = time.monotonic() + 5.0
    while sim.stats.slips == 0 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sim.stats.slips >= 1 and sim.stats.slipped_ms >= 150
    assert np.all(np.diff(sim.history()["tick"]) == 1)  # every tick still ran, one after another
    fb = fresh(c)
    assert fb.state is S.HOLDING and not fb.faults  # not charged to the host: no watchdog, no fault
