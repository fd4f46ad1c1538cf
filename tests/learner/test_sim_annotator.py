"""The simulated annotator against a served web app (real HTTP on a free port), on
samples logged from real SimRig frames as the worker logs them (TEAM.md contract 3)."""

from __future__ import annotations

import dataclasses
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner
from factories import make_accounts, make_samples, prediction
from flask import Flask, request
from sqlalchemy import select
from werkzeug.serving import make_server

from app import create_app
from foldloop.cli import main
from learner.sim_annotator import (
    ROLLOUT_EQUAL_MARGIN,
    AnnotatorConfig,
    ApiClient,
    ApiError,
    CoarseOracle,
    Person,
    RolloutOracle,
    SimAnnotator,
    SimSample,
    make_oracle,
)
from robot_worker.rig import camera_fields, frame_arrays
from robot_worker.sim.coarse import HALF_SUBSTEPS, TWIN_SPACINGS, CoarseTwin
from robot_worker.sim.expert import expert_action, fling_pair_score
from robot_worker.sim.garment import garment_set
from robot_worker.sim.metrics import rewards
from robot_worker.sim.rig import SimRig
from store.accounts import create_token
from store.blobs import LocalBlobStore
from store.db import Database
from store.enums import ActionType, Backend, ComparisonLabel, GarmentCategory, InitRecipe, Split
from store.errors import InvalidInput
from store.models import Annotation, Episode, Garment, Sample
from store.questions import ranked_pairs
from store.rounds import RoundSpec, claim_next_episode, start_round
from store.samples import SampleFields, log_sample

SEED = 3  # where the search for a state the expert flings from starts


@dataclass
class Served:
    url: str
    db: Database
    blobs: LocalBlobStore
    token: str


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@contextmanager
def serving(application: Flask, port: int) -> Iterator[str]:
    """The app served over real HTTP on 127.0.0.1:``port`` by werkzeug's threaded server in a
    thread (it shuts down cleanly from another thread), stopped on exit."""
    server = make_server("127.0.0.1", port, application, threaded=True)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join(timeout=10)


def _app(db: Database, blob_dir: Path, lease_seconds: int) -> Flask:
    return create_app({"TESTING": True, "DATABASE_URL": db.url, "BLOB_DIR": str(blob_dir),
                       "SECRET_KEY": "test-secret", "LEASE_SECONDS": lease_seconds, "GOLD_RATE": 0.0})


@pytest.fixture
def served(db: Database, tmp_path: Path) -> Iterator[Served]:
    """A served app whose leases expire after 6 s unless renewed (rollouts take minutes, so an
    answer only lands if the annotator's heartbeats work), and an annotator's API token. 2 s was
    too tight for a machine under load: one late heartbeat (every 1 s) lost the lease."""
    accounts = make_accounts(db, annotators=1)
    _, token = create_token(db, accounts.annotators[0].username, "sim annotator")
    with serving(_app(db, tmp_path / "blobs", lease_seconds=6), _free_port()) as url:
        yield Served(url, db, LocalBlobStore(tmp_path / "blobs"), token)


def fling_prediction(xyz: np.ndarray, seed: int) -> dict:
    """A prediction as a worker logs it (``factories.prediction``: candidates on this cloud)
    with at least two pairs the robot could fling, so there are comparisons to judge."""
    for attempt in range(seed, seed + 50):
        try:
            predicted = prediction(xyz, np.random.default_rng(attempt))
        except InvalidInput:  # all its candidates too close together to fling any pair
            continue
        if len(ranked_pairs(predicted)) >= 2:
            return predicted
    raise AssertionError("no prediction with two flingable pairs on this cloud")


@dataclass
class Logged:
    sample: Sample
    rig: SimRig  # still at the sample's step
    frame: object


