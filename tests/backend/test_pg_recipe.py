"""The PostgreSQL recipe of the README and docs/api.md is complete: its statements, run as written
(names made unique, the host this machine's), make a role and a database on which ``casog serve``'s
migration builds every table, owned by that role. (The test server trusts 127.0.0.1, so the password is
sent but not checked here.)"""

from __future__ import annotations

import re
import secrets
from pathlib import Path

import pytest
from sqlalchemy import text

from backend import migrate
from backend.db import make_engine
from tests.backend.conftest import _pg_admin

REPO = Path(__file__).resolve().parents[2]


def recipe(doc: str) -> tuple[list[str], str]:
    """The SQL statements (``psql -c "..."``) and the ``CASOG_DATABASE_URL`` of ``doc``'s recipe."""
    block = next(b for b in re.findall(r"```\n(.*?)```", (REPO / doc).read_text(), re.S) if "CREATE ROLE" in b)
    psql = next(line for line in block.splitlines() if line.lstrip().startswith("sudo -u postgres psql"))
    url = re.search(r"CASOG_DATABASE_URL=(\S+)", block).group(1)
    return re.findall(r'-c "([^"]+)"', psql), url


@pytest.mark.parametrize("doc", ["README.md", "docs/api.md"])
def test_the_postgresql_recipe_makes_a_database_the_service_migrates(doc: str) -> None:
    statements, url = recipe(doc)
    assert [s.split()[:2] for s in statements] == [["CREATE", "ROLE"], ["CREATE", "DATABASE"]], statements
    name, password = f"casog_recipe_{secrets.token_hex(4)}", secrets.token_hex(16)

    def ours(s: str) -> str:
        return re.sub(r"\bcasog\b", name, s.replace("$PGPASSWORD_CASOG", password))

    url = ours(url).replace("@db-host/", "@127.0.0.1:5432/")
    assert url == f"postgresql+psycopg://{name}:{password}@127.0.0.1:5432/{name}"
    admin = _pg_admin()
    try:
        with admin.connect() as c:
            for s in statements:
                c.execute(text(ours(s)))
        engine = make_engine(url)
        try:
            migrate.upgrade(engine)  # what `casog serve` does on start, as the recipe's role
            with engine.connect() as c:
                owners = set(c.scalars(text("SELECT tableowner FROM pg_tables WHERE schemaname = 'public'")))
                assert c.scalar(text("SELECT current_user")) == name
                assert c.scalar(text("SELECT count(*) FROM episodes")) == 0
        finally:
            engine.dispose()
        assert owners == {name}
    finally:
        with admin.connect() as c:
            c.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
            c.execute(text(f'DROP ROLE IF EXISTS "{name}"'))
        admin.dispose()
