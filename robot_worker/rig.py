"""What a robot worker needs from a rig: the camera ``Frame`` it sees and the ``Rig`` it drives.

``policy.types.Observation`` is what UFONet is handed (a masked point cloud); a ``Frame`` is
everything the rig's camera gave, from which that observation and the logged sample are made.

A rig is anything with the methods of ``Rig`` (a structural protocol, the shape of LeRobot's
``robots/robot.py``): ``robot_worker.sim.rig.SimRig`` is one, ``robot_worker.replay.ReplayRig``
another, ``tests/mocks/mock_rig.py`` a third that the episode loop is tested against, and
``examples/lab_rig.py`` a lab's, in one file.

What a lab implements for its own dual-arm rig (a class with these methods, nothing to inherit):

- ``observe()``: grab an RGB-D frame from the calibrated overhead camera, segment the garment
  (``robot_worker.calibration.Calibration.segment``: the calibrated table plane removed plus
  depth and colour thresholds; pass your own ``Segmenter`` for a learned one), back-project the
  mask to world-frame points (``frame_from_image``) and return a ``Frame`` with
  ``points_nocs``/``points_vertex`` None.
- ``fling(left, right)``, ``pick_and_place(...)``, ``drag(...)``: run the primitive with the left
  arm (the one at smaller world x) on the first point of each pair; return an ``Outcome``-like
  object whose ``ok`` is False, with a ``reason``, when the grasp missed or the arm refused.
- ``reachable(point)``: whether either arm can reach a world-frame point (the worker drags the
  garment back into reach otherwise).
- ``reset(recipe)``: on a real rig a person (or a scripted crumple) prepares the garment; return
  the recipe and an outcome.
- ``metrics()``: ground truth when the rig has it (the simulator), else None.
- raise ``RigStopped`` from any of them when the episode cannot go on (an emergency stop).
- optionally ``connect()`` and ``close()`` (or ``__enter__``/``__exit__``): the worker opens its
  rig once, before its first claim, and closes it on every way out (``connected``).

``foldloop rig check MODULE:FACTORY`` (``robot_worker.rig_check``) tells a lab whether its class
does all this before an arm moves; ``foldloop worker --backend rig --rig MODULE:FACTORY`` runs it.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from robot_worker.segment import back_project_image
from store.enums import ActionType, AnnotationAction, InitRecipe
from store.errors import FoldLoopError, InvalidInput
from store.payloads import POINT_COUNTS

log = logging.getLogger(__name__)

# how many world-frame points each executed action carries, in the store's order: the same
# counts an annotation of that action carries (fling (left, right); the others (left pick,
# right pick, left place, right place))
ACTION_POINT_COUNTS: dict[ActionType, int] = {action: POINT_COUNTS[AnnotationAction(action.value)] for action in ActionType}


@dataclass(frozen=True)
class Frame:
    """One camera frame. Images are (H, W); points are the masked pixels back-projected to the
    world frame (metres, z up, table at z = 0). ``points_nocs`` and ``points_vertex`` are the
    ground-truth NOCS and mesh vertex of the surface seen at each point: a simulator knows them,
    a real rig does not (None)."""

    rgb: np.ndarray  # (H, W, 3) uint8
    depth: np.ndarray  # (H, W) float32 metres
    mask: np.ndarray  # (H, W) bool
    points_xyz: np.ndarray  # (N, 3) float32 world frame
    points_rgb: np.ndarray  # (N, 3) uint8
    points_nocs: np.ndarray | None  # (N, 3) float32
    points_vertex: np.ndarray | None  # (N,) int32
    intrinsics: np.ndarray  # (3, 3)
    extrinsics: np.ndarray  # (4, 4) camera-to-world


@dataclass(frozen=True)
class Action:
    """An action to execute: ``points`` (P, 3) world frame in the store's order
    (``ACTION_POINT_COUNTS``)."""

    action_type: ActionType
    points: np.ndarray

    def __post_init__(self) -> None:
        points = np.asarray(self.points, dtype=np.float64).reshape(-1, 3)
        want = ACTION_POINT_COUNTS[self.action_type]
        if len(points) != want or not np.all(np.isfinite(points)):
            raise ValueError(f"{self.action_type.value} needs {want} finite world-frame points, got {points.tolist()}")
        object.__setattr__(self, "points", points)


class RigStopped(Exception):
    """The rig cannot go on with this episode. A replay's recording ran out: the episode fails
    with this message. A lab's rig (an emergency stop): the episode is handed back and the
    worker stops, since the rig needs a person before it moves again."""


class RigFailed(FoldLoopError):
    """A lab's rig could not be opened or closed (``connect()`` raised: a camera unplugged, an
    arm's controller not reachable); said in one line, not as a traceback."""


class Outcome(Protocol):
    """What a primitive reports: ``ok`` False with a ``reason`` when it did not run."""

    ok: bool
    reason: str


class GroundTruth(Protocol):
    """A rig's ground-truth state metrics (the simulator's ``Metrics``)."""

    coverage: float
    iou: float
    fold1: bool
    fold2: bool

    def as_dict(self) -> dict[str, Any]: ...


# the methods of ``Rig`` every rig has; ``connect`` and ``close`` are optional
RIG_METHODS = ("reset", "observe", "reachable", "fling", "pick_and_place", "drag", "metrics")


