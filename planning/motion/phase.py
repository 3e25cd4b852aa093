"""One stretch of a program on the 1 ms grid, and the joint-space point-to-point move.

A program is a sequence of :class:`Phase` values (approach, descent, stroke, lift-off,
transfer, retreat, replay), each sampled at 1 kHz with both ends included; consecutive
phases share their joining sample. planning.motion.builder assembles and checks them.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np

from planning import PlanningError
from planning.motion.robot import ARMS
from planning.motion.settings import MotionContext
from planning.motion.timing import point_to_point
from planning.motion.tool_path import PosePath
from planning.motion.trajectory import PHASE_CODE


@dataclasses.dataclass
class Phase:
    """One stretch of the program on the 1 ms grid (both ends included)."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    phase: int
    stroke: int = -1
    arm: np.ndarray | None = None  # int8 per sample (contact), default all -1
    where: str = ""
    # for the path check: arm -> (reference path, s per sample)
    refs: dict[str, tuple[PosePath, np.ndarray]] = dataclasses.field(default_factory=dict)
    in_air: tuple[str, ...] = ()  # arms that must keep clear of the body during this phase
    clearance_checked: bool = False  # already checked at the final check's stride (ProgramBuilder.move)
    arm_strokes: dict[str, int] = dataclasses.field(default_factory=dict)  # which stroke each arm is on

    @property
    def end(self) -> np.ndarray:
        return self.q[-1]

    @classmethod
    def rest(cls, q: np.ndarray, phase: str, where: str) -> Phase:
        """A phase of one sample: standing at q (the start of a program)."""
        z = np.zeros((1, len(q)))
        return cls(np.asarray(q, float)[None].copy(), z, z.copy(), PHASE_CODE[phase], where=where)


def p2p_phase(ctx: MotionContext, q_from: np.ndarray, q_to: np.ndarray, phase: str, where: str, stroke: int = -1) -> Phase:
    """The 13-DOF, time-synchronised, rest-to-rest Ruckig move from q_from to q_to (every arm
    counts as in the air); refuses a target outside the joint limits."""
    robot, lim = ctx.robot, ctx.lim
    bad = np.flatnonzero((q_to < robot.pos_min) | (q_to > robot.pos_max))
    if len(bad):
        raise PlanningError(f"{where}: target puts joint {robot.joint_names[bad[0]]} outside its limits")
    with ctx.clock("point-to-point"):
        s = point_to_point(q_from, q_to, lim.p2p_vel, lim.acc, lim.jerk, where)
        cap = ctx.cfg.p2p_tool_speed_mm_s * 1e-3
        for _ in range(3):  # time scaling by k scales every tool speed by k; a second pass mops up rounding
            peak = tool_speed_peak(ctx.robot, s.p, stride=5)
            if peak <= cap:
                break
            k = 0.98 * cap / peak  # 2 % for the program's assembly of its phases
            s = point_to_point(q_from, q_to, lim.p2p_vel * k, lim.acc * k**2, lim.jerk * k**3, where)
    return Phase(s.p, s.v, s.a, PHASE_CODE[phase], stroke=stroke, where=where, in_air=ARMS)


def tool_speed_peak(robot: Any, q: np.ndarray, dt: float = 1e-3, stride: int = 1) -> float:
    """The fastest either tool moves along joint samples ``q`` [N, 13] taken ``dt`` apart, m/s,
    measured over every ``stride``-th sample (a smooth move's chord speed over a few ms is its
    speed within a fraction of a per cent)."""
    q = np.concatenate([q[::stride], q[-1:]]) if stride > 1 else q
    dt = dt * stride
    if len(q) < 2:
        return 0.0
    peak = 0.0
    for poses in robot.fk_batch(q):
        step = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
        peak = max(peak, float(step.max()) / dt)
    return peak
