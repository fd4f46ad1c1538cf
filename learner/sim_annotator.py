"""A simulated annotator: a client of the web app's JSON API that answers as a person would,
from simulator ground truth (``foldloop annotate-sim``).

It takes exactly a person's path (``app/api.py``): a bearer token, one lease at a time,
heartbeats while it thinks, the page's payload, an idempotency key per answer that a retry
reuses, and retries with backoff when the network fails. What a person sees, it rebuilds:
``GET /api/sim/sample`` (``app/sim_api.py``) gives the leased sample's garment template, the
cloth's vertex positions at the step and the ground-truth NOCS of every observed point.

- Best action type and points: the scripted expert's choice for that state
  (``robot_worker.sim.expert.expert_action``), in the store's point order.
- Each fling-pair comparison: by the expected outcome of both pairs, from a fork of the
  simulator state executing each fling (``rollout``, the honest oracle; the R_CA reward of the
  result, cached per pair within a sample), from the same fling on coarse twins of the garment
  laid in that state (``coarse``: a fraction of the cost, and most of the rollout's ranking; see
  ``robot_worker.sim.coarse``), from the same fling on the garment at half the solver's
  substeps (``quick``: 72 % of the cost, and it ranks the rollouts' mean outcome at 0.8 or
  more), or from the keypoint proxy (``keypoints``: how wide across the garment, in ground-truth
  NOCS x, the two grasps are, ``fling_pair_score``; cheapest, and a rough ranking). Within a
  margin the pairs are "equal".
- "My pair beats every predicted pair" (best-vs-all, fling answers only): yes only when the
  expert's own pair beats, by the same oracle, each pair that a "yes" stands for
  (``store.questions.best_vs_all``).
- Like a person, it is sometimes wrong (``noise``: a definite label replaced by another) and
  sometimes unsure (``cant_tell``).

At the end it prints throughput and how often its submitted labels agree with the rollout
oracle (with ``quick``, ``coarse`` or ``keypoints``, on every ``audit_every``-th sample it also runs the rollouts).
"""

from __future__ import annotations

import base64
import dataclasses
import io
import logging
import random
import threading
import time
import uuid
from abc import ABC, abstractmethod
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, Protocol

import click
import numpy as np
import requests
from requests.adapters import HTTPAdapter
from urllib3.util.retry import Retry

from store.enums import ActionType, ComparisonLabel, SkipReason
from store.errors import FoldLoopError

if TYPE_CHECKING:  # the simulator (numba) loads only when a sample is answered
    from robot_worker.sim.metrics import Metrics

log = logging.getLogger(__name__)

OracleKind = Literal["rollout", "quick", "coarse", "keypoints"]
# rollout: R_CA rewards (units of metrics.REWARD_SCALE) closer than this are "equal"
ROLLOUT_EQUAL_MARGIN = 0.25
# keypoints: grasp widths across the garment (NOCS x, 0 to 1) closer than this are "equal"
KEYPOINT_EQUAL_MARGIN = 0.03
SIM_ARRAYS = "sim_state,xyz,rgb,nocs,vertex,image,depth,mask"
RETRY_STATUSES = frozenset({502, 503, 504})
MAX_BACKOFF_SECONDS = 10.0
DEFINITE = (ComparisonLabel.first_better, ComparisonLabel.second_better, ComparisonLabel.equal)


class ApiError(FoldLoopError):
    """The web app refused a request (4xx) or could not be reached after every retry."""

    def __init__(self, status: int | None, message: str) -> None:
        super().__init__(f"{message} (HTTP {status})" if status else message)
        self.status = status


