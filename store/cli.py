"""``foldloop db | users | tokens | garments | rounds | status``: the store's commands.

Each command is a thin function over one store operation; errors a user can cause surface as
one line and exit code 1 (see ``foldloop.cli.LazyGroup``).
"""

from __future__ import annotations

import secrets
from pathlib import Path

import click
from sqlalchemy import func, select

from store import accounts, leasing, rounds
from store.config import load_settings
from store.db import Database, open_database
from store.enums import Backend, EpisodeStatus, GarmentCategory, Role, RoundPolicy, RoundStatus, Split
from store.errors import InvalidInput
from store.models import CollectionRound, CurrentCheckpoint, Episode, Garment, Sample

ROLE_CHOICE = click.Choice([role.value for role in Role])
CATEGORY_CHOICE = click.Choice([category.value for category in GarmentCategory])


def _db() -> Database:
    return open_database()


# --- db -------------------------------------------------------------------------------------


@click.group()
def db() -> None:
    """The database schema."""


@db.command("upgrade")
@click.option("--revision", default="head", show_default=True)
def db_upgrade(revision: str) -> None:
    """Create or upgrade the schema (Alembic migrations)."""
    from store.migrate import current_revision, upgrade

    url = load_settings().resolved_database_url()
    upgrade(url, revision)
    click.echo(f"database at revision {current_revision(url)}")


# --- users ----------------------------------------------------------------------------------


@click.group()
def users() -> None:
    """Accounts of annotators, operators and admins."""


@users.command("add")
@click.argument("name")
@click.option("--role", type=ROLE_CHOICE, required=True)
@click.option("--password", help="Prompted for (hidden, twice) when not given.")
def users_add(name: str, role: str, password: str | None) -> None:
    """Create an account."""
    if password is None:
        password = click.prompt("Password", hide_input=True, confirmation_prompt=True)
    user = accounts.create_user(_db(), name, password, role)
    click.echo(f"created {user.role.value} {user.username}")


@users.command("list")
def users_list() -> None:
    for user in accounts.list_users(_db()):
        state = "active" if user.active else "disabled"
        click.echo(f"{user.username:<24} {user.role.value:<10} {state}")


@users.command("disable")
@click.argument("name")
def users_disable(name: str) -> None:
    """Disable an account; its open sessions end on their next request."""
    accounts.set_active(_db(), name, False)
    click.echo(f"disabled {name}")


@users.command("enable")
@click.argument("name")
def users_enable(name: str) -> None:
    accounts.set_active(_db(), name, True)
    click.echo(f"enabled {name}")


@users.command("set-password")
@click.argument("name")
@click.option("--password", help="Prompted for (hidden, twice) when not given.")
def users_set_password(name: str, password: str | None) -> None:
    if password is None:
        password = click.prompt("New password", hide_input=True, confirmation_prompt=True)
    accounts.set_password(_db(), name, password)
    click.echo(f"password of {name} changed")


# where `users bootstrap` keeps the generated credentials; `foldloop web` warns while they still work
BOOTSTRAP_ACCOUNTS = Path("var/accounts.txt")


@users.command("bootstrap")
@click.option("--out", type=click.Path(path_type=Path), default=BOOTSTRAP_ACCOUNTS, show_default=True,
              help="Where the generated credentials are kept (mode 0600).")
def users_bootstrap(out: Path) -> None:
    """Create the first admin, operator and annotator with random passwords, once, and print
    their credentials (again on later runs, from OUT)."""
    database = _db()
    existing = {user.username for user in accounts.list_users(database)}
    kept = dict(line.split(maxsplit=1) for line in out.read_text().splitlines() if line.strip()) if out.exists() else {}
    for role in ("admin", "operator", "annotator"):
        if role not in existing:
            kept[role] = secrets.token_urlsafe(12)
            accounts.create_user(database, role, kept[role], role)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text("".join(f"{name} {password}\n" for name, password in kept.items()))
    out.chmod(0o600)
    click.echo(f"accounts (username password), kept in {out}:")
    for role in ("admin", "operator", "annotator"):
        click.echo(f"  {role} {kept.get(role, '(password set elsewhere)')}")


# --- tokens ---------------------------------------------------------------------------------


