"""Stroke programs: limits by finite differences of the 1 kHz samples, the tool on the stroke
and along its normal, continuity, arm assignment, every refusal, taught-path replays, and the
`massage trajectory` command. Bodies are seeded random parametric backs (no camera needed)."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import config
from planning import PlanningError
from planning.plan import BodyFrame, Plan, SkinStroke
from planning.motion.program import assign_arms, plan_motion
from planning.motion.replay import plan_joint_path, plan_tcp_path
from planning.motion.retreat import plan_retreat
from planning.motion.robot import ARM_COLUMNS, load_robot
from planning.motion.settings import motion_config
from planning.motion.trajectory import DT_S, PHASE_CODE, Trajectory

REPO = Path(__file__).resolve().parent.parent


# ---------------------------------------------------------------- synthetic bodies


@dataclasses.dataclass(frozen=True)
class Back:
    """A prone back in its body frame (x right, y to the head, z out of the back), origin at
    the waist on the spine: buttocks toward -y, shoulder blades toward +y, rounded across."""

    hips: float = 0.07
    shoulders: float = 0.035
    round_: float = 2.5
    groove: float = 0.004

    def z(self, x, y):
        return (self.hips * np.exp(-(((y + 0.18) / 0.11) ** 2)) + self.shoulders * np.exp(-(((y - 0.3) / 0.13) ** 2))
                - self.round_ * x**2 - self.groove * np.exp(-((x / 0.02) ** 2)))

    def normal(self, x, y, h=1e-5):
        dzdx = (self.z(x + h, y) - self.z(x - h, y)) / (2 * h)
        dzdy = (self.z(x, y + h) - self.z(x, y - h)) / (2 * h)
        n = np.stack([-dzdx, -dzdy, np.ones_like(dzdx)], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def body_frame(offset_x=0.0, offset_y=0.0, yaw_deg=0.0, height=1.0) -> BodyFrame:
    """Camera 1 m (``height``) above the waist looking down, image y toward the feet."""
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    # camera axes in body coordinates: x_cam = body x, y_cam = -body y, z_cam = -body z (then yawed)
    r_cb = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    origin_cam = np.array([offset_x, 0.12 + offset_y, height])
    rot = r_cb.T  # rows: body axes in camera coordinates
    return BodyFrame(rotation=rot, translation=-rot @ origin_cam)


def stroke_on(back: Back, bf: BodyFrame, name: str, kind: str, xy: np.ndarray, design: dict, noise=None) -> SkinStroke:
    x, y = xy[:, 0], xy[:, 1]
    p_body = np.stack([x, y, back.z(x, y)], axis=1)
    n_body = back.normal(x, y)
    if noise is not None:
        rng, depth_mm, tilt_deg = noise
        p_body = p_body + n_body * rng.normal(0, depth_mm * 1e-3, len(x))[:, None]
        n_body = n_body + rng.normal(0, math.radians(tilt_deg), n_body.shape)
        n_body /= np.linalg.norm(n_body, axis=1, keepdims=True)
    return SkinStroke(name=name, kind=kind, design=design, points=bf.to_camera(p_body), normals=bf.dirs_to_camera(n_body))


def paper_strokes(spacing=0.005, y0=-0.1, y1=0.32, radius=0.03):
    """The paper's strokes in the body x-y plane, as in config [strokes]."""
    ys = np.arange(y0, y1 + 1e-9, spacing)
    out = [("spine_right", "vertical", np.stack([np.full_like(ys, 0.05), ys], 1), {"x_m": 0.05}),
           ("spine_left", "vertical", np.stack([np.full_like(ys, -0.05), ys], 1), {"x_m": -0.05})]
    xs = np.arange(-0.12, 0.12 + 1e-9, spacing)
    out.append(("upper_back", "horizontal", np.stack([xs, np.full_like(xs, 0.24)], 1), {"y_m": 0.24}))
    xs = np.arange(-0.1, 0.1 + 1e-9, spacing)
    out.append(("lower_back", "horizontal", np.stack([xs, np.full_like(xs, 0.02)], 1), {"y_m": 0.02}))
    k = int(round(2 * math.pi * radius / spacing))
    a = np.linspace(0, 2 * math.pi, k + 1)
    out.append(("circle_right", "circle", np.stack([0.07 + radius * np.cos(a), 0.17 + radius * np.sin(a)], 1), {}))
    out.append(("circle_left", "circle", np.stack([-0.07 - radius * np.cos(a), 0.17 + radius * np.sin(a)], 1), {}))
    return out


def synthetic_plan(seed: int | None = None, *, strokes=None, noise=False) -> Plan:
    """The paper's strokes on a seeded random back, seen from a seeded random camera pose."""
    if seed is None:
        back, bf, rng = Back(), body_frame(), np.random.default_rng(0)
    else:
        rng = np.random.default_rng(seed)
        back = Back(hips=rng.uniform(0.04, 0.09), shoulders=rng.uniform(0.02, 0.05), round_=rng.uniform(1.5, 3.5),
                    groove=rng.uniform(0.0, 0.006))
        bf = body_frame(rng.uniform(-0.03, 0.03), rng.uniform(-0.04, 0.04), rng.uniform(-6, 6), rng.uniform(0.95, 1.08))
    made = [stroke_on(back, bf, n, k, xy, d, (rng, 0.3, 1.5) if noise else None)
            for n, k, xy, d in (strokes if strokes is not None else paper_strokes())]
    return Plan(frame=f"synthetic-{seed}", confidence=1.0, body_frame=bf, strokes=made)


@pytest.fixture(scope="module")
def robot():
    return load_robot(config.load())


@pytest.fixture(scope="module")
def mcfg():
    return motion_config(config.load())


@pytest.fixture(scope="module")
def programs(robot, mcfg):
    """A few planned programs shared by the property tests: the default back, random backs
    (one with camera-like noise), and one in by_side mode."""
    out = {"default": (synthetic_plan(), plan_motion(synthetic_plan(), robot, mcfg))}
    for seed in (11, 23):
        plan = synthetic_plan(seed)
        out[f"seed{seed}"] = (plan, plan_motion(plan, robot, mcfg))
    plan = synthetic_plan(5, noise=True)
    out["noisy"] = (plan, plan_motion(plan, robot, mcfg))
    return out


