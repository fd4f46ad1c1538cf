"""``foldloop`` as an operator types it: accounts, tokens, rounds, status, and one-line errors."""

from __future__ import annotations

import pytest
from alembic.script import ScriptDirectory
from click.testing import CliRunner
from sqlalchemy import select

from foldloop.cli import main
from store.migrate import alembic_config
from store.enums import RoundPolicy
from store.models import ApiToken, CollectionRound


@pytest.fixture
def run(db, tmp_path, monkeypatch):
    monkeypatch.setenv("FOLDLOOP_DATABASE_URL", db.url)
    monkeypatch.setenv("FOLDLOOP_BLOB_DIR", str(tmp_path / "blobs"))
    runner = CliRunner()

    def invoke(*args: str, input: str | None = None):
        return runner.invoke(main, list(args), input=input, catch_exceptions=False)

    return invoke


def test_db_upgrade_reports_the_revision(run, db):
    head = ScriptDirectory.from_config(alembic_config(db.url)).get_current_head()
    result = run("db", "upgrade")
    assert result.exit_code == 0 and f"revision {head}\n" in result.output


def test_users_lifecycle(run):
    assert run("users", "add", "ann", "--role", "annotator", "--password", "long-enough-pw").exit_code == 0
    assert run("users", "add", "op", "--role", "operator", input="secret-pass-1\nsecret-pass-1\n").exit_code == 0
    listing = run("users", "list").output
    assert "ann" in listing and "operator" in listing
    assert run("users", "disable", "ann").exit_code == 0
    assert "disabled" in run("users", "list").output
    assert run("users", "set-password", "op", "--password", "another-pass-2").exit_code == 0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["users", "add", "x1", "--role", "annotator", "--password", "short"], "at least 8 characters"),
        (["users", "add", "x1", "--role", "wizard", "--password", "long-enough-pw"], "'wizard' is not one of"),
        (["users", "disable", "ghost"], "no user 'ghost'"),
        (["tokens", "revoke", "77"], "no token 77"),
        (["rounds", "start", "--category", "long_sleeve", "--episodes", "3"], "no long_sleeve train garments"),
        (["rounds", "pause", "5"], "no round 5"),
    ],
)
def test_bad_input_is_one_line_and_exit_1(run, args, message):
    result = run(*args)
    assert result.exit_code == 1
    assert message in result.output
    assert "Traceback" not in result.output


def test_duplicate_user_is_refused(run):
    run("users", "add", "ann", "--role", "annotator", "--password", "long-enough-pw")
    result = run("users", "add", "ann", "--role", "admin", "--password", "long-enough-pw")
    assert result.exit_code == 1 and "already exists" in result.output


def test_tokens_are_shown_once_and_stored_hashed(run, db):
    run("users", "add", "bot", "--role", "operator", "--password", "long-enough-pw")
    result = run("tokens", "create", "bot", "--name", "robot-pc-1")
    plaintext = result.output.strip().splitlines()[-1]
    assert plaintext.startswith("fl_") and len(plaintext) > 40
    with db.session() as session:
        stored = session.scalar(select(ApiToken))
    assert plaintext not in (stored.token_hash, stored.prefix) and len(stored.token_hash) == 64
    assert plaintext not in run("tokens", "list").output
    assert run("tokens", "revoke", str(stored.id)).exit_code == 0
    assert "revoked" in run("tokens", "list").output


def test_bootstrap_creates_accounts_once_and_reprints_them(run, tmp_path):
    out = tmp_path / "accounts.txt"
    first = run("users", "bootstrap", "--out", str(out)).output
    second = run("users", "bootstrap", "--out", str(out)).output
    assert first == second and "admin " in first and "annotator " in first
    assert oct(out.stat().st_mode & 0o777) == "0o600"


def test_a_round_started_from_the_cli_shows_in_status(run):
    run("garments", "add", "ls-1", "--category", "long_sleeve", "--width", "0.7", "--length", "0.8")
    result = run("rounds", "start", "--category", "long_sleeve", "--episodes", "4", "--seed", "3",
                 "--wait-for-checkpoint")
    assert result.exit_code == 0 and "4 episodes" in result.output
    status = run("status").output
    assert "1 running" in status and "4 pending" in status and "none published yet" in status
    assert "is paused" in run("rounds", "pause", "1").output
    run("rounds", "start", "--category", "long_sleeve", "--episodes", "1", "--wait-for-checkpoint")
    listed = run("rounds", "list").output.splitlines()
    assert [line.split()[1] for line in listed] == ["2", "1"]  # newest first, as the console lists them


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--checkpoint", "99"], "checkpoint v99 is not a published checkpoint"),
        ([], 'no checkpoint of long_sleeve is published yet, so "latest" has nothing to run'),
        (["--episodes", "0"], "episodes must be between 1 and"),
        (["--policy", "expert", "--backend", "rig"], "ground truth, which a lab's rig has none of"),
    ],
)
def test_the_cli_is_held_to_the_stores_round_rules(run, args, message):
    run("garments", "add", "ls-1", "--category", "long_sleeve", "--width", "0.7", "--length", "0.8")
    result = run("rounds", "start", "--category", "long_sleeve", "--episodes", "4", *args)
    assert result.exit_code == 1 and message in result.output and "Traceback" not in result.output
    assert "round" not in run("rounds", "list").output


def test_an_expert_round_from_the_cli(run, db):
    run("garments", "add", "ls-1", "--category", "long_sleeve", "--width", "0.7", "--length", "0.8")
    result = run("rounds", "start", "--category", "long_sleeve", "--episodes", "2", "--policy", "expert")
    assert result.exit_code == 0 and "(expert)" in result.output
    with db.session() as session:
        assert session.scalar(select(CollectionRound.policy)) is RoundPolicy.expert


def test_a_bad_setting_is_one_line_naming_the_variable(run, monkeypatch):
    monkeypatch.setenv("FOLDLOOP_QUEUE_ORDER", "oldest")
    result = run("status")
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "invalid setting FOLDLOOP_QUEUE_ORDER: Input should be 'newest', 'uncertain' or 'random'" in result.output


def test_a_bug_is_not_dressed_up_as_bad_input(run, monkeypatch):
    """Only the store's error types become one line; a ValueError from a bug keeps its traceback."""
    run("garments", "add", "ls-1", "--category", "long_sleeve", "--width", "0.7", "--length", "0.8")

    def broken(*args, **kwargs):
        raise ValueError("an internal inconsistency")

    monkeypatch.setattr("store.rounds.start_round", broken)
    with pytest.raises(ValueError, match="an internal inconsistency"):
        run("rounds", "start", "--category", "long_sleeve", "--episodes", "2")
