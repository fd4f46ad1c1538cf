"""A person's answers in the browser are what the learner learns from: an annotator answers the
queue in Chromium, the learner's next look trains on those answers and publishes, and the operator
sees the new checkpoint on the checkpoints page."""

from __future__ import annotations

import re

import pytest
from factories import make_accounts, make_samples
from sqlalchemy import select

from learner.daemon import LearnerConfig, due, run
from learner.evaluation import GateTolerance
from store.blobs import BlobStore
from store.checkpoints import current_checkpoint
from store.db import Database
from store.models import Annotation, Garment
from tests.app.browsing import POINTS, answer_with_keys, current_sample, log_in, served, wait_for_next
from tests.learner.store_data import CATEGORY, KILL_TRAIN, make_demonstrations, publish_untrained

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ANSWERS = 3  # fling samples the annotator answers; the learner trains at exactly this many


def _stage_one(db: Database, blobs: BlobStore) -> None:
    """What `make demo` leaves: accounts, expert demonstrations, a published v1, and a round of it
    waiting for answers."""
    make_accounts(db, annotators=1)
    make_demonstrations(db, blobs, episodes=4)  # so the round's episode is id 5: trained on, not held out
    publish_untrained(db, blobs)
    with db.session() as session:
        garment = session.scalars(select(Garment).where(Garment.name == "ls-train-0")).one()
    make_samples(db, blobs, ANSWERS, points=POINTS, garment=garment, seed=3)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    with served(tmp_path_factory.mktemp("browser-loop"), _stage_one) as served_site:
        yield served_site


def test_answers_given_in_the_browser_train_and_publish_the_next_checkpoint(browser, site, tmp_path):
    db, blobs = site["db"], site["blobs"]
    learner = LearnerConfig(CATEGORY, min_new=ANSWERS, train=KILL_TRAIN,
                            tolerance=GateTolerance(accuracy=1.0, demo_loss_fraction=100.0), state_dir=tmp_path)
    assert due(db, learner) is None and current_checkpoint(db, CATEGORY).version == 1

    page = log_in(browser, site, "annotator0")
    answered = []
    for n in range(ANSWERS):
        answered.append(current_sample(page))
        answer_with_keys(page, "f")
        if n < ANSWERS - 1:
            wait_for_next(page, answered[-1])
    page.wait_for_function("prev => !document.querySelector('#sample-label').textContent"
                           ".startsWith(`sample ${prev} `)", arg=answered[-1])
    page.context.close()
    with db.session() as session:
        stored = session.scalars(select(Annotation.sample_id).order_by(Annotation.id)).all()
    assert stored == answered
    assert f"{ANSWERS} new annotations" in due(db, learner)

    run(db, blobs, learner, once=True)  # the learner daemon's next look

    current = current_checkpoint(db, CATEGORY)
    assert current.version == 2 and current.parent_version == 1
    assert current.training_summary["annotations"] == ANSWERS  # trained on exactly the browser's answers
    operator = log_in(browser, site, "operator", home=r".*/operate/$")
    operator.goto(f"{site['url']}/checkpoints/")
    row = operator.locator("tr", has_text=re.compile(r"v2 \(current\)"))
    assert "published" in row.inner_text() and "v1" in row.inner_text()
    operator.context.close()
