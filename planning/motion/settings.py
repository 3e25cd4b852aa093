"""The motion planner's settings and the context every planning step shares.

:class:`MotionConfig` is ``[motion]`` of config/default.toml (every field is documented
there); :class:`OfflineLimits` are the joint limits the offline planner keeps (a fraction of
the robot's, the rest is the online executor's margin to pause); :class:`MotionContext`
carries the robot, the settings, those limits, the IK settings and the stage clock from one
planning step to the next, so that no step takes them one by one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any, Literal

import config
from config import bounded
from planning.motion.force_control import force_control_config
from planning.motion.ik import IKSettings
from planning.motion.robot import RobotModel
from planning.motion.stage_clock import StageClock
from planning.motion.tool_path import ToolPathSettings

_TP = ToolPathSettings  # the tool path's defaults, written once (there)
# the hard bound of every speed on the skin: [safety] max_contact_speed_m_s's
_SKIN_SPEED_MM_S = 250.0
_SKIN_SPEED_WHY = "[safety] max_contact_speed_m_s's hard bound, 3 x the most pleasant measured stroking speed"

# a tool in the air may dip this far below the height the clearance rule asks of it (IK
# residuals, the cubic between knots, sampling every few ms)
AIR_SLACK_M = 0.002

# the sampled joint values may reach this fraction of the offline limits: the continuous
# motion between two 1 ms samples can peak a little higher than the samples
SAMPLE_MARGIN = 0.98


@dataclasses.dataclass(kw_only=True)
class MotionConfig:
    """[motion] in config/default.toml; every field is documented there."""

    stroke_speed_mm_s: float = bounded(50.0, gt=0.0, le=_SKIN_SPEED_MM_S, unit="mm/s", bound=_SKIN_SPEED_WHY)
    stroke_acc_mm_s2: float = bounded(250.0, gt=0.0, le=10000.0, unit="mm/s^2")
    stroke_jerk_mm_s3: float = bounded(2500.0, gt=0.0, le=1e6, unit="mm/s^3")
    press_depth_mm: float = bounded(_TP.press_depth_mm, ge=-50.0, le=50.0, unit="mm",
                                    bound="within [safety] max_press_depth_mm's hard bound, 60 mm")
    approach_offset_mm: float = bounded(_TP.approach_offset_mm, gt=0.0, le=300.0, unit="mm")
    normal_smoothing_mm: float = bounded(_TP.normal_smoothing_mm, gt=0.0, le=200.0, unit="mm")
    heading_smoothing_mm: float = bounded(_TP.heading_smoothing_mm, ge=0.0, le=200.0, unit="mm")
    max_tilt_rate_deg_per_mm: float = bounded(_TP.max_tilt_rate_deg_per_mm, gt=0.0, le=10.0, unit="deg/mm")
    max_normal_deviation_deg: float = bounded(_TP.max_normal_deviation_deg, gt=0.0, le=90.0, unit="deg")
    path_tolerance_mm: float = bounded(_TP.path_tolerance_mm, ge=0.0, le=10.0, unit="mm")
    depth_tolerance_mm: float = bounded(_TP.depth_tolerance_mm, ge=0.0, le=10.0, unit="mm")
    descend_speed_mm_s: float = bounded(40.0, gt=0.0, le=_SKIN_SPEED_MM_S, unit="mm/s", bound=_SKIN_SPEED_WHY)
    air_speed_mm_s: float = bounded(150.0, gt=0.0, le=790.0, unit="mm/s",
                                    bound="[safety] max_tool_speed_m_s's hard bound, 0.79 m/s")
    air_acc_mm_s2: float = bounded(600.0, gt=0.0, le=20000.0, unit="mm/s^2")
    air_jerk_mm_s3: float = bounded(6000.0, gt=0.0, le=1e6, unit="mm/s^3")
    rotation_radius_mm: float = bounded(_TP.rotation_radius_m * 1e3, gt=0.0, le=1000.0, unit="mm")
    p2p_velocity_fraction: float = bounded(0.5, gt=0.0, le=1.0)
    p2p_tool_speed_mm_s: float = bounded(600.0, gt=0.0, le=790.0, unit="mm/s",
                                         bound="[safety] max_tool_speed_m_s's hard bound, 0.79 m/s")
    acceleration_fraction: float = bounded(0.5, gt=0.0, lt=1.0, bound="the online executor needs the rest to pause")
    jerk_fraction: float = bounded(0.5, gt=0.0, lt=1.0, bound="the online executor needs the rest to pause")
    knot_spacing_mm: float = bounded(10.0, gt=0.0, le=200.0, unit="mm")
    ik_position_tolerance_mm: float = bounded(0.01, gt=0.0, le=0.1, unit="mm", bound="the tool follows its stroke within 0.5 mm")
    ik_rotation_tolerance_deg: float = bounded(0.005, gt=0.0, le=0.1, unit="deg", bound="the tool follows its stroke within 1 deg")
    max_knot_step_deg: float = bounded(30.0, gt=0.0, le=90.0, unit="deg")
    max_tracking_error_mm: float = bounded(0.1, gt=0.0, le=0.5, unit="mm", bound="the tool follows its stroke within 0.5 mm")
    max_normal_error_deg: float = bounded(0.2, gt=0.0, le=1.0, unit="deg", bound="the tool follows its stroke within 1 deg")
    lift_mode: Literal["auto", "fixed"] = "auto"
    lift_above_skin_m: float = bounded(0.66, gt=0.0, le=2.0, unit="m")
    lift_m: float = bounded(0.45, ge=-2.0, le=2.0, unit="m")
    min_clearance_mm: float = bounded(25.0, ge=0.0, le=300.0, unit="mm")
    mirror_tolerance_mm: float = bounded(15.0, ge=0.0, le=200.0, unit="mm")
    pause_rate_fraction: float = bounded(1.0, gt=0.0, le=1.0)

    def validate(self) -> None:
        if not -self.approach_offset_mm < self.press_depth_mm < self.approach_offset_mm:
            raise ValueError("press_depth_mm must lie within -approach_offset_mm .. approach_offset_mm "
                             "(negative: the stroke hovers above the skin, a force loop presses)")
        if self.min_clearance_mm >= self.approach_offset_mm:
            raise ValueError("min_clearance_mm must be smaller than approach_offset_mm")

    def tool_path_settings(self) -> ToolPathSettings:
        return ToolPathSettings(
            press_depth_mm=self.press_depth_mm, approach_offset_mm=self.approach_offset_mm,
            normal_smoothing_mm=self.normal_smoothing_mm, heading_smoothing_mm=self.heading_smoothing_mm,
            max_tilt_rate_deg_per_mm=self.max_tilt_rate_deg_per_mm, max_normal_deviation_deg=self.max_normal_deviation_deg,
            path_tolerance_mm=self.path_tolerance_mm,
            depth_tolerance_mm=self.depth_tolerance_mm, rotation_radius_m=self.rotation_radius_mm * 1e-3,
        )

    def ik_settings(self, robot: RobotModel) -> IKSettings:
        return IKSettings(
            pos_tol_m=self.ik_position_tolerance_mm * 1e-3, rot_tol_rad=math.radians(self.ik_rotation_tolerance_deg),
            min_singular_value=robot.config.min_singular_value, max_knot_step_rad=math.radians(self.max_knot_step_deg),
        )


def motion_config(cfg: Mapping[str, Any]) -> MotionConfig:
    """[motion] of the merged config dict. With force control on (``[force_control] enabled``)
    the strokes hover ``contact_error_mm`` above the scanned skin (``press_depth_mm`` negative):
    the force loop presses from there, through a skin up to that far off in either direction."""
    mcfg = config.build(MotionConfig, cfg.get("motion", {}), "motion")
    fc = force_control_config(cfg)
    if fc.enabled:
        mcfg = dataclasses.replace(mcfg, press_depth_mm=-fc.contact_error_mm)
        mcfg.validate()
    return mcfg


class OfflineLimits:
    """The offline limits: full velocity on paths, a fraction for point-to-point; a fraction
    of acceleration and jerk everywhere (the online executor's margin)."""

    def __init__(self, robot: RobotModel, cfg: MotionConfig):
        self.vel = robot.vel_max.copy()
        self.p2p_vel = robot.vel_max * cfg.p2p_velocity_fraction
        self.acc = robot.acc_max * cfg.acceleration_fraction
        self.jerk = robot.jerk_max * cfg.jerk_fraction


@dataclasses.dataclass(eq=False)
class MotionContext:
    """What every planning step of one program shares: the robot, the settings and what is
    derived from them once (offline limits, IK and tool path settings, the tracking
    tolerance of joint splines), and the clock of where the planning time goes."""

    robot: RobotModel
    cfg: MotionConfig
    clock: StageClock = dataclasses.field(default_factory=StageClock)

    def __post_init__(self) -> None:
        self.lim = OfflineLimits(self.robot, self.cfg)
        self.ik = self.cfg.ik_settings(self.robot)
        self.tps = self.cfg.tool_path_settings()
        # a joint spline follows its path within these (m, rad), else knots are added
        self.track_tol = (self.cfg.max_tracking_error_mm * 1e-3, math.radians(self.cfg.max_normal_error_deg))

    # the speeds of the three kinds of path, as (v, a, j) in metres
    @property
    def stroke_speed(self) -> tuple[float, float, float]:
        c = self.cfg
        return c.stroke_speed_mm_s * 1e-3, c.stroke_acc_mm_s2 * 1e-3, c.stroke_jerk_mm_s3 * 1e-3

    @property
    def descend_speed(self) -> tuple[float, float, float]:
        c = self.cfg
        return c.descend_speed_mm_s * 1e-3, c.stroke_acc_mm_s2 * 1e-3, c.stroke_jerk_mm_s3 * 1e-3

    @property
    def air_speed(self) -> tuple[float, float, float]:
        c = self.cfg
        return c.air_speed_mm_s * 1e-3, c.air_acc_mm_s2 * 1e-3, c.air_jerk_mm_s3 * 1e-3
