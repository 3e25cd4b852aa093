"""The simulated servo bridge: its own 1 ms loop, 13 servo axes, the watchdog, limits and faults.

It honours the bridge's side of docs/bridge-protocol.md (sections 5 and 9): it consumes
exactly one setpoint per tick from a buffer the host keeps filled, checks every frame's
CRC and every setpoint's sequence number, time, position and implied velocity, makes a
jerk-limited controlled stop (Ruckig, velocity interface) on hold, stop, underrun, the
watchdog and every fault, and reports state, buffer level, faults and encoder positions
every tick. In teach mode it is compliant and plays a seeded, smooth hand motion.

Time: the simulated servo time is the tick counter, 1 ms per tick, and nothing else. The
loop thread runs each tick at its wall-clock deadline when it can; when Python or the VM
delays it, it first takes every frame that arrived meanwhile and then runs the ticks it
owes back to back, up to ``max_catch_up_ms`` of them; a longer stall of the simulator's
own process is not charged to the host: simulated time waits and the slip is counted
(section 9.1). So the simulated motion is the same whatever the jitter; jitter only
delays when the feedback leaves. ``step(n)`` runs ticks by hand (no thread) for tests
that need exact tick counts.
"""

from __future__ import annotations

import collections
import dataclasses
import heapq
import logging
import random
import threading
import time
from collections.abc import Sequence
from typing import Any

import can
import numpy as np
import ruckig
from scipy.linalg import expm

from drivers.bridge import protocol as p
from drivers.bridge.config import BridgeConfig
from drivers.bridge.correction import CorrectionChannel
from drivers.bridge.errors import BridgeError, CodecError
from drivers.bridge.faults import FrameFaults
from drivers.bridge.profiles import BusMeter, SetpointAssembler, make_profile
from drivers.bridge.rt import use_fifo

log = logging.getLogger(__name__)
S = p.BridgeState
F = p.BridgeFault
DT = p.TICK_S
_HOST_IDS = {p.FrameId.ESTOP, p.FrameId.STOP, p.FrameId.HOLD, p.FrameId.COMMAND, p.FrameId.HOST_HEARTBEAT}
_FD_HOST_IDS = _HOST_IDS | {p.FrameId.CORRECTION, p.FrameId.TOOL_AXIS}
_BRIDGE_IDS = {p.FrameId.FEEDBACK, p.FrameId.EVENT, p.FrameId.BRIDGE_HEARTBEAT, p.FrameId.CORRECTION_STATE}
_ENABLED = (S.HOLDING, S.RUNNING, S.STOPPING, S.STOPPED, S.TEACH)
_CODEC_FAULT = {"crc": F.CRC, "sequence": F.SEQUENCE}


class _StopPlan:
    """A jerk-limited stop from the current command state to standstill (Ruckig, offline)."""

    def __init__(self, q, v, a, acc_max, jerk_max, vel_max, final: p.BridgeState) -> None:  # type: ignore[no-untyped-def]
        self.final = final
        self.t = 0.0
        n = len(q)
        v = np.clip(v, -vel_max, vel_max)
        a = np.clip(a, -acc_max, acc_max)
        self.q0, self.v0 = np.array(q, float), v
        self.traj: ruckig.Trajectory | None = None
        if np.all(np.abs(v) < 1e-9) and np.all(np.abs(a) < 1e-9):
            self.duration = 0.0
            return
        inp = ruckig.InputParameter(n)
        inp.control_interface = ruckig.ControlInterface.Velocity
        inp.current_position = list(map(float, q))
        inp.current_velocity = list(map(float, v))
        inp.current_acceleration = list(map(float, a))
        inp.target_velocity = [0.0] * n
        inp.target_acceleration = [0.0] * n
        inp.max_velocity = list(map(float, np.maximum(vel_max, np.abs(v))))
        inp.max_acceleration = list(map(float, acc_max))
        inp.max_jerk = list(map(float, jerk_max))
        traj = ruckig.Trajectory(n)
        try:
            ruckig.Ruckig(n, DT).calculate(inp, traj)
            self.traj, self.duration = traj, traj.duration
        except Exception:  # Ruckig refused: constant deceleration per joint instead
            self.acc = np.maximum(acc_max, 1e-9)
            self.duration = float(np.max(np.abs(v) / self.acc))

    def sample(self, dt: float) -> tuple[np.ndarray, bool]:
        self.t += dt
        t = min(self.t, self.duration)
        if self.duration == 0.0:
            return self.q0.copy(), True
        if self.traj is not None:
            pos, _, _ = self.traj.at_time(t)
            q = np.array(pos)
        else:
            tj = np.minimum(t, np.abs(self.v0) / self.acc)
            q = self.q0 + self.v0 * tj - 0.5 * np.sign(self.v0) * self.acc * tj * tj
        return q, self.t >= self.duration


