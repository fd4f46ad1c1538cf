"""The annotation page in headless Chromium, against a real served app and its viser 3D view:
what an annotator presses and clicks is what the database holds."""

from __future__ import annotations

import io
import re
import time

import numpy as np
import pytest
from factories import PASSWORD, make_accounts, make_garment, make_samples
from PIL import Image
from sqlalchemy import select, update

from app.viewer import COLOURS
from store.blobs import BlobStore
from store.db import Database
from store.enums import GarmentCategory, LeaseStatus, SkipReason
from store.models import Annotation, Lease, Sample, Skip, User
from store.samples import load_arrays
from tests.app.browsing import (POINTS, TIMEOUT_MS, answer_with_keys, current_sample, log_in, screenshot, served,
                                wait_for_next, wait_for_view)

pytestmark = [pytest.mark.browser, pytest.mark.slow]

COMPARISON_KEYS = ["1", "2", "3", "4"]


def _queue(db: Database, blobs: BlobStore) -> None:
    make_accounts(db, annotators=3)
    make_samples(db, blobs, 12, points=POINTS)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    with served(tmp_path_factory.mktemp("browser"), _queue) as served_site:
        yield served_site


def annotation_of(site, sample_id):
    with site["db"].session() as session:
        return session.scalars(select(Annotation).where(Annotation.sample_id == sample_id)).all()


def sample_row(site, sample_id) -> Sample:
    with site["db"].session() as session:
        return session.get(Sample, sample_id)


def test_fling_sample_with_the_keyboard(browser, site):
    page = log_in(browser, site, "annotator0")
    sample_id = current_sample(page)
    page.keyboard.press("f")
    page.keyboard.press("a")  # the model's pair is right
    pressed = []
    page.wait_for_selector("#annotate[data-step=compare0]")
    # each pair is named by what it grasps, not only by candidate numbers
    assert re.search(r"A: [a-z ]+ \+ [a-z ]+ \(the model's guess of where they lie; candidates \d → \d\)",
                     page.inner_text("#step-body"))
    for i in range(16):  # the page handles keys in order, so no need to wait between them
        key = COMPARISON_KEYS[i % 4]
        pressed.append(key)
        page.keyboard.press(key)
    # the pair is the model's own, so "is yours better than every predicted pair?" is not asked
    page.wait_for_selector("#annotate[data-step=review]")
    assert "best vs all: not asked (your pair is the model's own pair" in page.inner_text("#step-body")
    screenshot(page, site, "annotate_review")
    page.keyboard.press("Enter")
    wait_for_next(page, sample_id)

    [annotation] = annotation_of(site, sample_id)
    row = sample_row(site, sample_id)
    best = row.prediction["best_pair"]
    assert annotation.action.value == "fling"
    assert annotation.action_points == [row.prediction["candidates_xyz"][i] for i in best]
    ranking = [c for c in annotation.comparisons if c["source"] == "ranking"]
    assert len(ranking) == 16
    for key, comparison in zip(pressed, ranking):
        a_is_first = comparison["shown_first"] == "first"
        expected = {"1": "first_better" if a_is_first else "second_better",
                    "2": "second_better" if a_is_first else "first_better",
                    "3": "equal", "4": "cant_tell"}[key]
        assert comparison["label"] == expected
    assert {c["shown_first"] for c in ranking} == {"first", "second"}
    assert annotation.best_vs_all is None  # recorded as not asked
    assert not [c for c in annotation.comparisons if c["source"] == "best_vs_all"]
    page.context.close()


def test_fold_sample_with_clicks_in_the_3d_view(browser, site):
    page = log_in(browser, site, "annotator1")
    sample_id = current_sample(page)
    wait_for_view(page, sample_id)
    page.keyboard.press("1")  # fold1
    page.wait_for_selector("#annotate[data-step=points]")
    box = page.locator("#viewer").bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    offsets = [(-70, -40), (70, -40), (-70, 60), (70, 60)]  # left pick, right pick, left place, right place
    for n, (dx, dy) in enumerate(offsets, start=1):
        page.mouse.click(cx + dx, cy + dy)
        # a function, not an expression string: the page's CSP (no 'unsafe-eval') blocks Playwright's eval
        page.wait_for_function("n => document.querySelectorAll('#step-body .swatch.pick').length >= n"
                               " || document.querySelector('#annotate').dataset.step === 'review'", arg=n)
        if n == 2:
            page.wait_for_timeout(500)  # let the viser client draw the two markers
            screenshot(page, site, "annotate_fold_points")
    page.wait_for_selector("#annotate[data-step=review]")
    page.keyboard.press("Enter")
    wait_for_next(page, sample_id)

    [annotation] = annotation_of(site, sample_id)
    assert annotation.action.value == "fold1"
    points = np.asarray(annotation.action_points)  # (4, 3) world frame
    xyz = load_arrays(site["blobs"], sample_row(site, sample_id), ["xyz"])["xyz"]
    # the picks are points of the cloud (picked on the server from the click's ray); the place
    # targets are where the ray meets the table plane, so a target on the bare table can be given
    assert all(np.min(np.linalg.norm(xyz - point, axis=1)) < 1e-6 for point in points[:2])
    assert (points[2:, 2] == 0).all() and all(np.min(np.linalg.norm(xyz - point, axis=1)) > 1e-6 for point in points[2:])
    # screen right is world +x and screen down is world -y in the top view
    assert points[0, 0] < points[1, 0] and points[2, 0] < points[3, 0]
    assert points[2, 1] < points[0, 1] and points[3, 1] < points[1, 1]
    # equal pixel offsets are equal distances on a flat garment seen from above
    across, down = points[1, 0] - points[0, 0], points[0, 1] - points[2, 1]
    assert across / down == pytest.approx(140 / 100, rel=0.3)
    page.context.close()


