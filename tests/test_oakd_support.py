"""Shared helpers for the OAK-D tests: seeded feed frames, a calibration saved to and loaded
from JSON, and a recording made through the real RecordMessage path. No device is touched."""

from __future__ import annotations

import datetime
import os
import re
from pathlib import Path

import depthai as dai
import numpy as np
import pytest

from drivers.camera.oakd import (
    FeedFrame,
    HostFeedSource,
    OakDCamera,
    OakDConfig,
    calibration_from_intrinsics,
)
from drivers.camera.oakd_pipeline import load_calibration

#: the calibrated colour camera: fx, fy, cx, cy at CALIB_SIZE (a 16:10 sensor mode)
CALIB_K = (1000.0, 1002.0, 642.0, 398.0)
CALIB_SIZE = (1280, 800)
W, H = 64, 40


def calibration(tmp_path: Path):
    """A CalibrationHandler for CAM_A written to JSON and read back, as a device file would be."""
    path = tmp_path / "device-calibration.json"
    calibration_from_intrinsics({"CAM_A": CALIB_K}, *CALIB_SIZE).eepromToJsonFile(str(path))
    return load_calibration(path)


def expected_intrinsics(width: int = W, height: int = H) -> np.ndarray:
    """Known answer: same aspect ratio, so every term scales by width / calibrated width."""
    s = width / CALIB_SIZE[0]
    assert abs(height / CALIB_SIZE[1] - s) < 1e-12
    fx, fy, cx, cy = CALIB_K
    return np.array([fx * s, fy * s, cx * s, cy * s])


def depth_for(seq: int, h: int = H, w: int = W, seed: int = 0) -> np.ndarray:
    """Depth in mm whose top-left pixel encodes the sequence number (so pairing can be checked)."""
    rng = np.random.default_rng(seed + seq)
    d = rng.integers(300, 2500, (h, w)).astype(np.uint16)
    d[rng.random((h, w)) < 0.05] = 0  # holes, as stereo has
    d[0, 0] = 1000 + seq
    return d


def feed(
    count: int, *, start_seq: int = 100, t0_s: float = 50.0, fps: float = 30.0, seed: int = 0,
    knobs: dict[int, dict] | None = None,
) -> list[FeedFrame]:
    """``count`` seeded frames at ``fps``; ``knobs[i]`` sets FeedFrame fault fields of frame i."""
    knobs = knobs or {}
    rng = np.random.default_rng(seed)
    frames = []
    for i in range(count):
        seq = start_seq + i
        frames.append(
            FeedFrame(
                rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
                depth=depth_for(seq, seed=seed),
                timestamp_s=t0_s + i / fps,
                sequence=seq,
                **knobs.get(i, {}),
            )
        )
    return frames


def feed_camera(tmp_path: Path, frames: list[FeedFrame], *, fps: float = 30.0, **cfg) -> OakDCamera:
    opts = {"width": W, "height": H, "fps": fps, "latest_only": False, "queue_size": 64, **cfg}
    source = HostFeedSource(frames, width=W, height=H, calibration=calibration(tmp_path), fps=fps)
    return OakDCamera(OakDConfig(**opts), source=source)


def make_recording(tmp_path: Path, count: int = 12, fps: float = 30.0) -> tuple[Path, list]:
    """Record ``count`` frames from a host feed with RecordMessage; returns (folder, frames read live)."""
    folder = tmp_path / "rec"
    cam = feed_camera(tmp_path, feed(count, fps=fps), fps=fps, record_dir=str(folder))
    with cam:
        live = [cam.read(5.0) for _ in range(count)]
    return folder, live


def device_info(name, status, dev_id=""):
    return dai.DeviceInfo(
        name, dev_id, dai.XLinkDeviceState.X_LINK_UNBOOTED, dai.XLinkProtocol.X_LINK_USB_VSC,
        dai.XLinkPlatform.X_LINK_MYRIAD_X, status,
    )


class UncalibratedDevice:
    """A connected device whose EEPROM holds no calibration (depthai then returns an empty handler)."""

    def __init__(self):
        self.closed = False

    def getDeviceId(self):
        return "14442C10"

    def readCalibration(self):
        return dai.CalibrationHandler()

    def close(self):
        self.closed = True