def flinging_state(template: object, first_seed: int) -> tuple[int, SimRig, object]:
    """The first rig seed from ``first_seed`` whose random-lift state the scripted expert unfolds
    by a fling (the case with comparisons to judge), the rig at that state and its frame."""
    for seed in range(first_seed, first_seed + 20):
        rig = SimRig(template, seed)
        rig.reset(InitRecipe.random_lift)
        frame = rig.observe()
        if expert_action(rig, frame, 0).action_type is ActionType.fling:
            return seed, rig, frame
    raise AssertionError(f"no random-lift state from seed {first_seed} on is unfolded by a fling")


def log_sim_sample(db: Database, blobs: LocalBlobStore, seed: int = SEED, spacing: float | None = None) -> Logged:
    """A round on a simulator garment and one step logged from a real SimRig frame as a worker
    logs it; the episode records the rig's seed and recipe, and ``spacing`` when the worker's
    simulator overrides the garment's grid step (``--sim-spacing``)."""
    stored = garment_set(GarmentCategory.long_sleeve, Split.train, 1, seed=0)[0]
    template = stored if spacing is None else dataclasses.replace(stored, spacing=spacing)
    with db.transaction() as session:
        garment = Garment(name=f"sim-ls-{seed}", category=GarmentCategory.long_sleeve, split=Split.train,
                          width_m=0.7, length_m=0.8, template_params=stored.params)
        session.add(garment)
    start_round(db, RoundSpec(category=garment.category, garment_ids=[garment.id], target_episodes=1,
                              backend=Backend.sim, seed=seed), actor="test")
    claimed = claim_next_episode(db, "sim-test", sim_spacing=spacing)
    assert claimed is not None
    rig_seed, rig, frame = flinging_state(template, seed)
    with db.transaction() as session:
        episode = session.get(Episode, claimed.id)
        episode.seed, episode.init_recipe = rig_seed, {"kind": InitRecipe.random_lift.value}
    predicted = fling_prediction(frame.points_xyz, seed)
    arrays = {**frame_arrays(frame), "sim_state": rig.positions.astype(np.float32)}
    sample = log_sample(db, blobs, claimed.id, 0, arrays,
                        SampleFields(camera=camera_fields(frame), prediction=predicted, action_type=ActionType.fling,
                                     action_points=[predicted["candidates_xyz"][i] for i in predicted["best_pair"]],
                                     metrics_before=rig.metrics().as_dict()))
    rig.cloth.set_state(rig.positions.astype(np.float32))  # the state exactly as logged
    return Logged(sample, rig, frame)


def _annotation(db: Database, sample_id: int) -> Annotation:
    with db.session() as session:
        return session.scalars(select(Annotation).where(Annotation.sample_id == sample_id)).one()


def _ranking(annotation: Annotation) -> list[dict]:
    return [comparison for comparison in annotation.comparisons if comparison["source"] == "ranking"]


def _rca(rig: SimRig, state: np.ndarray, pair: list[list[float]]) -> float:
    """R_CA reward of flinging ``pair`` from ``state`` on a rig of its own."""
    from policy.config import UFONetConfig

    rig.cloth.set_state(state)
    before = rig.metrics()
    assert rig.fling(np.asarray(pair[0]), np.asarray(pair[1])).ok
    r_c, r_a = rewards(before, rig.metrics())
    beta = UFONetConfig().alignment_weight
    return (1 - beta) * r_c + beta * r_a


@pytest.mark.slow
def test_rollout_answers_like_the_expert_and_the_simulated_outcome(served: Served) -> None:
    logged = log_sim_sample(served.db, served.blobs)
    expected = expert_action(logged.rig, logged.frame, 0)

    summary = SimAnnotator(AnnotatorConfig(url=served.url, token=served.token, oracle="rollout",
                                           stop_when_empty=True, seed=0)).run()

    assert (summary.annotated, summary.skipped) == (1, 0)  # landed although the lease is 6 s: heartbeats
    annotation = _annotation(served.db, logged.sample.id)
    assert annotation.action.value == "fling"
    np.testing.assert_allclose(annotation.action_points, expected.points, atol=1e-6)
    ranking = _ranking(annotation)
    assert ranking and summary.comparisons == len(ranking)
    assert summary.agreement() == 1.0 and summary.rollouts >= 2
    # one comparison checked on a rig of the test's own: its label is the outcome of both flings
    first = next(c for c in ranking if c["label"] != ComparisonLabel.equal.value)
    check = SimRig(logged.rig.template, 0)
    state = logged.rig.positions.astype(np.float32)
    a, b = _rca(check, state, first["first"]["xyz"]), _rca(check, state, first["second"]["xyz"])
    assert first["label"] == ("first_better" if a > b else "second_better")


