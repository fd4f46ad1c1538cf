"""The pages as people work on them (issue 32), in headless Chromium against the served app: the
3D view frames the whole garment, a click off the cloth is refused with a reason, the 3D view
follows the panel instead of holding it up, one episode numbering, and the operator's pages
read right (workers, rounds, learning curve labels, audit trail, exam counts)."""

from __future__ import annotations

import datetime as dt
import re
import time

import numpy as np
import pytest
from factories import camera, make_accounts, make_samples, prediction, render, tshirt_cloud
from sqlalchemy import select, update

from store import audit, questions
from store.enums import ActionType, Backend, CheckpointStatus, GarmentCategory, RoundPolicy
from store.leasing import lease_next_sample, submit_annotation
from store.models import Annotation, Checkpoint, Episode, Garment, Sample, User, WorkerHeartbeat, utcnow
from store.rounds import RoundSpec, claim_next_episode, heartbeat, start_round
from store.samples import SampleFields, log_sample
from tests.app.browsing import POINTS, TIMEOUT_MS, log_in, screenshot, served, wait_for_view
from tests.app.test_browser import share, view_pixels

pytestmark = [pytest.mark.browser, pytest.mark.slow]

GARMENT = (40, 90, 200)  # the factory cloud's colour
ROUND_EPISODES = 25  # more than a page of the round page
LOPSIDED_INDEX = 6  # the lopsided sample's episode's place in its round
OFF_CLOTH = (0.9, -0.9, 0.0)  # where the lopsided sample's model puts its fold2 picks: far off the cloth
# checkpoints trained on nearly the same number of annotations: their labels sat on top of each other
TRAINED_ON = [0, 12, 12, 13, 13, 40]  # a retrain on the same annotations lands on the same x
AUDIT_FLOAT = 0.6183452796936035