@click.group()
def tokens() -> None:
    """API tokens for workers and scripts."""


@tokens.command("create")
@click.argument("username")
@click.option("--name", required=True, help="What the token is for, e.g. 'robot-pc-2'.")
def tokens_create(username: str, name: str) -> None:
    """Create a token; it is shown once and stored hashed."""
    token, plaintext = accounts.create_token(_db(), username, name)
    click.echo(f"token {token.id} for {username} ({name}); shown once, store it now:")
    click.echo(plaintext)


@tokens.command("list")
def tokens_list() -> None:
    for token in accounts.list_tokens(_db()):
        state = "revoked" if token.revoked_at else "active"
        used = token.last_used_at.isoformat(timespec="seconds") if token.last_used_at else "never"
        click.echo(f"{token.id:>4} {token.prefix}… {token.user.username:<20} {token.name:<20} {state:<8} last used {used}")


@tokens.command("revoke")
@click.argument("token_id", type=int)
def tokens_revoke(token_id: int) -> None:
    accounts.revoke_token(_db(), token_id)
    click.echo(f"revoked token {token_id}")


# --- garments -------------------------------------------------------------------------------


@click.group()
def garments() -> None:
    """The garments rounds are run with."""


@garments.command("add")
@click.argument("name")
@click.option("--category", type=CATEGORY_CHOICE, required=True)
@click.option("--split", type=click.Choice([split.value for split in Split]), default="train", show_default=True)
@click.option("--width", "width_m", type=click.FloatRange(0.1, 3.0), required=True, help="Flat width in metres.")
@click.option("--length", "length_m", type=click.FloatRange(0.1, 3.0), required=True, help="Flat length in metres.")
@click.option("--material", default="")
def garments_add(name: str, category: str, split: str, width_m: float, length_m: float, material: str) -> None:
    from sqlalchemy.exc import IntegrityError

    from store.errors import Conflict

    garment = Garment(name=name, category=GarmentCategory(category), split=Split(split),
                      width_m=width_m, length_m=length_m, material=material)
    try:
        with _db().transaction() as session:
            session.add(garment)
    except IntegrityError:
        raise Conflict(f"garment {name!r} already exists") from None
    click.echo(f"garment {garment.id}: {name}")


@garments.command("list")
def garments_list() -> None:
    with _db().session() as session:
        for garment in session.scalars(select(Garment).order_by(Garment.id)):
            click.echo(f"{garment.id:>4} {garment.name:<24} {garment.category.value:<13} {garment.split.value:<5} "
                       f"{garment.width_m:.2f}x{garment.length_m:.2f} m {garment.material}")


# --- rounds ---------------------------------------------------------------------------------


@click.group("rounds")
def rounds_group() -> None:
    """Collection rounds: start, pause, resume, abort, list."""


@rounds_group.command("start")
@click.option("--name", default="", help="Defaults to '<category> <UTC date and time>'.")
@click.option("--category", type=CATEGORY_CHOICE, required=True)
@click.option("--garment", "garment_names", multiple=True, help="Garment name; repeat. Default: all train garments of the category.")
@click.option("--episodes", type=int, required=True)
@click.option("--policy", type=click.Choice([policy.value for policy in RoundPolicy]), default="checkpoint",
              show_default=True, help="UFONet from --checkpoint, or the simulator's scripted expert (demonstrations).")
@click.option("--checkpoint", default="latest", show_default=True, help="'latest' or a pinned version number.")
@click.option("--exploration", type=float, default=0.05, show_default=True)
@click.option("--backend", type=click.Choice([backend.value for backend in Backend]), default="sim", show_default=True)
@click.option("--seed", type=int, default=None)
@click.option("--wait-for-checkpoint", is_flag=True,
              help="With --checkpoint latest: start even though none is published yet; workers wait for one.")
