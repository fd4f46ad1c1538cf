"""What a FoldLoop MCAP export contains: its topics, the JSON Schemas of its JSON messages and
the schema version that names this layout.

An export is read back only when its ``schema_version`` is one this module knows, so any change
to a topic, a message shape or a field's meaning bumps ``SCHEMA_VERSION``.

Every sample is one group of messages at the sample's time, in this file order: ``/episode``
(only before an episode's first sample), ``/sample``, then the rest. Arrays travel losslessly
on the topics ``ARRAY_TOPICS`` names; ``/camera/rgb`` (JPEG) and ``/camera/depth`` (16-bit
millimetres) are for looking at in Foxglove and are not read back.
"""

from __future__ import annotations

from typing import Any

from store.enums import (
    ActionType,
    AnnotationAction,
    Backend,
    ComparisonLabel,
    EpisodeStatus,
    GarmentCategory,
    RoundStatus,
    Split,
)

SCHEMA_VERSION = 1
METADATA_NAME = "foldloop.export"
WORLD_FRAME = "world"
CAMERA_FRAME = "camera"

# topic -> JSON Schema title, for the JSON topics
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


def _values(enum_class: type) -> list[str]:
    return [member.value for member in enum_class]


def _nullable(schema: dict[str, Any]) -> dict[str, Any]:
    return {"anyOf": [schema, {"type": "null"}]}


_TIME = {"type": "string", "format": "date-time"}
_ID = {"type": "integer", "minimum": 1}
_POINT = {"type": "array", "items": {"type": "number"}, "minItems": 3, "maxItems": 3}
_POINTS = {"type": "array", "items": _POINT}
_SCORES = {"type": "array", "items": {"type": "array", "items": _nullable({"type": "number"})}}
_OBJECT = {"type": "object"}

GARMENT_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": ["name", "category", "split", "width_m", "length_m", "material", "template_params"],
    "additionalProperties": False,
    "properties": {
        "name": {"type": "string"},
        "category": {"enum": _values(GarmentCategory)},
        "split": {"enum": _values(Split)},
        "width_m": {"type": "number"},
        "length_m": {"type": "number"},
        "material": {"type": "string"},
        "template_params": _nullable(_OBJECT),
    },
}

ROUND_SCHEMA: dict[str, Any] = {
    "type": "object",
    "required": [
        "round_id", "name", "category", "target_episodes", "pinned_checkpoint_version", "exploration_rate",
        "backend", "status", "created_by", "created_at", "started_at", "finished_at", "garments",
    ],
    "additionalProperties": False,
    "properties": {
        "round_id": _ID,
        "name": {"type": "string"},
        "category": {"enum": _values(GarmentCategory)},
        "target_episodes": {"type": "integer", "minimum": 1},
        "pinned_checkpoint_version": _nullable({"type": "integer"}),
        "exploration_rate": {"type": "number", "minimum": 0, "maximum": 1},
        "backend": {"enum": _values(Backend)},
        "status": {"enum": _values(RoundStatus)},
        "created_by": _nullable({"type": "string"}),
        "created_at": _TIME,
        "started_at": _nullable(_TIME),
        "finished_at": _nullable(_TIME),
        "garments": {"type": "array", "items": GARMENT_SCHEMA},
    },
}

EPISODE_SCHEMA: dict[str, Any] = {
    "$id": f"https://foldloop.invalid/schemas/v{SCHEMA_VERSION}/episode.json",
    "title": "foldloop.Episode",
    "description": "An episode and its round, sent before the episode's first sample.",
    "type": "object",
    "required": [
        "episode_id", "round", "index", "garment", "worker_id", "checkpoint_version", "init_recipe", "seed",
        "status", "success", "final_coverage", "final_iou", "steps", "created_at", "claimed_at", "finished_at",
    ],
    "additionalProperties": False,
    "properties": {
        "episode_id": _ID,
        "round": ROUND_SCHEMA,
        "index": {"type": "integer", "minimum": 0},
        "garment": GARMENT_SCHEMA,
        "worker_id": _nullable({"type": "string"}),
        "checkpoint_version": _nullable({"type": "integer"}),
        "init_recipe": _OBJECT,
        "seed": {"type": "integer"},
        "status": {"enum": _values(EpisodeStatus)},
        "success": _nullable({"type": "boolean"}),
        "final_coverage": _nullable({"type": "number"}),
        "final_iou": _nullable({"type": "number"}),
        "steps": {"type": "integer", "minimum": 0},
        "created_at": _TIME,
        "claimed_at": _nullable(_TIME),
        "finished_at": _nullable(_TIME),
    },
}

_ARRAY_ENTRY: dict[str, Any] = {
    "type": "object",
    "required": ["dtype", "shape"],
    "additionalProperties": False,
    "properties": {
        "dtype": {"type": "string"},
        "shape": {"type": "array", "items": {"type": "integer", "minimum": 0}},
        "topic": {"enum": sorted(set(ARRAY_TOPICS.values()))},
        "attachment": {"type": "string"},
    },
    # an array travels either on its topic or as an .npy attachment, never both
    "oneOf": [{"required": ["topic"]}, {"required": ["attachment"]}],
}

