"""Solve the camera pose in the robot base frame from marker point pairs (Kabsch / Umeyama).

    python tools/calibrate_camera.py PAIRS.csv [--scale] [--max-residual-mm 3]

Touch markers with the tool (TCP positions from the robot's FK, in the base frame) and find
the same markers in the camera (3D points from the depth image, in the camera frame): at
least 3 pairs, not all on one line; more pairs, spread over the work volume, average out
the noise. PAIRS.csv has one pair per line: ``cam_x, cam_y, cam_z, base_x, base_y, base_z``
in metres (a header line before the first pair and ``#`` comments are skipped). Pairs are
numbered from 1 in file order in the report. A .json file may instead hold
``[{"camera": [x, y, z], "base": [x, y, z]}, ...]``.

It prints the transform p_base = R p_cam + t as the 4x4 ``camera_to_base`` for config
[robot] (and as xyz + rpy), the residual of every pair and their RMS. ``--scale`` also fits
a scale (Umeyama), as a check of the depth scale: it should come out within a few parts per
thousand of 1. Exit code 2 with a one-line reason for bad input, 1 when a residual exceeds
``--max-residual-mm`` (a marker mismatched or moved).

Method: Kabsch (1976) / Umeyama (1991): centre both point sets, SVD of their covariance,
R = U diag(1, 1, det(U V^T)) V^T, which rules out a reflection.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np


class CalibrationError(ValueError):
    """Bad pairs: the message says which line and why."""


def read_pairs(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(camera points [N, 3], base points [N, 3]) from a .csv or .json file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise CalibrationError(f"{path}: cannot read ({e})") from None
    if path.suffix.lower() == ".json":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{path}: not valid JSON ({e.msg} at line {e.lineno})") from None
        if not isinstance(data, list):
            raise CalibrationError(f"{path}: expected a list of {{\"camera\": [...], \"base\": [...]}}")
        cam, base = [], []
        for i, item in enumerate(data):
            if not isinstance(item, dict) or "camera" not in item or "base" not in item:
                raise CalibrationError(f"{path}: item {i}: needs 'camera' and 'base'")
            cam.append(_xyz(item["camera"], f"{path}: item {i}: camera"))
            base.append(_xyz(item["base"], f"{path}: item {i}: base"))
        return np.array(cam, float).reshape(-1, 3), np.array(base, float).reshape(-1, 3)
    rows = []
    for lineno, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        fields = [f.strip() for f in line.replace(";", ",").split(",")]
        try:
            values = [float(f) for f in fields]
        except ValueError:
            if not rows and all(not _is_number(f) for f in fields):
                continue  # a header (before the first pair; a line with some numbers is a broken pair)
            raise CalibrationError(f"{path}: line {lineno}: not six numbers: {line!r}") from None
        if len(values) != 6:
            raise CalibrationError(f"{path}: line {lineno}: expected 6 numbers (cam x y z, base x y z), got {len(values)}")
        if not all(math.isfinite(v) for v in values):
            raise CalibrationError(f"{path}: line {lineno}: NaN or infinity")
        rows.append(values)
    arr = np.array(rows, float).reshape(-1, 6)
    return arr[:, :3], arr[:, 3:]


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def _xyz(value, where: str) -> list[float]:
    try:
        v = [float(x) for x in value]
    except (TypeError, ValueError):
        raise CalibrationError(f"{where}: must be three numbers") from None
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise CalibrationError(f"{where}: must be three finite numbers")
    return v


def solve(cam: np.ndarray, base: np.ndarray, with_scale: bool = False) -> tuple[np.ndarray, float]:
    """The transform [4, 4] with p_base = s R p_cam + t (s = 1 unless ``with_scale``) and s."""
    cam = np.asarray(cam, float)
    base = np.asarray(base, float)
    if cam.shape != base.shape or cam.ndim != 2 or cam.shape[1] != 3:
        raise CalibrationError(f"camera and base points must both be [N, 3], got {cam.shape} and {base.shape}")
    n = len(cam)
    if n < 3:
        raise CalibrationError(f"need at least 3 point pairs, got {n}")
    if not (np.isfinite(cam).all() and np.isfinite(base).all()):
        raise CalibrationError("points contain NaN or infinity")
    mc, mb = cam.mean(axis=0), base.mean(axis=0)
    xc, xb = cam - mc, base - mb
    for name, x in (("camera", xc), ("base", xb)):
        sv = np.linalg.svd(x, compute_uv=False)
        if sv[1] < 1e-3 * max(sv[0], 1e-12) or sv[0] < 1e-4:
            raise CalibrationError(f"the {name} points are (nearly) collinear or coincident: the rotation is not "
                                   "determined; spread the markers over the work volume")
    cov = xb.T @ xc / n
    u, sig, vt = np.linalg.svd(cov)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(u @ vt)) or 1.0])
    rot = u @ d @ vt
    scale = 1.0
    if with_scale:
        scale = float(np.trace(np.diag(sig) @ d) / (np.sum(xc**2) / n))
    t = mb - scale * rot @ mc
    out = np.eye(4)
    out[:3, :3] = rot
    out[:3, 3] = t
    return out, scale


def residuals(transform: np.ndarray, cam: np.ndarray, base: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Distance [N] (m) between each base point and its camera point mapped into the base frame."""
    mapped = scale * cam @ transform[:3, :3].T + transform[:3, 3]
    return np.linalg.norm(mapped - base, axis=1)


