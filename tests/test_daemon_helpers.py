"""The daemon's helpers on their own, without a Daemon: what the bridge's feedback says, the body
check after a rescan, and one execution driven through its events interface."""

from __future__ import annotations

import dataclasses
import threading
import time
from typing import Any

import numpy as np
import pytest

import config
from app.daemon.body_check import BodyCheck, check_body, compare_body
from app.daemon.executor import Execution
from app.daemon.hardware import Hardware, bridge_fault_text, bridge_recoverable
from app.daemon.records import Program, ScanRecord
from app.daemon.safety import SafetyMonitor, Workspace, safety_config
from app.daemon.state_machine import Event, State
from drivers.bridge import BridgeFault, BridgeFeedback, BridgeState, FeedbackTimeout
from drivers.bridge.protocol import Info
from test_daemon_fakes import HOME, FakeBridge, FakeForce, FakePlanner, FakeRobot, body_frame_of, flat_frame, program_traj

SAFETY = safety_config(config.load())


def feedback(state: BridgeState, faults: BridgeFault = BridgeFault.NONE) -> BridgeFeedback:
    return BridgeFeedback(q_measured=np.zeros(13), buffer_level=0, state=state, faults=faults, info=Info.NONE, tick=7,
                          bridge_time_s=0.007, host_time_s=time.monotonic(), seq=7, setpoint_seq=0)  # fmt: skip


@pytest.mark.parametrize("state", list(BridgeState))
def test_bridge_fault_text_names_every_latched_fault_and_the_stopped_states(state: BridgeState):
    assert bool(bridge_fault_text(feedback(state))) == (state in (BridgeState.FAULT, BridgeState.ESTOP))
    assert bool(bridge_fault_text(feedback(state, BridgeFault.UNDERRUN))) == bool(bridge_fault_text(feedback(state)))  # a warning
    for fault in BridgeFault:
        if fault and fault is not BridgeFault.UNDERRUN:
            text = bridge_fault_text(feedback(state, fault))
            assert fault.name in text and state.name in text


def test_only_host_side_faults_in_a_clearable_state_may_be_recovered_from():
    assert bridge_recoverable(feedback(BridgeState.FAULT, BridgeFault.WATCHDOG))
    assert bridge_recoverable(feedback(BridgeState.HOLDING, BridgeFault.UNDERRUN))
    assert bridge_recoverable(feedback(BridgeState.FAULT, BridgeFault.CRC | BridgeFault.SEQUENCE))
    assert not bridge_recoverable(feedback(BridgeState.FAULT))  # nothing to clear
    assert not bridge_recoverable(feedback(BridgeState.FAULT, BridgeFault.WATCHDOG | BridgeFault.FOLLOWING_ERROR))
    for fault in (BridgeFault.FOLLOWING_ERROR, BridgeFault.POSITION_LIMIT, BridgeFault.BUS_OFF, BridgeFault.RESET, BridgeFault.ESTOP):
        assert not bridge_recoverable(feedback(BridgeState.FAULT, fault))
    for state in (BridgeState.ESTOP, BridgeState.TEACH, BridgeState.BOOT, BridgeState.DISABLED):
        assert not bridge_recoverable(feedback(state, BridgeFault.WATCHDOG))


def test_hardware_feedback_is_a_bridge_feedback_or_a_timeout_saying_why():
    bridge = FakeBridge()
    try:
        hw = Hardware(robot=FakeRobot(), planner=None, bridge=bridge)
        assert isinstance(hw.feedback(100.0), BridgeFeedback)
        bridge.silent = True
        with pytest.raises(FeedbackTimeout, match="bridge feedback: no feedback for more than 100 ms"):
            hw.feedback(100.0)
        assert hw.measured_q(100.0) is None
    finally:
        bridge.close()


def test_body_check_tells_a_moved_person_from_an_unusable_scan():
    planned = body_frame_of(flat_frame(0.0))
    assert compare_body(planned, body_frame_of(flat_frame(0.009)), SAFETY) is None
    moved = compare_body(planned, body_frame_of(flat_frame(0.011)), SAFETY)
    assert moved == BodyCheck(moved=True, message=moved.message) and "moved 11.0 mm" in moved.message
    assert (moved.fault, moved.final) == ("person_moved", State.IDLE)
    nan = dataclasses.replace(planned, translation=np.full(3, np.nan))
    lost = compare_body(planned, nan, SAFETY)
    assert lost is not None and not lost.moved and (lost.fault, lost.final) == ("rescan", State.FAULT)

    def no_scan() -> Any:
        raise RuntimeError("camera lost")

    failed = check_body(planned, no_scan, SAFETY, failed="cannot check the body")
    assert failed == BodyCheck(moved=False, message="cannot check the body: camera lost")


class RecordedEvents:
    """An ExecutionEvents that records what the execution says, and scans a fake camera."""

    def __init__(self, offset_x_m: float = 0.0) -> None:
        self.fired: list[Event] = []
        self.faults: list[tuple[str, State, bool | None]] = []
        self.offset_x_m = offset_x_m
        self.ended = threading.Event()

    def fire(self, event: Event, target: State | None, reason: str) -> bool:
        self.fired.append(event)
        return True

    def fault(self, kind: str, message: str, *, final: State = State.FAULT, hold: bool | None = None) -> None:
        self.faults.append((kind, final, hold))
        self.ex.stop(kind, message, final=final)

    def bridge_recovery(self, ex: Execution, message: str) -> bool:
        return False

    def scan_body(self, *, reason: str) -> ScanRecord:
        frame = flat_frame(self.offset_x_m)
        return ScanRecord(frame=frame, body_frame=body_frame_of(frame), confidence=0.95)

    def paused(self) -> bool:
        return False

    def execution_ended(self, ex: Execution) -> None:
        self.ended.set()