SAMPLE_SCHEMA: dict[str, Any] = {
    "$id": f"https://foldloop.invalid/schemas/v{SCHEMA_VERSION}/sample.json",
    "title": "foldloop.Sample",
    "description": "One episode step: what was done, its metrics, annotation state and which arrays follow.",
    "type": "object",
    "required": [
        "sample_id", "episode_id", "step", "created_at", "camera", "checkpoint_version", "action_type",
        "action_points", "exploratory", "fallback", "metrics_before", "metrics_after", "uncertainty",
        "annotations_needed", "annotations_done", "is_gold", "gold_annotation_id", "arrays",
    ],
    "additionalProperties": False,
    "properties": {
        "sample_id": _ID,
        "episode_id": _ID,
        "step": {"type": "integer", "minimum": 0},
        "created_at": _TIME,
        "camera": _nullable(_OBJECT),
        "checkpoint_version": _nullable({"type": "integer"}),
        "action_type": _nullable({"enum": _values(ActionType)}),
        "action_points": _nullable(_POINTS),
        "exploratory": {"type": "boolean"},
        "fallback": _nullable({"type": "string"}),
        "metrics_before": _nullable(_OBJECT),
        "metrics_after": _nullable(_OBJECT),
        "uncertainty": {"type": "number"},
        "annotations_needed": {"type": "integer", "minimum": 0},
        "annotations_done": {"type": "integer", "minimum": 0},
        "is_gold": {"type": "boolean"},
        "gold_annotation_id": _nullable(_ID),
        "arrays": {"type": "object", "additionalProperties": _ARRAY_ENTRY},
    },
}

PREDICTION_SCHEMA: dict[str, Any] = {
    "$id": f"https://foldloop.invalid/schemas/v{SCHEMA_VERSION}/prediction.json",
    "title": "foldloop.Prediction",
    "description": "The model's full prediction for a sample (policy.types.Prediction.to_dict()).",
    "type": "object",
    "required": ["sample_id", "checkpoint_version", "prediction"],
    "additionalProperties": False,
    "properties": {
        "sample_id": _ID,
        "checkpoint_version": _nullable({"type": "integer"}),
        "prediction": {
            "type": "object",
            # the policy owns this dict; only the keys the export draws are constrained
            "properties": {
                "action_type": {"enum": _values(ActionType)},
                "candidates_xyz": _POINTS,
                "best_pair": {"type": "array", "items": {"type": "integer", "minimum": 0}, "minItems": 2, "maxItems": 2},
                "r_c": _SCORES,
                "r_a": _SCORES,
                "r_ca": _SCORES,
            },
        },
    },
}

_PAIR: dict[str, Any] = {
    "type": "object",
    "required": ["xyz"],
    "properties": {
        "xyz": {"type": "array", "items": _POINT, "minItems": 2, "maxItems": 2},
        "candidates": _nullable({"type": "array", "items": {"type": "integer"}, "minItems": 2, "maxItems": 2}),
    },
}

ANNOTATION_SCHEMA: dict[str, Any] = {
    "$id": f"https://foldloop.invalid/schemas/v{SCHEMA_VERSION}/annotation.json",
    "title": "foldloop.Annotations",
    "description": "Every annotation of a sample, oldest first; an edit names the row it supersedes.",
    "type": "object",
    "required": ["sample_id", "checkpoint_version", "annotations"],
    "additionalProperties": False,
    "properties": {
        "sample_id": _ID,
        "checkpoint_version": _nullable({"type": "integer"}),
        "annotations": {
            "type": "array",
            "minItems": 1,
            "items": {
                "type": "object",
                "required": [
                    "annotation_id", "annotator", "action", "action_points", "invalid_reason", "comparisons",
                    "best_vs_all", "seconds_spent", "idempotency_key", "supersedes_id", "created_at",
                ],
                "additionalProperties": False,
                "properties": {
                    "annotation_id": _ID,
                    "annotator": {"type": "string"},
                    "action": {"enum": _values(AnnotationAction)},
                    "action_points": _POINTS,
                    "invalid_reason": _nullable({"type": "string"}),
                    "comparisons": {
                        "type": "array",
                        "items": {
                            "type": "object",
                            "required": ["first", "second", "label"],
                            "properties": {
                                "first": _PAIR,
                                "second": _PAIR,
                                "label": {"enum": _values(ComparisonLabel)},
                                "shown_first": {"enum": ["first", "second"]},
                                "source": {"enum": ["ranking", "best_vs_all"]},
                            },
                        },
                    },
                    "best_vs_all": _nullable({"type": "boolean"}),
                    "seconds_spent": _nullable({"type": "number", "minimum": 0}),
                    "idempotency_key": {"type": "string", "minLength": 1, "maxLength": 128},
                    "supersedes_id": _nullable(_ID),
                    "created_at": _TIME,
                },
            },
        },
    },
}

JSON_TOPICS: dict[str, dict[str, Any]] = {
    EPISODE_TOPIC: EPISODE_SCHEMA,
    SAMPLE_TOPIC: SAMPLE_SCHEMA,
    PREDICTION_TOPIC: PREDICTION_SCHEMA,
    ANNOTATION_TOPIC: ANNOTATION_SCHEMA,
}