def test_keypoints_labels_follow_the_width_proxy(served: Served) -> None:
    logged = log_sim_sample(served.db, served.blobs)
    summary = SimAnnotator(AnnotatorConfig(url=served.url, token=served.token, oracle="keypoints",
                                           audit_every=0, stop_when_empty=True, seed=0)).run()
    assert summary.annotated == 1 and summary.rollouts == 0
    frame, mesh = logged.frame, logged.rig.mesh

    def proxy(pair: list[list[float]]) -> float:
        nearest = [int(np.argmin(np.linalg.norm(frame.points_xyz - np.asarray(p), axis=1))) for p in pair]
        return fling_pair_score(mesh, frame.points_nocs[nearest[0]], frame.points_nocs[nearest[1]])

    annotation = _annotation(served.db, logged.sample.id)
    ranking = _ranking(annotation)
    assert len(ranking) == summary.comparisons > 0
    for comparison in ranking:
        a, b = proxy(comparison["first"]["xyz"]), proxy(comparison["second"]["xyz"])
        label = "equal" if abs(a - b) < 0.03 else "first_better" if a > b else "second_better"
        assert comparison["label"] == label
    # best-vs-all: yes exactly when the expert's pair beats every pair the robot could fling
    candidates = np.asarray(logged.sample.prediction["candidates_xyz"])
    beaten = [proxy(annotation.action_points) - proxy(candidates[list(pair)]) >= 0.03
              for pair in ranked_pairs(logged.sample.prediction)]
    assert annotation.best_vs_all is all(beaten)


def _label(a: float, b: float) -> str:
    """The label two rewards call for, by the reward oracles' margin."""
    return "equal" if abs(a - b) < ROLLOUT_EQUAL_MARGIN else "first_better" if a > b else "second_better"


@pytest.mark.slow
def test_coarse_labels_are_the_flings_of_the_garments_coarse_twin(served: Served) -> None:
    logged = log_sim_sample(served.db, served.blobs)
    summary = SimAnnotator(AnnotatorConfig(url=served.url, token=served.token, oracle="coarse",
                                           audit_every=0, stop_when_empty=True, seed=0)).run()
    assert summary.annotated == 1 and summary.rollouts == 0  # no full-resolution fling was run
    from policy.config import UFONetConfig

    state, beta = logged.rig.positions.copy(), UFONetConfig().alignment_weight
    twins = [CoarseTwin(logged.rig.template, logged.rig.mesh, spacing) for spacing in TWIN_SPACINGS]

    def reward(pair: list[list[float]]) -> float:
        """The mean over the twins of R_CA, each from its own metrics of the state."""
        each = []
        for twin in twins:
            before, after = twin.metrics(state), twin.fling(state, *np.asarray(pair))
            assert after is not None
            r_c, r_a = rewards(before, after)
            each.append((1 - beta) * r_c + beta * r_a)
        return float(np.mean(each))

    ranking = _ranking(_annotation(served.db, logged.sample.id))
    assert len(ranking) == summary.comparisons > 0
    for comparison in ranking:
        a, b = reward(comparison["first"]["xyz"]), reward(comparison["second"]["xyz"])
        assert comparison["label"] == _label(a, b)


