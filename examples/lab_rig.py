"""A lab's dual-arm rig in one file: what ``foldloop worker --backend rig`` drives.

    foldloop rig check examples/lab_rig.py:make_rig --calibration examples/lab_calibration.yaml --move
    foldloop worker --backend rig --rig examples/lab_rig.py:make_rig --calibration examples/lab_calibration.yaml

Three parts, and a lab replaces only the first:

1. ``Camera`` and ``Arms``: the small interface to the hardware, the vendor SDK's calls (grab an
   aligned RGB-D pair; run a primitive on the arms). Here the cloth simulator stands in for both
   (``simulated_hardware``), and it hands over only what a real camera and real arms give: images
   and whether a motion ran. No mask, no NOCS, no metrics: the rig must work without ground truth,
   as a lab's does. Write your own two classes with the same methods (``RealSenseCamera``,
   ``UR5Arms`` ...) and build them in ``make_rig``.
2. ``LabRig``: the ``robot_worker.rig.Rig`` FoldLoop drives, on top of that interface. It turns
   images into a ``Frame`` with the calibration (garment segmented with the calibrated table
   plane, mask back-projected to world points), refuses motions outside the calibrated workspace,
   turns a motion that did not run into a failed outcome and the emergency stop into
   ``RigStopped``. A lab keeps it as it is, or adapts it.
3. ``make_rig(settings)``: the factory ``--rig`` names. It gets the worker's ``RigSettings`` (its
   name, the calibration file it was given) and returns the rig, not yet connected: the worker
   connects it once, runs every episode on it and closes it on every way out.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from robot_worker.calibration import Calibration, load_calibration
from robot_worker.rig import Frame, RigStopped, frame_from_image
from robot_worker.rig_factory import RigSettings
from robot_worker.segment import SegmentConfig
from store.enums import InitRecipe

HERE = Path(__file__).resolve().parent


# ---- 1. the hardware interface a lab replaces -----------------------------------------------

class MotionRefused(Exception):
    """The arms did not run a motion (a grasp missed, no inverse kinematics, out of reach)."""


class EmergencyStop(Exception):
    """The emergency stop is pressed: nothing may move until a person releases it."""


class Camera(Protocol):
    """The overhead RGB-D camera, looking down at the table; the one the calibration file is of."""

    def open(self) -> None: ...

    def close(self) -> None: ...

    def capture(self) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres registered to the colour image)."""
        ...


class Arms(Protocol):
    """Two arms, the left one at smaller world x; every point is world-frame xyz (3,), metres.
    A motion that does not run raises MotionRefused; the emergency stop raises EmergencyStop."""

    def open(self) -> None: ...  # power on, home, open the grippers

    def close(self) -> None: ...  # home, power off

    def can_reach(self, point: np.ndarray) -> bool: ...

    def fling(self, left: np.ndarray, right: np.ndarray) -> None: ...

    def pick_and_place(self, picks: list[np.ndarray], places: list[np.ndarray], *, low: bool) -> None:
        """Grasp ``picks`` (one per arm used), carry them to ``places`` (``low``: slide along the
        table, a drag), release."""
        ...

    def crumple(self, recipe: InitRecipe) -> None:
        """Prepare the next garment state: a scripted lift-and-drop, or wait for a person."""
        ...


# ---- 2. the rig FoldLoop drives ---------------------------------------------------------------

@dataclass(frozen=True)
class LabOutcome:
    ok: bool
    reason: str = ""


