"""Sample arrays to Foxglove protobuf messages and back.

The lossless encoders (point cloud, raw images) have a decoder beside them that gives back the
exact array, dtype and shape included; the viewing encoders (JPEG, 16-bit millimetre depth,
scene entities) only go one way. Points and transforms are in the world frame (metres, z up);
images are in the camera frame, row-major, RGB channel order.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LinePrimitive_pb2 import LinePrimitive
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from google.protobuf.timestamp_pb2 import Timestamp
from viser.transforms import SO3

from export.schemas import CAMERA_FRAME, WORLD_FRAME

JPEG_QUALITY = 90
SPHERE_DIAMETER_M = 0.02
LINE_THICKNESS_M = 0.005
RGBA = tuple[float, float, float, float]

_FLOAT32 = PackedElementField.NumericType.FLOAT32
_UINT8 = PackedElementField.NumericType.UINT8
_NUMPY_OF_FIELD = {
    PackedElementField.NumericType.UINT8: "u1",
    PackedElementField.NumericType.INT8: "i1",
    PackedElementField.NumericType.UINT16: "<u2",
    PackedElementField.NumericType.INT16: "<i2",
    PackedElementField.NumericType.UINT32: "<u4",
    PackedElementField.NumericType.INT32: "<i4",
    PackedElementField.NumericType.FLOAT32: "<f4",
    PackedElementField.NumericType.FLOAT64: "<f8",
}
# RawImage encoding -> (numpy dtype, channels)
_RAW_ENCODINGS: dict[str, tuple[str, int]] = {"rgb8": ("u1", 3), "32FC1": ("<f4", 1), "mono8": ("u1", 1), "16UC1": ("<u2", 1)}


class FormatError(ValueError):
    """A message whose content does not describe an array the export writes."""


def timestamp(nanoseconds: int) -> Timestamp:
    stamp = Timestamp()
    stamp.FromNanoseconds(nanoseconds)
    return stamp


def _identity_pose() -> Pose:
    pose = Pose()
    pose.orientation.w = 1.0
    return pose


# ---------------------------------------------------------------- point cloud (lossless)


def point_cloud(xyz: np.ndarray, rgb: np.ndarray | None, stamp_ns: int) -> PointCloud:
    """``xyz`` (N, 3) float32 world points and optional ``rgb`` (N, 3) uint8 colours as a
    ``foxglove.PointCloud`` (alpha 255) in the world frame."""
    if xyz.dtype != np.float32 or xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"xyz must be (N, 3) float32, got {xyz.shape} {xyz.dtype}")
    if rgb is not None and (rgb.dtype != np.uint8 or rgb.shape != xyz.shape):
        raise ValueError(f"rgb must be {xyz.shape} uint8 like xyz, got {rgb.shape} {rgb.dtype}")
    columns = [np.ascontiguousarray(xyz, dtype="<f4").view(np.uint8)]  # (N, 12) bytes of x, y, z
    fields = [PackedElementField(name=name, offset=4 * i, type=_FLOAT32) for i, name in enumerate("xyz")]
    if rgb is not None:
        columns += [rgb, np.full((len(xyz), 1), 255, np.uint8)]  # (N, 3) colour, (N, 1) alpha
        fields += [PackedElementField(name=name, offset=12 + i, type=_UINT8) for i, name in enumerate("rgba")]
    points = np.hstack(columns)  # (N, 12) or (N, 16) little-endian records
    return PointCloud(
        timestamp=timestamp(stamp_ns),
        frame_id=WORLD_FRAME,
        pose=_identity_pose(),
        point_stride=points.shape[1],
        fields=fields,
        data=points.tobytes(),
    )


def read_point_cloud(message: PointCloud) -> dict[str, np.ndarray]:
    """The exact ``xyz`` (N, 3) float32 and, when the cloud has colour, ``rgb`` (N, 3) uint8."""
    fields = {field.name: field for field in message.fields}
    if any(name not in fields for name in "xyz") or message.point_stride <= 0:
        raise FormatError("point cloud lacks x, y, z fields")
    if len(message.data) % message.point_stride:
        raise FormatError(f"point cloud data ({len(message.data)} bytes) is not a whole number of points")
    layout = np.dtype(
        {
            "names": list(fields),
            "formats": [_NUMPY_OF_FIELD[field.type] for field in fields.values()],
            "offsets": [field.offset for field in fields.values()],
            "itemsize": message.point_stride,
        }
    )
    points = np.frombuffer(message.data, layout)  # (N,) records
    arrays = {"xyz": np.column_stack([points["x"], points["y"], points["z"]]).astype(np.float32, copy=False)}
    if all(name in fields for name in "rgb"):
        arrays["rgb"] = np.column_stack([points["r"], points["g"], points["b"]]).astype(np.uint8, copy=False)
    return arrays


# ---------------------------------------------------------------- images


def raw_image(array: np.ndarray, encoding: str, stamp_ns: int) -> RawImage:
    """A ``foxglove.RawImage`` whose pixels are exactly ``array``: rgb8 (H, W, 3) uint8,
    32FC1 (H, W) float32, mono8 (H, W) uint8 or 16UC1 (H, W) uint16."""
    dtype, channels = _RAW_ENCODINGS[encoding]
    expected_ndim = 3 if channels > 1 else 2
    if array.ndim != expected_ndim or (channels > 1 and array.shape[2] != channels) or array.dtype != np.dtype(dtype):
        raise ValueError(f"{encoding} needs {'(H, W, 3)' if channels > 1 else '(H, W)'} {np.dtype(dtype)}, got {array.shape} {array.dtype}")
    height, width = array.shape[:2]
    return RawImage(
        timestamp=timestamp(stamp_ns),
        frame_id=CAMERA_FRAME,
        width=width,
        height=height,
        encoding=encoding,
        step=width * channels * np.dtype(dtype).itemsize,
        data=array.tobytes(),  # C order whatever the layout
    )


def read_raw_image(message: RawImage) -> np.ndarray:
    """The pixels as written: (H, W, 3) for rgb8, (H, W) otherwise."""
    if message.encoding not in _RAW_ENCODINGS:
        raise FormatError(f"raw image encoding {message.encoding!r} is not one the export writes")
    dtype, channels = _RAW_ENCODINGS[message.encoding]
    row_bytes = message.width * channels * np.dtype(dtype).itemsize
    if message.step != row_bytes or len(message.data) != row_bytes * message.height:
        raise FormatError(f"{message.encoding} image of {message.width}x{message.height} has {len(message.data)} bytes")
    shape = (message.height, message.width, channels) if channels > 1 else (message.height, message.width)
    return np.frombuffer(message.data, dtype).reshape(shape).copy()


def mask_image(mask: np.ndarray, stamp_ns: int) -> RawImage:
    """A (H, W) bool mask as mono8, 0 and 255, so it is visible as it is and exact to read."""
    if mask.dtype != np.bool_ or mask.ndim != 2:
        raise ValueError(f"mask must be (H, W) bool, got {mask.shape} {mask.dtype}")
    return raw_image(mask.view(np.uint8) * np.uint8(255), "mono8", stamp_ns)


def read_mask(message: RawImage) -> np.ndarray:
    if message.encoding != "mono8":
        raise FormatError(f"a mask is mono8, got {message.encoding!r}")
    return read_raw_image(message) != 0


def depth_millimetres(depth: np.ndarray, stamp_ns: int) -> RawImage:
    """A (H, W) float32 depth in metres as 16UC1 millimetres for viewing (0 where unknown)."""
    if depth.ndim != 2:
        raise ValueError(f"depth must be (H, W), got {depth.shape}")
    millimetres = depth * np.float32(1000.0)  # (H, W) float32, a new array worked on in place
    np.rint(millimetres, out=millimetres)
    millimetres[~np.isfinite(millimetres)] = 0.0
    np.clip(millimetres, 0.0, 65535.0, out=millimetres)
    return raw_image(millimetres.astype("<u2"), "16UC1", stamp_ns)


def jpeg_image(image: np.ndarray, stamp_ns: int) -> CompressedImage:
    """A (H, W, 3) uint8 RGB image as JPEG for viewing."""
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be (H, W, 3) uint8, got {image.shape} {image.dtype}")
    ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray(image[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise ValueError("OpenCV could not encode the image as JPEG")
    return CompressedImage(timestamp=timestamp(stamp_ns), frame_id=CAMERA_FRAME, data=encoded.tobytes(), format="jpeg")


# ---------------------------------------------------------------- camera


def calibration(intrinsics: np.ndarray, width: int, height: int, stamp_ns: int) -> CameraCalibration:
    """A pinhole camera without distortion; ``intrinsics`` is the 3x3 K."""
    if intrinsics.shape != (3, 3):
        raise ValueError(f"intrinsics must be 3x3, got {intrinsics.shape}")
    projection = np.hstack([intrinsics, np.zeros((3, 1))])  # (3, 4) P = [K | 0]
    return CameraCalibration(
        timestamp=timestamp(stamp_ns),
        frame_id=CAMERA_FRAME,
        width=int(width),
        height=int(height),
        distortion_model="plumb_bob",
        D=[0.0] * 5,
        K=intrinsics.astype(float).ravel().tolist(),
        R=np.eye(3).ravel().tolist(),
        P=projection.astype(float).ravel().tolist(),
    )


def quaternion(rotation: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w), Foxglove's order, of a 3x3 rotation matrix (viser's SO3; it stores wxyz)."""
    if rotation.shape != (3, 3):
        raise ValueError(f"a rotation is 3x3, got {rotation.shape}")
    w, x, y, z = (float(v) for v in SO3.from_matrix(rotation).wxyz)
    return x, y, z, w


