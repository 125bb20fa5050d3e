"""The ``casog`` command line (typer). Every command has ``--help``."""

from __future__ import annotations

import importlib

import typer

app = typer.Typer(
    name="casog",
    help="CASOG: learn autonomous guidewire delivery from demonstrations (simulator, data, training).",
    no_args_is_help=True,
    add_completion=False,
)

# Each module registers its commands; the order is the order of `casog --help`.
COMMAND_MODULES = (
    "casog.commands.bridge",
    "casog.commands.dataset",
    "casog.commands.evaluate",
    "casog.commands.interchange",
    "casog.commands.serve",
    "casog.commands.train",
)

for _name in COMMAND_MODULES:
    importlib.import_module(_name).register(app)


if __name__ == "__main__":
    app()