def _lopsided_cloud(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A shirt with a thin strip flung far out towards the camera's bottom edge (world -y):
    its mean point lies near the shirt, the middle of its bounds far below it."""
    body, colours = tshirt_cloud(rng, POINTS - 600)
    along = np.linspace(0.4, 1.1, 600)
    strip = np.column_stack([rng.uniform(-0.03, 0.03, 600), -along, np.full(600, 0.005)]).astype(np.float32)
    return np.concatenate([body, strip]), np.concatenate([colours, np.tile(np.uint8(GARMENT), (600, 1))])


def _populate(db, blobs) -> None:
    accounts = make_accounts(db, annotators=3)
    make_samples(db, blobs, 4, points=POINTS)  # round 1: one episode of fling samples
    # a fling answer with best-vs-all, as the exam page lists it (before the lopsided sample is
    # logged: the newest sample is leased first, and that one is for the framing test)
    annotator = accounts.annotators[2]
    grant = lease_next_sample(db, annotator.id)
    with db.session() as session:
        row = session.get(Sample, grant.sample_id)
    asked = questions.questions_for(row.prediction, grant.lease_id)
    pair = [row.prediction["candidates_xyz"][i] for i in row.prediction["best_pair"]]
    answer = {"action": "fling", "action_points": pair, "best_vs_all": True, "seconds_spent": 9.0,
              "comparisons": [{"first": q["first"], "second": q["second"], "label": "first_better",
                               "shown_first": q["shown_first"], "source": "ranking"} for q in asked]}
    stored = submit_annotation(db, blobs, grant.token, annotator.id, answer, "exam-answer")
    assert len(asked) == 16 and any(c["source"] == "best_vs_all" for c in stored.comparisons)
    with db.session() as session:
        garment = session.get(Garment, 1)
    second = start_round(db, RoundSpec(name="long round", category=GarmentCategory.long_sleeve, garment_ids=[garment.id],
                                       target_episodes=ROUND_EPISODES, backend=Backend.sim, policy=RoundPolicy.expert,
                                       seed=1), actor="test")
    for _ in range(LOPSIDED_INDEX + 1):
        episode = claim_next_episode(db, "sim-1", round_id=second.id)
    rng = np.random.default_rng(5)
    xyz, rgb = _lopsided_cloud(rng)
    predicted = prediction(xyz, rng)
    predicted["fold2_pick"] = [list(OFF_CLOTH), list(OFF_CLOTH)]
    log_sample(db, blobs, episode.id, 0, {"xyz": xyz, "rgb": rgb, **render(xyz, rgb)},
               SampleFields(camera=camera(), prediction=predicted, action_type=ActionType.fling,
                            action_points=[predicted["candidates_xyz"][i] for i in predicted["best_pair"]],
                            metrics_before={"coverage": 0.4, "iou": 0.3}, metrics_after={"coverage": 0.5, "iou": 0.4}))
    # a worker that stopped cleanly and one that went silent, both last heard of ten minutes ago
    heartbeat(db, "sim-stopped", state="stopped", backend=Backend.sim)
    heartbeat(db, "sim-silent", state="running", backend=Backend.sim)
    with db.transaction() as session:
        session.execute(update(WorkerHeartbeat).values(last_seen=utcnow() - dt.timedelta(minutes=10)))
        for version, annotations in enumerate(TRAINED_ON, start=1):
            session.add(Checkpoint(version=version, category=GarmentCategory.long_sleeve, parent_version=version - 1 or None,
                                   blob_hash=f"{version:064x}", blob_size=1, config_name="tiny",
                                   status=CheckpointStatus.published,
                                   training_summary={"losses": {"demo/total": 2.0 / version}, "annotations": annotations},
                                   validation_metrics={"scores": {"preference_accuracy": 0.5 + 0.05 * version}}))
        audit.record(session, "learner", "checkpoint.publish", "checkpoint", 3, category="long_sleeve",
                     held_out_loss=AUDIT_FLOAT, steps=120)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    with served(tmp_path_factory.mktemp("browser-page"), _populate) as served_site:
        yield served_site


def _garment_shown(page) -> np.ndarray:
    """The 3D view's pixels once the garment is painted in it (its colour groups arrive over a
    few frames, slowly under software WebGL), or as they are after TIMEOUT_MS."""
    deadline = time.monotonic() + TIMEOUT_MS / 1000
    while True:
        pixels = view_pixels(page)
        if share(pixels, GARMENT, 45) > 0.02 or time.monotonic() > deadline:
            page.wait_for_timeout(500)  # and the last groups after the first
            return view_pixels(page)
        page.wait_for_timeout(250)


def _episode_of(site, sample_id: int) -> Episode:
    with site["db"].session() as session:
        return session.get(Sample, sample_id).episode


def test_a_lopsided_cloud_is_framed_whole_its_episode_named_as_the_round_page_does_and_withheld_points_explained(browser, site):
    page = log_in(browser, site, "annotator0")
    page.wait_for_selector("#annotate[data-step=action]")
    label = page.text_content("#sample-label")
    sample_id = int(re.match(r"sample (\d+)", label).group(1))
    episode = _episode_of(site, sample_id)
    assert episode.index == LOPSIDED_INDEX, "the newest sample, the lopsided one, comes first"
    wait_for_view(page, sample_id)
    pixels = _garment_shown(page)
    screenshot(page, site, "annotate_lopsided")
    assert share(pixels, GARMENT, 45) > 0.02, "the garment is not in the 3D view"
    border = 6
    edges = {"left": pixels[:, :border], "right": pixels[:, -border:], "bottom": pixels[-border:]}
    touching = {name: share(band, GARMENT, 45) for name, band in edges.items()}
    assert not any(touching.values()), f"the garment runs off the view: {touching}"
    # the page gives the episode the number the round page and the logs give it, and its place
    assert f"episode {episode.id} step 0 (round {episode.round_id}, #{episode.index})" in label
    # its model put the fold2 picks far off the cloth: the page says so plainly (which action,
    # which point, how far), without the coordinates a script's refusal carries
    page.keyboard.press("2")  # fold2
    page.wait_for_selector("#annotate[data-step=points] .withheld")
    text = page.inner_text(".withheld")
    screenshot(page, site, "annotate_withheld")
    assert re.fullmatch(r"The model's fold2 points are not offered: its left pick is \d\.\d\d m from the garment's "
                        r"cloud \(at most 0\.05 m\)\. Click them yourself\.", text.strip()), text
    colour = page.eval_on_selector(".withheld", "element => getComputedStyle(element).color")
    assert colour == "rgb(29, 36, 51)", f"withheld text in {colour}, not the page's text colour"
    page.context.close()
    with site["db"].transaction() as session:  # the other tests' annotators get the shirts
        session.execute(update(Sample).where(Sample.id == sample_id).values(annotations_needed=0))
    operator = log_in(browser, site, "operator", home=r".*/operate/$")
    operator.goto(f"{site['url']}/operate/rounds/{episode.round_id}")
    row = operator.locator("table tr", has_text="ls-train-000").nth(LOPSIDED_INDEX)
    cells = [cell.strip() for cell in row.inner_text().split("\t")]
    assert cells[:2] == [str(episode.id), str(episode.index)], cells
    operator.context.close()


def test_a_click_off_the_cloth_is_refused_with_a_reason_and_one_on_it_is_taken(browser, site):
    page = log_in(browser, site, "annotator1")
    page.wait_for_selector("#annotate[data-step=action]")
    sample_id = int(re.match(r"sample (\d+)", page.text_content("#sample-label")).group(1))
    wait_for_view(page, sample_id)
    page.keyboard.press("1")  # fold1: its two picks must be on the cloth
    page.wait_for_selector("#annotate[data-step=points]")
    box = page.locator("#viewer").bounding_box()
    page.mouse.click(box["x"] + box["width"] * 0.04, box["y"] + box["height"] * 0.95)  # the bare table, a corner
    page.wait_for_selector(".click-refusal")
    assert re.search(r"Click not taken: the click is \d+ cm off the cloth", page.inner_text(".click-refusal"))
    assert page.locator("#step-body .swatch.pick").count() == 0
    screenshot(page, site, "annotate_click_refused")
    page.mouse.click(box["x"] + box["width"] * 0.5, box["y"] + box["height"] * 0.5)  # the shirt's middle
    page.wait_for_selector("#step-body .swatch.pick")
    assert page.locator(".click-refusal").count() == 0
    page.context.close()


def test_judgements_pressed_in_a_row_redraw_the_3d_view_once_they_are_painted(browser, site):
    """The 3D view follows the panel: sixteen comparisons answered as fast as keys go send the
    view a handful of updates (each a redraw that holds the browser up), not one per key; the
    pair names say they are the model's guess."""
    page = log_in(browser, site, "annotator2")
    page.wait_for_selector("#annotate[data-step=action]")
    sample_id = int(re.match(r"sample (\d+)", page.text_content("#sample-label")).group(1))
    wait_for_view(page, sample_id)
    page.keyboard.press("f")
    page.keyboard.press("a")
    page.wait_for_selector("#annotate[data-step=compare0]")
    named = page.inner_text("#step-body .pair")
    page.wait_for_timeout(1000)  # the first comparison's view update has gone
    updates = []
    page.on("request", lambda request: updates.append(request.url)
            if request.method == "POST" and "/api/view/" in request.url else None)
    viewer = site["app"].extensions["foldloop.viewer"]
    answer = viewer.set_overlay

    def busy_view(*args, **kwargs):
        time.sleep(0.5)  # a 3D view slower than the keys (as under software WebGL), deterministically
        return answer(*args, **kwargs)

    viewer.set_overlay = busy_view
    try:
        for _ in range(16):
            page.keyboard.press("3")
        page.wait_for_selector("#annotate:is([data-step=best], [data-step=review])")  # the panel kept up
        page.wait_for_timeout(2000)  # any update still to go
    finally:
        del viewer.set_overlay
    assert 1 <= len(updates) <= 4, f"{len(updates)} 3D view updates for 16 judgements"
    assert "(the model's guess of where they lie; candidates" in named, named
    page.context.close()


