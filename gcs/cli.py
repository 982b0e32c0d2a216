"""The ``columba`` command line: a thin launcher over typed ``main`` functions.

Exit status: 0 success, 1 runtime failure (e.g. a mission that failed in flight),
2 invalid input (one clear line on stderr naming the file and the field).
"""

from __future__ import annotations

import importlib
import sys

import click

# subcommand name -> module under columba.gcs.commands exposing ``command``
SUBCOMMANDS = {
    "plan": "plan",
    "simulate": "simulate",
    "sim": "sim",
    "gcs": "gcs",
    "agent": "agent",
    "mission": "mission",
    "demo": "demo",
    "paper": "paper",
}


class _LazyGroup(click.Group):
    """Imports a subcommand's module only when that subcommand is used."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(SUBCOMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        module = SUBCOMMANDS.get(name)
        if module is None:
            return None
        return importlib.import_module(f"columba.gcs.commands.{module}").command


@click.group(cls=_LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.option("-v", "--verbose", count=True, help="More logging (repeat for debug).")
def cli(verbose: int) -> None:
    """Columba: pigeon-inspired virtual-tube swarm ground control over MAVLink and Zenoh."""
    from columba.gcs.logs import setup_logging

    setup_logging(verbose)


def main(argv: list[str] | None = None) -> None:
    cli.main(args=argv, prog_name="columba")


if __name__ == "__main__":  # pragma: no cover
    main(sys.argv[1:])