def camera_transform(extrinsics: np.ndarray, stamp_ns: int) -> FrameTransform:
    """The camera's pose in the world: ``extrinsics`` is the 4x4 camera-to-world matrix."""
    if extrinsics.shape != (4, 4):
        raise ValueError(f"extrinsics must be 4x4, got {extrinsics.shape}")
    transform = FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=WORLD_FRAME, child_frame_id=CAMERA_FRAME)
    transform.translation.x, transform.translation.y, transform.translation.z = (float(v) for v in extrinsics[:3, 3])
    rotation = transform.rotation
    rotation.x, rotation.y, rotation.z, rotation.w = quaternion(extrinsics[:3, :3])
    return transform


# ---------------------------------------------------------------- scene


def labelled_points(
    entity_id: str,
    points: np.ndarray,
    labels: Sequence[str],
    color: RGBA,
    stamp_ns: int,
    *,
    lines: Sequence[tuple[int, int]] = (),
) -> SceneEntity:
    """Spheres at ``points`` (M, 3) world, each with its text label, and a line for each
    (i, j) index pair in ``lines``."""
    if points.ndim != 2 or points.shape[1] != 3 or len(labels) != len(points):
        raise ValueError(f"need (M, 3) points and M labels, got {points.shape} and {len(labels)}")
    entity = SceneEntity(timestamp=timestamp(stamp_ns), frame_id=WORLD_FRAME, id=entity_id)
    rgba = Color(r=color[0], g=color[1], b=color[2], a=color[3])
    for point, label in zip(points.tolist(), labels):
        sphere = SpherePrimitive(color=rgba)
        sphere.pose.position.x, sphere.pose.position.y, sphere.pose.position.z = point
        sphere.pose.orientation.w = 1.0
        sphere.size.x = sphere.size.y = sphere.size.z = SPHERE_DIAMETER_M
        entity.spheres.append(sphere)
        text = TextPrimitive(billboard=True, font_size=14.0, scale_invariant=True, color=rgba, text=label)
        text.pose.position.x, text.pose.position.y = point[0], point[1]
        text.pose.position.z = point[2] + SPHERE_DIAMETER_M
        text.pose.orientation.w = 1.0
        entity.texts.append(text)
    for first, second in lines:
        line = LinePrimitive(type=LinePrimitive.Type.LINE_LIST, thickness=LINE_THICKNESS_M, color=rgba)
        line.pose.orientation.w = 1.0
        for index in (first, second):
            vertex = line.points.add()
            vertex.x, vertex.y, vertex.z = (float(v) for v in points[index])
        entity.lines.append(line)
    return entity


def scene_update(entities: Sequence[SceneEntity], stamp_ns: int) -> SceneUpdate:
    """A scene that replaces whatever the topic showed before (so an empty one clears it)."""
    return SceneUpdate(
        deletions=[SceneEntityDeletion(timestamp=timestamp(stamp_ns), type=SceneEntityDeletion.Type.ALL)],
        entities=list(entities),
    )