class LabRig:
    """A ``robot_worker.rig.Rig`` over a ``Camera`` and ``Arms``, calibrated (see the module)."""

    def __init__(self, camera: Camera, arms: Arms, calibration: Calibration,
                 segment: SegmentConfig = SegmentConfig()) -> None:
        self.camera, self.arms, self.calibration, self.segment_config = camera, arms, calibration, segment

    def connect(self) -> None:
        self.camera.open()
        self.arms.open()

    def close(self) -> None:
        try:
            self.arms.close()
        finally:
            self.camera.close()

    def reset(self, recipe: InitRecipe | str | None = None) -> tuple[InitRecipe, LabOutcome]:
        recipe = InitRecipe(recipe or InitRecipe.random_lift)
        self._stoppable(lambda: self.arms.crumple(recipe))
        return recipe, LabOutcome(True)

    def observe(self) -> Frame:
        rgb, depth = self._stoppable(self.camera.capture)
        mask = self.calibration.segment(rgb, depth, self.segment_config)
        return frame_from_image(rgb, depth, mask, self.calibration.intrinsics, self.calibration.extrinsics)

    def reachable(self, point: np.ndarray) -> bool:
        return bool(self.calibration.in_workspace(point)) and bool(self.arms.can_reach(np.asarray(point, dtype=float)))

    def fling(self, p1: np.ndarray, p2: np.ndarray) -> LabOutcome:
        return self._move([p1, p2], lambda: self.arms.fling(np.asarray(p1, float), np.asarray(p2, float)))

    def pick_and_place(self, p1: np.ndarray, q1: np.ndarray, p2: np.ndarray | None = None,
                       q2: np.ndarray | None = None) -> LabOutcome:
        return self._pick_place(p1, q1, p2, q2, low=False)

    def drag(self, p1: np.ndarray, q1: np.ndarray, p2: np.ndarray | None = None,
             q2: np.ndarray | None = None) -> LabOutcome:
        return self._pick_place(p1, q1, p2, q2, low=True)

    def metrics(self) -> None:
        return None  # a lab's rig does not know the garment's true state

    def _pick_place(self, p1, q1, p2, q2, *, low: bool) -> LabOutcome:
        picks = [np.asarray(p, float) for p in (p1, p2) if p is not None]
        places = [np.asarray(q, float) for q in (q1, q2) if q is not None]
        if len(picks) != len(places):
            return LabOutcome(False, "give a place for every pick")
        return self._move(picks + places, lambda: self.arms.pick_and_place(picks, places, low=low))

    def _move(self, points: list[np.ndarray], motion) -> LabOutcome:
        outside = [np.round(p, 3).tolist() for p in points if not self.calibration.in_workspace(p)]
        if outside:
            return LabOutcome(False, f"outside the workspace: {outside}")
        try:
            self._stoppable(motion)
        except MotionRefused as error:
            return LabOutcome(False, str(error))
        return LabOutcome(True)

    @staticmethod
    def _stoppable(call):
        try:
            return call()
        except EmergencyStop as error:
            raise RigStopped(f"emergency stop: {error}") from None


# ---- the simulator, standing in for a lab's camera and arms -----------------------------------

class _SimulatedCamera:
    """The simulator's camera, built from the calibration file; gives only RGB and depth."""

    def __init__(self, sim) -> None:
        self.sim = sim

    def open(self) -> None: ...

    def close(self) -> None: ...

    def capture(self) -> tuple[np.ndarray, np.ndarray]:
        frame = self.sim.observe()
        return frame.rgb, frame.depth


class _SimulatedArms:
    """The simulator's two arms; a primitive that did not run raises MotionRefused."""

    def __init__(self, sim) -> None:
        self.sim = sim

    def open(self) -> None: ...

    def close(self) -> None: ...

    def can_reach(self, point: np.ndarray) -> bool:
        return self.sim.reachable(point)

    def fling(self, left: np.ndarray, right: np.ndarray) -> None:
        self._ran(self.sim.fling(left, right))

    def pick_and_place(self, picks: list[np.ndarray], places: list[np.ndarray], *, low: bool) -> None:
        pairs = [value for pick, place in zip(picks, places) for value in (pick, place)]
        self._ran((self.sim.drag if low else self.sim.pick_and_place)(*pairs))

    def crumple(self, recipe: InitRecipe) -> None:
        self.sim.reset(recipe)

    @staticmethod
    def _ran(outcome) -> None:
        if not outcome.ok:
            raise MotionRefused(outcome.reason)


def simulated_hardware(calibration: Calibration, *, category: str = "long_sleeve", seed: int = 0,
                       spacing: float | None = None) -> tuple[Camera, Arms]:
    """The simulator as a ``Camera`` and ``Arms``: one garment of ``category`` on the table,
    seen by a simulated camera where the calibration says the camera is (it must look straight
    down at the world origin with square pixels, as the simulated camera does)."""
    from robot_worker.sim.camera import Camera as SimCamera
    from robot_worker.sim.garment import garment_set
    from robot_worker.sim.rig import SimRig

    intrinsics, extrinsics = calibration.intrinsics, calibration.extrinsics
    camera = SimCamera(width=calibration.camera.width, height_px=calibration.camera.height,
                       focal=float(intrinsics[0, 0]), height=float(extrinsics[2, 3]))
    if not (np.allclose(camera.intrinsics, intrinsics) and np.allclose(camera.extrinsics, extrinsics)):
        raise ValueError("the simulated camera looks straight down at the world origin with its principal point "
                         f"at the image centre; the calibration {calibration.source} has another camera")
    template = garment_set(category, "train", 1)[0]
    if spacing is not None:
        template = dataclasses.replace(template, spacing=spacing)
    sim = SimRig(template, seed, camera=camera)
    return _SimulatedCamera(sim), _SimulatedArms(sim)


# ---- 3. the factory ----------------------------------------------------------------------------

def make_rig(settings: RigSettings) -> LabRig:
    """The lab's rig. A lab builds its own camera and arms here, e.g.
    ``camera, arms = RealSenseCamera(serial="..."), UR5Arms(left="10.0.0.2", right="10.0.0.3")``
    (hosts from the environment or a config file, never hard-coded)."""
    calibration = settings.calibration or load_calibration(HERE / "lab_calibration.yaml")
    camera, arms = simulated_hardware(calibration)
    return LabRig(camera, arms, calibration)
