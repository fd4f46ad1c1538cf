"""What a FoldLoop MCAP export contains: its topics and the schema version that names this
layout (the records of its JSON topics are the pydantic models of ``export.records``).

An export is read back only when its ``schema_version`` is one this module knows, so any change
to a topic, a message shape or a field's meaning bumps ``SCHEMA_VERSION``.

Every sample is one group of messages at the sample's time, in this file order: ``/episode``
(only before an episode's first sample), ``/sample``, then the rest. Arrays travel losslessly
on the topics ``ARRAY_TOPICS`` names; ``/camera/rgb`` (JPEG) and ``/camera/depth`` (16-bit
millimetres) are for looking at in Foxglove and are not read back.
"""

from __future__ import annotations

# 2: the round record carries its policy; the JSON Schemas are the records' model_json_schema()
SCHEMA_VERSION = 2
METADATA_NAME = "foldloop.export"
WORLD_FRAME = "world"
CAMERA_FRAME = "camera"

# the JSON topics (export.records.JSON_RECORDS gives each its record)
SAMPLE_TOPIC = "/sample"
EPISODE_TOPIC = "/episode"
PREDICTION_TOPIC = "/policy/prediction"
ANNOTATION_TOPIC = "/annotation"

# topic -> protobuf message name, for the Foxglove topics
POINTS_TOPIC = "/garment/points"
RGB_JPEG_TOPIC = "/camera/rgb"
RGB_RAW_TOPIC = "/camera/rgb/raw"
DEPTH_MM_TOPIC = "/camera/depth"
DEPTH_RAW_TOPIC = "/camera/depth/raw"
MASK_TOPIC = "/camera/mask"
CALIBRATION_TOPIC = "/camera/calibration"
TF_TOPIC = "/tf"
CANDIDATES_TOPIC = "/policy/candidates"
EXECUTED_TOPIC = "/action/executed"
ANNOTATION_POINTS_TOPIC = "/annotation/points"

PROTOBUF_TOPICS: dict[str, str] = {
    POINTS_TOPIC: "foxglove.PointCloud",
    RGB_JPEG_TOPIC: "foxglove.CompressedImage",
    RGB_RAW_TOPIC: "foxglove.RawImage",
    DEPTH_MM_TOPIC: "foxglove.RawImage",
    DEPTH_RAW_TOPIC: "foxglove.RawImage",
    MASK_TOPIC: "foxglove.RawImage",
    CALIBRATION_TOPIC: "foxglove.CameraCalibration",
    TF_TOPIC: "foxglove.FrameTransform",
    CANDIDATES_TOPIC: "foxglove.SceneUpdate",
    EXECUTED_TOPIC: "foxglove.SceneUpdate",
    ANNOTATION_POINTS_TOPIC: "foxglove.SceneUpdate",
}

# the lossless topic of each array the store names; other arrays go as .npy attachments
ARRAY_TOPICS: dict[str, str] = {
    "xyz": POINTS_TOPIC,
    "rgb": POINTS_TOPIC,
    "image": RGB_RAW_TOPIC,
    "depth": DEPTH_RAW_TOPIC,
    "mask": MASK_TOPIC,
}