class ApiClient:
    """JSON over HTTP with a bearer token. Connection errors, read timeouts and 502/503/504 are
    retried by urllib3's ``Retry`` (through requests' ``HTTPAdapter``) with exponential backoff
    and jitter, every method included: each POST the annotator sends is idempotent (an answer
    carries its idempotency key, a lease or a heartbeat is safe twice). Any other refusal
    raises ``ApiError`` at once, and so does a failure left after every retry."""

    def __init__(self, url: str, token: str, *, retries: int = 5, backoff: float = 0.5,
                 timeout: float = 60.0) -> None:
        if not url.startswith(("http://", "https://")):
            raise ApiError(None, f"--url must start with http:// or https://, got {url!r}")
        self.url = url.rstrip("/")
        self.retries = retries
        self.timeout = timeout
        retry = Retry(total=retries, connect=retries, read=retries, status=retries, other=0,
                      status_forcelist=RETRY_STATUSES, allowed_methods=None, backoff_factor=backoff,
                      backoff_max=MAX_BACKOFF_SECONDS, backoff_jitter=backoff, raise_on_status=False)
        self.session = requests.Session()
        for prefix in ("http://", "https://"):
            self.session.mount(prefix, HTTPAdapter(max_retries=retry))
        self.session.headers.update({"Authorization": f"Bearer {token}", "Accept": "application/json"})

    def get(self, path: str, headers: dict[str, str] | None = None) -> dict[str, Any]:
        return self.request("GET", path, None, headers)

    def post(self, path: str, body: dict[str, Any]) -> dict[str, Any]:
        return self.request("POST", path, body)

    def request(self, method: str, path: str, body: dict[str, Any] | None = None,
                headers: dict[str, str] | None = None) -> dict[str, Any]:
        tries = f"after {self.retries + 1} tries"
        try:
            response = self.session.request(method, self.url + path, json=body, headers=headers,
                                            timeout=self.timeout)
        except requests.RequestException as error:
            raise ApiError(None, f"{method} {path}: no answer from {self.url} {tries} ({error})") from None
        if response.status_code in RETRY_STATUSES:
            raise ApiError(response.status_code, f"{method} {path}: no answer from {self.url} {tries} "
                                                 f"({_error_message(response)})")
        if not response.ok:
            raise ApiError(response.status_code, f"{method} {path}: {_error_message(response)}")
        return response.json()


def _error_message(response: requests.Response) -> str:
    try:
        return str(response.json().get("error", response.reason))
    except (ValueError, AttributeError):
        return str(response.reason)


# ---- the sample as the simulator sees it ---------------------------------------------------


@dataclass(frozen=True)
class SimSample:
    """A leased sample rebuilt in the simulator: the rig with the cloth as it was at the step,
    the state itself (to fork from), and the camera frame the worker logged."""

    sample_id: int
    rig: Any  # robot_worker.sim.rig.SimRig
    state: np.ndarray  # (V, 3) float32 cloth vertex positions at observation time
    frame: Any  # robot_worker.rig.Frame


def decode_npy(text: str) -> np.ndarray:
    return np.load(io.BytesIO(base64.b64decode(text)), allow_pickle=False)


class Unanswerable(FoldLoopError):
    """The sample cannot be rebuilt in this simulator; it is skipped, as a person skips."""


def rig_at(template_params: dict[str, Any], sim_spacing: float | None, seed: int, camera: dict[str, Any],
           state: np.ndarray, what: str) -> Any:
    """A simulator rig with the garment of ``template_params`` (at the grid step the worker ran
    it with, when it overrode the garment's), seen by the logged ``camera``, its cloth at
    ``state``; ``Unanswerable`` naming ``what`` when the state does not fit the garment."""
    from robot_worker.sim.camera import Camera
    from robot_worker.sim.garment import GarmentTemplate
    from robot_worker.sim.rig import SimRig

    intrinsics, extrinsics = np.asarray(camera["intrinsics"]), np.asarray(camera["extrinsics"])
    # a simulated camera is fixed by its image size, focal length and height above the table
    lens = Camera(width=int(camera["width"]), height_px=int(camera["height"]), focal=float(intrinsics[0, 0]),
                  height=float(extrinsics[2, 3]))
    template = GarmentTemplate.from_params(template_params)
    if sim_spacing is not None:
        template = dataclasses.replace(template, spacing=float(sim_spacing))
    rig = SimRig(template, seed, camera=lens)
    if state.shape != rig.positions.shape:
        raise Unanswerable(f"{what}: its cloth state has {len(state)} vertices but the garment's template builds "
                           f"{len(rig.positions)} at grid step {template.spacing} m")
    rig.cloth.set_state(state)
    return rig