@runtime_checkable
class Rig(Protocol):
    """The interface every backend implements; see the module docstring for a real rig."""

    def reset(self, recipe: InitRecipe | str | None = None) -> tuple[InitRecipe, Outcome]: ...

    def observe(self) -> Frame: ...

    def reachable(self, point: np.ndarray) -> bool: ...

    def fling(self, p1: np.ndarray, p2: np.ndarray) -> Outcome: ...

    def pick_and_place(self, p1: np.ndarray, q1: np.ndarray, p2: np.ndarray | None = None,
                       q2: np.ndarray | None = None) -> Outcome: ...

    def drag(self, p1: np.ndarray, q1: np.ndarray, p2: np.ndarray | None = None,
             q2: np.ndarray | None = None) -> Outcome: ...

    def metrics(self) -> GroundTruth | None: ...


def missing_methods(rig: object) -> list[str]:
    """The methods of ``Rig`` that ``rig`` lacks (or has as something not callable)."""
    return [name for name in RIG_METHODS if not callable(getattr(rig, name, None))]


@contextmanager
def connected(rig: Rig) -> Iterator[Rig]:
    """``rig`` opened for the ``with`` block and closed on every way out of it (an exception,
    Ctrl-C, a RigStopped): ``__enter__``/``__exit__`` when the rig is a context manager, else its
    ``connect()``/``close()`` where it has them, else nothing (the simulator). A connect that
    raises is a RigFailed; a close that raises is logged, so it never hides why the block ended."""
    if hasattr(rig, "__enter__") and hasattr(rig, "__exit__"):
        _call(rig.__enter__, "entering the rig")
        try:
            yield rig
        except BaseException as error:
            if not rig.__exit__(type(error), error, error.__traceback__):
                raise
        else:
            _close(lambda: rig.__exit__(None, None, None))
        return
    connect, close = getattr(rig, "connect", None), getattr(rig, "close", None)
    if callable(connect):
        _call(connect, "connect()")
    try:
        yield rig
    finally:
        if callable(close):
            _close(close)


def _call(method: Any, what: str) -> None:
    try:
        method()
    except Exception as error:  # noqa: BLE001 - a lab's hardware code: any error means "not connected"
        raise RigFailed(f"the rig could not be opened: {what} raised {type(error).__name__}: {error}") from None


def _close(close: Any) -> None:
    try:
        close()
        log.info("rig closed")
    except Exception as error:  # noqa: BLE001 - nothing is left to do but say so
        log.error("the rig did not close cleanly: %s: %s", type(error).__name__, error)


def frame_from_image(rgb: np.ndarray, depth: np.ndarray, mask: np.ndarray, intrinsics: np.ndarray,
                     extrinsics: np.ndarray) -> Frame:
    """A real camera's ``Frame``: the mask's pixels (where the depth is valid) back-projected in
    row-major order with the camera's intrinsics and camera-to-world extrinsics; no ground truth."""
    if not (rgb.shape[:2] == depth.shape == mask.shape):
        raise InvalidInput(f"rgb {rgb.shape}, depth {depth.shape} and mask {mask.shape} must share (H, W)")
    mask = mask & np.isfinite(depth) & (depth > 0)
    points = back_project_image(depth, intrinsics, extrinsics)[mask]
    return Frame(rgb=rgb, depth=depth, mask=mask, points_xyz=points.astype(np.float32), points_rgb=rgb[mask],
                 points_nocs=None, points_vertex=None, intrinsics=intrinsics, extrinsics=extrinsics)


def execute(rig: Rig, action: Action) -> Outcome | None:
    """Run ``action`` on ``rig`` (``done`` runs nothing and returns None)."""
    p = action.points  # [left pick, right pick, left place, right place] or [left, right]
    if action.action_type is ActionType.fling:
        return rig.fling(p[0], p[1])
    if action.action_type is ActionType.drag:
        return rig.drag(p[0], p[2], p[1], p[3])
    if action.action_type is ActionType.done:
        return None
    return rig.pick_and_place(p[0], p[2], p[1], p[3])


def camera_fields(frame: Frame, calibration: dict[str, Any] | None = None) -> dict[str, Any]:
    """The sample's ``camera`` field: intrinsics (3x3), camera-to-world extrinsics (4x4) and the
    image size, as the app and the MCAP export read it, and on a calibrated rig the calibration's
    table plane and file (``Calibration.sample_fields``). Written only here."""
    height, width = frame.depth.shape
    return {"intrinsics": np.asarray(frame.intrinsics, dtype=float).tolist(),
            "extrinsics": np.asarray(frame.extrinsics, dtype=float).tolist(),
            "width": int(width), "height": int(height), **(calibration or {})}


def frame_arrays(frame: Frame) -> dict[str, np.ndarray]:
    """The observation arrays of a sample under the names every reader uses (TEAM contract 3):
    xyz, rgb, image, depth, mask, and in simulation nocs and vertex."""
    arrays = {
        "xyz": np.asarray(frame.points_xyz, dtype=np.float32),
        "rgb": np.asarray(frame.points_rgb, dtype=np.uint8),
        "image": np.asarray(frame.rgb, dtype=np.uint8),
        "depth": np.asarray(frame.depth, dtype=np.float32),
        "mask": np.asarray(frame.mask, dtype=bool),
    }
    if frame.points_nocs is not None:
        arrays["nocs"] = np.asarray(frame.points_nocs, dtype=np.float32)
    if frame.points_vertex is not None:
        arrays["vertex"] = np.asarray(frame.points_vertex, dtype=np.int32)
    return arrays