def test_the_console_shows_a_stopped_worker_as_stopped_and_a_silent_one_as_stale(browser, site):
    page = log_in(browser, site, "operator", home=r".*/operate/$")
    stopped = page.locator("tr", has_text="sim-stopped").locator("td").last  # its last heartbeat
    silent = page.locator("tr", has_text="sim-silent").locator("td").last
    assert "(stopped)" in stopped.inner_text() and "stale" not in stopped.inner_text()
    assert "(stale" in silent.inner_text()
    red = "rgb(192, 57, 43)"
    assert stopped.evaluate("cell => getComputedStyle(cell).color") != red
    assert silent.evaluate("cell => getComputedStyle(cell).color") == red
    screenshot(page, site, "console_workers")
    page.context.close()


def test_the_round_page_shows_its_episodes_a_page_at_a_time(browser, site):
    page = log_in(browser, site, "operator", home=r".*/operate/$")
    page.goto(f"{site['url']}/operate/rounds/2")
    with site["db"].session() as session:  # the round's episodes, those given back by the console added
        total = len(session.scalars(select(Episode.id).where(Episode.round_id == 2)).all())
    assert 20 < total <= 40
    rows = page.locator("table tr", has_text="ls-train-000")
    assert rows.count() == 20
    assert f"Episodes 1–20 of {total}" in page.inner_text(".pager")
    screenshot(page, site, "round_page_paged")
    page.locator(".pager a[rel=next]").first.click()
    page.wait_for_url(re.compile(r".*page=2$"))
    assert rows.count() == total - 20
    assert page.goto(f"{site['url']}/operate/rounds/2?page=9").status == 404
    assert page.goto(f"{site['url']}/operate/rounds/2?page=x").status == 422  # InvalidInput
    page.context.close()