def rebuild(truth: dict[str, Any]) -> SimSample:
    """The simulator at the sample's step, from ``GET /api/sim/sample``'s reply: the garment
    rebuilt from its template, seen by the camera that took the frame, the cloth restored."""
    from robot_worker.rig import Frame

    arrays = {name: decode_npy(text) for name, text in truth["arrays"].items()}
    camera = truth["camera"] or {}
    rig = rig_at(truth["garment"]["template_params"], truth["episode"].get("sim_spacing"),
                 int(truth["episode"]["seed"]), camera, arrays["sim_state"],
                 f"sample {truth['sample_id']} of garment {truth['garment']['name']}")
    frame = Frame(rgb=arrays["image"], depth=arrays["depth"], mask=arrays["mask"], points_xyz=arrays["xyz"],
                  points_rgb=arrays["rgb"], points_nocs=arrays["nocs"], points_vertex=arrays["vertex"],
                  intrinsics=np.asarray(camera["intrinsics"]), extrinsics=np.asarray(camera["extrinsics"]))
    return SimSample(int(truth["sample_id"]), rig, arrays["sim_state"], frame)


# ---- oracles -------------------------------------------------------------------------------


class PairOracle(Protocol):
    """How good a fling pair (2, 3) world frame (left, right) is; higher is better. Two pairs
    closer than ``margin`` are equal."""

    margin: float

    def score(self, pair: np.ndarray) -> float: ...


class RewardOracle(ABC):
    """Ranks a pair by the R_CA reward, (1 - beta) R_C + beta R_A with the policy's own beta, of
    flinging it from the sample's state (so the label says what the scores are trained to rank),
    cached per pair. A fling the rig refuses (off the cloth, out of reach) is worse than any that
    runs. Subclasses say where the fling runs."""

    margin = ROLLOUT_EQUAL_MARGIN

    def __init__(self, sample: SimSample) -> None:
        from policy.config import UFONetConfig

        self.sample = sample
        self.beta = UFONetConfig().alignment_weight
        self._scores: dict[tuple[float, ...], float] = {}
        self.rollouts = 0

    def score(self, pair: np.ndarray) -> float:
        key = tuple(np.round(np.asarray(pair, dtype=float), 5).ravel())
        if key not in self._scores:
            reward = self._reward(np.asarray(pair[0], float), np.asarray(pair[1], float))
            self.rollouts += 1
            self._scores[key] = -np.inf if reward is None else reward
        return self._scores[key]

    def r_ca(self, before: Metrics, after: Metrics) -> float:
        from robot_worker.sim.metrics import rewards

        r_c, r_a = rewards(before, after)
        return (1 - self.beta) * r_c + self.beta * r_a

    @abstractmethod
    def _reward(self, p1: np.ndarray, p2: np.ndarray) -> float | None:
        """R_CA of flinging by p1 and p2 from the sample's state; None when the rig refuses."""


class RolloutOracle(RewardOracle):
    """Fork the simulator state and fling: the honest oracle, seconds a pair."""

    def __init__(self, sample: SimSample, rig: Any = None) -> None:
        super().__init__(sample)
        self.rig = sample.rig if rig is None else rig
        self.rig.cloth.set_state(sample.state)
        self.before = self.rig.metrics()

    def _reward(self, p1: np.ndarray, p2: np.ndarray) -> float | None:
        outcome = self.rewards(p1, p2)
        return None if outcome is None else (1 - self.beta) * outcome[0] + self.beta * outcome[1]

    def rewards(self, p1: np.ndarray, p2: np.ndarray) -> tuple[float, float] | None:
        """(R_C, R_A) of flinging by p1 and p2 from the sample's state; None when the rig refuses."""
        from robot_worker.sim.metrics import rewards

        self.rig.cloth.set_state(self.sample.state)
        outcome = self.rig.fling(p1, p2)
        result = rewards(self.before, self.rig.metrics()) if outcome.ok else None
        self.rig.cloth.set_state(self.sample.state)  # the rig stays at the sample's step
        return result


