"""The robot worker process: claim an episode, run it on a rig, log every step, repeat.

One process per robot (or simulator). All it shares with other processes goes through the
store: it heartbeats from a thread, gives back the episodes of workers that went silent, claims
the next pending episode of a running round of its backend, loads the round's checkpoint (the
category's current one or the pinned version, reused while the version is unchanged) and runs
the episode. SIGTERM or Ctrl-C lets the step in flight finish and be logged; the episode is
then given back (a fresh copy is queued) and the process exits 0.

A simulator or replay rig is built for each episode (it is the episode's garment and seed, or
its recording). A lab's rig (backend ``rig``) is the robot itself: it is built from its factory
(``robot_worker.rig_factory``) and connected once, before the first claim, used for every
episode and closed on every way out: a signal, a ``RigStopped`` (an emergency stop: the episode
is handed back and the worker stops, exit 1), or a crash (the episode is handed back, then the
error surfaces).
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import socket
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sqlalchemy import select

from policy.policy import Policy
from robot_worker.decide import Decider, ExpertDecider, ModelDecider
from robot_worker.episode import EpisodeConfig, EpisodeResult, Step, run_episode
from robot_worker.calibration import Calibration, load_calibration
from robot_worker.rig import Rig, RigStopped, camera_fields, connected, frame_arrays
from robot_worker.rig_factory import RigSettings, build_rig
from store import workers
from store.blobs import BlobStore
from store.checkpoints import current_checkpoint, load_checkpoint_bytes
from store.db import Database
from store.enums import Backend, EpisodeStatus, GarmentCategory, RoundPolicy, RoundStatus
from store.errors import Conflict, FoldLoopError
from store.models import CollectionRound, Episode, Garment
from store.rounds import claim_next_episode, finish_episode, heartbeat
from store.samples import SampleFields, log_sample

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class WorkerConfig:
    """Args:
        backend: the rounds this worker runs (``sim``, ``replay`` or ``rig``).
        worker_id: its name in the store; defaults to ``<host>-<pid>``.
        round_id: only this round (else every running round of the backend, oldest first).
        once: exit when nothing is left to claim, instead of polling.
        poll_seconds: wait between claims when there is nothing to do.
        heartbeat_seconds: between heartbeats (from a thread).
        silent_seconds: a worker silent this long is dead; its episode is given back.
        episode: the episode's limits.
        sim_spacing: the simulator's cloth grid step (m); None keeps each garment's own (~2 cm).
        image_scale: the simulated camera's resolution relative to 640 x 480.
        replay_source: an MCAP export or a folder of frames (``replay`` backend).
        torch_threads: threads for predict (one measured fastest on a shared 2-core machine).
        rig: the lab's rig factory (``rig`` backend): MODULE:FACTORY, FILE.py:FACTORY or an
            entry point name of ``foldloop.rigs`` (``robot_worker.rig_factory``).
        calibration: the rig's calibration file (YAML or JSON, ``robot_worker.calibration``):
            handed to the factory and recorded with every sample.
    """

    backend: Backend = Backend.sim
    worker_id: str = ""
    round_id: int | None = None
    once: bool = False
    poll_seconds: float = 2.0
    heartbeat_seconds: float = 5.0
    silent_seconds: float = workers.DEFAULT_SILENT_SECONDS
    episode: EpisodeConfig = dataclasses.field(default_factory=EpisodeConfig)
    sim_spacing: float | None = None
    image_scale: float = 1.0
    replay_source: Path | None = None
    torch_threads: int = 1
    rig: str = ""
    calibration: Path | None = None

    def __post_init__(self) -> None:
        if not self.worker_id:
            object.__setattr__(self, "worker_id", f"{socket.gethostname()}-{os.getpid()}")
        if self.backend is Backend.rig and not self.rig.strip():
            raise ValueError("the rig backend needs the lab's rig factory: --rig MODULE:FACTORY (or FOLDLOOP_RIG)")
        if self.backend is not Backend.rig and self.rig:
            raise ValueError(f"--rig names a lab's rig; it is for --backend rig, not {self.backend.value}")
        if self.backend is Backend.replay and self.replay_source is None:
            raise ValueError("the replay backend needs a recording (an MCAP export or a folder of frames)")
        if min(self.poll_seconds, self.heartbeat_seconds, self.silent_seconds) <= 0:
            raise ValueError("poll, heartbeat and silence intervals must be > 0")
        if self.heartbeat_seconds >= self.silent_seconds:
            raise ValueError(f"heartbeats every {self.heartbeat_seconds} s would count as silent after "
                             f"{self.silent_seconds} s")
        if not 0 < self.image_scale <= 1:
            raise ValueError(f"image_scale must be in (0, 1], got {self.image_scale}")


class Refused(FoldLoopError):
    """This worker cannot run a round (no usable checkpoint, expert off the simulator)."""


class RigHalted(FoldLoopError):
    """The lab's rig raised RigStopped (an emergency stop): the episode was handed back and the
    worker stopped, since the rig needs a person before it moves again."""


class CheckpointCache:
    """The loaded policy per category, reloaded only when the round's version changes. A
    version that fails to load leaves the previous one in use and says so in ``problem``."""

    def __init__(self, db: Database, blobs: BlobStore) -> None:
        self.db, self.blobs = db, blobs
        self.loaded: dict[GarmentCategory, tuple[int, Policy]] = {}
        self.problem = ""

    def policy_for(self, category: GarmentCategory, pinned: int | None) -> tuple[Policy, int]:
        version = pinned if pinned is not None else _current_version(self.db, category)
        previous = self.loaded.get(category)
        if version is None:
            raise Refused(f"no published {category.value} checkpoint: publish one, or start the round "
                          "with --policy expert to collect demonstrations")
        if previous is not None and previous[0] == version:
            return previous[1], version
        try:
            policy = Policy.from_checkpoint(load_checkpoint_bytes(self.db, self.blobs, version))
        except Exception as error:  # noqa: BLE001 - bad blob, wrong format, config or weights mismatch
            reason = f"checkpoint v{version} failed to load ({type(error).__name__}: {error})"
            if previous is None:
                self.problem = reason
                raise Refused(f"{reason}; no earlier {category.value} checkpoint is loaded") from None
            self.problem = f"{reason}; still using v{previous[0]}"
            log.warning("%s", self.problem)
            return previous[1], previous[0]
        log.info("loaded checkpoint v%d for %s%s", version, category.value,
                 "" if previous is None else f" (was v{previous[0]})")
        self.loaded[category], self.problem = (version, policy), ""
        return policy, version


def _current_version(db: Database, category: GarmentCategory) -> int | None:
    checkpoint = current_checkpoint(db, category)
    return None if checkpoint is None else checkpoint.version


@dataclass(frozen=True)
class Claimed:
    episode_id: int
    round_id: int
    seed: int
    recipe: str
    garment_params: dict | None
    garment_index: int
    make_decider: Callable[[Rig], Decider]
    annotations_needed: int


class Worker:
    """``run()`` until there is nothing to do (``once``) or a signal says stop.

    ``make_rig`` builds the rig for a claimed episode; by default the simulator or the replay
    rig of ``config.backend``, or on the ``rig`` backend the lab's rig, built from
    ``config.rig`` once for the worker's life (see the module)."""

    def __init__(self, db: Database, blobs: BlobStore, config: WorkerConfig,
                 make_rig: Callable[[Claimed], Rig] | None = None) -> None:
        self.db, self.blobs, self.config = db, blobs, config
        self.make_rig = make_rig or self._rig
        self.rig_given = make_rig is not None  # a test's or a script's rigs, per episode, on any backend
        self.checkpoints = CheckpointCache(db, blobs)
        self.stopping = threading.Event()
        # (state, episode id, step) as one tuple: the heartbeat thread reads it whole, never half-updated
        self.status: tuple[str, int | None, int | None] = ("starting", None, None)
        self.version: int | None = None
        self.refusals: dict[int, str] = {}
        self.results: list[EpisodeResult] = []
        self.calibration: Calibration | None = None
        self.lab_rig: Rig | None = None  # the rig backend's one rig, connected while run() runs
        self.halted = ""  # why the lab's rig stopped the worker

    # ---- process -------------------------------------------------------------------------
    def run(self, handle_signals: bool = False) -> None:
        import torch

        torch.set_num_threads(self.config.torch_threads)
        if self.config.backend is Backend.replay:
            from robot_worker.replay import load_recordings

            load_recordings(Path(self.config.replay_source))  # a bad recording fails here, before any claim
        if self.config.calibration is not None:
            self.calibration = load_calibration(self.config.calibration)
        with self._lab_rig():  # a bad factory or a rig that does not connect fails here, before any claim
            self._loop(handle_signals)
        if self.halted:
            raise RigHalted(self.halted)

    @contextmanager
    def _lab_rig(self) -> Iterator[None]:
        """The rig backend's rig, built and connected for the ``with`` block (nothing otherwise)."""
        if self.config.backend is not Backend.rig or self.rig_given:
            yield
            return
        rig = build_rig(self.config.rig, RigSettings(self.config.worker_id, self.calibration))
        with connected(rig):
            log.info("worker %s connected rig %s (%s)", self.config.worker_id, self.config.rig, type(rig).__name__)
            self.lab_rig = rig
            try:
                yield
            finally:
                self.lab_rig = None

    def _loop(self, handle_signals: bool) -> None:
        if handle_signals:
            for signum in (signal.SIGTERM, signal.SIGINT):
                signal.signal(signum, self._on_signal)
        beats = threading.Thread(target=self._heartbeats, name="heartbeat", daemon=True)
        beats.start()
        log.info("worker %s started (%s backend)", self.config.worker_id, self.config.backend.value)
        try:
            while not self.stopping.is_set():
                workers.requeue_silent(self.db, silent_seconds=self.config.silent_seconds,
                                       actor=f"worker:{self.config.worker_id}")
                claimed = self._claim()
                if claimed is None:
                    if self.config.once:
                        break
                    self._set("idle")
                    self.stopping.wait(self.config.poll_seconds)
                    continue
                self._run(claimed)
        finally:
            self._set("stopped")
            self.stopping.set()
            beats.join(timeout=5)
            self._beat()
            log.info("worker %s stopped after %d episodes", self.config.worker_id, len(self.results))

    def _on_signal(self, signum: int, _frame: object) -> None:
        log.info("worker %s got %s: finishing the step in flight", self.config.worker_id, signal.Signals(signum).name)
        self.stopping.set()

    def _set(self, state: str, episode_id: int | None = None, step: int | None = None) -> None:
        self.status = (state, episode_id, step)

    def _heartbeats(self) -> None:
        while not self.stopping.wait(self.config.heartbeat_seconds):
            self._beat()

    def _beat(self) -> None:
        message = self.checkpoints.problem or "; ".join(self.refusals.values())
        state, episode_id, step = self.status
        try:
            heartbeat(self.db, self.config.worker_id, state=state, hostname=socket.gethostname(),
                      pid=os.getpid(), backend=self.config.backend, episode_id=episode_id,
                      checkpoint_version=self.version, step=step, message=message)
        except Exception as error:  # noqa: BLE001 - a missed beat must not kill the worker
            log.warning("heartbeat failed: %s", error)

    # ---- claiming --------------------------------------------------------------------------
    def _claim(self) -> Claimed | None:
        """The next episode of the oldest running round of this backend this worker can run."""
        with self.db.session() as session:
            query = select(CollectionRound).where(CollectionRound.status == RoundStatus.running,
                                                  CollectionRound.backend == self.config.backend)
            if self.config.round_id is not None:
                query = query.where(CollectionRound.id == self.config.round_id)
            rounds = list(session.scalars(query.order_by(CollectionRound.id)))
        for collection_round in rounds:
            try:
                make_decider = self._decider_for(collection_round)
            except Refused as error:
                if self.refusals.get(collection_round.id) != str(error):
                    log.warning("worker %s refuses round %d: %s", self.config.worker_id, collection_round.id, error)
                self.refusals[collection_round.id] = f"round {collection_round.id}: {error}"
                if self.config.round_id is not None:
                    raise
                continue
            self.refusals.pop(collection_round.id, None)
            spacing = self.config.sim_spacing if self.config.backend is Backend.sim else None
            episode = claim_next_episode(self.db, self.config.worker_id, collection_round.id, sim_spacing=spacing)
            if episode is not None:
                return self._claimed(episode, make_decider, collection_round.policy)
        return None

    def _decider_for(self, collection_round: CollectionRound) -> Callable[[Rig], Decider]:
        if collection_round.policy is RoundPolicy.expert:
            if self.config.backend is Backend.rig:
                raise Refused("the scripted expert runs only in the simulator: it reads the simulator's ground "
                              "truth, which a lab's rig has none of; run the rig round with the checkpoint policy")
            if self.config.backend is not Backend.sim:
                raise Refused("the scripted expert runs only in the simulator")
            return ExpertDecider
        policy, version = self.checkpoints.policy_for(collection_round.category,
                                                      collection_round.pinned_checkpoint_version)
        rate = collection_round.exploration_rate
        return lambda _rig: ModelDecider(policy, version, rate)

    def _claimed(self, episode: Episode, make_decider: Callable[[Rig], Decider], policy: RoundPolicy) -> Claimed:
        with self.db.session() as session:
            garment = session.get(Garment, episode.garment_id)
            params = garment.template_params
        return Claimed(episode.id, episode.round_id, episode.seed, episode.init_recipe.get("kind", ""), params,
                       episode.index, make_decider, 0 if policy is RoundPolicy.expert else 1)

    # ---- one episode -----------------------------------------------------------------------
    def _run(self, claimed: Claimed) -> None:
        """Run one claimed episode; a crash (any error this worker does not expect, a lab rig's
        included) hands the episode back before it surfaces, so it is not left running until the
        worker is found silent."""
        self._set("running", claimed.episode_id, 0)
        try:
            self._run_episode(claimed)
        except BaseException as error:
            self._give_back(claimed, f"the worker crashed: {type(error).__name__}: {error}")
            raise

    def _run_episode(self, claimed: Claimed) -> None:
        """On the lab's rig, or on one built (and connected) for this episode."""
        if self.lab_rig is not None:
            self._run_on(self.lab_rig, claimed)
            return
        try:
            rig = self.make_rig(claimed)
        except (FoldLoopError, ValueError) as error:  # a garment or recording this backend cannot use
            self._cannot_run(claimed, error)
            return
        with connected(rig):
            self._run_on(rig, claimed)

    def _cannot_run(self, claimed: Claimed, error: Exception) -> None:
        log.error("episode %d cannot run: %s", claimed.episode_id, error)
        finish_episode(self.db, claimed.episode_id, self.config.worker_id, status=EpisodeStatus.failed,
                       success=False, final_coverage=None, final_iou=None, steps=0)

    def _run_on(self, rig: Rig, claimed: Claimed) -> None:
        try:
            rig.reset(claimed.recipe or None)
        except (FoldLoopError, ValueError) as error:  # a garment or recording this backend cannot use
            self._cannot_run(claimed, error)
            return
        except RigStopped as error:
            result = EpisodeResult(EpisodeStatus.failed, False, None, None, 0, f"the rig stopped: {error}",
                                   rig_stopped=True)
            self._after(claimed, result, None)
            return
        decider = claimed.make_decider(rig)
        version = self.version = decider.checkpoint_version

        def record(step: Step) -> None:
            self._log(claimed, step, version)
            self._set("running", claimed.episode_id, step.index + 1)

        result = run_episode(rig, decider, self.config.episode, np.random.default_rng(claimed.seed),
                             record, lambda: self._stop_reason(claimed.episode_id))
        self._after(claimed, result, version)

    def _after(self, claimed: Claimed, result: EpisodeResult, version: int | None) -> None:
        """Record how the episode ended: finished, or handed back (a shutdown; the lab's rig stopped)."""
        self.results.append(result)
        log.info("episode %d: %s after %d steps (%s)", claimed.episode_id, result.status.value, result.steps,
                 result.reason)
        if result.status is EpisodeStatus.aborted and result.reason == SHUTDOWN:
            self._give_back(claimed, SHUTDOWN)
        elif result.rig_stopped and self.config.backend is Backend.rig:
            self._give_back(claimed, result.reason)
            self.halted = f"{result.reason}; episode {claimed.episode_id} was handed back and the worker stopped"
            log.error("worker %s: %s", self.config.worker_id, self.halted)
            self.stopping.set()
        elif result.reason != LOST:
            try:
                finish_episode(self.db, claimed.episode_id, self.config.worker_id, status=result.status,
                               success=result.success, final_coverage=result.final_coverage,
                               final_iou=result.final_iou, steps=result.steps, checkpoint_version=version)
            except Conflict as error:  # given back while we ran (we were thought dead)
                log.warning("episode %d could not be finished: %s", claimed.episode_id, error)
        self._set("idle")

    def _give_back(self, claimed: Claimed, reason: str) -> None:
        """Queue a fresh copy of the episode; a failure is logged, never raised (this runs on the
        way out of a crash, whose own error must surface)."""
        try:
            workers.give_back(self.db, claimed.episode_id, actor=f"worker:{self.config.worker_id}", reason=reason)
        except Exception as error:  # noqa: BLE001 - finished meanwhile, or the store is gone
            log.warning("episode %d could not be handed back: %s", claimed.episode_id, error)

    def _rig(self, claimed: Claimed) -> Rig:
        if self.config.backend is Backend.rig:  # only reached when run() has no lab rig: never
            raise RuntimeError("the rig backend's rig is built once in run(), not per episode")
        if self.config.backend is Backend.replay:
            from robot_worker.replay import ReplayRig

            return ReplayRig.open(self.config.replay_source, claimed.garment_index)
        from robot_worker.sim.camera import Camera
        from robot_worker.sim.garment import GarmentTemplate
        from robot_worker.sim.rig import SimRig

        if not claimed.garment_params:
            raise Refused(f"episode {claimed.episode_id}'s garment has no simulator template parameters")
        template = GarmentTemplate.from_params(claimed.garment_params)
        if self.config.sim_spacing is not None:
            template = dataclasses.replace(template, spacing=self.config.sim_spacing)
        scale = self.config.image_scale
        camera = Camera(width=round(640 * scale), height_px=round(480 * scale), focal=525.0 * scale)
        return SimRig(template, claimed.seed, camera=camera)

    def _stop_reason(self, episode_id: int) -> str | None:
        """Why the episode must stop before its next step: shutdown, the round aborted, or the
        episode given back to another worker (this one was thought dead). Paused rounds go on."""
        if self.stopping.is_set():
            return SHUTDOWN
        with self.db.session() as session:
            row = session.execute(
                select(Episode.status, Episode.worker_id, CollectionRound.status)
                .join(CollectionRound, CollectionRound.id == Episode.round_id).where(Episode.id == episode_id)
            ).one()
        if row[0] is not EpisodeStatus.running or row[1] != self.config.worker_id:
            return LOST
        return "the round was aborted" if row[2] is RoundStatus.aborted else None

    def _log(self, claimed: Claimed, step: Step, version: int | None) -> None:
        decision = step.decision
        arrays = {**frame_arrays(step.frame), **decision.arrays}
        if step.sim_state is not None:
            arrays["sim_state"] = step.sim_state
        fields = SampleFields(
            camera=camera_fields(step.frame, None if self.calibration is None else self.calibration.sample_fields()),
            prediction=None if decision.prediction is None else decision.prediction.to_dict(),
            checkpoint_version=version,
            action_type=decision.action.action_type,
            action_points=decision.action.points.tolist(),
            exploratory=decision.exploratory,
            fallback=decision.fallback,
            metrics_before=None if step.before is None else step.before.as_dict(),
            metrics_after=None if step.after is None else step.after.as_dict(),
            uncertainty=decision.uncertainty,
            annotations_needed=claimed.annotations_needed,
        )
        log_sample(self.db, self.blobs, claimed.episode_id, step.index, arrays, fields)


SHUTDOWN = "the worker is shutting down"
LOST = "the episode was given back to another worker"