def rpy_deg(rot: np.ndarray) -> np.ndarray:
    """URDF roll, pitch, yaw (deg) of a rotation: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    pitch = math.atan2(-rot[2, 0], math.hypot(rot[0, 0], rot[1, 0]))
    if abs(math.cos(pitch)) < 1e-9:
        return np.degrees([0.0, pitch, math.atan2(-rot[0, 1], rot[1, 1])])
    return np.degrees([math.atan2(rot[2, 1], rot[2, 2]), pitch, math.atan2(rot[1, 0], rot[0, 0])])


def report(transform: np.ndarray, res: np.ndarray, scale: float, with_scale: bool) -> str:
    lines = ["# camera pose in the robot base frame (p_base = R p_cam + t), for config [robot]:"]
    rows = ", ".join("[" + ", ".join(f"{v:.6f}" for v in row) + "]" for row in transform)
    lines.append(f"camera_to_base = [{rows}]")
    xyz = ", ".join(f"{v:.4f}" for v in transform[:3, 3])
    rpy = ", ".join(f"{v:.3f}" for v in rpy_deg(transform[:3, :3]))
    lines.append(f"# or, with camera_to_base = []: camera_to_base_xyz_m = [{xyz}], camera_to_base_rpy_deg = [{rpy}]")
    if with_scale:
        lines.append(f"# fitted scale {scale:.5f} (1 = the depth scale agrees with the robot's)")
    lines.append(f"# residuals of pairs 1..{len(res)}, mm: " + " ".join(f"{r * 1e3:.2f}" for r in res))
    lines.append(f"# RMS {math.sqrt(float(np.mean(res**2))) * 1e3:.2f} mm, max {float(res.max()) * 1e3:.2f} mm "
                 f"(pair {int(res.argmax()) + 1})")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description="camera -> robot base transform from marker point pairs (Kabsch/Umeyama)")
    p.add_argument("pairs", help="CSV (cam x y z, base x y z per line, metres) or JSON")
    p.add_argument("--scale", action="store_true", help="also fit a scale (Umeyama), as a check of the depth scale")
    p.add_argument("--max-residual-mm", type=float, default=3.0, help="exit 1 if any pair is off by more (default 3)")
    args = p.parse_args(argv)
    if not (math.isfinite(args.max_residual_mm) and args.max_residual_mm > 0):
        print(f"calibrate_camera: error: --max-residual-mm must be a positive number of mm, got {args.max_residual_mm}",
              file=sys.stderr)
        return 2
    try:
        cam, base = read_pairs(args.pairs)
        transform, scale = solve(cam, base, args.scale)
    except CalibrationError as e:
        print(f"calibrate_camera: error: {e}", file=sys.stderr)
        return 2
    res = residuals(transform, cam, base, scale)
    print(report(transform, res, scale, args.scale))
    if float(res.max()) * 1e3 > args.max_residual_mm:
        print(f"calibrate_camera: pair {int(res.argmax()) + 1} (of {len(res)}, in file order) is off by {float(res.max()) * 1e3:.1f} mm "
              f"(> {args.max_residual_mm:g} mm): a marker mismatched or moved?", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
