"""The one configuration source: ``FOLDLOOP_*`` environment variables.

Relative paths are resolved against the working directory at the moment the settings are read,
so two checkouts (or two test runs) never share a database or a blob folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationError
from pydantic_settings import BaseSettings, SettingsConfigDict

from store.errors import InvalidInput


class Settings(BaseSettings):
    """Every setting a FoldLoop process reads. Secrets have no useful default on purpose."""

    model_config = SettingsConfigDict(env_prefix="FOLDLOOP_", extra="ignore")

    # where state lives
    database_url: str = "sqlite:///var/foldloop.db"
    blob_backend: Literal["local", "s3"] = "local"
    blob_dir: Path = Path("var/blobs")
    s3_endpoint_url: str | None = None
    s3_bucket: str = "foldloop"
    s3_region: str = "us-east-1"
    s3_access_key_id: str | None = None
    s3_secret_access_key: str | None = None

    # annotation queue: lease length, order ("newest" first so feedback is on the current
    # policy, "uncertain" first, or "random") and the share of gold (exam) samples mixed in
    lease_seconds: int = Field(default=300, gt=0)
    # live leases one annotator may hold; their oldest are given back when they lease more
    max_live_leases: int = Field(default=1, ge=1, le=100)
    queue_order: Literal["newest", "uncertain", "random"] = "newest"
    gold_rate: float = Field(default=0.05, ge=0.0, le=1.0)

    # web app
    secret_key: str | None = None
    # werkzeug's method string; the default is deliberately slow, tests choose a fast one
    password_hash_method: str = "scrypt"
    # behind a TLS proxy: mark cookies Secure, and trust this many proxies' X-Forwarded-* headers
    # (werkzeug's ProxyFix; 0 = none, the default, as for a direct local install)
    secure_cookies: bool = False
    proxy_hops: int = Field(default=0, ge=0, le=5)

    def resolved_database_url(self) -> str:
        """The database URL with a relative SQLite path made absolute against the working dir."""
        prefix = "sqlite:///"
        if self.database_url.startswith(prefix) and self.database_url != "sqlite:///:memory:":
            path = Path(self.database_url[len(prefix):])
            if not path.is_absolute():
                return prefix + str((Path.cwd() / path).resolve())
        return self.database_url

    def resolved_blob_dir(self) -> Path:
        return self.blob_dir if self.blob_dir.is_absolute() else (Path.cwd() / self.blob_dir).resolve()


def load_settings(**overrides: object) -> Settings:
    """Read the environment now (not at import time), with explicit overrides winning; a value
    outside its range is ``InvalidInput`` naming the variable."""
    try:
        return Settings(**overrides)  # type: ignore[arg-type]
    except ValidationError as error:
        problems = "; ".join(
            f"FOLDLOOP_{'_'.join(str(part) for part in issue['loc']).upper()}: {issue['msg']}" for issue in error.errors()
        )
        raise InvalidInput(f"invalid setting {problems}") from None