class QuickOracle(RolloutOracle):
    """The same fling on a rig of its own with the solver at half its substeps
    (``robot_worker.sim.coarse.HALF_SUBSTEPS``): 72 % of the rollout's cost; it ranks the mean
    outcome of three rollouts at 0.81 / 0.85, where one rollout ranks it at 0.92 / 0.90 (the
    figures are there)."""

    def __init__(self, sample: SimSample) -> None:
        from robot_worker.sim.coarse import HALF_SUBSTEPS
        from robot_worker.sim.rig import SimRig

        super().__init__(sample, SimRig(sample.rig.template, 0, camera=sample.rig.camera, cloth_config=HALF_SUBSTEPS))


class CoarseOracle(RewardOracle):
    """The fling on coarse twins of the garment laid in the sample's shape
    (``robot_worker.sim.coarse``), the mean of their rewards: a fraction of the rollout's cost,
    and close to its ranking (``TWIN_SPACINGS`` gives the figures)."""

    def __init__(self, sample: SimSample, spacings: list[float]) -> None:
        from robot_worker.sim.coarse import CoarseTwin

        super().__init__(sample)
        self.twins = [CoarseTwin(sample.rig.template, sample.rig.mesh, spacing) for spacing in spacings]
        self.before = [twin.metrics(sample.state) for twin in self.twins]

    def _reward(self, p1: np.ndarray, p2: np.ndarray) -> float | None:
        rewards = []
        for twin, before in zip(self.twins, self.before):
            after = twin.fling(self.sample.state, p1, p2)
            if after is None:
                return None
            rewards.append(self.r_ca(before, after))
        return float(np.mean(rewards))


class KeypointOracle:
    """The cheap proxy: how far apart across the garment (ground-truth NOCS x of the observed
    points nearest each grasp) the pair holds it (``fling_pair_score``, which says how often it
    disagrees with the physics)."""

    margin = KEYPOINT_EQUAL_MARGIN

    def __init__(self, sample: SimSample) -> None:
        self.sample = sample

    def score(self, pair: np.ndarray) -> float:
        from robot_worker.sim.expert import fling_pair_score

        frame = self.sample.frame
        nearest = [int(np.argmin(np.linalg.norm(frame.points_xyz - np.asarray(p), axis=1))) for p in pair]
        return fling_pair_score(self.sample.rig.mesh, frame.points_nocs[nearest[0]], frame.points_nocs[nearest[1]])


def make_oracle(kind: OracleKind, sample: SimSample) -> PairOracle:
    """The oracle of that kind for the sample. ``coarse`` takes the twins coarser than the
    sample's grid; on a grid as coarse as them (a worker's ``--sim-spacing``) it is the rollout."""
    from robot_worker.sim.coarse import TWIN_SPACINGS

    if kind == "keypoints":
        return KeypointOracle(sample)
    if kind == "quick":
        return QuickOracle(sample)
    coarser = [spacing for spacing in TWIN_SPACINGS if spacing > sample.rig.template.spacing]
    return CoarseOracle(sample, coarser) if kind == "coarse" and coarser else RolloutOracle(sample)


def judge(oracle: PairOracle, first: np.ndarray, second: np.ndarray) -> ComparisonLabel:
    """The noiseless label of "first vs second" by ``oracle``."""
    a, b = oracle.score(first), oracle.score(second)
    if a == b or abs(a - b) < oracle.margin:  # a == b: two refused flings (-inf)
        return ComparisonLabel.equal
    return ComparisonLabel.first_better if a > b else ComparisonLabel.second_better


