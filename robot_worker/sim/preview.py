"""A PNG strip of what the simulator does: RGB, depth and mask before and after each primitive
of an expert episode, one row per step, so a person can look at it."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from robot_worker.sim.expert import StepRecord

TILE = (320, 240)  # width, height of each image in the strip


def _depth_image(depth: np.ndarray) -> np.ndarray:
    near, far = float(depth.min()), float(depth.max())
    scaled = (far - depth) / max(far - near, 1e-6)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_VIRIDIS)[:, :, ::-1]


def _tiles(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray) -> list[np.ndarray]:
    images = [rgb, _depth_image(depth), np.repeat(mask[:, :, None].astype(np.uint8) * 255, 3, axis=2)]
    return [cv2.resize(im, TILE, interpolation=cv2.INTER_AREA) for im in images]


def strip(records: list[StepRecord], after: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> np.ndarray:
    """(rows * 240, 6 * 320, 3) uint8: per step, before (rgb, depth, mask) then after; ``after``
    holds each step's (rgb, depth, mask) once it ran."""
    if len(records) != len(after):
        raise ValueError(f"{len(records)} records but {len(after)} after-images")
    rows = []
    for record, (rgb, depth, mask) in zip(records, after):
        obs = record.observation
        row = np.hstack(_tiles(obs.rgb, obs.depth, obs.mask) + _tiles(rgb, depth, mask))
        label = (f"{record.action.action_type.value}  coverage {record.before.coverage:.2f} -> "
                 f"{record.after.coverage:.2f}  fold1 {record.after.fold1} fold2 {record.after.fold2}")
        cv2.putText(row, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2, cv2.LINE_AA)
        rows.append(row)
    return np.vstack(rows)


def write_png(image: np.ndarray, path: Path) -> None:
    if not cv2.imwrite(str(path), image[:, :, ::-1]):
        raise ValueError(f"cannot write a PNG to {path}")
