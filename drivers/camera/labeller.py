"""The seam through which body-part labels reach frames from cameras that have none.

The perception pipeline needs a label image (``RGBDFrame.labels`` + ``label_names``, PCL
people module names). The replay and synthetic cameras deliver one; the OAK-D does not: its
frames carry ``labels=None``, and planning refuses them with a clear error. A *labeller*
fills the gap: any object with

    label_names: tuple[str, ...]
    def label(self, frame: RGBDFrame) -> RGBDFrame   # the same frame with labels set

registered by name in :data:`LABELLERS` (lazily imported, like the cameras) and chosen in
config with ``[camera] labeller = "<name>"``; its options live in ``[labeller.<name>]``.
:func:`camera_from_config` builds the configured camera and, when a labeller is chosen,
wraps it in :class:`LabelledCamera`. See docs/camera-labels.md.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

from drivers.camera.base import Camera, CameraError, RGBDFrame, create_camera


class LabellerError(CameraError):
    """A labeller cannot be built, or it returned a frame that breaks the frame contract."""


@runtime_checkable
class Labeller(Protocol):
    """Adds body-part labels to a frame (see the module docstring)."""

    label_names: tuple[str, ...]

    def label(self, frame: RGBDFrame) -> RGBDFrame: ...


#: name -> (module, class with ``from_config(options)``); each labeller adds its entry
LABELLERS: dict[str, tuple[str, str]] = {}


def create_labeller(name: str, options: Mapping[str, Any] | None = None) -> Labeller | None:
    """The labeller called ``name`` built from its options, or None for ``""`` (no labeller)."""
    if not name:
        return None
    try:
        module, cls = LABELLERS[name]
    except KeyError:
        known = ", ".join(sorted(LABELLERS)) or "none is available yet"
        raise LabellerError(f"unknown labeller '{name}' in [camera] labeller (known: {known})") from None
    return getattr(importlib.import_module(module), cls).from_config(dict(options or {}))


class LabelledCamera(Camera):
    """A camera whose frames pass through a labeller; open/close go to the wrapped camera."""

    def __init__(self, camera: Camera, labeller: Labeller) -> None:
        super().__init__()
        self.camera = camera
        self.labeller = labeller
        self.name = camera.name

    def _open(self) -> None:
        self.camera.open()

    def _close(self) -> None:
        self.camera.close()

    def _read(self, timeout_s: float | None) -> RGBDFrame:
        frame = self.camera.read(timeout_s)
        try:
            labelled = self.labeller.label(frame)
        except CameraError:
            raise
        except Exception as e:  # a failing labeller is a camera fault (the daemon stops safely), not a crash
            raise LabellerError(f"{type(self.labeller).__name__} failed on {frame.source}: {type(e).__name__}: {e}") from e
        if not isinstance(labelled, RGBDFrame) or labelled.labels is None:
            raise LabellerError(f"{type(self.labeller).__name__} returned a frame without labels ({frame.source})")
        try:
            return labelled.validate(f"{frame.source} (labelled)")
        except CameraError as e:
            raise LabellerError(str(e)) from None


def camera_from_config(cfg: Mapping[str, Any], driver: str | None = None) -> Camera:
    """The camera of the merged config (``[camera] driver``, or ``driver``), labelled if configured.

    Not opened: the caller opens it (device discovery happens only then).
    """
    section = cfg.get("camera", {})
    name = driver or section.get("driver", "")
    if not name:
        raise CameraError("no camera driver configured ([camera] driver)")
    camera = create_camera(name, section.get(name, {}))
    labeller_name = section.get("labeller", "")
    labeller = create_labeller(labeller_name, cfg.get("labeller", {}).get(labeller_name, {}))
    return camera if labeller is None else LabelledCamera(camera, labeller)
