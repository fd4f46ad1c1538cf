"""Logging in and out, and who may see what.

People log in with a password (a session cookie, CSRF-checked on every unsafe request);
scripts, workers and the simulated annotator send ``Authorization: Bearer <token>`` with an
API token from ``foldloop tokens create``. Both arrive as ``current_user``, so every view is
guarded the same way: ``@role_required("operator", "admin")``.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import wraps
from typing import Any, TypeVar
from urllib.parse import urlparse

from flask import Blueprint, Flask, Response, abort, current_app, flash, g, jsonify, redirect, render_template, request, url_for
from flask import session as cookie_session
from flask_login import LoginManager, UserMixin, current_user, login_user, logout_user
from flask_wtf import FlaskForm
from flask_wtf.csrf import CSRFProtect
from wtforms import Field, PasswordField, StringField
from wtforms.validators import DataRequired, Length, StopValidation

from app import database, security
from store import accounts
from store.enums import Role
from store.models import User

bp = Blueprint("auth", __name__, url_prefix="/auth")
login_manager = LoginManager()
csrf = CSRFProtect()

F = TypeVar("F", bound=Callable[..., Any])

# where each role lands after logging in
HOME = {Role.annotator: "annotate.index", Role.operator: "operate.index", Role.admin: "operate.index"}


@dataclass(frozen=True)
class SessionUser(UserMixin):
    """What a request knows about its user; the store's row stays in the store."""

    id: int
    username: str
    role: Role

    @classmethod
    def of(cls, user: User) -> SessionUser:
        return cls(user.id, user.username, user.role)


def token_user() -> SessionUser | None:
    """The user of this request's ``Authorization: Bearer`` token when the token is valid
    (checked once per request, against the tokens this process checked before while the store's
    credential epoch holds: ``store.accounts.TokenCache``). A request with a valid token acts as that user and its
    cookie is ignored; an invalid token authenticates nothing, so the cookie session (and its
    CSRF check) applies as if there were no header."""
    if "token_user" not in g:
        header = request.headers.get("Authorization", "")
        tokens = current_app.extensions.setdefault("foldloop.tokens", accounts.TokenCache())
        user = tokens.user(database(), header[len("Bearer "):].strip()) if header.startswith("Bearer ") else None
        g.token_user = SessionUser.of(user) if user is not None else None
    return g.token_user


@login_manager.user_loader
def _load_user(user_id: str) -> SessionUser | None:
    if token_user() is not None:
        return None  # the token wins; Flask-Login then asks the request loader
    with database().session() as session:
        user = session.get(User, int(user_id))
    # a disabled account loses its open sessions on the next request, and a logout, a new password,
    # a disable or an enable ends every session issued before it: session_is_current checks both
    if user is None or not security.session_is_current(user):
        return None
    return SessionUser.of(user)


@login_manager.request_loader
def _load_token_user(_req: Any) -> SessionUser | None:
    return token_user()


@login_manager.unauthorized_handler
def _unauthorized():
    from app.errors import wants_json

    if wants_json() or request.headers.get("Authorization"):
        abort(401, "log in or send a valid API token")
    return redirect(url_for("auth.login", next=request.full_path))


def role_required(*roles: str) -> Callable[[F], F]:
    """Only logged-in users (session or token) with one of ``roles`` get past; others get
    401 (not logged in) or 403 (logged in, wrong role)."""
    allowed = {Role(role) for role in roles}

    def decorate(view: F) -> F:
        @wraps(view)
        def guarded(*args: Any, **kwargs: Any) -> Any:
            if not current_user.is_authenticated:
                return login_manager.unauthorized()
            if current_user.role not in allowed:
                abort(403, f"this page is for {', '.join(sorted(r.value for r in allowed))}")
            return view(*args, **kwargs)

        return guarded  # type: ignore[return-value]

    return decorate


def _text(form: FlaskForm, field: Field) -> None:
    """A JSON login can send a number or an object where a form sends text; refuse it as a
    validation error (WTForms' Length would raise a TypeError, a 500)."""
    if field.data is not None and not isinstance(field.data, str):
        raise StopValidation("must be text")


class LoginForm(FlaskForm):
    username = StringField("Username", validators=[_text, DataRequired(), Length(max=64)])
    password = PasswordField("Password", validators=[_text, DataRequired(), Length(max=256)])


def _safe_next(target: str | None) -> str | None:
    """Only same-site paths, so a crafted link cannot send a user elsewhere after login."""
    if not target:
        return None
    parsed = urlparse(target)
    return target if not parsed.scheme and not parsed.netloc and target.startswith("/") else None


@bp.route("/login", methods=["GET", "POST"])
def login():
    form = LoginForm()
    if form.validate_on_submit():
        db, username, address = database(), form.username.data, security.client_address()
        # the try is counted before its password is checked, so parallel tries cannot outrun the count
        wait = security.take_login_try(db, username, address)
        if wait:
            return _too_many_tries(form, wait)
        user = accounts.authenticate(db, username, form.password.data)
        if user is None:
            flash("Wrong username or password, or the account is disabled.", "error")
        else:
            security.clear_failures(db, username, address)
            login_user(SessionUser.of(user))
            security.start_session(user)
            return redirect(_safe_next(request.args.get("next")) or url_for(HOME[user.role]))
    # a form that fails its checks (missing, too long, not text) is refused as such, with its reasons
    return render_template("auth/login.html", form=form), 422 if form.errors else 200


def _too_many_tries(form: LoginForm, wait: int) -> Response | tuple[Any, int, dict[str, str]]:
    from app.errors import wants_json

    message = f"Too many wrong passwords for this account from this address; try again in {wait} s."
    headers = {"Retry-After": str(wait)}
    if wants_json():
        return jsonify(error=message), 429, headers
    flash(message, "error")
    return render_template("auth/login.html", form=form), 429, headers


@bp.route("/logout", methods=["POST"])
def logout():
    if current_user.is_authenticated:
        security.end_sessions(database(), current_user.id)
    logout_user()
    return redirect(url_for("auth.login"))


def init_app(app: Flask) -> None:
    login_manager.init_app(app)
    # Requests authenticated by a valid token need no CSRF check (a browser cannot be made to
    # send one); every other unsafe request, cookie session or not, gets one, so a cookie
    # plus a made-up Authorization header is checked like a cookie alone.
    app.config.setdefault("WTF_CSRF_CHECK_DEFAULT", False)
    csrf.init_app(app)

    @app.before_request
    def _csrf_unless_token() -> None:
        if request.method in {"GET", "HEAD", "OPTIONS"} or not app.config.get("WTF_CSRF_ENABLED", True):
            return
        if token_user() is not None:
            return
        if request.headers.get("Authorization", "").startswith("Bearer ") and "_user_id" not in cookie_session:
            return  # a script with a bad token and no cookie session: nothing to forge; role_required says 401
        csrf.protect()

    @app.route("/")
    def index():
        if not current_user.is_authenticated:
            return redirect(url_for("auth.login"))
        return redirect(url_for(HOME[current_user.role]))