def test_pick_and_place_with_the_models_points(browser, site):
    """Every action the expert demonstrates can be chosen, pick-and-place included (key p)."""
    page = log_in(browser, site, "annotator2")
    sample_id = current_sample(page)
    page.wait_for_selector("#step-body li:has-text('pick and place')")
    page.keyboard.press("p")
    page.wait_for_selector("#annotate[data-step=points]")
    assert "Click the 4 pick_and_place points" in page.inner_text("#step-title")
    page.keyboard.press("a")  # the model's pick-and-place points
    page.wait_for_selector("#annotate[data-step=review]")
    page.keyboard.press("Enter")
    wait_for_next(page, sample_id)

    [annotation] = annotation_of(site, sample_id)
    prediction = sample_row(site, sample_id).prediction
    assert annotation.action.value == "pick_and_place"
    assert annotation.action_points == [*prediction["pick_and_place_pick"], *prediction["pick_and_place_place"]]
    page.context.close()


def test_annotators_cannot_open_the_operator_console(browser, site):
    page = log_in(browser, site, "annotator2")
    response = page.goto(f"{site['url']}/operate/")
    assert response.status == 403
    page.context.close()


def test_two_browsers_never_see_the_same_sample(browser, site):
    first, second = log_in(browser, site, "annotator0"), log_in(browser, site, "annotator2")
    seen = {0: [], 1: []}
    for _ in range(2):
        for index, page in enumerate((first, second)):
            sample_id = current_sample(page)
            seen[index].append(sample_id)
            page.keyboard.press("n")  # done
            page.wait_for_selector("#annotate[data-step=review]")
            page.keyboard.press("Enter")
            wait_for_next(page, sample_id)
    assert not set(seen[0]) & set(seen[1])
    # each 3D view holds its own browser's sample, never the other's
    for page in (first, second):
        wait_for_view(page, current_sample(page))
    assert current_sample(first) != current_sample(second)
    first.context.close()
    second.context.close()


def test_leaving_a_leased_sample_gives_its_lease_back(browser, site):
    """The page's beacon as it goes away (POST /annotate/release, its CSRF token in the form,
    since a beacon sends no headers) releases the lease in the database."""
    page = log_in(browser, site, "annotator2")
    sample_id = current_sample(page)
    with site["db"].session() as session:
        user_id = session.scalars(select(User.id).where(User.username == "annotator2")).one()
    lease = select(Lease.status).where(Lease.sample_id == sample_id, Lease.user_id == user_id)
    with site["db"].session() as session:
        assert session.scalars(lease).all() == [LeaseStatus.live]
    page.goto("about:blank")
    deadline = time.monotonic() + 30
    while True:
        with site["db"].session() as session:
            statuses = session.scalars(lease).all()
        if statuses != [LeaseStatus.live] or time.monotonic() > deadline:
            break
        time.sleep(0.1)
    assert statuses == [LeaseStatus.released]
    page.context.close()


def test_skip_asks_why_and_moves_on_to_another_sample(browser, site):
    page = log_in(browser, site, "annotator1")
    first = current_sample(page)
    page.keyboard.press("s")
    page.wait_for_selector("#annotate[data-step=skip]")
    assert [line.strip() for line in page.inner_text("#step-body ul").splitlines()][:3] == [
        "1 can't judge", "2 bad cloud", "3 robot error"]
    page.keyboard.press("Escape")  # changed their mind: back where they were
    page.wait_for_selector("#annotate[data-step=action]")
    page.keyboard.press("s")
    page.keyboard.press("2")
    second = wait_for_next(page, first)
    page.keyboard.press("s")
    page.keyboard.press("3")
    third = wait_for_next(page, second)
    assert len({first, second, third}) == 3  # the skipped samples did not come straight back
    with site["db"].session() as session:
        reasons = dict(session.execute(select(Skip.sample_id, Skip.reason)
                                       .where(Skip.sample_id.in_([first, second]))).all())
    assert reasons == {first: SkipReason.bad_cloud, second: SkipReason.robot_error}
    page.context.close()