def run_execution(events: RecordedEvents, workspace: Workspace | None = None) -> Execution:
    bridge = FakeBridge()
    hw = Hardware(robot=FakeRobot(), planner=FakePlanner(), bridge=bridge, force=FakeForce(bridge))
    hw.closers.append(("bridge", bridge.close))
    program = Program(trajectory=program_traj(HOME), meta={}, body_frame=body_frame_of(flat_frame(0.0)))
    monitor = SafetyMonitor(hw.robot, SAFETY, workspace=workspace, camera_to_base=hw.robot.camera_to_base)
    ex = Execution(program, hw=hw, monitor=monitor, safety=SAFETY, events=events, rescan_between_strokes=True)
    events.ex = ex  # type: ignore[attr-defined]
    try:
        ex.start()
        assert events.ended.wait(20.0)
    finally:
        hw.close()
    return ex


def test_an_execution_runs_through_its_events_interface_alone():
    events = RecordedEvents()
    ex = run_execution(events)
    assert ex.final is not None and ex.final[0] is State.IDLE and events.faults == []
    assert ex.stats.strokes_done == 2 and ex.stats.ended_by == "finished"
    assert events.fired == [Event.CONTACT, Event.STROKE_DONE, Event.CONTACT, Event.RETREAT]
    assert ex.stats.peak_force_n == pytest.approx(10.0, abs=1.0)  # 2 N/mm x 5 mm on the skin


def test_a_person_who_moved_between_strokes_is_a_typed_fault_that_retreats_to_idle():
    events = RecordedEvents(offset_x_m=0.02)  # every rescan sees the person 20 mm away
    ex = run_execution(events)
    assert events.faults == [("person_moved", State.IDLE, None)]
    assert ex.final is not None and ex.final[0] is State.IDLE and ex.stats.ended_by == "person_moved"
    assert ex.stats.strokes_done == 1


def test_a_tool_that_leaves_the_workspace_box_while_moving_is_a_fault_that_stops_and_retreats():
    """The runtime workspace check is live: the measured tools (FK of the measured joints)
    against the program's box, every supervisor tick. Here the box ends 1 mm above the
    skin the program presses into (the tool goes 5 mm in), so the descent leaves it."""
    box = Workspace(rotation=np.eye(3), translation=np.zeros(3), lo=np.array([-0.5, -0.5, 0.5]), hi=np.array([0.5, 0.5, 1.001]))
    events = RecordedEvents()
    ex = run_execution(events, workspace=box)
    assert [f[0] for f in events.faults] == ["workspace"], events.faults
    assert ex.stats.ended_by == "workspace" and ex.final is not None and ex.final[0] is State.FAULT
    assert ex.stats.strokes_done == 0  # stopped on the way in, before the first stroke was done
    events = RecordedEvents()
    ex = run_execution(events, workspace=dataclasses.replace(box, hi=np.array([0.5, 0.5, 1.1])))
    assert events.faults == [] and ex.stats.ended_by == "finished"  # the same program inside a box that holds it


def test_a_fresh_frame_is_one_whose_read_began_after_the_request():
    """A read under way when the daemon asks for a fresh frame may deliver a picture of the person
    before they moved: it does not count; the next read's frame does."""
    from app.daemon.camera import CameraWatcher
    from test_daemon_fakes import FakeCamera

    class SlowCamera(FakeCamera):
        def _read(self, timeout_s: float | None) -> Any:
            offset = self.offset_x_m  # the scene as it is when the read begins
            time.sleep(0.15)
            return flat_frame(offset)

    cam = SlowCamera()
    watcher = CameraWatcher(cam, timeout_ms=2000.0, read_timeout_s=1.0).start()
    try:
        watcher.fresh_frame(5.0)
        for _ in range(5):
            time.sleep(0.05)  # somewhere inside a read
            cam.offset_x_m += 0.03  # the person moves, then the daemon asks
            frame = watcher.fresh_frame(5.0)
            assert float(frame.source.split(":")[1]) == pytest.approx(cam.offset_x_m)
    finally:
        watcher.close()


def test_the_bridge_test_control_reaches_an_in_process_or_a_spawned_simulator():
    """`test/bridge` with a name of drivers/bridge/inject.py: on an in-process SimBridge it acts at
    once; with a spawned one it forwards the request (sim-bridge --control); bad names and
    arguments are one-line refusals."""
    import types

    from test_bridge_support import shutdown, sim_and_host

    from app.daemon.testctl import bridge
    from app.errors import AppError
    from drivers.bridge import protocol as p

    cfg, sim, host, buses = sim_and_host("fd")
    try:
        hw = types.SimpleNamespace(sim={"bridge": sim})
        assert bridge(hw, {"fault": "reset"}) == {"fault": "reset", "done": "a restart"}
        assert sim.active_faults & p.BridgeFault.RESET
        with pytest.raises(AppError, match=r"unknown bridge fault 'melt' \(kill, crc, sequence"):
            bridge(hw, {"fault": "melt"})
        with pytest.raises(AppError, match="bridge fault following_error: joint must be an integer in"):
            bridge(hw, {"fault": "following_error", "joint": 99})
    finally:
        shutdown(*buses)
    asked: list[dict] = []
    spawned = types.SimpleNamespace(control=lambda request: asked.append(request) or "a blocked axis")
    got = bridge(types.SimpleNamespace(sim={"bridge_process": spawned}), {"fault": "following_error", "joint": 3})
    assert got == {"fault": "following_error", "done": "a blocked axis"}
    assert asked == [{"fault": "following_error", "joint": 3}]