@pytest.mark.slow
def test_quick_labels_are_the_flings_at_half_the_solvers_substeps(served: Served) -> None:
    logged = log_sim_sample(served.db, served.blobs)
    summary = SimAnnotator(AnnotatorConfig(url=served.url, token=served.token, oracle="quick",
                                           audit_every=0, stop_when_empty=True, seed=0)).run()
    assert summary.annotated == 1 and summary.rollouts == 0  # no fling at the solver's full substeps
    quick = SimRig(logged.rig.template, 0, cloth_config=HALF_SUBSTEPS)
    state = logged.rig.positions.astype(np.float32)
    ranking = _ranking(_annotation(served.db, logged.sample.id))
    assert len(ranking) == summary.comparisons > 0
    for comparison in ranking:
        a, b = _rca(quick, state, comparison["first"]["xyz"]), _rca(quick, state, comparison["second"]["xyz"])
        assert comparison["label"] == _label(a, b)


def test_a_sample_logged_with_a_worker_grid_step_is_answered(served: Served) -> None:
    spacing = 0.05  # not the garment's own ~2 cm: the mesh, and so the logged cloth state, is another size
    assert garment_set(GarmentCategory.long_sleeve, Split.train, 1, seed=0)[0].spacing != spacing
    logged = log_sim_sample(served.db, served.blobs, spacing=spacing)
    summary = SimAnnotator(AnnotatorConfig(url=served.url, token=served.token, oracle="keypoints",
                                           stop_when_empty=True, seed=0)).run()
    assert (summary.annotated, summary.skipped) == (1, 0)
    assert _annotation(served.db, logged.sample.id).action.value == "fling"


@pytest.mark.parametrize(("spacing", "twins"), [(None, list(TWIN_SPACINGS)), (0.042, [0.045]), (0.05, None)])
def test_the_coarse_oracle_takes_the_twins_coarser_than_the_sample_else_the_rollout(spacing, twins) -> None:
    template = garment_set(GarmentCategory.long_sleeve, Split.train, 1, seed=0)[0]
    rig = SimRig(template if spacing is None else dataclasses.replace(template, spacing=spacing), 0)
    oracle = make_oracle("coarse", SimSample(0, rig, rig.positions.copy(), rig.observe()))
    if twins is None:
        assert isinstance(oracle, RolloutOracle)
    else:
        assert isinstance(oracle, CoarseOracle) and [t.rig.template.spacing for t in oracle.twins] == twins


def test_a_person_errs_and_hesitates_at_the_configured_rates() -> None:
    import random

    truth = ComparisonLabel.first_better
    unsure, wrong = Person(cant_tell=1.0, rng=random.Random(0)), Person(noise=1.0, rng=random.Random(0))
    assert {unsure.says(truth) for _ in range(50)} == {ComparisonLabel.cant_tell}
    wrong = {wrong.says(truth) for _ in range(50)}
    assert wrong == {ComparisonLabel.second_better, ComparisonLabel.equal}
    person = Person(noise=0.2, cant_tell=0.1, rng=random.Random(1))
    said = [person.says(truth) for _ in range(4000)]
    assert said.count(ComparisonLabel.cant_tell) / 4000 == pytest.approx(0.1, abs=0.02)
    assert 1 - said.count(truth) / 4000 == pytest.approx(0.1 + 0.9 * 0.2, abs=0.03)
    with pytest.raises(ValueError, match="noise"):
        Person(noise=1.5)


def test_samples_not_from_the_simulator_are_refused_and_skipped(served: Served) -> None:
    (sample,) = make_samples(served.db, served.blobs, 1)  # a garment without a simulator template
    client = ApiClient(served.url, served.token, retries=0)
    lease = client.post("/api/lease", {})["lease"]
    with pytest.raises(ApiError, match="has no simulator template") as refused:
        client.get("/api/sim/sample", {"X-Lease-Token": lease["token"]})
    assert refused.value.status == 409
    client.post("/api/skip", {"token": lease["token"]})

    summary = SimAnnotator(AnnotatorConfig(url=served.url, token=served.token, stop_when_empty=True)).run()
    assert (summary.annotated, summary.skipped) == (0, 1)
    with served.db.session() as session:
        row = session.get(Sample, sample.id)
        assert row is not None and row.leases_live == 0 and row.annotations_done == 0


