"""No Docker engine runs here, so check docker-compose.yml against the code instead: every
FoldLoop service runs a real ``foldloop`` subcommand and sets only variables the config reads."""

from __future__ import annotations

import shlex
from pathlib import Path

import click
import pytest
import yaml

from foldloop.cli import main
from store.config import Settings

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
FOLDLOOP_SERVICES = {name: service for name, service in COMPOSE["services"].items() if "build" in service}


def _resolve(words: list[str]) -> click.Command:
    command: click.Command = main
    context = click.Context(main)
    for word in words:
        if word.startswith("-"):
            break
        if not isinstance(command, click.Group):
            break
        sub = command.get_command(context, word)
        assert sub is not None, f"'foldloop {' '.join(words)}': no subcommand {word!r}"
        command = sub
    return command


def test_there_are_foldloop_services():
    assert {"migrate", "web"} <= set(FOLDLOOP_SERVICES)
    assert {"postgres", "minio"} <= set(COMPOSE["services"])


@pytest.mark.parametrize("name", sorted(FOLDLOOP_SERVICES))
def test_each_service_runs_a_real_subcommand(name):
    words = shlex.split(FOLDLOOP_SERVICES[name]["command"])
    assert words[0] == "foldloop"
    command = _resolve(words[1:])
    assert not isinstance(command, click.Group), f"{name} runs a command group, not a command"
    command.make_context("foldloop", _args_after(words[1:], command))  # click rejects bad options


def _args_after(words: list[str], command: click.Command) -> list[str]:
    """The arguments that follow the subcommand path, for click to parse (and reject if wrong)."""
    index = words.index(command.name) if command.name in words else 0
    return words[index + 1:]


@pytest.mark.parametrize("name", sorted(FOLDLOOP_SERVICES))
def test_every_foldloop_variable_is_one_the_config_reads(name):
    known = {f"FOLDLOOP_{field.upper()}" for field in Settings.model_fields}
    variables = {key for key in FOLDLOOP_SERVICES[name].get("environment", {}) if key.startswith("FOLDLOOP_")}
    assert variables, f"{name} sets no FOLDLOOP_ variable"
    assert variables <= known, f"{name} sets variables the config never reads: {variables - known}"


def test_no_secret_is_committed():
    text = (ROOT / "docker-compose.yml").read_text()
    for secret in ("POSTGRES_PASSWORD", "MINIO_ROOT_PASSWORD", "FOLDLOOP_SECRET_KEY"):
        assert f"${{{secret}:?" in text


def test_the_image_copies_everything_the_processes_read():
    copied = {line.split()[1] for line in (ROOT / "Dockerfile").read_text().splitlines() if line.startswith("COPY ")}
    needed = {"foldloop", "store", "policy", "robot_worker", "learner", "app", "export", "migrations", "templates"}
    assert needed <= copied, f"the Dockerfile does not copy {sorted(needed - copied)}"


def _option(command: click.Command, words: list[str], name: str):
    """The value click gives option ``name`` of ``command`` run with ``words``, its default included."""
    context = command.make_context("foldloop", _args_after(words[1:], command))
    return context.params[name]


def _published(service: dict) -> set[tuple[int, int]]:
    """(host port, container port) pairs a service publishes, from "HOST:CONTAINER" entries."""
    pairs = set()
    for entry in service.get("ports", []):
        *_, host, container = str(entry).split(":")
        pairs.add((int(host), int(container.split("/")[0])))
    return pairs


def test_the_web_service_publishes_its_3d_view_on_the_same_port():
    """Issue 29 item 6. Before: only 5000 was published, so the annotation page's iframe, which
    the page points at viser's own port on the host the browser used, could not connect. The
    page names the port viser listens on, so the host must publish that same number."""
    web = FOLDLOOP_SERVICES["web"]
    words = shlex.split(web["command"])
    command = _resolve(words[1:])
    assert not _option(command, words, "no_viewer"), "the web service runs without the 3D view"
    viser_port, port = _option(command, words, "viser_port"), _option(command, words, "port")
    assert viser_port != 0, "a port picked at random cannot be published"
    assert _option(command, words, "host") == "0.0.0.0"  # viser listens on the same address
    assert {(port, port), (viser_port, viser_port)} <= _published(web)


# one-shot services: they must not run again once done, which 'always' / 'unless-stopped' would do
ONE_SHOT = {"migrate"}


@pytest.mark.parametrize("name", sorted(COMPOSE["services"]))
def test_every_long_running_service_comes_back_after_a_crash(name):
    """Issue 29 item 6. Before: no service had a restart policy, so a crashed worker or learner
    (or the web app) stayed down until someone noticed."""
    policy = COMPOSE["services"][name].get("restart", "no")
    if name in ONE_SHOT:
        assert policy in {"no", "on-failure"} or policy.startswith("on-failure:"), f"{name} would run again and again"
    else:
        assert policy in {"always", "unless-stopped"}, f"{name} stays down after a crash (restart: {policy})"
