"""The tool-axis correction channel (docs/bridge-protocol.md section 13): its frames (codec,
CRC, reserved bits), and the simulated bridge as its reference: applied on the next tick,
within its speed bounds, through the joint map; a target beyond its bound, without a map, or
a map beyond the bridge's own bound is a fault and a controlled stop; a correction not
refreshed decays (is released); every stop kind backs the tool off along its axis and folds
the correction into the hold position without a jump."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_bridge_support import assert_no_jump, sim_and_host, shutdown

from drivers.bridge import protocol as p
from drivers.bridge.config import bridge_config
from drivers.bridge.correction import AxisMap, CorrectionChannel, _track
from drivers.bridge.errors import CodecError
from drivers.bridge.profiles import ClassicProfile, FdProfile, profile_load

S, F, C = p.BridgeState, p.BridgeFault, p.Command
i24 = st.integers(p.INT24_MIN, p.INT24_MAX)
i32 = st.integers(p.INT32_MIN, p.INT32_MAX)
u8, u16 = st.integers(0, 255), st.integers(0, 0xFFFF)
U = np.array([0.5, -1.0, 2.0, 0.3, 0.2, 0.1])  # rad/m: a plausible arm map (docs section 13.3)
W = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])  # rad/m^2


# ----------------------------------------------------------------------------- frames


@given(counter=u8, release=st.booleans(), z=st.tuples(i24, i24))
def test_correction_round_trip(counter: int, release: bool, z: tuple[int, int]) -> None:
    flags = p.CorrectionFlag.RELEASE if release else p.CorrectionFlag.NONE
    fid, data = p.encode_correction(counter, flags, z)
    assert fid == p.FrameId.CORRECTION and len(data) == p.FD_SHORT_PAYLOAD
    assert p.decode(fid, data, fd=True) == p.Correction(counter, flags, z)


@given(seq=u16, arm=st.sampled_from([0, 1]), valid=st.booleans(), depth=u16, height=u16,
       u=st.lists(i32, min_size=6, max_size=6), w=st.lists(i32, min_size=6, max_size=6))  # fmt: skip
def test_tool_axis_round_trip(seq, arm, valid, depth, height, u, w) -> None:  # type: ignore[no-untyped-def]
    flags = p.AxisFlag.VALID if valid else p.AxisFlag.NONE
    fid, data = p.encode_tool_axis(seq, arm, flags, depth, height, u, w)
    assert fid == p.FrameId.TOOL_AXIS and len(data) == 64
    assert p.decode(fid, data, fd=True) == p.ToolAxis(seq, arm, flags, depth, height, tuple(u), tuple(w))


@given(tick=u16, flags=st.integers(0, 0x3F).map(p.CorrectionStateFlag), counter=u8, z=st.tuples(i24, i24))
def test_correction_state_round_trip(tick, flags, counter, z) -> None:  # type: ignore[no-untyped-def]
    fid, data = p.encode_correction_state(tick, flags, counter, z)
    assert p.decode(fid, data, fd=True) == p.CorrectionState(tick, flags, counter, z)


@settings(max_examples=50)
@given(z=st.tuples(i24, i24), bit=st.integers(0, 12 * 8 - 1))
def test_every_bit_flip_of_a_correction_is_rejected(z: tuple[int, int], bit: int) -> None:
    fid, data = p.encode_correction(7, p.CorrectionFlag.NONE, z)
    bad = bytearray(data)
    bad[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(CodecError) as e:
        p.decode(fid, bytes(bad), fd=True)
    assert e.value.kind in ("crc", "value")


def test_correction_frames_crc_covers_the_id_reserved_bits_and_sizes() -> None:
    fid, data = p.encode_correction(1, p.CorrectionFlag.NONE, (10, 20))
    with pytest.raises(CodecError, match="CRC"):
        p.decode(p.FrameId.STOP, data[:8], fd=True)  # the wrong length for a stop frame
    with pytest.raises(CodecError) as e:
        p.decode(p.FrameId.CORRECTION_STATE, data, fd=True)  # a correction delivered under another id
    assert e.value.kind == "crc"
    body = bytearray(data[:10])
    body[1] = 0x80  # a reserved flag bit, with a valid CRC
    with pytest.raises(CodecError, match="reserved"):
        p.decode(fid, p.seal_fd(fid, bytes(body)), fd=True)
    with pytest.raises(CodecError, match="length|12"):
        p.decode(fid, data + b"\0" * 4, fd=True)
    with pytest.raises(CodecError, match="classic"):
        p.decode(fid, data, fd=False)  # the classic profile has no correction channel
    with pytest.raises(CodecError, match="does not fit") as e:
        p.encode_correction(0, p.CorrectionFlag.NONE, (p.INT24_MAX + 1, 0))
    assert e.value.kind == "range"
    with pytest.raises(CodecError):
        p.encode_tool_axis(0, 2, p.AxisFlag.VALID, 0, 0, [0] * 6, [0] * 6)


def test_axis_map_frame_round_trip_in_si_units() -> None:
    amap = AxisMap(seq=-1, valid=True, depth_max_m=0.04567, height_max_m=0.01, u=U * 1.2345, w=W * -7.7)
    rec = p.decode(*amap.frame(4242, 1), fd=True)
    back = AxisMap.from_record(rec, 4242)
    assert back.valid and back.seq == 4242 and rec.arm == 1
    np.testing.assert_allclose(back.u, amap.u, atol=p.AXIS_RAD_PER_M_PER_COUNT)
    np.testing.assert_allclose(back.w, amap.w, atol=p.AXIS_RAD_PER_M2_PER_COUNT)
    assert back.depth_max_m == pytest.approx(0.04567, abs=1e-5)
    with pytest.raises(CodecError, match="finite"):
        dataclasses.replace(amap, u=U * np.nan).frame(1, 0)


def test_only_the_fd_profile_carries_the_correction_channel_and_stays_under_half_the_bus() -> None:
    frame = p.encode_correction(1, p.CorrectionFlag.NONE, (0, 0))
    assert FdProfile().correction_frame(frame) == [(0, *frame)]
    with pytest.raises(CodecError, match="no tool-axis correction channel"):
        ClassicProfile([[0, 1, 2, 3, 4, 5, 6], [7, 8, 9, 10, 11, 12]]).correction_frame(frame)
    (load,) = profile_load(bridge_config({}))
    assert load.worst < 0.5 and load.frames_per_s == pytest.approx(3400)


def test_tracker_is_time_optimal_within_its_bounds_and_lands() -> None:
    z = v = 0.0
    zs = []
    for _ in range(2000):
        z, v, _ = _track(z, v, 0.02, 0.03, 0.3, 2.0, 1e-3)
        zs.append(z)
    zs = np.array(zs)
    speed = np.diff(zs) / 1e-3
    assert speed.max() <= 0.03 + 1e-9 and np.all(np.diff(speed) / 1e-3 <= 2.0 + 1e-6)
    assert zs[-1] == 0.02 and np.all(zs <= 0.02 + 1e-9)  # no overshoot
    # 20 mm at 30 mm/s after a 15 ms ramp: about 0.68 s
    assert 0.66 < (np.argmax(zs >= 0.02) + 1) * 1e-3 < 0.72


# ----------------------------------------------------------------------------- the simulated bridge


class Rig:
    """A stepped FD bridge streaming a still pose with tool-axis maps; targets per tick."""

    def __init__(self, *, depth_m: float = 0.03, height_m: float = 0.01, **over) -> None:  # type: ignore[no-untyped-def]
        self.cfg, self.sim, self.host, self.buses = sim_and_host("fd", **over)
        self.q0 = self.sim.snapshot()["q_cmd"]
        self.path = np.repeat(self.q0[None], 20000, axis=0)
        self.amap = AxisMap(seq=-1, valid=True, depth_max_m=depth_m, height_max_m=height_m, u=U, w=W)
        self.sent = 0
        self.target = (0.0, 0.0)
        self.counter = 0
        self.refresh = True
        self.host.command(C.STREAM_START, 1, 20)
        self._top_up()

    def _top_up(self, maps: AxisMap | None = None) -> None:
        while self.sent - max(0, self.sim.snapshot()["applied_seq"]) < 60:
            for arm in (0, 1):
                self.host.send([(0, *(maps or self.amap).frame(1 + self.sent, arm))])
            self.host.setpoints(1 + self.sent, self.path[self.sent : self.sent + 20], t0=self.sent)
            self.sent += 20

    def tick(self, n: int = 1, *, release: bool = False, maps: AxisMap | None = None) -> None:
        for _ in range(n):
            if self.refresh:
                self.counter += 1
                flags = p.CorrectionFlag.RELEASE if release else p.CorrectionFlag.NONE
                self.host.send([(0, *p.encode_correction(self.counter, flags, [round(z * 1e6) for z in self.target]))])
            if self.sim.tick % 10 == 0:
                self.host.heartbeat()
            if self.sim.state is S.RUNNING:
                self._top_up(maps)
            self.sim.step(1)

    def z(self) -> np.ndarray:
        return self.sim.snapshot()["correction_m"]

    def close(self) -> None:
        shutdown(*self.buses)


@pytest.fixture
def rig():  # type: ignore[no-untyped-def]
    r = Rig()
    r.tick(5)
    yield r
    r.close()


def press(r: Rig, z: float, ticks: int = 1500) -> None:
    r.target = (z, 0.0)
    r.tick(ticks)
    assert r.z()[0] == pytest.approx(z, abs=2e-6)


def test_a_correction_moves_the_joints_on_the_next_tick_through_the_map(rig) -> None:  # type: ignore[no-untyped-def]
    rig.target = (0.01, 0.0)
    before = rig.sim.snapshot()["q_out"]
    rig.tick(1)
    after = rig.sim.snapshot()
    assert after["correction_m"][0] > 0 and np.any(after["q_out"][1:7] != before[1:7])  # the very next tick
    np.testing.assert_array_equal(after["q_out"][7:], before[7:])  # the other arm and the lift stay
    rig.tick(1500)
    s = rig.sim.snapshot()
    z = s["correction_m"][0]
    assert z == pytest.approx(0.01, abs=2e-6)
    np.testing.assert_allclose(s["q_out"][1:7] - s["q_cmd"][1:7], U * z + 0.5 * W * z * z, atol=1e-12)
    assert s["state"] is S.RUNNING and not s["faults"]


def test_speed_bounds_in_and_out(rig) -> None:  # type: ignore[no-untyped-def]
    rig.target = (0.025, 0.0)
    rig.tick(400)
    h = rig.sim.history()["correction_m"][:, 0]
    assert np.max(np.diff(h)) / 1e-3 <= rig.cfg.correction_speed_in_mm_s * 1e-3 + 1e-9
    rig.tick(800)
    rig.target = (-0.009, 0.0)
    rig.tick(300)
    h = rig.sim.history()["correction_m"][-300:, 0]
    assert np.min(np.diff(h)) / 1e-3 >= -rig.cfg.correction_speed_out_mm_s * 1e-3 - 1e-9
    assert h[-1] == pytest.approx(-0.009, abs=2e-6)


def test_maps_take_effect_with_their_setpoint_and_are_interpolated() -> None:
    r = Rig()
    try:
        r.tick(5)
        press(r, 0.01)
        s0 = r.sim.snapshot()
        r.tick(200, maps=dataclasses.replace(r.amap, u=2 * U))  # maps with twice the joint motion, from later setpoints
        s1 = r.sim.snapshot()
        assert s1["applied_seq"] > s0["applied_seq"]
        dq = s1["q_out"][1:7] - s1["q_cmd"][1:7]
        z = s1["correction_m"][0]
        assert np.all(np.abs(dq - (2 * U * z + 0.5 * W * z * z)) < 1e-9)
        step = np.abs(np.diff(r.sim.history()["q_out"][:, 1:7], axis=0))
        # from one map to the next without a jump: spread over the 20 setpoints between two maps
        assert np.all(step.max(axis=0) <= np.abs(U) * z / 20 * 1.01 + 1e-9)
    finally:
        r.close()


@pytest.mark.parametrize("target, why", [((0.031, 0.0), "deeper than the map allows"),
                                         ((0.0, -0.0105), "farther out than the map allows")])  # fmt: skip
def test_a_target_beyond_its_bound_is_a_fault_and_a_controlled_stop(rig, target, why) -> None:  # type: ignore[no-untyped-def]
    press(rig, 0.02)
    rig.target = target
    rig.tick(3)
    ev = [e for e in rig.host.events(p.EventCode.FAULT) if e.arg == F.CORRECTION.bit_length() - 1]
    assert ev, why
    assert ev[0].joint == (0 if target[0] else 1) and ev[0].value == round(max(target, key=abs) * 1e6)
    rig.tick(1500)
    s = rig.sim.snapshot()
    assert s["state"] is S.FAULT and s["faults"] & F.CORRECTION
    assert np.all(s["correction_m"] == 0) and np.abs(s["q_out"] - s["q_cmd"]).max() == 0  # backed off, folded
    assert_no_jump(rig.sim)


def test_no_correction_without_a_valid_map_and_no_map_beyond_the_bridge_bound() -> None:
    r = Rig(depth_m=0.0)
    try:
        r.amap = AxisMap.none()
        r.tick(5)
        r.target = (0.001, 0.0)
        r.tick(2)
        assert r.sim.state is S.STOPPING or r.sim.state is S.FAULT
        assert r.sim.active_faults & F.CORRECTION
    finally:
        r.close()
    r = Rig(depth_m=0.081)  # beyond [bridge] correction_max_mm = 80
    try:
        r.tick(30)
        assert r.sim.active_faults & F.CORRECTION
        assert np.all(r.z() == 0)  # nothing ever moved
    finally:
        r.close()


def test_a_correction_not_refreshed_decays_and_recovers(rig) -> None:  # type: ignore[no-untyped-def]
    press(rig, 0.02)
    rig.refresh = False
    hold = rig.cfg.correction_hold_ms
    rig.tick(hold - 5)
    assert rig.z()[0] == pytest.approx(0.02, abs=2e-6)  # held through a stall shorter than the hold
    assert not rig.sim.snapshot()["correction_flags"] & p.CorrectionStateFlag.STALE
    rig.tick(40)
    s = rig.sim.snapshot()
    assert s["correction_flags"] & p.CorrectionStateFlag.STALE and s["correction_m"][0] < 0.02
    speed = -np.diff(rig.sim.history()["correction_m"][-30:, 0]) / 1e-3
    assert speed.max() <= rig.cfg.release_speed_mm_s * 1e-3 + 1e-9
    rig.refresh = True  # the host is back: the stroke goes on
    rig.tick(1500)
    assert rig.z()[0] == pytest.approx(0.02, abs=2e-6) and rig.sim.state is S.RUNNING


def _stop_kinds():  # type: ignore[no-untyped-def]
    def command(code):  # type: ignore[no-untyped-def]
        return lambda r: r.host.command(code)

    def corrupt(r):  # type: ignore[no-untyped-def]
        fid, data = p.encode_command(C.ENABLE, 99)
        r.host.send([(0, fid, data[:7] + bytes([data[7] ^ 1]))])

    def host_gone(r):  # type: ignore[no-untyped-def]
        r.refresh = False
        r.host.heartbeat = lambda: None  # type: ignore[method-assign]
        r._top_up = lambda maps=None: None  # type: ignore[method-assign]

    return {
        "stop": (command(C.STOP), S.STOPPED), "hold": (command(C.HOLD), S.HOLDING), "estop": (command(C.ESTOP), S.ESTOP),
        "fault": (corrupt, S.FAULT), "host gone (underrun, watchdog)": (host_gone, S.FAULT),
        "bridge reset": (lambda r: r.sim.inject_reset(), S.BOOT),
    }  # fmt: skip


@pytest.mark.parametrize("kind", list(_stop_kinds()))
def test_every_stop_backs_the_tool_off_along_its_axis_and_folds(kind: str) -> None:
    act, final = _stop_kinds()[kind]
    r = Rig()
    try:
        r.tick(5)
        press(r, 0.03)
        r.target = (0.03, 0.0)
        act(r)
        ticks_to_off = None
        for k in range(1500):
            r.tick(1)
            if ticks_to_off is None and r.z()[0] < 0.0:
                ticks_to_off = k  # back past the planned path
        s = r.sim.snapshot()
        assert s["state"] is final, s["state"]
        h = r.sim.history()
        z = h["correction_m"][:, 0]
        assert z.min() == pytest.approx(-0.01, abs=2e-6)  # backed off to height_max above the plan ...
        assert np.all(s["correction_m"] == 0)  # ... and folded into the hold position
        np.testing.assert_allclose(s["q_cmd"], s["q_out"], atol=1e-12)
        assert ticks_to_off is not None and ticks_to_off * 1e-3 < 0.03 / (r.cfg.release_speed_mm_s * 1e-3) + 0.25
        backing = z[np.argmax(z >= 0.03 - 1e-6) : int(np.argmin(z)) + 1]
        assert np.all(np.diff(backing) <= 1e-12)  # only ever backing off
        assert_no_jump(r.sim)
    finally:
        r.close()


def test_fast_release_when_the_host_lost_its_force_reading(rig) -> None:  # type: ignore[no-untyped-def]
    press(rig, 0.03)
    rig.tick(1, release=True)
    k = 0
    while rig.z()[0] > 0.0:
        rig.tick(1)
        k += 1
    # 30 mm at up to 300 mm/s within 6 m/s^2: about 0.13 s
    assert k * 1e-3 < 0.15 and rig.sim.snapshot()["correction_flags"] & p.CorrectionStateFlag.FAST
    rig.host.command(C.STOP)
    rig.tick(500)
    assert rig.sim.state is S.STOPPED and np.all(rig.z() == 0)


def test_clear_fault_waits_for_the_back_off(rig) -> None:  # type: ignore[no-untyped-def]
    press(rig, 0.03)
    rig.host.command(C.ESTOP)
    rig.tick(20)
    rig.host.command(C.CLEAR_FAULT)
    rig.tick(1)
    rej = rig.host.events(p.EventCode.REJECTED)
    assert rej and rej[-1].arg == C.CLEAR_FAULT and rej[-1].joint == p.Reject.WRONG_STATE
    assert rig.sim.state is S.ESTOP


def test_corrections_outside_running_are_ignored_and_teach_needs_none() -> None:
    cfg, sim, host, buses = sim_and_host("fd")
    try:
        host.send([(0, *p.encode_correction(1, p.CorrectionFlag.NONE, (5000, 0)))])
        sim.step(50)
        assert sim.state is S.HOLDING and np.all(sim.snapshot()["correction_m"] == 0) and not sim.active_faults
    finally:
        shutdown(*buses)


def test_classic_bridge_ignores_the_correction_channel() -> None:
    cfg, sim, host, buses = sim_and_host("classic")
    try:
        fid, data = p.encode_correction(1, p.CorrectionFlag.NONE, (5000, 0))
        host.buses[0].send(host.profile.message(fid, data))
        sim.step(5)
        assert sim.state is S.HOLDING and not sim.active_faults and sim.stats.ignored >= 1
    finally:
        shutdown(*buses)


def test_channel_fold_and_flags_known_answer() -> None:
    ch = CorrectionChannel(bridge_config({}))
    assert ch.released and not ch.active and ch.state_flags() == p.CorrectionStateFlag.NONE
    assert ch.z_counts() == (0, 0)


def test_a_blocked_axis_freed_after_its_fault_stays_where_it_stood() -> None:
    """A joint blocked mid-press: FOLLOWING_ERROR, the tool backs off along its axis through the
    other joints and folds the correction in; when the obstacle is gone, the freed joint stays
    where it stood (it does not catch up with a back-off it never made)."""
    r = Rig()
    try:
        r.tick(5)
        press(r, 0.005)
        r.sim.inject_stuck_axis(3)
        r.target = (0.03, 0.0)  # the force loop presses on
        r.tick(5000)
        assert r.sim.state is S.FAULT and r.sim.active_faults & F.FOLLOWING_ERROR
        stood = r.sim.snapshot()["q_true"]
        r.sim.clear_injected()
        r.tick(500)
        s = r.sim.snapshot()
        np.testing.assert_allclose(s["q_true"], stood, atol=1e-6)
        np.testing.assert_allclose(s["q_cmd"], s["q_out"], atol=1e-12)
    finally:
        r.close()
