"""A rig's camera calibration: the file a lab keeps beside its rig, validated before anything moves.

A lab calibrates its overhead RGB-D camera once (intrinsics from the vendor or a checkerboard,
camera-to-world extrinsics from a hand-eye calibration) and measures the table plane. FoldLoop's
world frame is fixed (DESIGN section 6: metres, z up, table at z = 0), so the calibration says
where the camera sits in *that* frame, and the table plane it records is a measured refinement of
z = 0 (a few millimetres, a small tilt), not a different frame. The file is YAML or JSON::

    camera:
      width: 640
      height: 480
      intrinsics: [[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]]
      extrinsics:            # camera-to-world (OpenCV camera: x right, y down, z along the view)
        - [1.0, 0.0, 0.0, 0.0]
        - [0.0, -1.0, 0.0, 0.0]
        - [0.0, 0.0, -1.0, 1.8]
        - [0.0, 0.0, 0.0, 1.0]
    table:                   # normal . x = offset, world frame (optional: z = 0)
      normal: [0.0, 0.0, 1.0]
      offset: 0.0
    workspace:               # where the garment may be, world frame (optional)
      min: [-1.0, -1.0, -0.02]
      max: [1.0, 1.0, 0.6]

The segmenter removes the table by this plane instead of fitting one, ``foldloop rig check``
compares it with the table it sees in the depth, and every sample logged with a calibration
records its table plane and which file it came from (``Calibration.sample_fields``).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robot_worker.segment import SegmentConfig, segment_garment
from store.errors import InvalidInput

# how far the measured table may be from FoldLoop's z = 0 before the world frame is wrong
MAX_TABLE_OFFSET_M = 0.03
MAX_TABLE_TILT_DEG = 5.0
ROTATION_TOLERANCE = 1e-3  # |R R^T - I| and |det R - 1| of a camera-to-world rotation


class CameraCalibration(BaseModel):
    """The camera's image size, pinhole intrinsics (3 x 3) and camera-to-world extrinsics (4 x 4)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    intrinsics: tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]
    extrinsics: tuple[tuple[float, float, float, float], tuple[float, float, float, float],
                      tuple[float, float, float, float], tuple[float, float, float, float]]

    @model_validator(mode="after")
    def _sane(self) -> CameraCalibration:
        problem = intrinsics_problem(np.array(self.intrinsics), self.width, self.height) \
            or extrinsics_problem(np.array(self.extrinsics))
        if problem:
            raise ValueError(problem)
        return self


class TablePlane(BaseModel):
    """The table as ``normal . x = offset`` in the world frame (the normal points up)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0

    @model_validator(mode="after")
    def _near_z0(self) -> TablePlane:
        normal = np.array(self.normal)
        length = float(np.linalg.norm(normal))
        if length < 1e-6:
            raise ValueError("the table's normal must not be zero")
        tilt = float(np.degrees(np.arccos(np.clip(normal[2] / length, -1.0, 1.0))))
        if tilt > MAX_TABLE_TILT_DEG:
            raise ValueError(f"the table's normal is {tilt:.1f} deg from world +z (at most {MAX_TABLE_TILT_DEG}): "
                             "FoldLoop's world frame has z up from the table; fix the extrinsics' frame")
        if abs(self.offset / length) > MAX_TABLE_OFFSET_M:
            raise ValueError(f"the table lies {self.offset / length:+.3f} m from z = 0 (at most {MAX_TABLE_OFFSET_M}): "
                             "FoldLoop's world frame puts the table at z = 0; move the world origin onto the table")
        return self


class Workspace(BaseModel):
    """The box (world frame, metres) the garment must stay in; primitives outside it are refused."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    min: tuple[float, float, float] = (-1.0, -1.0, -0.02)
    max: tuple[float, float, float] = (1.0, 1.0, 0.6)

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        if not all(low < high for low, high in zip(self.min, self.max)):
            raise ValueError(f"the workspace's min {list(self.min)} must be below its max {list(self.max)} on every axis")
        return self