class HandGuide:
    """A therapist's hand guiding the arms: seeded minimum-jerk moves between nearby poses.

    Deterministic in (seed, start pose, elapsed ticks). Only the chosen arm's joints move;
    the lift stays. Each move's duration keeps its peak speed below 40 % of vel_max.
    """

    # how far each arm joint strays from the start pose, relative to the amplitude
    WEIGHTS = (1.0, 0.8, 1.0, 0.6, 0.6, 0.4)

    def __init__(self, start_q, pos_min, pos_max, vel_max, *, seed: int, arms: str, amplitude_rad: float) -> None:  # type: ignore[no-untyped-def]
        self.rng = random.Random(seed)
        self.start = np.array(start_q, float)
        self.lo = np.asarray(pos_min, float)
        self.hi = np.asarray(pos_max, float)
        self.vel = np.asarray(vel_max, float)
        self.amp = np.zeros(len(start_q))
        joints = {"left": range(1, 7), "right": range(7, 13), "both": range(1, 13)}[arms]
        for j in joints:
            self.amp[j] = amplitude_rad * self.WEIGHTS[(j - 1) % 6]
        self.segments: list[tuple[float, float, np.ndarray, np.ndarray]] = []  # (t0, t1, from, to)
        self._end_t = 0.25  # the hand takes hold first
        self._end_q = self.start.copy()

    def _extend(self) -> None:
        margin = 0.05 * (self.hi - self.lo)
        lo = np.maximum(self.lo + margin, self.start - self.amp)
        hi = np.minimum(self.hi - margin, self.start + self.amp)
        target = np.array([self.rng.uniform(a, b) if b > a else s for a, b, s in zip(lo, hi, self._end_q)])
        target[self.amp == 0] = self._end_q[self.amp == 0]
        dist = np.abs(target - self._end_q)
        duration = max(1.2, float(np.max(1.875 * dist / (0.4 * self.vel)))) + self.rng.uniform(0.0, 1.0)
        t0 = self._end_t
        self.segments.append((t0, t0 + duration, self._end_q, target))
        self._end_t = t0 + duration + self.rng.uniform(0.2, 0.6)  # a short dwell
        self._end_q = target

    def at(self, t: float) -> np.ndarray:
        while self._end_t <= t:
            self._extend()
            if len(self.segments) > 64:  # keep only what is still ahead
                del self.segments[:32]
        for t0, t1, q0, q1 in reversed(self.segments):
            if t >= t0:
                if t >= t1:
                    return q1.copy()
                s = (t - t0) / (t1 - t0)
                blend = s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)  # minimum jerk
                return q0 + (q1 - q0) * blend
        return self.start.copy()


@dataclasses.dataclass
class SimStats:
    ticks: int = 0
    late_ticks: int = 0  # ticks that ran more than 1 ms after their deadline
    max_late_ms: float = 0.0
    consumed: int = 0
    underruns: int = 0
    frames_rx: int = 0
    frames_tx: int = 0
    crc_errors: int = 0
    ignored: int = 0  # frames of other nodes or of an ended stream
    min_buffer: int = -1  # lowest buffer level seen while a stream was consuming
    slips: int = 0  # stalls of the simulator longer than max_catch_up_ms ...
    slipped_ms: int = 0  # ... and the simulated time they did not run
    streams: int = 0
    # per E-stop: [time.monotonic() when the bridge took the frame, when its next tick applied
    # it (buffer dropped, the stop begun, ESTOP in that tick's feedback)]; CLOCK_MONOTONIC is
    # one clock for every process of the machine, so a host can subtract its own send time
    estops: collections.deque = dataclasses.field(default_factory=lambda: collections.deque(maxlen=1000))