def test_the_sim_route_needs_a_token_a_live_lease_and_known_arrays(served: Served) -> None:
    log_sim_sample(served.db, served.blobs)
    with pytest.raises(ApiError) as anonymous:
        ApiClient(served.url, "not-a-token", retries=0).get("/api/sim/sample")
    assert anonymous.value.status == 401
    client = ApiClient(served.url, served.token, retries=0)
    with pytest.raises(ApiError) as no_lease:
        client.get("/api/sim/sample", {"X-Lease-Token": "nope"})
    assert no_lease.value.status == 409
    token = client.post("/api/lease", {})["lease"]["token"]
    with pytest.raises(ApiError, match="unknown array blobs") as unknown:
        client.get("/api/sim/sample?arrays=sim_state,blobs", {"X-Lease-Token": token})
    assert unknown.value.status == 422
    reply = client.get("/api/sim/sample", {"X-Lease-Token": token})
    assert set(reply["arrays"]) == {"sim_state", "xyz", "nocs", "vertex"} and reply["garment"]["template_params"]


def test_the_client_retries_until_the_server_answers(db: Database, tmp_path: Path) -> None:
    accounts = make_accounts(db, annotators=1)
    _, token = create_token(db, accounts.annotators[0].username, "retry test")
    port = _free_port()
    url = f"http://127.0.0.1:{port}"
    with pytest.raises(ApiError, match="no answer .* after 2 tries"):
        ApiClient(url, token, retries=1, backoff=0.01).get("/api/whoami")

    def serve_late(ready: threading.Event, done: threading.Event) -> None:
        with serving(_app(db, tmp_path / "blobs", lease_seconds=60), port):
            ready.set()
            done.wait(30)

    ready, done = threading.Event(), threading.Event()
    later = threading.Timer(0.5, serve_late, (ready, done))
    later.start()
    try:
        assert ApiClient(url, token, retries=8, backoff=0.1).get("/api/whoami")["username"] == "annotator0"
        assert ready.is_set()
    finally:
        done.set()
        later.join()


def _gateway(statuses: list[int], bodies: list[Any]) -> Flask:
    """A stand-in for a proxy in front of the app: answers each of ``statuses`` in turn (as JSON),
    then 200 with the body it received; every received JSON body goes into ``bodies``."""
    gateway = Flask("gateway")

    @gateway.post("/api/submit")
    def submit() -> tuple[dict[str, Any], int]:
        bodies.append(request.get_json())
        status = statuses.pop(0) if statuses else 200
        return ({"error": f"gateway says {status}"} if status != 200 else {"got": bodies[-1]}), status

    return gateway


def test_the_client_retries_502_503_504_with_the_same_body_and_then_gives_up() -> None:
    bodies: list[Any] = []
    body = {"token": "t", "idempotency_key": "k-1"}
    with serving(_gateway([502, 503, 504], bodies), _free_port()) as url:
        assert ApiClient(url, "token", retries=3, backoff=0.01).post("/api/submit", body) == {"got": body}
    assert bodies == [body] * 4  # three gateway errors retried, the same answer each time
    bodies.clear()
    with serving(_gateway([503, 502, 504, 503], bodies), _free_port()) as url:
        with pytest.raises(ApiError, match="no answer .* after 3 tries .*gateway says 504") as gave_up:
            ApiClient(url, "token", retries=2, backoff=0.01).post("/api/submit", body)
    assert gave_up.value.status == 504 and len(bodies) == 3
    bodies.clear()
    with serving(_gateway([500], bodies), _free_port()) as url:  # not a gateway's: refused at once
        with pytest.raises(ApiError, match="gateway says 500") as refused:
            ApiClient(url, "token", retries=3, backoff=0.01).post("/api/submit", body)
    assert refused.value.status == 500 and len(bodies) == 1


def test_bad_command_line_input_is_one_line_and_exit_1() -> None:
    result = CliRunner().invoke(main, ["annotate-sim", "--url", "ftp://x", "--token", "t"])
    assert result.exit_code == 1 and "must start with http:// or https://" in result.output
    assert "Traceback" not in result.output