def test_an_empty_queue_shows_no_dead_ends(browser, site):
    """With nothing to annotate: no 3D view "connecting..." forever, no skip/back hints, no
    empty reference card, no stray separator in the progress line."""
    with site["db"].transaction() as session:
        needed = dict(session.execute(select(Sample.id, Sample.annotations_needed)).all())
        session.execute(update(Sample).values(annotations_needed=0))
    try:
        page = log_in(browser, site, "annotator2")
        page.wait_for_selector("#annotate[data-step=empty]")
        assert page.inner_text("#step-title") == "Nothing to annotate"
        assert page.inner_text("#view-status") == "3D view: no sample to show"
        assert not page.is_visible("#keys-always") and not page.is_visible("#reference")
        assert page.inner_text("#progress").strip().startswith("done today")
        screenshot(page, site, "annotate_empty")
        page.context.close()
    finally:
        with site["db"].transaction() as session:
            for sample_id, count in needed.items():
                session.execute(update(Sample).where(Sample.id == sample_id).values(annotations_needed=count))


def test_operator_console_as_an_operator_uses_it(browser, site):
    """The console of a running round with no worker alive, its garment list following the
    category, abort asking first; a screenshot of each page an operator or admin opens."""
    make_garment(site["db"], "ss-train-000", GarmentCategory.short_sleeve)
    page = log_in(browser, site, "operator", home=r".*/operate/$")
    warning = page.inner_text(".flash.error")
    assert "No worker is alive for round 1 (sim)" in warning and "foldloop worker --backend sim" in warning
    ls, ss = page.locator("label[for^=garment-]", has_text="ls-train-000"), page.locator("label[for^=garment-]", has_text="ss-train-000")
    assert ls.is_visible() and not ss.is_visible()
    page.select_option("#category", "short_sleeve")
    assert ss.is_visible() and not ls.is_visible()
    page.select_option("#category", "long_sleeve")
    screenshot(page, site, "console_live_round")

    page.goto(f"{site['url']}/operate/rounds/1")
    dialogs = []
    page.once("dialog", lambda dialog: (dialogs.append(dialog.message), dialog.dismiss()))
    page.click("form[action$='/abort'] button")
    assert dialogs and dialogs[0].startswith("Abort round 1?")
    page.wait_for_timeout(300)
    assert page.url.endswith("/operate/rounds/1") and "running" in page.inner_text(".card p")  # not aborted
    page.click("form[action$='/pause'] button")
    page.wait_for_selector(".flash:has-text('Round 1 is now paused')")
    assert page.url.endswith("/operate/rounds/1")
    page.click("form[action$='/resume'] button")
    page.wait_for_selector(".flash:has-text('Round 1 is now running')")
    screenshot(page, site, "round_page")
    for name in ("checkpoints", "dashboard"):
        page.goto(f"{site['url']}/{name}/")
        screenshot(page, site, name)
    page.context.close()
    admin = log_in(browser, site, "admin", home=r".*/(operate|exam|dashboard)/$")
    admin.goto(f"{site['url']}/exam/")
    screenshot(admin, site, "exam")
    admin.context.close()