class NoDevices:
    """Stands in for depthai's device search, so open() runs its real code with no discovery.

    ``device``, if given, is what connecting to a found device returns (else it raises ``device_error``).
    """

    def __init__(self, infos=(), device_error: str | None = None, device=None):
        self.infos, self.device_error, self.searches = list(infos), device_error, 0
        self.opened = device

    def install(self, monkeypatch):
        def search():
            self.searches += 1
            return self.infos

        def device(*args, **kwargs):
            if self.opened is not None:
                return self.opened
            raise RuntimeError(self.device_error or "unexpected device open in a test")

        monkeypatch.setattr(dai.Device, "getAllConnectedDevices", staticmethod(search))
        monkeypatch.setattr(dai, "Device", type("NoDevice", (), {"getAllConnectedDevices": staticmethod(search),
                                                               "__new__": lambda cls, *a, **k: device()}))
        return self


# ---------------------------------------------------------------- depthai's real signatures, without a device


def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets (pybind signatures: ``tuple[int, int]``, ``<Enum.X: 0>``, ``(640, 400)``)."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "([<":
            depth += 1
        elif ch in ")]>":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur.strip())
            cur = ""
        else:
            cur += ch
    if cur.strip():
        parts.append(cur.strip())
    return parts


def pybind_overloads(func, name: str) -> list[tuple[list[tuple[str, str, bool]], str]]:
    """[(params [(name, type, has_default)] without self, return type)] from a pybind11 docstring."""
    out = []
    for line in (func.__doc__ or "").splitlines():
        m = re.match(rf"^(?:\d+\. )?{re.escape(name)}\((.*)\) -> (.+)$", line.strip())
        if not m or m.group(1) == "*args, **kwargs":
            continue
        params = []
        for p in _split_top(m.group(1))[1:]:  # [0] is self
            pname, _, rest = p.partition(": ")
            ptype, eq, _ = rest.partition(" = ")
            params.append((pname, ptype.strip(), bool(eq)))
        out.append((params, m.group(2).strip()))
    return out


def _resolve(type_name: str):
    if not type_name.startswith("depthai."):
        return None
    obj = dai
    for part in type_name.split(".")[1:]:
        obj = getattr(obj, part)
    return obj


def value_matches(value, type_name: str) -> bool:
    """Whether pybind11 would accept ``value`` for a parameter annotated ``type_name``."""
    t = type_name.strip()
    if t.startswith("Optional[") and t.endswith("]"):
        return value is None or value_matches(value, t[9:-1])
    if t.startswith("tuple[") and t.endswith("]"):
        items = _split_top(t[6:-1])
        return isinstance(value, tuple) and len(value) == len(items) and all(map(value_matches, value, items))
    if t == "bool":
        return isinstance(value, bool)
    if t == "int":
        return isinstance(value, int) and not isinstance(value, bool)
    if t == "float":
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if t == "str":
        return isinstance(value, str)
    if t == "os.PathLike":
        return isinstance(value, (str, os.PathLike))
    if t == "datetime.timedelta":
        return isinstance(value, datetime.timedelta)
    cls = _resolve(t)
    if cls is None:
        raise AssertionError(f"the signature check does not know the type {t!r}")
    if isinstance(value, Fake):
        return issubclass(value.dai_type, cls)
    return isinstance(value, cls)


def bind(func, name: str, args: tuple, kwargs: dict) -> str:
    """The return type of the overload that accepts (args, kwargs); AssertionError naming the call otherwise."""
    overloads = pybind_overloads(func, name)
    assert overloads, f"{name}: no signature in its docstring"
    for params, ret in overloads:
        names = [p[0] for p in params]
        if len(args) > len(params) or any(k not in names[len(args):] for k in kwargs):
            continue
        given = dict(zip(names, args)) | kwargs
        if any(not has_default and n not in given for n, _, has_default in params):
            continue
        if all(value_matches(given[n], t) for n, t, _ in params if n in given):
            return ret
    shown = ", ".join([repr(a) for a in args] + [f"{k}={v!r}" for k, v in kwargs.items()])
    raise AssertionError(f"no overload of {name} accepts ({shown}); depthai has: {[o[0] for o in overloads]}")


class Fake:
    """A depthai object of class ``dai_type`` whose every method call is checked against the real signature."""

    def __init__(self, dai_type, log: list):
        self.dai_type, self._log = dai_type, log
        self.configs: dict = {}  # the real config objects handed out, by property name

    def __repr__(self) -> str:
        return f"Fake({self.dai_type.__name__})"

    def __getattr__(self, name: str):
        attr = getattr(self.dai_type, name, None)
        assert attr is not None, f"{self.dai_type.__qualname__} has no attribute {name!r}"
        if isinstance(attr, property):  # an input, output or config: its type from the getter's signature
            ret = re.search(r"-> (\S+)", attr.fget.__doc__ or "")
            cls = _resolve(ret.group(1)) if ret else None
            assert cls is not None, f"{self.dai_type.__qualname__}.{name}: unknown property type"
            if cls is dai.StereoDepthConfig:
                return self.configs.setdefault(name, dai.StereoDepthConfig())  # the real object: typos raise
            return Fake(cls, self._log)

        def call(*args, **kwargs):
            ret = bind(attr, name, args, kwargs)
            self._log.append((self.dai_type, name, args, kwargs))
            cls = _resolve(ret)
            return None if cls is None else (self if cls is self.dai_type else Fake(cls, self._log))

        return call


class SignaturePipeline:
    """Stands in for a ``dai.Pipeline`` with a device: ``create(cls)`` gives a :class:`Fake` of the node."""

    def __init__(self):
        self.log: list = []
        self.nodes: list[Fake] = []

    def create(self, cls):
        assert issubclass(cls, dai.Node), f"{cls} is not a depthai node"
        self.log.append((dai.Pipeline, "create", (cls,), {}))
        node = Fake(cls, self.log)
        self.nodes.append(node)
        return node

    def stereo_configs(self):
        """The real StereoDepthConfig objects handed out as ``initialConfig`` of StereoDepth nodes."""
        return [n.configs["initialConfig"] for n in self.nodes if n.dai_type is dai.node.StereoDepth and n.configs]


# ---------------------------------------------------------------- the discovery guard

#: depthai calls that search for devices (USB, and a UDP broadcast to 255.255.255.255:11491)
DISCOVERY_CALLS = (
    (dai.DeviceBase, ("getAllAvailableDevices", "getAllConnectedDevices", "getAnyAvailableDevice", "getDeviceById",
                      "getDeviceByIdOrName", "getFirstAvailableDevice")),
    (dai.Device, ("getAllAvailableDevices", "getAllConnectedDevices", "getAnyAvailableDevice", "getDeviceById",
                  "getDeviceByIdOrName", "getFirstAvailableDevice")),
    (dai.DeviceBootloader, ("getAllAvailableDevices", "getFirstAvailableDevice")),
    (dai.XLinkConnection, ("getAllConnectedDevices", "getDeviceById", "getFirstDevice")),
)


def _refuse(what: str):
    def refused(*args, **kwargs):
        raise AssertionError(f"network rule: {what} searches for devices; never in a test")

    refused.refuses_discovery = True
    return refused


class HostOnlyPipeline(dai.Pipeline):
    """``dai.Pipeline`` that refuses an implicit device (which would search for one)."""

    def __init__(self, *args, **kwargs):
        implicit = args[0] if args else kwargs.get("createImplicitDevice", True)
        if implicit is True:
            raise AssertionError("network rule: dai.Pipeline() with an implicit device searches for devices; "
                                 "use dai.Pipeline(False) in a test")
        super().__init__(*args, **kwargs)


@pytest.fixture(autouse=True)
def no_device_discovery(monkeypatch):
    """Autouse in every OAK-D test module: a test that would search for a device fails instead."""
    for cls, names in DISCOVERY_CALLS:
        for name in names:
            monkeypatch.setattr(cls, name, staticmethod(_refuse(f"dai.{cls.__name__}.{name}()")))
    monkeypatch.setattr(dai, "Pipeline", HostOnlyPipeline)
    monkeypatch.setattr(dai.Device, "__init__", _refuse("dai.Device()"))
    yield