class Calibration(BaseModel):
    """A validated calibration file; ``source`` and ``sha256`` say which file, for the samples."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    camera: CameraCalibration
    table: TablePlane = TablePlane()
    workspace: Workspace = Workspace()
    source: str = Field(default="", exclude=True)
    sha256: str = Field(default="", exclude=True)

    @property
    def intrinsics(self) -> np.ndarray:
        return np.array(self.camera.intrinsics, dtype=float)

    @property
    def extrinsics(self) -> np.ndarray:
        return np.array(self.camera.extrinsics, dtype=float)

    @property
    def plane(self) -> np.ndarray:
        """(4,) ``(a, b, c, d)`` with ``a x + b y + c z + d = 0``, unit normal pointing up."""
        normal = np.array(self.table.normal, dtype=float)
        length = float(np.linalg.norm(normal))
        return np.append(normal / length, 0.0 - self.table.offset / length)  # 0.0 - : no -0.0 in the samples

    def height_above_table(self, points: np.ndarray) -> np.ndarray:
        """(N,) signed distance (m) of world-frame points (N, 3) above the table plane."""
        plane = self.plane
        return np.asarray(points, dtype=float) @ plane[:3] + plane[3]

    def in_workspace(self, points: np.ndarray) -> np.ndarray:
        """(N,) whether each world-frame point (N, 3) (or one point (3,)) lies in the workspace box."""
        points = np.asarray(points, dtype=float)
        return np.all((points >= self.workspace.min) & (points <= self.workspace.max), axis=-1)

    def segment(self, rgb: np.ndarray, depth: np.ndarray, config: SegmentConfig = SegmentConfig()) -> np.ndarray:
        """(H, W) garment mask of a frame of this camera, the table removed by the calibrated plane."""
        if depth.shape != (self.camera.height, self.camera.width):
            raise InvalidInput(f"the camera gave a {depth.shape[1]} x {depth.shape[0]} depth image; the calibration "
                               f"is for {self.camera.width} x {self.camera.height}")
        return segment_garment(rgb, depth, self.intrinsics, self.extrinsics, config, table_plane=self.plane)

    def sample_fields(self) -> dict[str, Any]:
        """What a logged sample records of the calibration beside the frame's camera fields."""
        return {"table_plane": self.plane.tolist(), "calibration": {"file": self.source, "sha256": self.sha256}}


def intrinsics_problem(intrinsics: np.ndarray, width: int, height: int) -> str:
    """Why a pinhole matrix is not a camera's of a ``width`` x ``height`` image ("" when it is)."""
    if intrinsics.shape != (3, 3) or not np.all(np.isfinite(intrinsics)):
        return f"intrinsics must be a finite 3 x 3 matrix, got shape {intrinsics.shape}"
    if not np.allclose(intrinsics[2], [0.0, 0.0, 1.0]) or intrinsics[1, 0] != 0.0:
        return f"intrinsics must be [[fx, s, cx], [0, fy, cy], [0, 0, 1]], got {intrinsics.tolist()}"
    if intrinsics[0, 0] <= 0 or intrinsics[1, 1] <= 0:
        return f"focal lengths must be > 0 pixels, got fx {intrinsics[0, 0]}, fy {intrinsics[1, 1]}"
    if not (0 < intrinsics[0, 2] < width and 0 < intrinsics[1, 2] < height):
        return (f"the principal point ({intrinsics[0, 2]}, {intrinsics[1, 2]}) lies outside the "
                f"{width} x {height} image")
    return ""


def extrinsics_problem(extrinsics: np.ndarray) -> str:
    """Why a 4 x 4 matrix is not the pose of a camera above the table looking down ("" when it is)."""
    if extrinsics.shape != (4, 4) or not np.all(np.isfinite(extrinsics)):
        return f"extrinsics must be a finite 4 x 4 matrix, got shape {extrinsics.shape}"
    rotation = extrinsics[:3, :3]
    if not np.allclose(extrinsics[3], [0.0, 0.0, 0.0, 1.0]):
        return f"the extrinsics' last row must be [0, 0, 0, 1], got {extrinsics[3].tolist()}"
    if (np.abs(rotation @ rotation.T - np.eye(3)).max() > ROTATION_TOLERANCE
            or abs(np.linalg.det(rotation) - 1.0) > ROTATION_TOLERANCE):
        return "the extrinsics' rotation is not a rotation (R R^T = I, det R = 1)"
    if extrinsics[2, 3] <= 0.2:
        return f"the camera sits {extrinsics[2, 3]:.2f} m above the table; it must look down from above it"
    if rotation[2, 2] > -0.5:  # the optical axis (camera z) in the world frame must point down
        return ("the camera does not look down at the table (its optical axis in the world frame is "
                f"{np.round(rotation[:, 2], 3).tolist()}): extrinsics must be camera-to-world")
    return ""


def _parse(path: Path, text: bytes) -> Any:
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return yaml.safe_load(text)
    if suffix == ".json":
        return json.loads(text)
    raise InvalidInput(f"a calibration is a .yaml, .yml or .json file, not {path.name}")


def load_calibration(path: Path) -> Calibration:
    """The calibration in ``path`` (.yaml, .yml or .json); InvalidInput in one line naming the
    file and the first thing wrong."""
    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as error:
        raise InvalidInput(f"cannot read the calibration {path}: {error.strerror or error}") from None
    try:
        data = _parse(path, text)
    except (yaml.YAMLError, ValueError) as error:  # json's JSONDecodeError is a ValueError
        raise InvalidInput(f"{path} does not parse: {str(error).splitlines()[0]}") from None
    if not isinstance(data, dict):
        raise InvalidInput(f"{path} must hold a mapping with camera (and optionally table, workspace)")
    try:
        return Calibration.model_validate({**data, "source": path.name, "sha256": hashlib.sha256(text).hexdigest()})
    except ValidationError as error:
        first = error.errors()[0]
        where = ".".join(str(part) for part in first["loc"]) or "the file"
        raise InvalidInput(f"{path}: {where}: {first['msg'].removeprefix('Value error, ')}") from None