class SimBridge:
    """A simulated bridge on one bus (FD) or one bus per joint group (classic).

    Limits come in as arrays (the app reads them from the robot model); missing ones take
    ``cfg.sim``'s defaults. ``start()`` runs the 1 ms loop in a thread; without it,
    ``step(n)`` runs ticks by hand. Fault injection: :attr:`faults` (frames, bus-off),
    :meth:`inject_reset`, :meth:`inject_stuck_axis`, :meth:`inject_mismatch`;
    :meth:`clear_injected` ends them.
    """

    def __init__(
        self,
        cfg: BridgeConfig,
        buses: can.BusABC | Sequence[can.BusABC],
        *,
        pos_min: Sequence[float] | None = None,
        pos_max: Sequence[float] | None = None,
        vel_max: Sequence[float] | None = None,
        acc_max: Sequence[float] | None = None,
        jerk_max: Sequence[float] | None = None,
        start_q: Sequence[float] | None = None,
        joint_count: int = p.JOINT_COUNT,
        seed: int | None = None,
        revolute: Sequence[bool] | None = None,
    ) -> None:
        self.cfg = cfg
        sim = cfg.sim
        self.buses = [buses] if isinstance(buses, can.BusABC) else list(buses)
        self.profile = make_profile(cfg, joint_count)
        if len(self.buses) != self.profile.bus_count:
            raise BridgeError(f"profile {cfg.profile} needs {self.profile.bus_count} bus(es), got {len(self.buses)}")
        n = self.n = joint_count

        def arr(v, default):  # type: ignore[no-untyped-def]
            a = np.array(default if v is None else v, float)
            if a.shape != (n,):
                raise BridgeError(f"simulated bridge: a limit array has shape {a.shape}, expected ({n},)")
            return a

        self.pos_min, self.pos_max = arr(pos_min, sim.pos_min), arr(pos_max, sim.pos_max)
        self.vel_max, self.acc_max = arr(vel_max, sim.vel_max), arr(acc_max, sim.acc_max)
        self.jerk_max = arr(jerk_max, sim.jerk_max)
        if np.any(self.pos_min >= self.pos_max) or np.any(self.vel_max <= 0) or np.any(self.acc_max <= 0):
            raise BridgeError("simulated bridge: limits need pos_min < pos_max and positive vel_max, acc_max")
        self.revolute = np.array([j != 0 for j in range(n)] if revolute is None else revolute, bool)
        self.seed = sim.seed if seed is None else seed
        self._rng = np.random.default_rng(self.seed)
        res = np.where(self.revolute, 2 * np.pi / sim.encoder_counts_per_rev, sim.lift_encoder_resolution_um * 1e-6)
        self._enc_res = res
        self._follow_max = np.where(self.revolute, sim.following_error_max_rad, sim.following_error_max_m)
        self._step_max = self.vel_max * DT * (1.0 + sim.velocity_tolerance) + 2.0 / p.COUNTS_PER_UNIT
        self._servo_matrices(sim.servo_bandwidth_hz, sim.velocity_feedforward)

        q0 = np.clip(arr(start_q, (self.pos_min + self.pos_max) / 2 if start_q is None else start_q), self.pos_min, self.pos_max)
        if start_q is None:
            q0[0] = self.pos_min[0] + 0.25 * (self.pos_max[0] - self.pos_min[0])
        self.q_true = q0.copy()
        self.v_true = np.zeros(n)
        self.q_cmd = q0.copy()  # the path: a setpoint, a stop's motion or the teach hand
        self.q_out = q0.copy()  # what the axes follow: the path plus the tool-axis correction
        self._dq = np.zeros(n)
        self._corr = CorrectionChannel(cfg, n) if self.profile.corrects else None
        self._host_ids = _FD_HOST_IDS if self.profile.corrects else _HOST_IDS
        self.v_cmd = np.zeros(n)
        self.a_cmd = np.zeros(n)
        self._stuck = np.zeros(n, bool)
        self._as_built: tuple[Any, ...] | None = None  # the settings before an inject_mismatch

        self.faults = FrameFaults(len(self.buses))
        self.stats = SimStats()
        self.meter = BusMeter(len(self.buses), cfg.bitrate_hz, cfg.data_bitrate_hz)
        self._lock = threading.RLock()
        self._delayed: list[tuple[int, int, str, int, can.Message]] = []  # (release tick, order, dir, bus, msg)
        self._order = 0
        self._threads: list[threading.Thread] = []
        self._closing = threading.Event()
        self._started = False
        self._teach_sessions = 0
        hist = max(1, int(sim.history_s * 1000))
        self._hist_tick = np.zeros(hist, np.int64)
        self._hist_state = np.zeros(hist, np.int8)
        self._hist_cmd = np.zeros((hist, n))
        self._hist_true = np.zeros((hist, n))
        self._hist_out = np.zeros((hist, n))
        self._hist_corr = np.zeros((hist, 2))
        self._hist_level = np.zeros(hist, np.int16)
        self._hist_seq = np.zeros(hist, np.int64)
        self._hist_n = 0
        self._boot(initial=True)

    # ------------------------------------------------------------------ model

    def _servo_matrices(self, bandwidth_hz: float, kff: float) -> None:
        # x'' = w^2 (u - x) + 2 w (kff u' - x'): critically damped, with velocity feed-forward;
        # exact zero-order-hold discretisation over one tick
        w = 2 * np.pi * bandwidth_hz
        a = np.array([[0.0, 1.0], [-w * w, -2 * w]])
        b = np.array([[0.0, 0.0], [w * w, 2 * w * kff]])
        m = np.zeros((4, 4))
        m[:2, :2], m[:2, 2:] = a, b
        e = expm(m * DT)
        self._A, self._B = e[:2, :2], e[:2, 2:]

    def _boot(self, *, initial: bool) -> None:
        self.tick = 0
        self.boot_id = random.Random(self.seed * 7919 + self.stats.ticks).randrange(256) if not initial else (self.seed & 0xFF)
        self.state = S.BOOT
        self.active_faults = F.NONE if initial else F.RESET
        self.info = p.Info.SIMULATED
        self._buffer: collections.deque[tuple[int, np.ndarray]] = collections.deque()
        self._asm = SetpointAssembler(self.profile)
        self._priming = False
        self._prefill = 0
        self._prime_start = 0
        self._end_seq: int | None = None
        self._applied_seq = -1
        self._last_sp: np.ndarray | None = None
        self._last_host_tick = 0
        self._host_seen = False
        self._recent_cmds: dict[tuple[int, int], int] = {}
        self._stop: _StopPlan | None = None
        self._teach: HandGuide | None = None
        self._teach_t0 = 0
        self._bus_off_reported = False

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> SimBridge:
        """Run the 1 ms loop in a thread."""
        if self._started:
            return self
        self._started = True
        t = threading.Thread(target=self._tick_loop, name="sim-bridge", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop the loop (the buses stay open: their owner closes them)."""
        self._closing.set()
        for t in self._threads:
            t.join(timeout=2.0)
        self._threads.clear()

    def __enter__(self) -> SimBridge:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def step(self, n: int = 1) -> None:
        """Take every frame waiting on the buses, then run ``n`` ticks (only without ``start``)."""
        if self._started:
            raise BridgeError("step() drives a simulated bridge that was not started")
        for _ in range(n):
            self._drain()
            with self._lock:
                self._run_tick()

    def _drain(self) -> bool:
        """Handle every frame waiting on every bus; True if there was one."""
        got = False
        for i, bus in enumerate(self.buses):
            while True:
                try:
                    msg = bus.recv(timeout=0)
                except (can.CanError, OSError, ValueError) as e:
                    log.warning("simulated bridge bus %d: %s", i, e)
                    break
                if msg is None:
                    break
                got = True
                self._on_frame(i, msg)
        return got

    def _tick_loop(self) -> None:
        # One thread receives and ticks, so a frame already on the bus is always handled
        # before the ticks that follow it (section 9.1): a late thread cannot starve itself.
        use_fifo(self.cfg.sim.realtime_priority, "simulated bridge")
        t0 = time.perf_counter()
        done = 0
        single = self.buses[0] if len(self.buses) == 1 else None
        catch_up = max(1, self.cfg.sim.max_catch_up_ms)
        while not self._closing.is_set():
            deadline = t0 + (done + 1) * DT
            while True:  # until the deadline, handle frames the moment they arrive
                self._drain()
                left = deadline - time.perf_counter()
                if left <= 0:
                    break
                if single is not None:
                    try:
                        msg = single.recv(timeout=left)
                    except (can.CanError, OSError, ValueError):
                        msg = None
                        time.sleep(left)
                    if msg is not None:
                        self._on_frame(0, msg)
                else:
                    time.sleep(min(left, 0.0002))
            self._drain()
            now = time.perf_counter()
            owed = max(1, int((now - t0) / DT) - done)
            late_ms = (now - deadline) * 1000.0
            if owed > catch_up:  # a long stall of this process: simulated time waits for it
                slip = owed - catch_up
                t0 += slip * DT
                owed = catch_up
                self.stats.slips += 1
                self.stats.slipped_ms += slip
            with self._lock:
                for _ in range(owed):
                    self._run_tick()
                done += owed
                if late_ms > 1.0:
                    self.stats.late_ticks += owed - 1
                    self.stats.max_late_ms = max(self.stats.max_late_ms, late_ms)

    # ------------------------------------------------------------------ inspection

    def snapshot(self) -> dict:
        """State, faults, tick, buffer level, commanded and true positions (copies)."""
        with self._lock:
            return {
                "state": self.state,
                "faults": self.active_faults,
                "tick": self.tick,
                "buffer_level": len(self._buffer),
                "applied_seq": self._applied_seq,
                "q_cmd": self.q_cmd.copy(),
                "q_out": self.q_out.copy(),
                "q_true": self.q_true.copy(),
                "v_true": self.v_true.copy(),
                "correction_m": self._correction_m(),
                "correction_flags": self._corr.state_flags() if self._corr is not None else p.CorrectionStateFlag.NONE,
            }

    def _correction_m(self) -> np.ndarray:
        """Each arm's applied tool-axis correction (m, into the skin positive)."""
        return np.array([a.z for a in self._corr.arms]) if self._corr is not None else np.zeros(2)

    def history(self) -> dict[str, np.ndarray]:
        """The recorded ticks (oldest first): tick, state, q_cmd, q_out, q_true, buffer_level,
        applied_seq and correction_m (left, right)."""
        with self._lock:
            size = len(self._hist_tick)
            k = self._hist_n
            idx = np.arange(max(0, k - size), k) % size
            return {
                "tick": self._hist_tick[idx].copy(),
                "state": self._hist_state[idx].copy(),
                "q_cmd": self._hist_cmd[idx].copy(),
                "q_out": self._hist_out[idx].copy(),
                "q_true": self._hist_true[idx].copy(),
                "correction_m": self._hist_corr[idx].copy(),
                "buffer_level": self._hist_level[idx].copy(),
                "applied_seq": self._hist_seq[idx].copy(),
            }

    def bus_load(self) -> list[tuple[float, float]]:
        """(nominal, worst-case) load of each bus over the ticks run so far."""
        with self._lock:
            return self.meter.load(self.stats.ticks * DT)

    # ------------------------------------------------------------------ fault injection

    def inject_reset(self) -> None:
        """The bridge restarts (power glitch, its own watchdog): BOOT, RESET flag, new boot id.

        The drives stop on their own, jerk-limited, from wherever they were going.
        """
        with self._lock:
            plan = self._plan_stop(S.BOOT)
            self._boot(initial=False)
            self._stop = plan
            self._event(p.EventCode.BOOTED, 0, p.NO_JOINT, self.boot_id)

    def inject_stuck_axis(self, joint: int, stuck: bool = True) -> None:
        """Joint ``joint`` stops moving (a blocked axis): its following error grows."""
        with self._lock:
            self._stuck[joint] = stuck
            if stuck:
                self.v_true[joint] = 0.0

    def inject_mismatch(self, what: str, joint: int = 1) -> None:
        """The bridge's own settings turn narrower than the host's (a swapped or misconfigured
        bridge), so that what the host sends next breaks them:

        - ``"position"``: ``joint``'s range shrinks to 1 mrad either side of where it is commanded;
        - ``"velocity"``: ``joint``'s step limit to 1 % of its speed limit;
        - ``"buffer"``: the buffer to 10 setpoints;
        - ``"correction"``: the deepest tool-axis map it takes to 0.1 mm.

        :meth:`clear_injected` restores the settings it was built with.
        """
        with self._lock:
            self._keep_as_built()
            if what == "position":
                self.pos_min[joint] = self.q_cmd[joint] - 1e-3
                self.pos_max[joint] = self.q_cmd[joint] + 1e-3
            elif what == "velocity":
                self._step_max[joint] *= 0.01
            elif what == "buffer":
                self.cfg = dataclasses.replace(self.cfg, buffer_capacity=10)
            elif what == "correction":
                if self._corr is None:
                    raise ValueError(f"the {self.cfg.profile} profile carries no tool-axis corrections")
                self._corr.cfg = dataclasses.replace(self._corr.cfg, correction_max_mm=0.1)
            else:
                raise ValueError(f"unknown mismatch {what!r} (position, velocity, buffer, correction)")

    def _keep_as_built(self) -> None:
        if self._as_built is None:
            corr = self._corr.cfg if self._corr is not None else None
            self._as_built = (self.pos_min.copy(), self.pos_max.copy(), self._step_max.copy(), self.cfg, corr)

    def clear_injected(self) -> None:
        """Every injected fault ends: frame rules and bus-off, stuck axes, narrowed settings.
        What the bridge latched stays latched until the host's clear_fault."""
        with self._lock:
            self.faults.clear()
            self._stuck[:] = False
            if self._as_built is not None:
                self.pos_min, self.pos_max, self._step_max, self.cfg, corr = self._as_built
                if self._corr is not None:
                    self._corr.cfg = corr
                self._as_built = None

    # ------------------------------------------------------------------ frames in

    def _on_frame(self, bus: int, msg: can.Message) -> None:
        with self._lock:
            if self.faults.is_bus_off(bus):
                return
            for out in self.faults.apply("rx", bus, msg):
                if out[0] > 0:
                    self._order += 1
                    heapq.heappush(self._delayed, (self.tick + out[0], self._order, "rx", bus, out[1]))
                else:
                    self._handle(bus, out[1])

    def _handle(self, bus: int, msg: can.Message) -> None:
        fid = msg.arbitration_id
        if msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame:
            self.stats.ignored += 1
            return
        if fid in _BRIDGE_IDS or p.FrameId.POSITION <= fid < p.FrameId.POSITION + p.MAX_PAIRS:
            self.stats.ignored += 1  # another bridge's frame seen on a shared bus
            return
        self.stats.frames_rx += 1
        self.meter.add(bus, len(msg.data), msg.is_fd)
        try:
            rec = p.decode(fid, msg.data, fd=self.profile.fd)
        except CodecError as e:
            if e.kind == "unknown" and not (p.FrameId.SETPOINT <= fid < p.FrameId.SETPOINT + p.MAX_PAIRS or fid in self._host_ids):
                self.stats.ignored += 1  # not ours
                return
            if e.kind == "crc":
                self.stats.crc_errors += 1
            self._fault(_CODEC_FAULT.get(e.kind, F.PROTOCOL), value=fid)
            return
        self._last_host_tick = self.tick
        self._host_seen = True
        if isinstance(rec, p.CommandFrame):
            key = (int(rec.code), rec.counter)
            if key in self._recent_cmds and self.tick - self._recent_cmds[key] < 100:
                return  # the same command's copy from another bus
            self._recent_cmds[key] = self.tick
            if len(self._recent_cmds) > 64:
                self._recent_cmds = {k: t for k, t in self._recent_cmds.items() if self.tick - t < 100}
            self._command(rec)
        elif isinstance(rec, (p.FdSetpoint, p.ClassicSetpoint)):
            self._setpoint(bus, rec)
        elif isinstance(rec, (p.Correction, p.ToolAxis)) and self._corr is not None:
            self._correction(rec)

    def _correction(self, rec: p.Correction | p.ToolAxis) -> None:
        corr = self._corr
        assert corr is not None
        if isinstance(rec, p.ToolAxis):
            if self.state is not S.RUNNING:
                self.stats.ignored += 1  # in flight when the stream ended
                return
            fault = corr.on_axis(rec, p.unwrap(rec.seq, 16, self._asm.next_seq))
        else:
            fault = corr.on_correction(rec, self.tick, self.state is S.RUNNING)
        if fault is not None:
            self._fault(*fault)

    def _setpoint(self, bus: int, rec: p.FdSetpoint | p.ClassicSetpoint) -> None:
        if self.state is not S.RUNNING:
            self.stats.ignored += 1  # in flight when the stream ended: harmless
            return
        try:
            done = self._asm.feed(bus, rec)
            while done is not None:
                self._accept(done[0], done[2])
                if self.state is not S.RUNNING:
                    return
                done = self._asm.pop_ready()
        except CodecError as e:
            self._fault(_CODEC_FAULT.get(e.kind, F.PROTOCOL), value=getattr(rec, "seq", 0))

    def _accept(self, seq: int, counts: Sequence[int]) -> None:
        q = np.asarray(counts, float) / p.COUNTS_PER_UNIT
        if self._end_seq is not None and seq > self._end_seq:
            self._fault(F.PROTOCOL, value=seq)
            return
        tol = 1.0 / p.COUNTS_PER_UNIT
        bad = np.flatnonzero((q < self.pos_min - tol) | (q > self.pos_max + tol))
        if bad.size:
            self._fault(F.POSITION_LIMIT, joint=int(bad[0]), value=int(counts[bad[0]]))
            return
        prev = self._last_sp if self._last_sp is not None else self.q_cmd
        step = np.abs(q - prev)
        bad = np.flatnonzero(step > self._step_max)
        if bad.size:
            self._fault(F.VELOCITY_LIMIT, joint=int(bad[0]), value=int(round(step[bad[0]] * p.COUNTS_PER_UNIT)))
            return
        if len(self._buffer) >= self.cfg.buffer_capacity:
            self._fault(F.OVERFLOW, value=seq)
            return
        self._buffer.append((seq, q))
        self._last_sp = q

    # ------------------------------------------------------------------ commands

    def _reject(self, code: p.Command, reason: p.Reject) -> None:
        self._event(p.EventCode.REJECTED, int(code), int(reason))

    def _command(self, rec: p.CommandFrame) -> None:
        """One COMMAND frame, by its code (docs/bridge-protocol.md: what each does in which state)."""
        handler = {
            p.Command.ESTOP: self._on_estop, p.Command.STOP: self._on_stop, p.Command.HOLD: self._on_hold,
            p.Command.ENABLE: self._on_enable, p.Command.DISABLE: self._on_disable,
            p.Command.CLEAR_FAULT: self._on_clear_fault, p.Command.TEACH_ON: self._on_teach_on,
            p.Command.TEACH_OFF: self._on_teach_off, p.Command.STREAM_START: self._on_stream_start,
            p.Command.STREAM_END: self._on_stream_end,
        }.get(rec.code)  # fmt: skip
        if handler is not None:
            handler(rec, self.state)

    def _on_estop(self, rec: p.CommandFrame, st: S) -> None:
        self.stats.estops.append([time.monotonic(), None])
        plan = self._plan_stop(S.ESTOP, scale=self.cfg.sim.estop_decel_scale)
        self._end_stream()
        self.active_faults |= F.ESTOP
        self.state = S.ESTOP
        self._stop = plan if st in _ENABLED else None
        self._event(p.EventCode.FAULT, F.ESTOP.bit_length() - 1, p.NO_JOINT, self.tick)

    def _on_stop(self, rec: p.CommandFrame, st: S) -> None:
        if st in (S.RUNNING, S.TEACH, S.HOLDING) or (st is S.STOPPING and self._stop and self._stop.final is S.HOLDING):
            self._begin_stop(S.STOPPED)

    def _on_hold(self, rec: p.CommandFrame, st: S) -> None:
        if st in (S.RUNNING, S.TEACH):
            self._begin_stop(S.HOLDING)

    def _on_enable(self, rec: p.CommandFrame, st: S) -> None:
        if st in (S.BOOT, S.DISABLED, S.STOPPED):
            if self.active_faults & p.LATCHING_FAULTS:
                self._reject(rec.code, p.Reject.FAULT_ACTIVE)
                return
            self.active_faults &= ~F.UNDERRUN
            self._hold_here()
        elif st in (S.FAULT, S.ESTOP):
            self._reject(rec.code, p.Reject.FAULT_ACTIVE)
        elif st is not S.HOLDING:
            self._reject(rec.code, p.Reject.WRONG_STATE)

    def _on_disable(self, rec: p.CommandFrame, st: S) -> None:
        if st in (S.RUNNING, S.TEACH):
            self._begin_stop(S.DISABLED)
        elif st in (S.HOLDING, S.STOPPED, S.FAULT, S.BOOT):
            self._stop = None
            self.state = S.DISABLED
        elif st is S.ESTOP:
            self._reject(rec.code, p.Reject.FAULT_ACTIVE)
        elif st is S.STOPPING and self._stop is not None:
            self._stop.final = S.DISABLED if self._stop.final in (S.HOLDING, S.STOPPED) else self._stop.final

    def _on_clear_fault(self, rec: p.CommandFrame, st: S) -> None:
        if st is S.STOPPING or (self._corr is not None and self._corr.active):  # a stop or back-off under way
            self._reject(rec.code, p.Reject.WRONG_STATE)
            return
        if self.faults.any_bus_off():
            self._reject(rec.code, p.Reject.FAULT_ACTIVE)  # the cause is still there
            return
        self.active_faults = F.NONE
        if st is S.FAULT:
            self._hold_here()
        elif st is S.ESTOP:
            self._stop = None
            self.state = S.DISABLED

    def _on_teach_on(self, rec: p.CommandFrame, st: S) -> None:
        if st is not S.HOLDING:
            self._reject(rec.code, p.Reject.FAULT_ACTIVE if st in (S.FAULT, S.ESTOP) else p.Reject.WRONG_STATE)
            return
        self._teach_sessions += 1
        sim = self.cfg.sim
        self._teach = HandGuide(
            self.q_true, self.pos_min, self.pos_max, self.vel_max,
            seed=self.seed * 1000 + self._teach_sessions, arms=sim.teach_arms, amplitude_rad=sim.teach_amplitude_rad,
        )
        self._teach_t0 = self.tick
        self.state = S.TEACH

    def _on_teach_off(self, rec: p.CommandFrame, st: S) -> None:
        if st is S.TEACH:
            self._begin_stop(S.HOLDING)

    def _on_stream_start(self, rec: p.CommandFrame, st: S) -> None:
        if st is not S.HOLDING:
            self._reject(rec.code, p.Reject.FAULT_ACTIVE if st in (S.FAULT, S.ESTOP) else p.Reject.WRONG_STATE)
            return
        if not 1 <= rec.arg1 <= self.cfg.buffer_capacity:
            self._reject(rec.code, p.Reject.BAD_ARGUMENT)
            return
        self._asm.reset(rec.arg0)
        if self._corr is not None:
            self._corr.reset_stream()
        self._buffer.clear()
        self._last_sp = None
        self._end_seq = None
        self._priming, self._prefill, self._prime_start = True, rec.arg1, self.tick
        self._applied_seq = rec.arg0 - 1
        self.active_faults &= ~F.UNDERRUN
        self.state = S.RUNNING
        self.stats.streams += 1

    def _on_stream_end(self, rec: p.CommandFrame, st: S) -> None:
        if st is not S.RUNNING:
            return  # late: the stream already ended
        self._end_seq = p.unwrap(rec.arg0, 16, self._asm.next_seq)
        if self._end_seq < self._applied_seq:
            self._fault(F.PROTOCOL, value=rec.arg0)

    def _hold_here(self) -> None:
        self._stop = None
        self.q_cmd = self.q_true.copy()
        self.v_cmd[:] = 0.0
        self.a_cmd[:] = 0.0
        self.state = S.HOLDING

    def _end_stream(self) -> None:
        self._buffer.clear()
        self._priming = False
        self._end_seq = None
        self._teach = None

    def _plan_stop(self, final: p.BridgeState, scale: float = 1.0) -> _StopPlan:
        v = self.v_cmd.copy()
        a = self.a_cmd.copy()
        q = self.q_cmd.copy()
        if self._stuck.any():  # a blocked axis is held where it stands, not where it was told
            q[self._stuck] = self.q_true[self._stuck]
            v[self._stuck] = 0.0
            a[self._stuck] = 0.0
        return _StopPlan(q, v, a, self.acc_max * scale, self.jerk_max * scale * scale, self.vel_max, final)

    def _begin_stop(self, final: p.BridgeState, scale: float = 1.0) -> None:
        self._stop = self._plan_stop(final, scale)
        if self._stuck.any():
            self.q_cmd[self._stuck] = self.q_true[self._stuck]
        self._end_stream()
        self.state = S.STOPPING

    def _fault(self, flag: p.BridgeFault, joint: int = p.NO_JOINT, value: int = 0) -> None:
        new = flag & ~self.active_faults
        self.active_faults |= flag
        if new:
            self._event(p.EventCode.FAULT, flag.bit_length() - 1, joint, value)
        if self.state is S.ESTOP:
            return
        if self.state in (S.RUNNING, S.TEACH, S.HOLDING, S.STOPPED):
            self._begin_stop(S.FAULT)
        elif self.state is S.STOPPING and self._stop is not None:
            self._stop.final = S.FAULT
        elif self.state in (S.BOOT, S.DISABLED):
            self.state = S.FAULT

    # ------------------------------------------------------------------ the tick

    def _run_tick(self) -> None:
        self.tick += 1
        self.stats.ticks += 1
        while self._delayed and self._delayed[0][0] <= self.tick:
            _, _, direction, bus, msg = heapq.heappop(self._delayed)
            if direction == "rx":
                self._handle(bus, msg)
            else:
                self._transmit(bus, msg)
        if self.faults.any_bus_off() and not self.active_faults & F.BUS_OFF:
            self._fault(F.BUS_OFF, value=self.faults.first_bus_off())
        if self.state in _ENABLED and self.tick - self._last_host_tick > self.cfg.watchdog_ms:
            self._fault(F.WATCHDOG, value=self.tick - self._last_host_tick)

        q_prev, v_prev = self.q_cmd.copy(), self.v_cmd.copy()
        q_out_prev = q_prev + self._dq  # before a stop's end folds the correction into the path
        if self._stop is not None:
            self._advance_stop()
        elif self.state is S.RUNNING:
            self._consume(q_prev, v_prev)
        elif self.state is S.TEACH and self._teach is not None:
            self.q_cmd = self._teach.at((self.tick - self._teach_t0) * DT)
        self.v_cmd = (self.q_cmd - q_prev) / DT
        self.a_cmd = (self.v_cmd - v_prev) / DT
        self._servo_tick(q_out_prev)
        self._send_feedback()
        if self.stats.estops and self.stats.estops[-1][1] is None and self.state is S.ESTOP:
            self.stats.estops[-1][1] = time.monotonic()
        self._record()

    def _servo_tick(self, q_out_prev: np.ndarray) -> None:
        """The axes follow the command: the path plus the tool-axis correction (section 13)."""
        if self._corr is not None:
            self._dq = self._corr.step(self.tick, self.state is S.RUNNING and not self._priming)
        if self._stuck.any() and self.state is not S.RUNNING:
            # stopped: a blocked axis is held where it stands, its share of the tool's back-off
            # included, so that it does not catch up with a motion it never made once freed
            self.q_cmd[self._stuck] = self.q_true[self._stuck] - self._dq[self._stuck]
        q_out = self.q_cmd + self._dq
        if self._corr is not None and self._corr.active:
            self._check_corrected(q_out, q_out_prev)
            q_out = np.clip(q_out, self.pos_min, self.pos_max)
        self.q_out = q_out
        v_out = (q_out - q_out_prev) / DT
        if self.state is S.TEACH:
            self.q_true, self.v_true = self.q_cmd.copy(), self.v_cmd.copy()  # compliant: the hand moves it
        elif self.state in _ENABLED or self.state in (S.FAULT, S.ESTOP) or self._stop is not None:
            xv = self._A @ np.vstack((self.q_true, self.v_true)) + self._B @ np.vstack((q_out, v_out))
            if self._stuck.any():
                xv[0, self._stuck], xv[1, self._stuck] = self.q_true[self._stuck], 0.0
            self.q_true, self.v_true = xv[0], xv[1]
        else:
            self.v_true[:] = 0.0  # brakes on

        if self.state not in (S.TEACH, S.BOOT, S.DISABLED):
            err = np.abs(q_out - self.q_true)
            over = err > self._follow_max
            if over.any() and not self.active_faults & F.FOLLOWING_ERROR:
                bad = np.flatnonzero(over)
                self._fault(F.FOLLOWING_ERROR, joint=int(bad[0]), value=int(round(err[bad[0]] * p.COUNTS_PER_UNIT)))

    def _check_corrected(self, q_out: np.ndarray, q_out_prev: np.ndarray) -> None:
        """The corrected command within the position and velocity limits, like a setpoint on arrival."""
        tol = 1.0 / p.COUNTS_PER_UNIT
        bad = np.flatnonzero((q_out < self.pos_min - tol) | (q_out > self.pos_max + tol))
        if bad.size:
            self._fault(F.POSITION_LIMIT, joint=int(bad[0]), value=int(round(q_out[bad[0]] * p.COUNTS_PER_UNIT)))
            return
        step = np.abs(q_out - q_out_prev)
        bad = np.flatnonzero(step > self._step_max)
        if bad.size:
            self._fault(F.VELOCITY_LIMIT, joint=int(bad[0]), value=int(round(step[bad[0]] * p.COUNTS_PER_UNIT)))

    def _send_feedback(self) -> None:
        noise = self._rng.normal(0.0, self.cfg.sim.encoder_noise_counts, self.n) if self.cfg.sim.encoder_noise_counts else 0.0
        measured = np.round(self.q_true / self._enc_res + noise) * self._enc_res
        counts = np.rint(measured * p.COUNTS_PER_UNIT).astype(np.int64).tolist()
        info = self.info
        if self._priming:
            info |= p.Info.PRIMING
        if self._end_seq is not None:
            info |= p.Info.END_RECEIVED
        for bus, fid, data in self.profile.feedback_frames(
            self.tick, max(self._applied_seq, 0), self.state, info, len(self._buffer), self.active_faults, counts
        ):
            self._send(bus, fid, data)
        if self.tick % 10 == 0:
            for bus in range(len(self.buses)):
                fid, data = p.encode_bridge_heartbeat(self.tick, self.boot_id, self.profile.code, bus)
                self._send(bus, fid, data)
        if self._corr is not None and self.tick % 10 == 5:  # between the heartbeats
            c = self._corr
            for bus, fid, data in self.profile.correction_frame(
                p.encode_correction_state(self.tick, c.state_flags(), max(c.counter, 0), c.z_counts())
            ):
                self._send(bus, fid, data)

    def _consume(self, q_prev: np.ndarray, v_prev: np.ndarray) -> None:
        if self._priming:
            ready = len(self._buffer) >= self._prefill or (
                self._end_seq is not None and self._buffer and self._buffer[-1][0] == self._end_seq
            )
            if not ready:
                if self.tick - self._prime_start > self.cfg.watchdog_ms:
                    self._fault(F.PROTOCOL, value=len(self._buffer))  # the stream never filled
                return
            self._priming = False
        if not self._buffer:
            self.stats.underruns += 1
            self.active_faults |= F.UNDERRUN
            self._event(p.EventCode.UNDERRUN, 0, p.NO_JOINT, self._applied_seq + 1)
            self._begin_stop(S.HOLDING)
            self._advance_stop()
            return
        seq, q = self._buffer.popleft()
        self.q_cmd = q
        self._applied_seq = seq
        if self._corr is not None:
            self._corr.on_consume(seq)
        self.stats.consumed += 1
        level = len(self._buffer)
        if self.stats.min_buffer < 0 or level < self.stats.min_buffer:
            if self._end_seq is None:  # the tail of a stream drains by design
                self.stats.min_buffer = level
        if self._end_seq is not None and seq >= self._end_seq:
            self._event(p.EventCode.STREAM_DONE, 0, p.NO_JOINT, seq)
            self._end_stream()
            v = (q - q_prev) / DT
            if np.all(np.abs(v) < 1e-3) and not (self._corr is not None and self._corr.active):
                self.state = S.HOLDING
            else:  # the program ended moving: stop smoothly from where it is
                self.v_cmd, self.a_cmd = v, (v - v_prev) / DT
                self._begin_stop(S.HOLDING)

    def _advance_stop(self) -> None:
        if self._stop is not None:
            q, finished = self._stop.sample(DT)
            self.q_cmd = np.clip(q, self.pos_min, self.pos_max)
            if finished:
                self._stop_finished()

    def _stop_finished(self) -> None:
        """The stop's path motion has ended; the stop ends once the tool-axis back-off has too,
        and the correction becomes part of the hold position."""
        if self._corr is not None and self._corr.active:
            if not self._corr.released:
                return  # still backing off along the tool axis: the stop goes on
            self.q_cmd = np.clip(self.q_cmd + self._dq, self.pos_min, self.pos_max)
            self._dq = np.zeros(self.n)
            self._corr.fold()
        if self.state is S.STOPPING and self._stop is not None:
            self.state = self._stop.final
        self._stop = None

    def _record(self) -> None:
        k = self._hist_n % len(self._hist_tick)
        self._hist_tick[k] = self.tick
        self._hist_state[k] = int(self.state)
        self._hist_cmd[k] = self.q_cmd
        self._hist_out[k] = self.q_out
        self._hist_true[k] = self.q_true
        self._hist_corr[k] = self._correction_m()
        self._hist_level[k] = len(self._buffer)
        self._hist_seq[k] = self._applied_seq
        self._hist_n += 1

    # ------------------------------------------------------------------ frames out

    def _event(self, code: p.EventCode, arg: int = 0, joint: int = p.NO_JOINT, value: int = 0) -> None:
        fid, data = p.encode_event(code, arg, joint, value)
        for bus in range(len(self.buses)):
            self._send(bus, fid, data)

    def _send(self, bus: int, fid: int, data: bytes) -> None:
        msg = self.profile.message(fid, data)
        for delay, out in self.faults.apply("tx", bus, msg):
            if delay > 0:
                self._order += 1
                heapq.heappush(self._delayed, (self.tick + delay, self._order, "tx", bus, out))
            else:
                self._transmit(bus, out)

    def _transmit(self, bus: int, msg: can.Message) -> None:
        if self.faults.is_bus_off(bus):
            return
        try:
            self.buses[bus].send(msg)
        except (can.CanError, OSError, ValueError):
            return  # nobody listening (the host went away): the watchdog will act
        self.stats.frames_tx += 1
        self.meter.add(bus, len(msg.data), msg.is_fd)


def run_until(sim: SimBridge, predicate, timeout_s: float) -> bool:  # type: ignore[no-untyped-def]
    """Wait (polling) until ``predicate(sim.snapshot())`` holds; for tests and tools."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate(sim.snapshot()):
            return True
        time.sleep(0.002)
    return False


__all__ = ["HandGuide", "SimBridge", "SimStats", "run_until"]
