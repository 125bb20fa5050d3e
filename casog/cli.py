"""The ``casog`` command line (typer). Every command has ``--help``.

The library's own commands come from ``COMMAND_MODULES``. Other packages add theirs through the
``casog.commands`` entry-point group (the service: ``backend.cli:register`` adds serve, worker, viewer
and upload): each entry point is a ``register(app: typer.Typer)``. They are loaded on first need — the
command list, ``--help``, or a name that is not the library's — so importing this module or running a
library command never imports them; without the service installed those commands are simply absent.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

import click
import typer
from typer.core import TyperGroup

ENTRY_POINT_GROUP = "casog.commands"

# Each module registers its commands; the order is the order of `casog --help` (entry points' after).
COMMAND_MODULES = (
    "casog.commands.bridge",
    "casog.commands.dataset",
    "casog.commands.evaluate",
    "casog.commands.interchange",
    "casog.commands.reproduce",
    "casog.commands.train",
    "casog.commands.td",
)


def _entry_point_commands() -> dict[str, click.Command]:
    """The commands that the ``casog.commands`` entry points register, by name."""
    extra = typer.Typer(rich_markup_mode=None)
    for ep in sorted(entry_points(group=ENTRY_POINT_GROUP), key=lambda e: e.name):
        try:
            register = ep.load()
        except ModuleNotFoundError as e:  # metadata left by a package since removed: skip it
            if e.name != ep.module.partition(".")[0]:
                raise  # the package is there but broken: say so
            continue
        register(extra)
    return dict(typer.main.get_group(extra).commands)


class _Commands(TyperGroup):
    """Adds the entry points' commands the first time the list or an unknown name is asked for."""

    _loaded = False

    def _load(self) -> None:
        if not self._loaded:
            self._loaded = True
            for name, command in _entry_point_commands().items():
                if name not in self.commands:  # the library's own command wins a clash
                    self.add_command(command, name)

    def list_commands(self, ctx: click.Context) -> list[str]:
        self._load()
        return super().list_commands(ctx)

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands:
            self._load()
        return super().get_command(ctx, cmd_name)


app = typer.Typer(
    name="casog",
    cls=_Commands,
    help="CASOG: learn autonomous guidewire delivery from demonstrations (simulator, data, training).",
    no_args_is_help=True,
    add_completion=False,
    rich_markup_mode=None,  # click's plain help: rendering it with rich imports rich (~0.2 s of `casog --help`)
)

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


if __name__ == "__main__":
    app()
