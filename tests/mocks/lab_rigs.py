"""Rig factories for the rig backend's tests, named as a lab names its own (``mocks.lab_rigs:coarse``).

``coarse`` is ``examples/lab_rig.py``'s ``LabRig`` as it ships, on the simulator standing in for
the camera and the arms, made fast for tests (a 3.5 cm cloth grid, the calibration's small
camera): its frames are segmented from RGB-D with the calibration, it has no NOCS and no
metrics. The others are that rig broken in one way each, for ``foldloop rig check``.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import yaml

from examples.lab_rig import LabRig, simulated_hardware
from robot_worker.rig_factory import RigSettings
from robot_worker.sim.camera import Camera

SPACING = 0.035
EVENTS: list[str] = []  # "connect" and "close", in order, of every CountingLabRig


def calibration_file(folder: Path, *, scale: float = 0.25, table_offset: float = 0.0, suffix: str = ".yaml") -> Path:
    """A calibration file of the simulated camera at ``scale`` of 640 x 480 (as the worker's
    ``image_scale``), with the table plane at ``table_offset`` (m)."""
    camera = Camera(width=round(640 * scale), height_px=round(480 * scale), focal=525.0 * scale)
    data = {"camera": {"width": camera.width, "height": camera.height_px, "intrinsics": camera.intrinsics.tolist(),
                       "extrinsics": camera.extrinsics.tolist()},
            "table": {"normal": [0.0, 0.0, 1.0], "offset": table_offset}}
    path = folder / f"calibration{suffix}"
    path.write_text(json.dumps(data) if suffix == ".json" else yaml.safe_dump(data))
    return path


class CountingLabRig(LabRig):
    """The example's rig, recording when it is connected and closed (in ``EVENTS``)."""

    def connect(self) -> None:
        super().connect()
        EVENTS.append("connect")

    def close(self) -> None:
        super().close()
        EVENTS.append("close")


def coarse(settings: RigSettings) -> LabRig:
    if settings.calibration is None:
        raise ValueError("these test rigs need --calibration (calibration_file)")
    camera, arms = simulated_hardware(settings.calibration, spacing=SPACING)
    return CountingLabRig(camera, arms, settings.calibration)


class _FlatPoints(CountingLabRig):
    def observe(self):
        frame = super().observe()
        return dataclasses.replace(frame, points_xyz=frame.points_xyz[:, :2])


def points_2d(settings: RigSettings) -> LabRig:
    """Its points are (N, 2): x and y only."""
    rig = coarse(settings)
    return _FlatPoints(rig.camera, rig.arms, rig.calibration)


class _Unplugged(CountingLabRig):
    def observe(self):
        raise RuntimeError("camera not found on USB 2-1")


def unplugged_camera(settings: RigSettings) -> LabRig:
    """Its camera raises on every capture."""
    rig = coarse(settings)
    return _Unplugged(rig.camera, rig.arms, rig.calibration)


class _NoDrag:
    def __init__(self, rig: LabRig) -> None:
        self.rig = rig

    def __getattr__(self, name: str):
        if name == "drag":
            raise AttributeError(name)
        return getattr(self.rig, name)


def no_drag(settings: RigSettings) -> _NoDrag:
    """A rig without a drag primitive."""
    return _NoDrag(coarse(settings))


def camera_above_calibration(settings: RigSettings) -> LabRig:
    """Its camera hangs 5 cm higher than the calibration file says (a hand-eye calibration gone
    stale): frames are built with the file's extrinsics, so the table seems 5 cm too low."""
    if settings.calibration is None:
        raise ValueError("these test rigs need --calibration (calibration_file)")
    extrinsics = settings.calibration.extrinsics
    extrinsics[2, 3] += 0.05
    moved = settings.calibration.model_copy(update={"camera": settings.calibration.camera.model_copy(
        update={"extrinsics": tuple(map(tuple, extrinsics.tolist()))})})
    camera, arms = simulated_hardware(moved, spacing=SPACING)
    return CountingLabRig(camera, arms, settings.calibration)