def test_a_new_annotator_gets_through_ten_samples_with_keys_and_two_clicks(browser, site):
    """A person who has never annotated logs in and, pressing keys only (and 2 clicks for a
    fold's two place targets on the table), answers 10 samples: no refusal, no sample twice."""
    from store.accounts import create_user
    from store.enums import Role
    from store.models import Garment

    with site["db"].session() as session:
        garment = session.get(Garment, 1)
    make_samples(site["db"], site["blobs"], 10, points=POINTS, garment=garment, seed=7)
    user = create_user(site["db"], "newcomer", PASSWORD, Role.annotator)
    page = log_in(browser, site, "newcomer")
    errors = []
    page.on("console", lambda message: errors.append(message.text)
            if message.type == "error" and message.location["url"].startswith(site["url"]) else None)
    plan = ["f", "n", "p", "1", "fold by clicks", "f", "n", "p", "1", "n"]
    seen = []
    for n, answer in enumerate(plan):
        sample_id = current_sample(page)
        assert sample_id not in seen, f"sample {sample_id} came back"
        seen.append(sample_id)
        if answer == "fold by clicks":
            wait_for_view(page, sample_id)
            page.keyboard.press("1")
            page.wait_for_selector("#annotate[data-step=points]")
            page.keyboard.press("a")  # the model's picks are right ...
            page.wait_for_selector("#annotate[data-step=review]")
            page.keyboard.press("Backspace")  # ... but not its places: back, and undo the right place
            page.wait_for_selector("#annotate[data-step=points]")
            page.keyboard.press("u")
            page.wait_for_selector("#step-body li:nth-child(3) b")  # "click it" on the left place
            box = page.locator("#viewer").bounding_box()
            for count, dx in enumerate((-0.35, 0.35), start=3):  # the bare table beside each sleeve
                page.mouse.click(box["x"] + box["width"] * (0.5 + dx), box["y"] + box["height"] * 0.5)
                page.wait_for_selector(f"#step-body li:nth-child({count}) .swatch.pick, #annotate[data-step=review]")
            page.wait_for_selector("#annotate[data-step=review]")
            screenshot(page, site, "annotate_fold_review")
            page.keyboard.press("Enter")
        else:
            answer_with_keys(page, answer)
        if n < len(plan) - 1:
            wait_for_next(page, sample_id)
        else:
            page.wait_for_function("prev => !document.querySelector('#sample-label').textContent"
                                   ".startsWith(`sample ${prev} `)", arg=sample_id)
        assert not page.is_visible("#message.error"), page.inner_text("#message")
    with site["db"].session() as session:
        answered = session.execute(select(Annotation.sample_id, Annotation.action)
                                   .where(Annotation.user_id == user.id).order_by(Annotation.id)).all()
    assert [sample for sample, _ in answered] == seen and len(set(seen)) == 10
    actions = {"f": "fling", "n": "done", "p": "pick_and_place", "1": "fold1", "fold by clicks": "fold1"}
    assert [action.value for _, action in answered] == [actions[answer] for answer in plan]
    with site["db"].session() as session:
        folded = session.scalars(select(Annotation).where(Annotation.sample_id == seen[4])).one()
    assert [point[2] for point in folded.action_points[2:]] == [0.0, 0.0]  # the two places: on the table
    assert not errors, errors
    page.context.close()


def pairs_on_screen(page, wanted: tuple[bool, bool]) -> tuple[bool, bool]:
    """Whether pair A's orange and pair B's magenta are in the 3D view, once they are as
    ``wanted`` or after TIMEOUT_MS (the view redraws slowly here)."""
    deadline = time.monotonic() + TIMEOUT_MS / 1000
    while True:
        pixels = view_pixels(page)
        visible = (share(pixels, COLOURS["A"]) > 0.0003, share(pixels, COLOURS["B"]) > 0.0003)
        if visible == wanted or time.monotonic() > deadline:
            return visible
        page.wait_for_timeout(250)


def test_a_comparison_shows_both_pairs_flips_pair_by_pair_and_recolours_the_cloud(browser, site):
    """The first comparison shows the garment's cloud and both pairs; v shows pair A alone, then
    B alone, then both again; c asks for the cloud in predicted NOCS colours, and a sample the
    model kept no NOCS for says so next to the view."""
    page = log_in(browser, site, "annotator0")
    wait_for_view(page, current_sample(page))
    page.keyboard.press("f")
    page.keyboard.press("a")
    page.wait_for_selector("#annotate[data-step=compare0]")
    assert pairs_on_screen(page, (True, True)) == (True, True), "pair A (orange) or B (magenta) is not visible"
    assert share(view_pixels(page), (40, 90, 200), 45) > 0.02, "the garment cloud is not visible"
    screenshot(page, site, "annotate_fling_comparison")
    for shown, wanted in {"only A": (True, False), "only B": (False, True), "both pairs": (True, True)}.items():
        page.keyboard.press("v")
        page.wait_for_selector(f"#step-body li:has-text('{shown} shown')")
        visible = pairs_on_screen(page, wanted)
        screenshot(page, site, f"annotate_fling_{shown.replace(' ', '_')}")
        assert visible == wanted, f"{shown}: A, B visible {visible}"
    page.keyboard.press("c")
    page.wait_for_selector("#view-colour.problem:has-text('no predicted NOCS')")
    page.context.close()


# viser's "Software WebGL rendering detected" notice covers the view's top 160 pixels, and its
# orange bar reads as pair A: the pixels below it only (the garment lies well below it)
NOTICE_ROWS = 160


def view_pixels(page) -> np.ndarray:
    """The 3D view as the person sees it, below viser's notice, (H, W, 3) int."""
    image = page.screenshot(clip=page.locator("#viewer").bounding_box(), type="png")
    return np.asarray(Image.open(io.BytesIO(image)).convert("RGB")).astype(int)[NOTICE_ROWS:]


def share(pixels: np.ndarray, colour, tolerance: int = 40) -> float:
    """How much of the picture is within ``tolerance`` of ``colour``."""
    return float((np.abs(pixels - np.asarray(colour)).max(axis=-1) < tolerance).mean())