# ---------------------------------------------------------------- checks shared by the tests


def fd_ratios(q: np.ndarray, robot) -> tuple[float, float, float]:
    """The largest |velocity|, |acceleration| and |jerk| by finite differences of 1 kHz
    samples, as fractions of the robot's limits."""
    v = np.abs(np.diff(q, axis=0)) / DT_S
    a = np.abs(np.diff(q, 2, axis=0)) / DT_S**2
    j = np.abs(np.diff(q, 3, axis=0)) / DT_S**3
    return (float(np.max(v / robot.vel_max)), float(np.max(a / robot.acc_max)), float(np.max(j / robot.jerk_max)))


def polyline_distance(points: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Distance of each point to a polyline."""
    a, b = poly[:-1], poly[1:]
    ab = b - a
    t = np.clip(np.einsum("nkd,kd->nk", points[:, None] - a[None], ab) / np.maximum(np.sum(ab * ab, 1), 1e-18), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.min(np.linalg.norm(points[:, None] - closest, axis=2), axis=1)


def stroke_samples(traj: Trajectory, plan: Plan, robot, i: int):
    """(tcp poses [M, 4, 4], the stroke's base-frame points and normals) of the arm on stroke i
    while it follows it."""
    c = robot.camera_to_base
    pts = plan.strokes[i].points @ c[:3, :3].T + c[:3, 3]
    nrm = plan.strokes[i].normals @ c[:3, :3].T
    on = traj.phase_of_sample == PHASE_CODE["stroke"]
    for k, tcp in enumerate((traj.tcp_left, traj.tcp_right)):
        m = on & (traj.stroke_of_arm[:, k] == i)
        if m.any():
            return tcp[m], pts, nrm
    raise AssertionError(f"stroke {i} never followed")


# ---------------------------------------------------------------- properties


@pytest.mark.parametrize("name", ["default", "seed11", "seed23", "noisy"])
def test_limits_hold_by_finite_differences(programs, robot, name):
    plan, traj = programs[name]
    assert traj.check_limits() == []
    assert np.all(traj.q >= robot.pos_min) and np.all(traj.q <= robot.pos_max)
    v, a, j = fd_ratios(traj.q, robot)
    assert v <= 1.0 and a <= 1.0 and j <= 1.0, (v, a, j)
    # the stored derivatives agree with the samples
    np.testing.assert_allclose(np.diff(traj.q, axis=0) / DT_S, 0.5 * (traj.qd[1:] + traj.qd[:-1]), atol=2e-3)
    # the online executor's margin is there: offline uses only a fraction of acc and jerk
    assert np.max(np.abs(traj.qdd) / robot.acc_max) <= 0.5 + 1e-9


@pytest.mark.parametrize("name", ["default", "seed11", "seed23", "noisy"])
def test_tool_follows_each_stroke_within_half_a_millimetre_and_one_degree(programs, robot, mcfg, name):
    from planning.motion.tool_path import stroke_geometry

    plan, traj = programs[name]
    depth = mcfg.press_depth_mm * 1e-3
    for i, st in enumerate(plan.strokes):
        tcp, pts, nrm = stroke_samples(traj, plan, robot, i)
        tcp = tcp[::10]
        # against the measured stroke: the contact point (the TCP backed out of the skin)
        contact = tcp[:, :3, 3] - depth * tcp[:, :3, 2]
        gap = polyline_distance(contact, pts)
        if name == "noisy":  # measured depth noise: smoothed along the normal, within the depth tolerance
            assert gap.max() <= mcfg.depth_tolerance_mm * 1e-3 + 0.5e-3, (st.name, gap.max())
        else:
            assert gap.max() <= 0.5e-3, (st.name, gap.max())
        # against the planned tool path: the pressed TCP within 0.5 mm, the tool axis within 1 deg
        # of the (smoothed, tilt-rate bounded) skin normal it presses along
        ref = stroke_geometry(pts, nrm, mcfg.tool_path_settings(), st.name).contact
        assert polyline_distance(tcp[:, :3, 3], ref.positions).max() <= 0.5e-3
        # match samples to the reference by the distance travelled (a circle passes its start twice)
        travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tcp[:, :3, 3], axis=0), axis=1))])
        ref_n = -ref.position_and_zaxis_at(travelled * ref.length / travelled[-1])[1]  # tool z = -normal
        worst = math.degrees(math.acos(min(1.0, float(np.min(np.sum(-tcp[:, :3, 2] * ref_n, axis=1))))))
        assert worst <= 1.0, (st.name, worst)


def test_smoothed_normals_stay_close_to_a_smooth_skin(programs, robot, mcfg):
    plan, traj = programs["default"]
    for i in (0, 1, 4, 5):  # away from the spine's groove, which the tool smooths over by design
        tcp, pts, nrm = stroke_samples(traj, plan, robot, i)
        tcp = tcp[::10]
        contact = tcp[:, :3, 3] - mcfg.press_depth_mm * 1e-3 * tcp[:, :3, 2]
        k = np.argmin(np.linalg.norm(contact[:, None] - pts[None], axis=2), axis=1)
        worst = math.degrees(math.acos(min(1.0, float(np.min(np.sum(-tcp[:, :3, 2] * nrm[k], axis=1))))))
        assert worst <= 3.0, (plan.strokes[i].name, worst)


def tool_tilt_rates_deg_per_mm(traj: Trajectory, plan: Plan, robot, window_m=0.01) -> dict[str, float]:
    """Per stroke: the largest turn of the tool axis over ``window_m`` of travel, per mm."""
    out = {}
    for i, st in enumerate(plan.strokes):
        tcp, _, _ = stroke_samples(traj, plan, robot, i)
        travelled = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(tcp[:, :3, 3], axis=0), axis=1))])
        z = tcp[np.searchsorted(travelled, np.arange(0.0, travelled[-1], window_m)), :3, 2]
        turn = np.degrees(np.arccos(np.clip(np.sum(z[1:] * z[:-1], axis=1), -1.0, 1.0)))
        out[st.name] = float(turn.max()) / (window_m * 1e3)
    return out


def test_the_tools_tilt_rate_is_bounded_on_a_noisy_skin(robot, mcfg):
    """With little normal smoothing the noisy skin's normals turn fast; the tool's axis turns at
    most max_tilt_rate_deg_per_mm (plus what the 0.2 deg tracking tolerance allows over 10 mm),
    and without the bound it would turn much faster (the check has teeth)."""
    plan = synthetic_plan(5, noise=True)
    rough = dataclasses.replace(mcfg, normal_smoothing_mm=3.0, max_tilt_rate_deg_per_mm=0.25)
    slack = 2 * rough.max_normal_error_deg / 10.0
    bounded = tool_tilt_rates_deg_per_mm(plan_motion(plan, robot, rough), plan, robot)
    assert max(bounded.values()) <= 0.25 + slack, bounded
    free = tool_tilt_rates_deg_per_mm(plan_motion(plan, robot, dataclasses.replace(rough, max_tilt_rate_deg_per_mm=100.0)),
                                      plan, robot)
    assert max(free.values()) > 2 * (0.25 + slack), free


@pytest.mark.parametrize("speed_mm_s", [20.0, 100.0])
def test_the_stroke_runs_at_the_configured_tool_speed(robot, mcfg, speed_mm_s):
    """The ends of the massage range: the tool along the stroke cruises at the configured
    speed (finite differences of the TCP), never faster, within the path acceleration."""
    plan = synthetic_plan(strokes=paper_strokes()[3:4])
    cfg = dataclasses.replace(mcfg, stroke_speed_mm_s=speed_mm_s)
    tcp, _, _ = stroke_samples(plan_motion(plan, robot, cfg), plan, robot, 0)
    speed = np.linalg.norm(np.diff(tcp[:, :3, 3], axis=0), axis=1) / DT_S * 1e3
    assert speed.max() <= speed_mm_s * 1.005
    assert np.median(speed) >= speed_mm_s * 0.99
    assert np.abs(np.diff(speed)).max() / DT_S <= cfg.stroke_acc_mm_s2 * 1.05


def test_tool_x_runs_along_the_stroke(programs, robot):
    plan, traj = programs["default"]
    for i, st in enumerate(plan.strokes):
        tcp, pts, _ = stroke_samples(traj, plan, robot, i)
        move = np.diff(tcp[::50, :3, 3], axis=0)
        move /= np.linalg.norm(move, axis=1, keepdims=True)
        along = np.sum(move * tcp[:-1:50, :3, 0][: len(move)], axis=1)
        assert np.median(along) > 0.95, st.name
        # the rotation about the tool axis is smooth: no jump of the heading between samples
        turn = np.degrees(np.arccos(np.clip(np.sum(tcp[1:, :3, 0] * tcp[:-1, :3, 0], axis=1), -1.0, 1.0)))
        assert turn.max() < 0.25, (st.name, turn.max())


def test_program_is_continuous_and_starts_and_ends_at_home(programs, robot):
    for plan, traj in programs.values():
        np.testing.assert_allclose(traj.q[0], robot.home_q, atol=1e-12)
        np.testing.assert_allclose(traj.q[-1], robot.home_q, atol=1e-9)
        np.testing.assert_allclose(traj.qd[[0, -1]], 0.0, atol=1e-9)
        assert np.all(np.abs(np.diff(traj.q, axis=0)) <= robot.vel_max * DT_S * (1 + 1e-6))
        assert np.allclose(np.diff(traj.t), DT_S)
        # the tool never jumps either
        assert np.max(np.linalg.norm(np.diff(traj.tcp_left[:, :3, 3], axis=0), axis=1)) < 2e-3


def test_every_stroke_in_order_with_descent_and_lift_off(programs):
    plan, traj = programs["default"]
    phases = traj.phase_of_sample
    for i in range(len(plan.strokes)):
        m = traj.stroke_of_sample == i
        if not m.any():
            continue  # the second of a mirrored pair is labelled with the first
        seq = [int(p) for p in phases[m][np.concatenate([[True], np.diff(phases[m]) != 0])]]
        assert seq == [PHASE_CODE["descend"], PHASE_CODE["stroke"], PHASE_CODE["lift_off"]]
    assert set(traj.stroke_of_sample[phases == PHASE_CODE["transfer"]]) == {-1}
    assert np.all(traj.arm_of_sample[traj.stroke_of_sample == -1] == -1)
    order = [s for s in traj.stroke_of_sample[np.concatenate([[True], np.diff(traj.stroke_of_sample) != 0])] if s >= 0]
    assert order == sorted(order)


def test_mirrored_vertical_strokes_run_together_and_the_lift_holds(programs):
    plan, traj = programs["default"]
    both = (traj.arm_of_sample == 2) & (traj.phase_of_sample == PHASE_CODE["stroke"])
    assert both.any()
    assert set(map(tuple, traj.stroke_of_arm[both])) == {(1, 0)}  # left arm spine_left, right arm spine_right
    assert np.ptp(traj.q[both, 0]) == 0.0  # the lift is shared: it holds during the pair
    # the two tools are mirror images about the spine (body x -> -x) within a few mm
    bf = plan.body_frame
    c_inv = np.linalg.inv(traj.camera_to_base)
    left = bf.to_body(traj.tcp_left[both, :3, 3] @ c_inv[:3, :3].T + c_inv[:3, 3])
    right = bf.to_body(traj.tcp_right[both, :3, 3] @ c_inv[:3, :3].T + c_inv[:3, 3])
    np.testing.assert_allclose(left[:, 0], -right[:, 0], atol=3e-3)
    np.testing.assert_allclose(left[:, 1], right[:, 1], atol=3e-3)


def test_arm_assignment_by_side(robot):
    plan = synthetic_plan()
    tasks = assign_arms(plan, robot, "by_side", 0.015)
    by_name = {plan.strokes[i].name: arm for t in tasks for arm, i in t.items()}
    assert by_name["spine_right"] == "right" and by_name["circle_right"] == "right"
    assert by_name["spine_left"] == "left" and by_name["circle_left"] == "left"
    assert by_name["upper_back"] == "left"  # across the spine, starting on the person's left
    mirrored = assign_arms(plan, robot, "mirrored", 0.015)
    assert {"left": 1, "right": 0} in mirrored and len(mirrored) == len(plan.strokes) - 1
    assert all(list(t) == ["right"] for t in assign_arms(plan, robot, "right", 0.015))


def test_by_side_program_uses_one_arm_per_stroke(robot, mcfg):
    cfg = config.load()
    cfg["robot"] = {**cfg["robot"], "arm_assignment": "by_side"}
    side_robot = load_robot(cfg)
    plan = synthetic_plan(strokes=paper_strokes()[:2])
    traj = plan_motion(plan, side_robot, mcfg)
    assert traj.check_limits() == []
    assert 2 not in set(traj.arm_of_sample)
    right = traj.arm_of_sample == 1
    assert set(traj.stroke_of_sample[right]) == {0}


@pytest.mark.parametrize("name", ["default", "seed11", "seed23", "noisy"])
def test_tools_in_the_air_stay_the_approach_offset_above_the_body(programs, robot, mcfg, name):
    assert_in_the_air_above_the_approach_offset(*programs[name], robot, mcfg)


def assert_in_the_air_above_the_approach_offset(plan, traj, robot, mcfg):
    """Approach, transfer (a path, or an arm going home and the next joining point-to-point)
    and retreat, and an idle arm: never lower above the skin than the approach offset
    (less 2 mm of IK, spline and sampling slack), whatever the phase."""
    from planning.motion.tool_path import BodyModel

    c = robot.camera_to_base
    body = BodyModel(np.concatenate([s.points for s in plan.strokes]) @ c[:3, :3].T + c[:3, 3],
                     np.concatenate([s.normals for s in plan.strokes]) @ c[:3, :3].T)
    air = np.isin(traj.phase_of_sample, [PHASE_CODE["approach"], PHASE_CODE["transfer"], PHASE_CODE["retreat"]])
    for k, tcp in enumerate((traj.tcp_left, traj.tcp_right)):
        idle = traj.stroke_of_arm[:, k] < 0
        h = body.clearance(tcp[(air | idle)][:, :3, 3])
        assert h.min() >= mcfg.approach_offset_mm * 1e-3 - 2e-3, (plan.frame, k, h.min())


@pytest.mark.parametrize("height, hips", [(0.85, 0.07), (0.8, 0.07), (0.8, 0.13), (0.75, 0.1)])
def test_an_arm_going_home_over_a_high_back_goes_in_the_air(robot, mcfg, height, hips):
    """A back high up toward the arms (camera 0.75-0.85 m above it): an arm that leaves after a
    stroke across the spine cannot swing home point-to-point, even with the torso raised, without
    passing within centimetres of the skin; it goes in the air to its home pose first. Every
    tool in the air still keeps the approach offset above the skin."""
    back, bf = Back(hips=hips, shoulders=hips * 0.5), body_frame(height=height)
    plan = Plan(frame=f"high back {height}", confidence=1.0, body_frame=bf,
                strokes=[stroke_on(back, bf, n, k, xy, d) for n, k, xy, d in paper_strokes()])
    traj = plan_motion(plan, robot, mcfg)
    assert traj.check_limits() == []
    assert_in_the_air_above_the_approach_offset(plan, traj, robot, mcfg)
    np.testing.assert_allclose(traj.q[-1], robot.home_q, atol=1e-9)


def test_start_configuration_is_honoured(robot, mcfg):
    plan = synthetic_plan(strokes=paper_strokes()[3:4])
    start = robot.home_q.copy()
    start[0] -= 0.05
    start[1] += 0.2
    traj = plan_motion(plan, robot, mcfg, start_q=start)
    np.testing.assert_allclose(traj.q[0], start)
    assert traj.check_limits() == []


def test_npz_round_trip(programs, tmp_path):
    _, traj = programs["seed11"]
    path = tmp_path / "t.npz"
    np.savez(path, **traj.to_npz_dict())
    back = Trajectory.load(path)
    for key, value in traj.to_npz_dict().items():
        np.testing.assert_array_equal(getattr(back, key), value)
    assert back.q.dtype == np.float64 and back.stroke_of_sample.dtype == np.int32 and back.arm_of_sample.dtype == np.int8
    assert back.joint_names.tolist() == list(traj.joint_names)


# ---------------------------------------------------------------- refusals


def test_unreachable_stroke_is_refused_naming_it_and_the_point(robot, mcfg):
    # the lower-back stroke carried on sideways for a metre: off the table, out of reach
    xs = np.arange(-0.1, 1.0, 0.005)
    bf = body_frame()
    p_body = np.stack([xs, np.full_like(xs, 0.02), np.full_like(xs, 0.01)], axis=1)  # a flat skin, for simplicity
    n_body = np.tile([0.0, 0.0, 1.0], (len(xs), 1))
    st = SkinStroke(name="lower_back", kind="horizontal", design={}, points=bf.to_camera(p_body), normals=bf.dirs_to_camera(n_body))
    with pytest.raises(PlanningError, match=r"stroke 0 'lower_back' \((left|right) arm\), point (\d+): (unreachable|too close to a singularity)") as e:
        plan_motion(Plan(frame="x", confidence=1.0, body_frame=bf, strokes=[st]), robot, mcfg)
    point = int(e.value.args[0].split("point ")[1].split(":")[0])
    assert 40 < point < len(xs)  # beyond the edge of the body (x = +0.1 m at point 40), not before


def test_far_away_stroke_is_refused_before_anything_moves(robot, mcfg):
    plan = synthetic_plan(strokes=paper_strokes()[:1])
    st = plan.strokes[0]
    moved = dataclasses.replace(st, points=st.points + np.array([0.0, -2.0, 0.0]))
    with pytest.raises(PlanningError, match=r"stroke 0 'spine_right'.*point 0: approach pose unreachable"):
        plan_motion(dataclasses.replace(plan, strokes=[moved]), robot, mcfg)


def test_singular_points_are_refused(robot):
    cfg = config.load()
    cfg["robot"] = {**cfg["robot"], "min_singular_value": 0.5}  # every pose is "too close" now
    strict = load_robot(cfg)
    with pytest.raises(PlanningError, match=r"stroke 0 'lower_back'.*point 0: approach pose too close to a singularity"):
        plan_motion(synthetic_plan(strokes=paper_strokes()[3:4]), strict, motion_config(config.load()))


def test_nan_in_a_stroke_is_refused(robot, mcfg):
    plan = synthetic_plan(strokes=paper_strokes()[2:3])
    pts = plan.strokes[0].points.copy()
    pts[7, 1] = np.nan
    with pytest.raises(PlanningError, match=r"stroke 0 'upper_back': point 7: NaN"):
        plan_motion(dataclasses.replace(plan, strokes=[dataclasses.replace(plan.strokes[0], points=pts)]), robot, mcfg)


def test_skin_tilting_too_fast_is_refused(robot):
    cfg = config.load()
    cfg["motion"] = {**cfg["motion"], "max_tilt_rate_deg_per_mm": 0.01}
    with pytest.raises(PlanningError, match=r"stroke 0 'lower_back': the skin turns too fast.*deg off the skin normal"):
        plan_motion(synthetic_plan(strokes=paper_strokes()[3:4]), robot, motion_config(cfg))


def test_gap_in_a_stroke_is_refused(robot, mcfg):
    plan = synthetic_plan(strokes=paper_strokes()[3:4])
    pts = plan.strokes[0].points.copy()
    pts[20:] += plan.body_frame.dirs_to_camera(np.array([0.0, 0.1, 0.0]))
    with pytest.raises(PlanningError, match=r"stroke 0 'lower_back': points 19 and 20 are 10\d mm apart"):
        plan_motion(dataclasses.replace(plan, strokes=[dataclasses.replace(plan.strokes[0], points=pts)]), robot, mcfg)


@pytest.mark.parametrize("fault, message", [
    (lambda q, k: q.__setitem__((slice(k, None), 3), q[k:, 3] + 1e-6),  # a 1 urad step of the elbow
     r"joint left_elbow: jerk \(finite difference\) [\d.e+]+ beyond 40 at sample (\d+)"),
    (lambda q, k: q.__setitem__((k, 3), np.nan), r"'q' has NaN or infinity at sample (\d+)"),
    (lambda q, k: q.__setitem__((k, 3), math.pi + 1e-3),  # beyond the elbow's +-180 deg
     r"joint left_elbow: position 3.14259 beyond \[-3.14159, 3.14159\] at sample (\d+)"),
])
def test_a_violated_limit_or_nan_is_refused_naming_the_stroke_and_the_point(robot, mcfg, monkeypatch, fault, message):
    """The final check of the 1 kHz samples is the backstop: a stroke phase that comes out with
    a jump or a NaN refuses the whole program, naming the stroke, its point and the sample."""
    import planning.motion.program as program

    real = program.follow_path

    def faulty(*args, **kwargs):
        phase = real(*args, **kwargs)
        if args[4] == "stroke":
            fault(phase.q, len(phase.q) // 2)
        return phase

    monkeypatch.setattr(program, "follow_path", faulty)
    plan = synthetic_plan(strokes=paper_strokes()[3:4])
    with pytest.raises(PlanningError, match=r"^stroke 0 'lower_back' \(left arm\), point (\d+): " + message) as e:
        plan_motion(plan, robot, mcfg)
    point = int(e.value.args[0].split("point ")[1].split(":")[0])
    assert 15 <= point <= 26  # the middle of the stroke's 41 points


def test_bad_start_and_empty_plans_are_refused(robot, mcfg):
    plan = synthetic_plan(strokes=paper_strokes()[3:4])
    start = robot.home_q.copy()
    start[3] = 4.0  # elbow beyond +-pi
    with pytest.raises(PlanningError, match="left_elbow.*outside its limits"):
        plan_motion(plan, robot, mcfg, start_q=start)
    with pytest.raises(PlanningError, match="no strokes"):
        plan_motion(dataclasses.replace(plan, strokes=[]), robot, mcfg)


def test_bad_motion_config_is_a_clear_error():
    from config import ConfigError

    for table, msg in (({"acceleration_fraction": 1.0}, "the online executor needs the rest to pause"),
                       ({"stroke_speed_mm_s": 0}, "'motion.stroke_speed_mm_s' = 0.0 is outside its range"),
                       ({"stroke_speed_mm_s": 5000.0}, "'motion.stroke_speed_mm_s' = 5000.0 is outside its range"),
                       ({"press_depth_mm": 1e9}, "'motion.press_depth_mm' = 1000000000.0 is outside its range"),
                       ({"press_depth_mm": 45.0, "approach_offset_mm": 40.0}, "within -approach_offset_mm .. approach_offset_mm"),
                       ({"lift_mode": "up"}, "not one of")):
        cfg = config.load()
        cfg["motion"] = {**cfg["motion"], **table}
        with pytest.raises(ConfigError, match=msg):
            motion_config(cfg)


# ---------------------------------------------------------------- taught motions


def taught(robot, seconds=4.0):
    t = np.arange(0.0, seconds + 1e-9, 0.001)
    q = np.tile(robot.home_q, (len(t), 1))
    q[:, 2] += 0.25 * (1 - np.cos(2 * np.pi * t / seconds)) / 2
    q[:, 4] += 0.15 * np.sin(2 * np.pi * t / seconds)
    return t, q


def test_joint_path_replays_with_the_taught_timing(robot, mcfg):
    t, q = taught(robot)
    traj = plan_joint_path(q, t, robot, mcfg)
    assert traj.check_limits() == []
    replay = traj.phase_of_sample == PHASE_CODE["replay"]
    qr = traj.q[replay]
    # once up to speed, every millisecond is one taught millisecond
    assert len(t) <= replay.sum() <= len(t) + 1500
    # the taught time of a replayed sample, from joint 4 (0.15 sin(pi t / 2), monotonic over 1..3 s):
    # 200 replayed milliseconds around the middle are 200 taught ones (the warp's rate is 1 less the
    # whole-millisecond rounding of its duration, at most 1 ms in 4 s), and there the replay is the
    # taught motion itself (the middle sample may fall between two taught ones)
    mid = len(qr) // 2
    home4 = robot.home_q[4]

    def taught_time(x):
        return 2.0 - 2.0 / np.pi * np.arcsin(np.clip((x - home4) / 0.15, -1.0, 1.0))

    tau = taught_time(qr[[mid - 200, mid, mid + 200], 4])
    assert 1.5 < tau[1] < 2.5
    np.testing.assert_allclose(np.diff(tau), [0.2, 0.2], atol=0.2 * 0.001 / 4.0)
    for i, tk in zip((mid - 200, mid, mid + 200), tau):
        np.testing.assert_allclose(qr[i, 2], robot.home_q[2] + 0.25 * (1 - np.cos(2 * np.pi * tk / 4.0)) / 2, atol=1e-5)
    np.testing.assert_allclose(qr[[0, -1]], q[[0, -1]], atol=1e-5)
    seq = [int(p) for p in traj.phase_of_sample[np.concatenate([[True], np.diff(traj.phase_of_sample) != 0])]]
    assert seq == [PHASE_CODE[p] for p in ("approach", "descend", "replay", "lift_off", "retreat")]


def test_joint_path_speed_scales_the_taught_timing(robot, mcfg):
    t, q = taught(robot)
    full = plan_joint_path(q, t, robot, mcfg)
    half = plan_joint_path(q, t, robot, mcfg, speed=0.5)
    n_full = int(np.sum(full.phase_of_sample == PHASE_CODE["replay"]))
    n_half = int(np.sum(half.phase_of_sample == PHASE_CODE["replay"]))
    assert n_half == pytest.approx(2 * len(t), rel=0.05) and n_full == pytest.approx(len(t), rel=0.1)
    with pytest.raises(PlanningError, match="speed must be in"):
        plan_joint_path(q, t, robot, mcfg, speed=1.5)


def test_joint_path_too_fast_or_outside_limits_is_refused(robot, mcfg):
    t, q = taught(robot, seconds=0.5)
    with pytest.raises(PlanningError, match=r"replay: at this speed joint left_\w+ reaches (acceleration|jerk).*play it slower"):
        plan_joint_path(q, t, robot, mcfg)
    t, q = taught(robot)
    q[100, 3] = 3.5
    with pytest.raises(PlanningError, match=r"sample 100 .*left_elbow"):
        plan_joint_path(q, t, robot, mcfg)
    with pytest.raises(PlanningError, match="time does not increase"):
        plan_joint_path(q[:10], np.zeros(10), robot, mcfg)


def test_tcp_path_is_followed_within_a_tenth_of_a_millimetre(robot, mcfg):
    t, q = taught(robot)
    left, _ = robot.fk_batch(q)
    shifted = left.copy()
    shifted[:, :3, 3] += np.array([0.01, -0.005, 0.0])  # the path moved onto another body
    traj = plan_tcp_path({"left": shifted}, t, robot, mcfg, q_reference=q)
    assert traj.check_limits() == []
    replay = traj.phase_of_sample == PHASE_CODE["replay"]
    got = traj.tcp_left[replay][:, :3, 3]
    assert np.max(polyline_distance(got[::20], shifted[::5, :3, 3])) < 1e-4
    # the right arm and the lift replay the reference
    right = traj.q[replay][:, ARM_COLUMNS["right"]]
    np.testing.assert_allclose(right, np.broadcast_to(robot.home_q[ARM_COLUMNS["right"]], right.shape), atol=1e-9)


def test_a_tool_axis_that_cannot_be_kept_is_refused_naming_the_angle(robot, mcfg):
    """With an angle tolerance below what IK itself reaches, the refusal names the angle, not the distance."""
    t, q = taught(robot)
    left, _ = robot.fk_batch(q)
    strict = dataclasses.replace(mcfg, max_normal_error_deg=1e-9)
    with pytest.raises(PlanningError, match=r"left arm\) at t = \d+\.\d{3} s: the tool axis cannot be kept within 1e-09 deg"):
        plan_tcp_path({"left": left}, t, robot, strict, q_reference=q)


def test_a_tighter_tracking_tolerance_adds_knots_where_the_spline_strays(robot, mcfg):
    """The knots added in the intervals where the joint spline leaves the path (solved all at
    once) make it follow within the tolerance; the program keeps every guarantee."""
    import planning.motion.joint_path as joint_path

    tight = dataclasses.replace(mcfg, max_tracking_error_mm=0.02)
    plan = synthetic_plan(strokes=[s for s in paper_strokes() if s[0] == "upper_back"])
    seen = []
    refine = joint_path._refine_knots

    def spy(*args, **kwargs):
        sig, knots = refine(*args, **kwargs)
        seen.append((len(args[3]), len(sig), knots is not None))
        return sig, knots

    joint_path._refine_knots = spy
    try:
        traj = plan_motion(plan, robot, tight)
    finally:
        joint_path._refine_knots = refine
    assert seen and all(added > before for before, added, _ in seen)
    assert any(batched for _, _, batched in seen)
    assert traj.check_limits() == []
    tcp, pts, _ = stroke_samples(traj, plan, robot, 0)
    assert np.max(polyline_distance(tcp[::10, :3, 3], pts)) < abs(tight.press_depth_mm) * 1e-3 + 2e-3


def test_joint_spline_equals_scipys_cubic_spline():
    from scipy.interpolate import CubicSpline, make_lsq_spline

    from planning.motion.joint_path import JointSpline

    rng = np.random.default_rng(4)
    sig = np.sort(np.concatenate([[0.0, 0.3], rng.uniform(0, 0.3, 20)]))
    knots = rng.normal(size=(22, 13))
    knots[:, 0] = 0.4  # a joint that does not move
    spline = JointSpline.through(sig, knots)
    assert list(spline.moving) == list(range(1, 13))
    ref = CubicSpline(sig, knots, axis=0)
    s = np.concatenate([sig, rng.uniform(0, 0.3, 500)])
    for nu, got in enumerate(spline.derivatives(s)):
        np.testing.assert_allclose(got, ref(s, nu)[:, 1:], rtol=1e-9, atol=1e-9 * np.abs(ref(s, nu)).max())
    np.testing.assert_allclose(spline(s), ref(s), atol=1e-12)
    t = np.linspace(0, 1, 200)
    bs = make_lsq_spline(t, np.column_stack([np.sin(3 * t), t**2]), np.r_[[0.0] * 4, 0.3, 0.6, [1.0] * 4], k=3)
    lsq = JointSpline.from_ppoly(bs)
    for nu, got in enumerate(lsq.derivatives(t)):
        np.testing.assert_allclose(got, bs(t, nu), atol=1e-9)


def _joint_motion_reference(spline, prof):
    """The chain rule in plain numpy: q, qd, qdd, jerk [n, m] of the spline's moving joints."""
    q, q1, q2, q3 = spline.derivatives(prof.p[:, 0])
    sd, sdd, sddd = prof.v[:, :1], prof.a[:, :1], prof.j[:, :1]
    return q, q1 * sd, q2 * (sd * sd) + sdd * q1, q3 * sd**3 + (3.0 * sd * sdd) * q2 + sddd * q1


@pytest.mark.parametrize("seed", range(6))
def test_compiled_path_sampling_equals_the_chain_rule(seed):
    """planning.motion.kernels.path_sampling against the plain chain rule: the same rows (to
    round-off), and the peaks of |qd|, |qdd|, |jerk| split into the ramps and the cruise."""
    from planning.motion.joint_path import JointSpline, joint_motion
    from planning.motion.kernels.path_sampling import RAMP_EPS
    from planning.motion.timing import path_profile

    rng = np.random.default_rng(seed)
    k = int(rng.integers(2, 40))
    length = float(rng.uniform(0.01, 0.5))
    sig = np.linspace(0.0, length, k)
    knots = np.cumsum(rng.normal(0, 0.05, (k, 13)), axis=0)
    knots[:, rng.choice(13, size=int(rng.integers(0, 13)), replace=False)] = 0.3  # joints that stand still
    spline = JointSpline.through(sig, knots)
    prof = path_profile(length, float(rng.uniform(0.02, 0.2)), float(rng.uniform(0.1, 1.0)), float(rng.uniform(1, 10)),
                        "test", step=int(rng.choice([1, 4])))
    (q, qd, qdd), peaks, cruise = joint_motion(spline, prof)
    ref = _joint_motion_reference(spline, prof)
    m = spline.moving
    still = np.setdiff1d(np.arange(13), m)
    for got, want in zip((q, qd, qdd), ref):
        np.testing.assert_allclose(got[:, m], want, rtol=0, atol=1e-12 * np.abs(want).max(initial=1.0))
    assert np.all(q[:, still] == 0.3) and not qd[:, still].any() and not qdd[:, still].any()
    ramp = (np.abs(prof.a[:, 0]) > RAMP_EPS) | (np.abs(prof.j[:, 0]) > RAMP_EPS)
    assert cruise == np.count_nonzero(~ramp)
    for group, rows in ((0, ramp), (1, ~ramp)):
        for kind, values in enumerate(ref[1:]):
            want = np.abs(values[rows]).max(axis=0) if rows.any() else np.zeros(len(m))
            np.testing.assert_allclose(peaks[group, kind], want, rtol=1e-12, atol=1e-300)
    none, _, _ = joint_motion(spline, prof, store=False)
    assert none is None
    # nothing moves: constant rows, no peaks, the same count of cruise samples
    still_spline = JointSpline.through(sig, np.tile(knots[0], (k, 1)))
    (q0, qd0, qdd0), peaks0, cruise0 = joint_motion(still_spline, prof)
    assert np.all(q0 == knots[0]) and not qd0.any() and not qdd0.any() and not peaks0.any() and cruise0 == cruise


def test_planning_time_per_stage_comes_with_the_program(programs):
    _, traj = programs["default"]
    ms = traj.planning_ms
    for stage in ("stroke geometry", "ik", "path timing", "point-to-point", "tcp fk", "limit check", "path check", "total"):
        assert ms[stage] >= 0.0, stage
    assert sum(v for k, v in ms.items() if k != "total") == pytest.approx(ms["total"], abs=0.1)
    assert traj.summary()["planning_stages_ms"] == ms


def test_body_clearance_equals_the_nearest_skin_points_tangent_plane():
    from planning.motion.tool_path import BodyModel

    rng = np.random.default_rng(6)
    pts = rng.uniform(-0.2, 0.2, (300, 3)) * [1, 1, 0.05]
    nrm = rng.normal(size=(300, 3)) * [0.2, 0.2, 1]
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    body = BodyModel(pts, nrm, reach_m=0.15)
    p = rng.uniform(-0.5, 0.5, (2000, 3))
    dist = np.linalg.norm(p[:, None] - pts[None], axis=2)
    k = np.argmin(dist, axis=1)
    want = np.where(dist[np.arange(len(p)), k] <= 0.15, np.sum((p - pts[k]) * nrm[k], axis=1), np.inf)
    np.testing.assert_allclose(body.clearance(p), want, atol=1e-12)
    assert np.isinf(want).any() and np.isfinite(want).any()


def test_smoothing_helpers_equal_their_definitions():
    from planning.motion.tool_path import _lipschitz_fit, local_linear

    rng = np.random.default_rng(7)
    u = np.sort(rng.uniform(0, 0.4, 300))
    y = rng.normal(0, 0.1, 300)
    d = 2.0 * np.abs(u[:, None] - u[None])
    np.testing.assert_allclose(_lipschitz_fit(u, y, 2.0), 0.5 * (np.min(y + d, axis=1) + np.max(y - d, axis=1)), atol=1e-14)
    x_in = np.sort(rng.uniform(0, 0.4, 80))
    v = np.column_stack([np.sin(8 * x_in), x_in**2]) + rng.normal(0, 1e-3, (80, 2))
    x_out = np.linspace(0, 0.4, 401)
    dd = x_in[None] - x_out[:, None]
    w = np.exp(-0.5 * (dd / 0.015) ** 2)
    s0, s1, s2 = w.sum(1), (w * dd).sum(1), (w * dd * dd).sum(1)
    want = (s2[:, None] * (w @ v) - s1[:, None] * ((w * dd) @ v)) / (s0 * s2 - s1 * s1)[:, None]
    np.testing.assert_allclose(local_linear(x_out, x_in, v, 0.015), want, atol=1e-11)


def test_retreat_backs_off_along_the_tool_axis_then_goes_home(programs, robot, mcfg):
    _, traj = programs["default"]
    k = int(np.flatnonzero(traj.phase_of_sample == PHASE_CODE["stroke"])[500])
    back = plan_retreat(traj.q[k], robot, mcfg)
    assert back.check_limits() == []
    np.testing.assert_allclose(back.q[-1], robot.home_q, atol=1e-9)
    off = back.phase_of_sample == PHASE_CODE["lift_off"]
    p = back.tcp_left[off][:, :3, 3]
    axis = back.tcp_left[0, :3, 2]
    moved = p[-1] - p[0]
    assert np.linalg.norm(moved) == pytest.approx(mcfg.approach_offset_mm * 1e-3, abs=1e-4)
    assert moved @ -axis == pytest.approx(np.linalg.norm(moved), rel=1e-3)


@pytest.mark.parametrize("where", [0.1, 0.4, 0.7, 0.95])
def test_a_way_home_from_anywhere_keeps_both_tools_under_the_point_to_point_speed_cap(programs, robot, mcfg, where):
    """The reported run: after a bridge restart mid-stroke the way home planned from where the
    arms stopped moved the left tool at 0.755 m/s, the checks refused it (0.75 m/s) again and
    again, and the robot could not be brought home. With fast point-to-point moves a random
    stop pose must still give a way home under [motion] p2p_tool_speed_mm_s, slowed in time only."""
    from planning.motion.phase import tool_speed_peak

    fast = dataclasses.replace(mcfg, p2p_velocity_fraction=1.0, p2p_tool_speed_mm_s=250.0)
    _, traj = programs["seed11"]
    q = traj.q[int(where * (len(traj.q) - 1))]  # stopped anywhere along a program
    capped = plan_retreat(q, robot, fast)
    free = plan_retreat(q, robot, dataclasses.replace(fast, p2p_tool_speed_mm_s=790.0))
    assert capped.check_limits() == []
    np.testing.assert_allclose(capped.q[-1], robot.home_q, atol=1e-9)
    assert tool_speed_peak(robot, capped.q) <= 0.25 * (1 + 1e-3)
    if tool_speed_peak(robot, free.q) > 0.25:  # the cap acted: the same way, slower
        assert capped.duration_s > free.duration_s


# ---------------------------------------------------------------- the command line


def run_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "app", *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def test_massage_trajectory_writes_npz_and_picture(tmp_path):
    plan = synthetic_plan(strokes=paper_strokes()[3:4])
    (tmp_path / "plan.json").write_text(plan.to_json())
    r = run_cli("trajectory", "plan.json", "--out", "traj.npz", "--png", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "lower_back" in r.stdout and "traj.npz" in r.stdout
    traj = Trajectory.load(tmp_path / "traj.npz")
    assert traj.check_limits() == []
    assert (tmp_path / "traj.motion.png").read_bytes()[:4] == b"\x89PNG"


def test_massage_trajectory_refuses_without_writing(tmp_path):
    plan = synthetic_plan(strokes=paper_strokes()[:1])
    data = plan.to_dict()
    data["strokes"][0]["points"] = (np.array(data["strokes"][0]["points"]) + [0, -2.0, 0]).tolist()
    (tmp_path / "far.json").write_text(json.dumps(data))
    r = run_cli("trajectory", "far.json", "--out", "traj.npz", cwd=tmp_path)
    assert r.returncode == 2
    assert "spine_right" in r.stderr and "unreachable" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "traj.npz").exists() and list(tmp_path.iterdir()) == [tmp_path / "far.json"]
    r = run_cli("trajectory", "missing.json", "--out", "t.npz", cwd=tmp_path)
    assert r.returncode == 2 and "no such plan file" in r.stderr
    (tmp_path / "bad.json").write_text("{not json")
    r = run_cli("trajectory", "bad.json", "--out", "t.npz", cwd=tmp_path)
    assert r.returncode == 2 and "not valid JSON" in r.stderr


def test_massage_plan_with_trajectory_on_the_example_frame(tmp_path):
    example = REPO / "app" / "data" / "example.frame.npz"
    if not example.is_file():
        pytest.fail("the bundled example frame is missing")
    r = run_cli("plan", str(example), "--out", "plan.json", "--trajectory", "traj.npz", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    traj = Trajectory.load(tmp_path / "traj.npz")
    assert traj.check_limits() == []
    plan = Plan.from_json((tmp_path / "plan.json").read_text())
    assert set(np.unique(traj.stroke_of_arm[traj.stroke_of_arm >= 0])) == set(range(len(plan.strokes)))
    # on this frame the right arm going home after the spine pair would dip to 30 mm above
    # the skin in plain joint space: the torso lifts it over instead
    assert_in_the_air_above_the_approach_offset(plan, traj, load_robot(config.load()), motion_config(config.load()))
