"""The FoldLoop web app: annotators, operators and admins in one Flask process.

``create_app`` builds a new app on every call (the Flask tutorial's factory): defaults, then
``FOLDLOOP_*`` settings, then the test's dict. One blueprint per area of the site.
"""

from __future__ import annotations

import importlib
import secrets
from collections.abc import Callable, Iterable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from flask import Flask, current_app

import store
from store.config import load_settings

# module:attribute of every blueprint, one per area of the site
BLUEPRINTS: tuple[str, ...] = (
    "app.auth:bp",
    "app.annotate:bp",
    "app.api:bp",
    "app.sim_api:bp",
    "app.operate:bp",
    "app.checkpoints:bp",
    "app.dashboard:bp",
    "app.exam:bp",
    "app.export_views:export_views",
)

# the navigation bar: (endpoint, label, roles that see it); links to areas not registered are left out
NAV: tuple[tuple[str, str, frozenset[str]], ...] = (
    ("annotate.index", "Annotate", frozenset({"annotator", "admin"})),
    ("operate.index", "Operate", frozenset({"operator", "admin"})),
    ("checkpoints.index", "Checkpoints", frozenset({"operator", "admin"})),
    ("dashboard.index", "Dashboard", frozenset({"operator", "admin"})),
    ("exam.index", "Exam & agreement", frozenset({"admin"})),
)

TEMPLATES = Path(__file__).resolve().parent.parent / "templates"
# The largest body any request may send (413 beyond; ``foldloop web`` has waitress refuse it
# too, before buffering it). The largest legitimate one is an answer with the 256 comparisons
# its payload allows, at most 17 significant digits a coordinate: about 125 kB. Everything the
# edge checks before login is linear in the body, and bounded by this: at most ~0.2 s of work.
MAX_BODY_BYTES = 256 * 1024


def create_app(test_config: dict[str, Any] | None = None) -> Flask:
    settings = load_settings()
    app = Flask(__name__, template_folder=str(TEMPLATES), instance_path=str(Path.cwd() / "var"))
    app.config.from_mapping(
        DATABASE_URL=settings.resolved_database_url(),
        BLOB_DIR=str(settings.resolved_blob_dir()),
        LEASE_SECONDS=settings.lease_seconds,
        MAX_LIVE_LEASES=settings.max_live_leases,
        QUEUE_ORDER=settings.queue_order,
        GOLD_RATE=settings.gold_rate,
        SESSION_COOKIE_HTTPONLY=True,
        SESSION_COOKIE_SAMESITE="Lax",
        SESSION_COOKIE_SECURE=settings.secure_cookies,
        REMEMBER_COOKIE_SECURE=settings.secure_cookies,
        PROXY_HOPS=settings.proxy_hops,
        MAX_CONTENT_LENGTH=MAX_BODY_BYTES,
    )
    if test_config is None:
        app.config["SECRET_KEY"] = settings.secret_key or _instance_secret(Path(app.instance_path))
    else:
        app.config.from_mapping(test_config)
    from app import auth, edge, errors, security

    edge.init_app(app)  # first: bounds every <int:> route and checks requests before any other hook
    security.init_app(app)
    store.init_app(app)
    app.wsgi_app = _in_database_scope(app.wsgi_app, store_of(app)[0])  # type: ignore[method-assign]
    auth.init_app(app)
    errors.init_app(app)
    for target in BLUEPRINTS:
        module_name, attribute = target.split(":")
        app.register_blueprint(getattr(importlib.import_module(module_name), attribute))

    @app.context_processor
    def _navigation() -> dict[str, Any]:
        return {"nav_links": lambda: [link for link in NAV if link[0] in app.view_functions]}

    app.add_template_filter(when)
    app.add_template_filter(figure)
    return app


def figure(value: Any) -> str:
    """A stored value as a person reads it on a page: floats to 4 significant digits (an audit
    event's 0.6183452796936035 reads 0.6183), inside lists and mappings too; the rest as it is.
    JSON replies keep the full values for scripts."""
    if isinstance(value, bool) or value is None:
        return str(value)
    if isinstance(value, float):
        return f"{value:.4g}"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{key}: {figure(item)}" for key, item in value.items()) + "}"
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(figure(item) for item in value) + "]"
    return str(value)


def when(iso_time: str) -> str:
    """A stored time as a person reads it on a page, to the minute and in the store's zone (UTC);
    JSON replies keep the full ISO string for scripts."""
    return datetime.fromisoformat(iso_time).astimezone(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")


def _in_database_scope(wsgi_app: Callable[..., Iterable[bytes]], db: store.Database) -> Callable[..., Iterable[bytes]]:
    """Every request in one ``Database.scope()``: its two to three sessions (the user or token,
    the lease, the work) share one pooled connection instead of one checkout, with its
    pre-ping, each. The scope ends when Flask has built the response and torn the request
    down; a streamed body that reads the store afterwards takes connections of its own."""

    def scoped(environ: dict[str, Any], start_response: Callable[..., Any]) -> Iterable[bytes]:
        with db.scope():
            return wsgi_app(environ, start_response)

    return scoped


def _instance_secret(instance: Path) -> str:
    """A per-installation secret kept in the instance folder, so a local install needs no
    manual step and two checkouts never share session keys. Shared deployments set
    FOLDLOOP_SECRET_KEY instead."""
    path = instance / "secret_key"
    if not path.exists():
        instance.mkdir(parents=True, exist_ok=True)
        path.write_text(secrets.token_hex(32))
        path.chmod(0o600)
    return path.read_text().strip()


def store_of(app: Flask) -> tuple[store.Database, store.BlobStore]:
    """The app's (Database, BlobStore)."""
    return app.extensions["foldloop.store"]


def database() -> store.Database:
    """The database of the app handling the current request."""
    return store_of(current_app)[0]
