"""Engine and session factory, built from settings (never at import)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, make_url
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker


def make_engine(url: str) -> Engine:
    """An engine for ``url``; SQLite gets foreign keys on, a busy timeout and WAL (threads share it).

    SQLite runs with ``synchronous=NORMAL``: in WAL mode that keeps the database consistent through any
    crash and skips the fsync of every commit (4 ms here, most of a policy step's budget); a power loss
    may lose the last commits — blobs are fsynced before the rows that name them, so it never leaves a
    row without its blob. PostgreSQL, the production engine, keeps its own durability settings."""
    u = make_url(url)
    if u.get_backend_name() == "sqlite":
        if u.database and u.database != ":memory:":
            Path(u.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_conn, _record):
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        return engine
    return create_engine(url, pool_pre_ping=True)


def make_session_factory(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def session_scope(factory: sessionmaker[Session]) -> Iterator[Session]:
    """A session committed on success and rolled back on error (for workers and start-up code)."""
    with factory() as db:
        try:
            yield db
            db.commit()
        except BaseException:
            db.rollback()
            raise


class DatabaseUnavailable(SystemExit):
    """The database cannot be reached at start-up. Its message is one line: what is wrong and what to do.

    A ``SystemExit``, so that ``casog serve`` (and any command) prints that line and exits with status 1
    instead of a driver traceback; tests catch it by this type."""

    def __init__(self, message: str):
        super().__init__(message)
        self.message = message


def check_reachable(engine: Engine) -> None:
    """Connect once, or raise :class:`DatabaseUnavailable` naming the database and how to fix it."""
    try:
        with engine.connect():
            pass
    except DBAPIError as e:
        raise DatabaseUnavailable(unavailable_message(engine.url, e.orig or e)) from None


def unavailable_message(url: URL, err: BaseException) -> str:
    shown = url.render_as_string(hide_password=True)
    reason = " ".join(str(err).split())  # the driver's text folded onto one line
    if url.get_backend_name() == "postgresql":
        host, port, user = url.host or "localhost", url.port or 5432, url.username or "postgres"
        if getattr(err, "sqlstate", None) == "3D000" or f'database "{url.database}" does not exist' in reason:
            return (f'error: the PostgreSQL database "{url.database}" does not exist on {host}:{port}; create it '
                    f"with `createdb -h {host} -p {port} -U {user} {url.database}` (or `CREATE DATABASE "
                    f'"{url.database}"` in psql), or point CASOG_DATABASE_URL at another one')
        return (f"error: cannot connect to the database {shown} ({reason[:300]}); is PostgreSQL running "
                "there, and is CASOG_DATABASE_URL right?")
    return f"error: cannot open the database {shown} ({reason[:300]}); check CASOG_DATABASE_URL"