def test_learning_curve_labels_do_not_print_over_each_other(browser, site):
    page = log_in(browser, site, "operator", home=r".*/operate/$")
    page.goto(f"{site['url']}/dashboard/")
    screenshot(page, site, "dashboard")
    for plot in ("learning-losses", "learning-scores"):
        page.goto(f"{site['url']}/dashboard/plots/{plot}.svg")
        labels = page.locator("text", has_text=re.compile(r"^v\d$"))
        boxes = [labels.nth(i).bounding_box() for i in range(labels.count())]
        assert len(boxes) == len(TRAINED_ON), plot
        overlaps = [(i, j) for i, a in enumerate(boxes) for j, b in enumerate(boxes[:i])
                    if a["x"] < b["x"] + b["width"] and b["x"] < a["x"] + a["width"]
                    and a["y"] < b["y"] + b["height"] and b["y"] < a["y"] + a["height"]]
        assert not overlaps, f"{plot}: labels v{[(i + 1, j + 1) for i, j in overlaps]} overlap"
    page.context.close()


def test_the_audit_trail_shows_figures_not_raw_floats(browser, site):
    page = log_in(browser, site, "operator", home=r".*/operate/$")
    page.goto(f"{site['url']}/checkpoints/")
    trail = page.locator(".card", has_text="Audit trail").inner_text()
    screenshot(page, site, "checkpoints")
    assert "held_out_loss=0.6183" in trail and str(AUDIT_FLOAT) not in trail
    versions = page.locator(".card", has_text="Versions").inner_text()  # a summary without a stage: a mapping
    assert "demo/total: 0.6667" in versions.replace("\n", " ") and "0.6666666" not in versions
    page.context.close()


def test_the_exam_page_counts_the_comparisons_judged_apart_from_best_vs_all(browser, site):
    page = log_in(browser, site, "admin", home=r".*/(operate|exam|dashboard)/$")
    page.goto(f"{site['url']}/exam/")
    with site["db"].session() as session:
        annotator = session.scalars(select(User.id).where(User.username == "annotator2")).one()
        [answer] = session.scalars(select(Annotation).where(Annotation.user_id == annotator)).all()
        derived = sum(1 for c in answer.comparisons if c["source"] == "best_vs_all")
    cell = page.locator(".card", has_text="Recent annotations").locator("tr", has_text="annotator2").locator("td").nth(4).inner_text()
    screenshot(page, site, "exam")
    assert cell.startswith("16 ") and f"against {derived} pairs" in cell, cell
    page.context.close()
