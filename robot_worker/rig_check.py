"""``foldloop rig check``: what a lab runs before its rig's first round, and after every change.

It builds the rig from its factory (``robot_worker.rig_factory``), connects it as the worker
would, takes frames and checks each against the contract of ``robot_worker.rig.Frame`` (shapes,
dtypes, finite points, the mask matches the points, the points are the masked depth
back-projected with the frame's camera, intrinsics and extrinsics sane and, given a calibration
file, equal to it, the points above the table and inside the workspace, a segmentation that is
not empty, the table in the depth where the calibration says it is), asks ``reachable`` about
the cloth, reads ``metrics``, and with ``move`` runs one fling and one short pick-and-place of
the checked points. Every check that passes is said as it passes; the first that fails stops
the check with one line (``CheckFailed``), whatever the rig's own code raised.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from robot_worker.calibration import Calibration, Workspace, extrinsics_problem, intrinsics_problem
from robot_worker.episode import EpisodeConfig
from robot_worker.rig import Frame, Rig, connected
from robot_worker.rig_factory import RigSettings, build_rig
from robot_worker.segment import back_project_image, fit_table_plane
from store.errors import FoldLoopError

BACK_PROJECTION_TOLERANCE_M = 0.01  # median distance of the points from the back-projected depth
BELOW_TABLE_M = 0.01  # a point this far under the table plane is below it
OUTLIER_SHARE = 0.01  # at most this share of the points may be below the table or outside the workspace
TABLE_AGREEMENT_M = 0.01  # the depth's table this far from the calibrated plane (at the garment) disagrees
TABLE_AGREEMENT_DEG = 2.0
MIN_TABLE_PIXELS = 500  # fewer table pixels than this are too few to fit the table to
CALIBRATION_TOLERANCE = 1e-3  # relative, frame camera against the calibration file's
PLACE_SHIFT_M = 0.05  # how far the --move pick-and-place carries its point towards the garment's centre


class CheckFailed(FoldLoopError):
    """The first thing wrong with the rig, in one line."""


@dataclass(frozen=True)
class CheckConfig:
    """Args:
        frames: how many frames to take and check.
        move: also run one fling and one pick-and-place (the arms move).
        calibration: the rig's calibration file, validated; None checks the frames against
            FoldLoop's conventions only (table at z = 0, the default workspace).
        min_points: fewer garment points than the worker's episode limit is an empty segmentation.
    """

    frames: int = 2
    move: bool = False
    calibration: Calibration | None = None
    min_points: int = EpisodeConfig().min_points


def check_rig(spec: str, config: CheckConfig, say: Callable[[str], None]) -> None:
    """Check the rig ``spec`` names; ``say`` is handed one line per check passed. CheckFailed
    (or the factory's InvalidInput / RigFailed) names the first that failed."""
    rig = build_rig(spec, RigSettings("rig-check", config.calibration))
    say(f"factory {spec} built a {type(rig).__name__} with every method of a rig")
    with connected(rig):
        say("connected" if _opens(rig) else "nothing to connect (no connect() or context manager)")
        frame = _check_frames(rig, config, say)
        points = _check_reachable(rig, frame, say)
        _check_metrics(rig, say)
        if config.move:
            _check_moves(rig, points, config, say)
    say("closed" if _opens(rig) else "nothing to close")


def _opens(rig: Rig) -> bool:
    return (hasattr(rig, "__enter__") and hasattr(rig, "__exit__")) or callable(getattr(rig, "connect", None))


def _call(what: str, method: Callable[..., Any], *args: Any) -> Any:
    """``method(*args)``, with anything it raises turned into the one line of a CheckFailed."""
    try:
        return method(*args)
    except Exception as error:  # noqa: BLE001 - the lab's code (a RigStopped too): say what it raised, in one line
        raise CheckFailed(f"{what} raised {type(error).__name__}: {error}") from None


def _check_frames(rig: Rig, config: CheckConfig, say: Callable[[str], None]) -> Frame:
    frame = None
    for number in range(1, config.frames + 1):
        frame = _call("observe()", rig.observe)
        summary = check_frame(frame, config.calibration, config.min_points)
        say(f"frame {number}: {summary}")
    assert frame is not None  # frames >= 1 (the CLI's range)
    return frame


def check_frame(frame: Any, calibration: Calibration | None, min_points: int) -> str:
    """A one-line summary of a good frame; CheckFailed with the first problem of a bad one."""
    if not isinstance(frame, Frame):
        raise CheckFailed(f"observe() returned a {type(frame).__name__}, not a robot_worker.rig.Frame")
    for check in (_image_problem, _points_problem, _camera_problem):
        problem = check(frame)
        if problem:
            raise CheckFailed(problem)
    problem = _calibration_problem(frame, calibration)
    if problem:
        raise CheckFailed(problem)
    table = _table_agreement(frame, calibration)  # before the points: a wrong table explains points below it
    problem = _back_projection_problem(frame)
    if problem:
        raise CheckFailed(problem)
    count = len(frame.points_xyz)
    if count < min_points:
        raise CheckFailed(f"the garment's segmentation has {count} points (an episode needs {min_points}): "
                          "is a garment on the table, and does the segmenter find it?")
    problem = _placement_problem(frame, calibration)
    if problem:
        raise CheckFailed(problem)
    height, width = frame.depth.shape
    truth = "none, as a lab's rig" if frame.points_nocs is None else "NOCS and vertices (a simulator)"
    return f"{width} x {height}, {count} garment points, {table}, ground truth: {truth}"


def _image_problem(frame: Frame) -> str:
    rgb, depth, mask = (np.asarray(a) for a in (frame.rgb, frame.depth, frame.mask))
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        return f"rgb is {rgb.shape} {rgb.dtype}; it must be (H, W, 3) uint8"
    if depth.shape != rgb.shape[:2] or not np.issubdtype(depth.dtype, np.floating):
        return f"depth is {depth.shape} {depth.dtype}; it must be (H, W) = {rgb.shape[:2]} float32 metres"
    if mask.shape != rgb.shape[:2] or mask.dtype != bool:
        return f"mask is {mask.shape} {mask.dtype}; it must be (H, W) = {rgb.shape[:2]} bool"
    return ""


def _points_problem(frame: Frame) -> str:
    xyz, colours = np.asarray(frame.points_xyz), np.asarray(frame.points_rgb)
    if xyz.ndim != 2 or xyz.shape[1] != 3 or not np.issubdtype(xyz.dtype, np.floating):
        return f"points_xyz is {xyz.shape} {xyz.dtype}; it must be (N, 3) float32 world-frame metres"
    count = len(xyz)
    if colours.shape != (count, 3) or colours.dtype != np.uint8:
        return f"points_rgb is {colours.shape} {colours.dtype}; it must be ({count}, 3) uint8, one colour a point"
    if not np.all(np.isfinite(xyz)):
        return f"{int((~np.isfinite(xyz).all(axis=1)).sum())} of the {count} points are not finite"
    pixels = int(np.asarray(frame.mask).sum())
    if pixels != count:
        return f"the mask has {pixels} pixels but there are {count} points: the points are the mask's pixels"
    if frame.points_nocs is not None and np.shape(frame.points_nocs) != (count, 3):
        return f"points_nocs is {np.shape(frame.points_nocs)}; it must be ({count}, 3), or None on a lab's rig"
    if frame.points_vertex is not None and np.shape(frame.points_vertex) != (count,):
        return f"points_vertex is {np.shape(frame.points_vertex)}; it must be ({count},), or None on a lab's rig"
    return ""


def _camera_problem(frame: Frame) -> str:
    height, width = np.asarray(frame.depth).shape
    intrinsics, extrinsics = np.asarray(frame.intrinsics, dtype=float), np.asarray(frame.extrinsics, dtype=float)
    problem = intrinsics_problem(intrinsics, width, height) or extrinsics_problem(extrinsics)
    return f"the frame's camera: {problem}" if problem else ""


def _calibration_problem(frame: Frame, calibration: Calibration | None) -> str:
    if calibration is None:
        return ""
    height, width = frame.depth.shape
    if (width, height) != (calibration.camera.width, calibration.camera.height):
        return (f"the frame is {width} x {height}; the calibration {calibration.source} is for "
                f"{calibration.camera.width} x {calibration.camera.height}")
    for name, mine, theirs in (("intrinsics", frame.intrinsics, calibration.intrinsics),
                               ("extrinsics", frame.extrinsics, calibration.extrinsics)):
        if not np.allclose(np.asarray(mine, dtype=float), theirs, rtol=CALIBRATION_TOLERANCE, atol=CALIBRATION_TOLERANCE):
            return (f"the frame's {name} are not the calibration's ({calibration.source}): build frames "
                    "with the calibration's intrinsics and extrinsics")
    return ""


def _back_projection_problem(frame: Frame) -> str:
    """The points must be the masked depth back-projected with the frame's own camera: else the
    intrinsics, the extrinsics (world-to-camera given for camera-to-world) or the mask are off."""
    expected = back_project_image(np.asarray(frame.depth, dtype=np.float64), np.asarray(frame.intrinsics, dtype=float),
                                  np.asarray(frame.extrinsics, dtype=float))[np.asarray(frame.mask)]
    if len(expected) == 0:
        return ""
    error = float(np.nanmedian(np.linalg.norm(expected - np.asarray(frame.points_xyz, dtype=float), axis=1)))
    if not error <= BACK_PROJECTION_TOLERANCE_M:
        return (f"the points are not the masked depth back-projected with the frame's intrinsics and "
                f"camera-to-world extrinsics (median {error:.3f} m apart): check the camera's calibration")
    return ""


def _plane(calibration: Calibration | None) -> np.ndarray:
    return np.array([0.0, 0.0, 1.0, 0.0]) if calibration is None else calibration.plane


def _placement_problem(frame: Frame, calibration: Calibration | None) -> str:
    xyz = np.asarray(frame.points_xyz, dtype=float)
    plane = _plane(calibration)
    below = float(np.mean(xyz @ plane[:3] + plane[3] < -BELOW_TABLE_M))
    if below > OUTLIER_SHARE:
        return (f"{below:.0%} of the garment's points lie more than {BELOW_TABLE_M * 100:.0f} cm below the table "
                "plane: check the extrinsics (and the calibration's table)")
    workspace = calibration.workspace if calibration else Workspace()
    low, high = np.array(workspace.min), np.array(workspace.max)
    outside = float(np.mean(~np.all((xyz >= low) & (xyz <= high), axis=1)))
    if outside > OUTLIER_SHARE:
        return (f"{outside:.0%} of the garment's points lie outside the workspace {low.tolist()} .. {high.tolist()}: "
                "check the extrinsics, or the calibration's workspace")
    return ""


def _table_agreement(frame: Frame, calibration: Calibration | None) -> str:
    """Where the depth's table lies against the calibrated plane (z = 0 without a calibration):
    CheckFailed when it is off by more than TABLE_AGREEMENT_M at the garment or tilted more than
    TABLE_AGREEMENT_DEG, else a few words for the summary."""
    world = back_project_image(np.asarray(frame.depth, dtype=np.float64), np.asarray(frame.intrinsics, dtype=float),
                               np.asarray(frame.extrinsics, dtype=float))
    table = world[~np.asarray(frame.mask) & np.isfinite(world).all(axis=-1)]
    if len(table) < MIN_TABLE_PIXELS:
        return f"table not checked ({len(table)} table pixels)"
    fitted, expected = fit_table_plane(table), _plane(calibration)
    garment = np.asarray(frame.points_xyz, dtype=float)
    centre = (garment if len(garment) else table).mean(axis=0)
    centre = centre - (centre @ expected[:3] + expected[3]) * expected[:3]  # the garment's foot on the expected table
    offset = float(-(centre @ fitted[:3] + fitted[3]))  # how far above the expected table the fitted one is there
    tilt = float(np.degrees(np.arccos(np.clip(fitted[:3] @ expected[:3], -1.0, 1.0))))
    against = f"the calibration's table ({calibration.source})" if calibration else "FoldLoop's table plane z = 0"
    if abs(offset) > TABLE_AGREEMENT_M or tilt > TABLE_AGREEMENT_DEG:
        raise CheckFailed(f"the table in the depth lies {offset * 100:+.1f} cm from {against}, tilted {tilt:.1f} deg "
                          f"(at most {TABLE_AGREEMENT_M * 100:.0f} cm, {TABLE_AGREEMENT_DEG:.0f} deg): recalibrate")
    return f"table within {abs(offset) * 1000:.0f} mm and {tilt:.1f} deg of the expected plane"


def _check_reachable(rig: Rig, frame: Frame, say: Callable[[str], None]) -> dict[str, np.ndarray]:
    """The garment's left-most, right-most and most central points, each asked of ``reachable``."""
    xyz = np.asarray(frame.points_xyz, dtype=float)
    centre = xyz.mean(axis=0)
    points = {"left": xyz[np.argmin(xyz[:, 0])], "right": xyz[np.argmax(xyz[:, 0])],
              "centre": xyz[np.argmin(np.linalg.norm(xyz - centre, axis=1))]}
    answers = {}
    for name, point in points.items():
        answer = _call(f"reachable({np.round(point, 3).tolist()})", rig.reachable, point)
        if not isinstance(answer, (bool, np.bool_)):
            raise CheckFailed(f"reachable() returned a {type(answer).__name__}, not a bool")
        answers[name] = bool(answer)
    if not any(answers.values()):
        raise CheckFailed("reachable() says no arm reaches the garment's left-most, right-most or central point: "
                          "is the garment in front of the arms, and are the extrinsics right?")
    say("reachable: " + ", ".join(f"{name} {'yes' if ok else 'no'}" for name, ok in answers.items()))
    return points


def _check_metrics(rig: Rig, say: Callable[[str], None]) -> None:
    metrics = _call("metrics()", rig.metrics)
    if metrics is None:
        say("metrics: none (a lab's rig; an episode succeeds when both folds ran)")
        return
    missing = [name for name in ("coverage", "iou", "fold1", "fold2") if not hasattr(metrics, name)]
    if missing or not callable(getattr(metrics, "as_dict", None)):
        raise CheckFailed(f"metrics() returned a {type(metrics).__name__} without {', '.join(missing or ['as_dict()'])}: "
                          "return None on a rig without ground truth")
    say(f"metrics: coverage {float(metrics.coverage):.2f}, iou {float(metrics.iou):.2f}")


def _check_outcome(what: str, outcome: Any) -> None:
    if not hasattr(outcome, "ok") or not hasattr(outcome, "reason"):
        raise CheckFailed(f"{what} returned a {type(outcome).__name__}, not an outcome with ok and reason")
    if not outcome.ok:
        raise CheckFailed(f"{what} did not run: {outcome.reason}")


def _check_moves(rig: Rig, points: dict[str, np.ndarray], config: CheckConfig, say: Callable[[str], None]) -> None:
    """One fling of the garment's left- and right-most points, then one pick-and-place carrying
    the right-most point of the new frame PLACE_SHIFT_M towards the centre; a frame after each."""
    left, right = points["left"], points["right"]
    what = f"fling({np.round(left, 3).tolist()}, {np.round(right, 3).tolist()})"
    _check_outcome(what, _call(what, rig.fling, left, right))
    frame = _call("observe()", rig.observe)
    say(f"{what} ran; frame after it: {check_frame(frame, config.calibration, config.min_points)}")
    xyz = np.asarray(frame.points_xyz, dtype=float)
    pick = xyz[np.argmax(xyz[:, 0])]
    towards = xyz.mean(axis=0) - pick
    towards[2] = 0.0
    place = pick + PLACE_SHIFT_M * towards / max(float(np.linalg.norm(towards)), 1e-6)
    what = f"pick_and_place({np.round(pick, 3).tolist()}, {np.round(place, 3).tolist()})"
    _check_outcome(what, _call(what, rig.pick_and_place, pick, place))
    frame = _call("observe()", rig.observe)
    say(f"{what} ran; frame after it: {check_frame(frame, config.calibration, config.min_points)}")
