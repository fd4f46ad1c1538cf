from factories import make_accounts, make_samples

from store.leasing import lease_next_sample, submit_annotation


def test_factory_samples_can_be_leased_and_answered(any_db, blobs):
    accounts = make_accounts(any_db)
    samples = make_samples(any_db, blobs, 3, points=2000)
    grant = lease_next_sample(any_db, accounts.annotators[0].id)
    assert grant is not None and grant.sample_id == samples[-1].id  # newest first
    annotation = submit_annotation(
        any_db, grant.token, accounts.annotators[0].id,
        {"action": "fling", "action_points": [[0, 0, 0], [0.3, 0, 0]], "best_vs_all": False}, "k1",
    )
    assert annotation.sample_id == grant.sample_id
