"""The store: the database, the blob store and the transactional operations every FoldLoop
process shares. Plain SQLAlchemy, no Flask: the worker and the learner have no web app."""

from store.blobs import BlobStore, open_blob_store
from store.config import Settings, load_settings
from store.db import Database, open_database

__all__ = ["BlobStore", "Database", "Settings", "load_settings", "open_blob_store", "open_database", "init_app"]


def init_app(app: object) -> None:
    """Attach this process's database and blob store to a web app as
    ``app.extensions["foldloop.store"] = (Database, BlobStore)``, honouring ``DATABASE_URL``
    and ``BLOB_DIR`` in the app's config (tests set them). Duck-typed: the store never imports
    Flask."""
    config = getattr(app, "config")
    settings = load_settings(
        **{key: config[name] for key, name in (("database_url", "DATABASE_URL"), ("blob_dir", "BLOB_DIR")) if name in config}
    )
    from store.accounts import EPOCH_PING  # accounts imports this package's modules

    getattr(app, "extensions")["foldloop.store"] = (
        # every request's connection is checked out with the credential epoch as its ping, so
        # the API-token check pays no query of its own (app.auth.token_user)
        Database(settings.resolved_database_url(), ping=EPOCH_PING),
        open_blob_store(settings),
    )