@dataclass
class Person:
    """The ways a person departs from the oracle: unsure (can't tell) with probability
    ``cant_tell``, otherwise wrong (another definite label) with probability ``noise``."""

    noise: float = 0.0
    cant_tell: float = 0.0
    rng: random.Random = field(default_factory=random.Random)

    def __post_init__(self) -> None:
        for name in ("noise", "cant_tell"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be within [0, 1], got {getattr(self, name)}")

    def says(self, truth: ComparisonLabel) -> ComparisonLabel:
        if self.rng.random() < self.cant_tell:
            return ComparisonLabel.cant_tell
        if self.rng.random() < self.noise:
            return self.rng.choice([label for label in DEFINITE if label is not truth])
        return truth


# ---- one answer ----------------------------------------------------------------------------


@dataclass(frozen=True)
class Answer:
    """The payload for ``POST /api/submit`` and the noiseless labels behind its comparisons."""

    annotation: dict[str, Any]
    truths: list[ComparisonLabel]


def _pair(side: dict[str, Any]) -> np.ndarray:
    return np.asarray(side["xyz"], dtype=float)  # (2, 3)


def answer(sample: SimSample, shown: dict[str, Any], oracle: PairOracle, person: Person) -> Answer:
    """The expert's action for the sample's state, and for a fling the comparisons the page
    asked and the best-vs-all reply (``shown``: ``GET /api/sample``'s reply)."""
    from robot_worker.sim.expert import expert_action
    from store.questions import best_vs_all

    metrics = sample.rig.metrics()
    folds_done = 2 if metrics.fold2 else 1 if metrics.fold1 else 0
    expert = expert_action(sample.rig, sample.frame, folds_done)
    annotation: dict[str, Any] = {
        "action": expert.action_type.value,
        "action_points": [[float(value) for value in point] for point in expert.points],
    }
    questions = shown["comparisons"]
    if expert.action_type is not ActionType.fling or not questions:
        return Answer(annotation, [])
    truths = [judge(oracle, _pair(q["first"]), _pair(q["second"])) for q in questions]
    annotation["comparisons"] = [
        {"first": q["first"], "second": q["second"], "label": person.says(truth).value,
         "shown_first": q["shown_first"], "source": "ranking"}
        for q, truth in zip(questions, truths)
    ]
    # "yes" stands for "my pair beats each of these" (best first, so a "no" is found early)
    own = np.asarray(expert.points, dtype=float)
    claimed = best_vs_all(shown["prediction"], annotation["action_points"], True)
    annotation["best_vs_all"] = all(judge(oracle, own, np.asarray(c.second.xyz)) is ComparisonLabel.first_better
                                    for c in claimed)
    return Answer(annotation, truths)


# ---- the session ---------------------------------------------------------------------------


@dataclass(frozen=True)
class AnnotatorConfig:
    url: str
    token: str
    oracle: OracleKind = "rollout"
    noise: float = 0.0
    cant_tell: float = 0.0
    max_samples: int | None = None  # stop after this many answers (None: run until stopped)
    stop_when_empty: bool = False  # stop when the queue is empty instead of waiting for samples
    audit_every: int = 5  # quick, coarse or keypoints oracle: also roll out every n-th sample to measure agreement
    poll_seconds: float = 5.0
    seed: int | None = None


@dataclass
class Summary:
    annotated: int = 0
    comparisons: int = 0
    skipped: int = 0
    rollouts: int = 0
    audited: int = 0  # comparisons with a rollout label
    agreed: int = 0  # of those, submitted label == rollout label
    cant_tell: int = 0  # of those, submitted as can't tell (not counted as agreeing or not)
    seconds: float = 0.0

    def agreement(self) -> float | None:
        counted = self.audited - self.cant_tell
        return self.agreed / counted if counted else None

    def lines(self) -> list[str]:
        rate = 60.0 * self.annotated / self.seconds if self.seconds else 0.0
        per = self.seconds / self.annotated if self.annotated else 0.0
        agreement = self.agreement()
        return [
            f"annotated {self.annotated} samples ({self.comparisons} comparisons, {self.skipped} skipped) "
            f"in {self.seconds:.1f} s: {rate:.1f} samples/min, {per:.1f} s per sample, {self.rollouts} rollouts",
            "agreement with rollout: "
            + (f"{agreement:.1%} of {self.audited - self.cant_tell} comparisons ({self.cant_tell} can't tell)"
               if agreement is not None else "no comparisons audited"),
        ]


@contextmanager
def heartbeats(client: ApiClient, token: str, every: float) -> Iterator[None]:
    """Renew the lease every ``every`` seconds while the body runs (a person thinking)."""
    stop = threading.Event()

    def beat() -> None:
        while not stop.wait(every):
            try:
                client.post("/api/heartbeat", {"token": token})
            except ApiError as error:
                log.warning("heartbeat refused: %s", error)
                return

    thread = threading.Thread(target=beat, name="lease-heartbeat", daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()


class SimAnnotator:
    """One simulated person working through the queue."""

    def __init__(self, config: AnnotatorConfig) -> None:
        self.config = config
        rng = random.Random(config.seed)
        self.client = ApiClient(config.url, config.token)
        self.person = Person(config.noise, config.cant_tell, random.Random(rng.random()))
        self.summary = Summary()
        self._unanswerable: set[int] = set()

    def run(self) -> Summary:
        whoami = self.client.get("/api/whoami")
        log.info("annotating as %s (%s) on %s with the %s oracle", whoami["username"], whoami["role"],
                 self.config.url, self.config.oracle)
        start = time.monotonic()
        try:
            while self.config.max_samples is None or self.summary.annotated < self.config.max_samples:
                if not self._one():
                    if self.config.stop_when_empty:
                        break
                    time.sleep(self.config.poll_seconds)
        finally:
            self.summary.seconds = time.monotonic() - start
        return self.summary

    def _one(self) -> bool:
        """Lease, answer and submit one sample; False when there was nothing to answer."""
        lease = self.client.post("/api/lease", {})["lease"]
        if lease is None:
            return False
        token, sample_id = lease["token"], int(lease["sample_id"])
        if sample_id in self._unanswerable:
            self._release(token, SkipReason.cant_judge)
            return False  # only samples it cannot answer are left for it
        started = time.monotonic()
        try:
            with heartbeats(self.client, token, every=max(lease["lease_seconds"] / 3.0, 1.0)):
                headers = {"X-Lease-Token": token}
                shown = self.client.get("/api/sample?arrays=", headers)
                sample = rebuild(self.client.get(f"/api/sim/sample?arrays={SIM_ARRAYS}", headers))
                reply = self._answer_and_submit(token, sample, shown, started)
        except (ApiError, Unanswerable) as error:
            if isinstance(error, ApiError) and error.status not in (409, 422):
                raise
            log.warning("sample %d skipped: %s", sample_id, error)
            self._unanswerable.add(sample_id)
            self.summary.skipped += 1
            self._release(token, SkipReason.cant_judge)
            return True
        except KeyboardInterrupt:  # stopped mid-answer: give the sample back for someone else
            self._release(token)
            raise
        log.info("sample %d answered: annotation %d, %d comparisons%s", sample_id, reply["annotation_id"],
                 reply["comparisons"], " (repeat)" if reply["repeated"] else "")
        return True

    def _answer_and_submit(self, token: str, sample: SimSample, shown: dict[str, Any],
                           started: float) -> dict[str, Any]:
        oracle = make_oracle(self.config.oracle, sample)
        result = answer(sample, shown, oracle, self.person)
        result.annotation["seconds_spent"] = time.monotonic() - started
        self._audit(sample, oracle, shown["comparisons"], result)
        body = {"token": token, "idempotency_key": uuid.uuid4().hex, "annotation": result.annotation}
        reply = self.client.post("/api/submit", body)  # the client retries with this same key
        self.summary.annotated += 1
        self.summary.comparisons += len(result.truths)
        return reply

    def _audit(self, sample: SimSample, oracle: PairOracle, questions: list[dict[str, Any]], result: Answer) -> None:
        """Count how many submitted labels the rollout oracle agrees with."""
        if not result.truths:
            return
        if type(oracle) is RolloutOracle:  # the labels are the rollout's own
            rollout, truths = oracle, result.truths
        elif self.config.audit_every and self.summary.annotated % self.config.audit_every == 0:
            rollout = RolloutOracle(sample)
            truths = [judge(rollout, _pair(q["first"]), _pair(q["second"])) for q in questions]
        else:
            return
        self.summary.rollouts += rollout.rollouts
        submitted = [ComparisonLabel(c["label"]) for c in result.annotation["comparisons"]]
        self.summary.audited += len(truths)
        self.summary.cant_tell += sum(label is ComparisonLabel.cant_tell for label in submitted)
        self.summary.agreed += sum(label is truth for label, truth in zip(submitted, truths))

    def _release(self, token: str, reason: SkipReason | None = None) -> None:
        """Give the leased sample back: a skip with its reason (so the queue hands this annotator
        other samples first), or, with no reason, only the lease (stopped mid-answer)."""
        try:
            self.client.post("/api/skip", {"token": token} if reason is None else {"token": token, "reason": reason.value})
        except ApiError as error:  # an expired lease needs no release
            log.info("lease not released: %s", error)


@click.command("annotate-sim")
@click.option("--url", required=True, help="The web app, e.g. http://127.0.0.1:5000")
@click.option("--token", envvar="FOLDLOOP_API_TOKEN", required=True,
              help="An annotator's API token ('foldloop tokens create'); or set FOLDLOOP_API_TOKEN.")
@click.option("--oracle", type=click.Choice(["rollout", "quick", "coarse", "keypoints"]), default="rollout",
              show_default=True,
              help="What ranks fling pairs: the rollout; the rollout at half the solver's substeps (72 % of its "
                   "cost); the fling on coarse twins of the garment (cheaper, rougher; the rollout itself on a grid "
                   "as coarse as they are); or the grasps' width (cheapest, rough).")
@click.option("--noise", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Chance a comparison's label is wrong.")
@click.option("--cant-tell", type=click.FloatRange(0, 1), default=0.0, show_default=True,
              help="Chance a comparison is answered 'can't tell'.")
@click.option("--max", "max_samples", type=click.IntRange(1), default=None, help="Stop after N answers.")
@click.option("--stop-when-empty", is_flag=True, help="Stop when the queue is empty instead of waiting.")
@click.option("--audit-every", type=click.IntRange(0), default=5, show_default=True,
              help="With --oracle quick, coarse or keypoints, roll out every N-th sample too, to measure "
                   "agreement (0: never).")
@click.option("--poll", "poll_seconds", type=click.FloatRange(min=0.1), default=5.0, show_default=True,
              help="Seconds between looks at an empty queue.")
@click.option("--seed", type=int, default=None, help="Seed of the noise and can't-tell draws.")
def annotate_sim(url: str, token: str, oracle: OracleKind, noise: float, cant_tell: float, max_samples: int | None,
                 stop_when_empty: bool, audit_every: int, poll_seconds: float, seed: int | None) -> None:
    """Annotate samples over the web app's JSON API as a person would, from simulator ground truth."""
    annotator = SimAnnotator(AnnotatorConfig(url=url, token=token, oracle=oracle, noise=noise, cant_tell=cant_tell,
                                             max_samples=max_samples, stop_when_empty=stop_when_empty,
                                             audit_every=audit_every, poll_seconds=poll_seconds, seed=seed))
    try:
        annotator.run()
    except KeyboardInterrupt:
        click.echo("stopped", err=True)
    for line in annotator.summary.lines():
        click.echo(line)