def rounds_start(name: str, category: str, garment_names: tuple[str, ...], episodes: int, policy: str,
                 checkpoint: str, exploration: float, backend: str, seed: int | None,
                 wait_for_checkpoint: bool) -> None:
    """Start a collection round; workers claim its episodes. The store checks the round."""
    database = _db()
    garment_category = GarmentCategory(category)
    pinned = _pinned_version(checkpoint)
    with database.session() as session:
        query = select(Garment.id, Garment.name).where(Garment.category == garment_category)
        if garment_names:
            query = query.where(Garment.name.in_(garment_names))
        else:
            query = query.where(Garment.split == Split.train)
        found = dict((garment_name, garment_id) for garment_id, garment_name in session.execute(query))
    missing = [garment_name for garment_name in garment_names if garment_name not in found]
    if missing:
        raise InvalidInput(f"no {category} garment named {', '.join(missing)}")
    if not found:
        raise InvalidInput(f"no {category} train garments; add one with 'foldloop garments add'")
    ids = [found[garment_name] for garment_name in garment_names] if garment_names else sorted(found.values())
    spec = rounds.RoundSpec(
        name=name, category=garment_category, garment_ids=ids, target_episodes=episodes, backend=Backend(backend),
        policy=RoundPolicy(policy), pinned_checkpoint_version=pinned, exploration_rate=exploration, seed=seed,
        require_published=not wait_for_checkpoint,
    )
    collection_round = rounds.start_round(database, spec, actor="cli")
    click.echo(f"round {collection_round.id} running: {episodes} episodes of {category} on {len(ids)} garments"
               f" ({policy})")


def _pinned_version(checkpoint: str) -> int | None:
    if checkpoint == "latest":
        return None
    if not checkpoint.isdigit():
        raise InvalidInput(f"--checkpoint must be 'latest' or a version number, got {checkpoint!r}")
    return int(checkpoint)


def _change(verb: str):
    @click.argument("round_id", type=int)
    def command(round_id: int) -> None:
        collection_round = rounds.change_round(_db(), round_id, verb, actor="cli")
        click.echo(f"round {round_id} is {collection_round.status.value}")

    command.__doc__ = f"{verb.capitalize()} a round."
    return rounds_group.command(verb)(command)


for _verb in ("pause", "resume", "abort"):
    _change(_verb)


@rounds_group.command("list")
def rounds_list() -> None:
    for line in _round_lines(_db()):
        click.echo(line)


def _round_lines(database: Database) -> list[str]:
    with database.session() as session:
        counts = dict(
            ((round_id, status), count)
            for round_id, status, count in session.execute(
                select(Episode.round_id, Episode.status, func.count()).group_by(Episode.round_id, Episode.status)
            )
        )
        lines = []
        # newest first, as the operator console lists them
        for collection_round in session.scalars(select(CollectionRound).order_by(CollectionRound.id.desc())):
            done = sum(counts.get((collection_round.id, status), 0)
                       for status in (EpisodeStatus.succeeded, EpisodeStatus.failed))
            lines.append(f"round {collection_round.id:>3} {collection_round.name:<24} {collection_round.status.value:<8} "
                         f"{done}/{collection_round.target_episodes} episodes")
        return lines


# --- status ---------------------------------------------------------------------------------


@click.command()
def status() -> None:
    """Rounds, episodes, samples, the annotation backlog and the current checkpoints."""
    database = _db()
    with database.session() as session:
        running = session.scalar(select(func.count()).where(CollectionRound.status == RoundStatus.running))
        total_rounds = session.scalar(select(func.count(CollectionRound.id)))
        episode_counts = dict(session.execute(select(Episode.status, func.count()).group_by(Episode.status)).all())
        samples = session.scalar(select(func.count(Sample.id)))
        current = list(session.scalars(select(CurrentCheckpoint).order_by(CurrentCheckpoint.category)))
    click.echo(f"database   {database.url}")
    click.echo(f"rounds     {total_rounds} ({running} running)")
    click.echo("episodes   " + (", ".join(f"{count} {state.value}" for state, count in sorted(episode_counts.items(), key=lambda item: item[0].value)) or "none"))
    waiting = leasing.backlog(database)
    click.echo(f"samples    {samples} ({waiting.samples_waiting} awaiting annotation, "
               f"{waiting.answers_needed} answers needed)")
    if current:
        for pointer in current:
            click.echo(f"checkpoint {pointer.category.value}: v{pointer.checkpoint.version} ({pointer.checkpoint.config_name})")
    else:
        click.echo("checkpoint none published yet")
