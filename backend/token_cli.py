"""``casog token create|list|revoke``: people's sign-in links and tokens, from the service's machine.

The commands open the service's database (``CASOG_DATABASE_URL``, migrated first, as ``casog serve``
does) and call ``backend.services.people`` and ``tokens``: the rules are those of the People page and of
``/api/v1/people``. Everything heavier than typer is imported inside the commands.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

import typer

if TYPE_CHECKING:
    from sqlalchemy.orm import Session

    from backend.settings import Settings

app = typer.Typer(help="People's sign-in links and API tokens: create (prints the sign-in link), list, revoke.",
                  no_args_is_help=True, add_completion=False)

ROLE_HELP = "volunteer, reviewer, trainer, deployer, robot or admin (docs/api.md, People)"


@contextmanager
def _database() -> Iterator[tuple[Session, Settings]]:
    from pydantic import ValidationError

    from backend import migrate
    from backend.db import check_reachable, make_engine, make_session_factory
    from backend.settings import get_settings

    try:
        settings = get_settings()
    except ValidationError as e:
        reasons = "; ".join(str(err["msg"]).removeprefix("Value error, ") for err in e.errors())
        typer.echo(f"error: {reasons}", err=True)
        raise typer.Exit(2) from None
    engine = make_engine(settings.database_url)
    try:
        check_reachable(engine)
        migrate.upgrade(engine)
        with make_session_factory(engine)() as db:
            yield db, settings
    finally:
        engine.dispose()


def _fail(err: Exception) -> typer.Exit:
    typer.echo(f"error: {getattr(err, 'message', err)}", err=True)
    return typer.Exit(1)


@app.command("create")
def create(
    name: str = typer.Argument(..., help="the person's name, as every record they make will show it"),
    role: str | None = typer.Option(None, "--role", help=f"{ROLE_HELP}; needed for a new person"),
    url: str = typer.Option("http://127.0.0.1:8000", "--url", help="the service's address, as the person's "
                            "browser reaches it (the link is printed under it)"),
    api_token: str | None = typer.Option(None, "--api-token", metavar="TOKEN_NAME",
                                         help="print an API token of that name instead of a sign-in link (for a "
                                              "robot bridge or a script; never expires)"),
) -> None:
    """Invite a person and print their sign-in link (shown once; it signs in once and expires after
    CASOG_SIGNIN_LINK_TTL_S, a week). For a person invited before: a new link, or --api-token."""
    from sqlalchemy import select

    from backend import models
    from backend.errors import ServiceError
    from backend.schemas.people import SIGNIN_PATH
    from backend.services import people

    with _database() as (db, settings):
        try:
            person = db.scalar(select(models.Person).where(models.Person.name == name.strip()))
            if person is None:
                if role is None:
                    raise _fail(ValueError(f"no person named {name!r}: give --role to invite them"))
                person = people.add(db, name, role)
            elif role is not None and role != person.role:
                raise _fail(ValueError(f"{name!r} exists with the role {person.role!r}; leave --role out for a "
                                       "new link or token"))
            if api_token is None and person.role == "robot":  # nothing is stored
                raise _fail(ValueError(f"{person.name} is a robot: robots get API tokens (--api-token NAME), not "
                                       "sign-in links"))
            if api_token is not None:
                row, secret = people.new_token(db, person.id, api_token)  # commits the new person too
                typer.echo(f"{person.name} ({person.role}): API token {row.id} {row.name!r}, shown once:\n{secret}")
                return
            link = people.new_link(db, person.id, settings.signin_link_ttl_s)
            typer.echo(f"{person.name} ({person.role}): sign-in link (token {link.row.id}), shown once; it signs in "
                       f"once, until {link.row.expires_at:%Y-%m-%d %H:%M} UTC:\n"
                       f"{url.rstrip('/')}{SIGNIN_PATH}{link.secret}")
        except ServiceError as e:
            raise _fail(e) from None


@app.command("list")
def list_(
    all_: bool = typer.Option(False, "--all", help="also the expired and revoked ones (a used link is revoked)"),
) -> None:
    """People's links, browser sessions and tokens, and the tokens of no person (never their secrets)."""
    from backend.services import tokens

    with _database() as (db, _):
        rows = [r for r in tokens.list_all(db) if all_ or tokens.live(r)]
        typer.echo(f"{'id':>4}  {'kind':<7}  {'person':<24}  {'role':<9}  {'state':<7}  {'expires (UTC)':<16}  "
                   f"{'prefix':<12}  name")
        for r in rows:
            state = "revoked" if r.revoked else "live" if tokens.live(r) else "expired"
            expires = "never" if r.expires_at is None else f"{r.expires_at:%Y-%m-%d %H:%M}"
            person = r.person.name if r.person else "-"
            role = r.person.role if r.person else ",".join(r.scopes)
            typer.echo(f"{r.id:>4}  {r.kind:<7}  {person[:24]:<24}  {role[:9]:<9}  {state:<7}  {expires:<16}  "
                       f"{r.prefix:<12}  {r.name}")


@app.command("revoke")
def revoke(
    token_id: int | None = typer.Argument(None, help="the id of a token or link (casog token list)"),
    person: str | None = typer.Option(None, "--person", help="instead: sign this person out everywhere (all their "
                                      "links, sessions and tokens)"),
    expire: bool = typer.Option(False, "--expire", help="expire the token or link now instead (listed as expired, "
                                "not revoked)"),
) -> None:
    """Revoke a token or a sign-in link (or --expire it), or (--person) every one of a person's."""
    from backend.errors import ServiceError
    from backend.services import people, tokens

    if (token_id is None) == (person is None):
        raise typer.BadParameter("give a token id or --person NAME (one of them)")
    with _database() as (db, _):
        try:
            if person is not None:
                n = people.sign_out_everywhere(db, people.by_name(db, person).id)
                typer.echo(f"{person}: signed out everywhere ({n} revoked)")
            else:
                row = (tokens.expire if expire else tokens.revoke)(db, token_id)
                typer.echo(f"{'expired' if expire else 'revoked'} {row.kind} {row.id} ({row.name})")
        except ServiceError as e:
            raise _fail(e) from None
