"""The ``exolab`` command line: the top-level group and the registration of command groups.

Command implementations live in :mod:`runtime.commands` modules; each exports its groups and
is registered here, so new groups (``run``, ``devices``, ``score``...) stay in their own modules.
"""

from __future__ import annotations

from importlib import metadata

import click

from runtime.commands import ExolabGroup
from runtime.commands.analysis import ANALYSIS_GROUPS
from runtime.commands.devices import DEVICE_GROUPS
from runtime.commands.protocol import PROTOCOL_GROUPS
from runtime.commands.replay import REPLAY_GROUPS
from runtime.commands.run import RUN_GROUPS
from runtime.commands.score import SCORE_GROUPS
from runtime.commands.weld import WELD_COMMANDS


def _version() -> str:
    try:
        return metadata.version("exolab")
    except metadata.PackageNotFoundError:
        return "unknown"


@click.group(cls=ExolabGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(_version(), prog_name="exolab")
def cli() -> None:
    """exolab: experiment runtime and replayer for exoskeleton-assisted balance studies."""


for _group in (*ANALYSIS_GROUPS, *PROTOCOL_GROUPS, *DEVICE_GROUPS, *RUN_GROUPS,
               *SCORE_GROUPS, *REPLAY_GROUPS, *WELD_COMMANDS):
    cli.add_command(_group)


def main() -> None:
    """Console entry point (``exolab``); exits with 2 and one error line on bad input."""
    cli.main(prog_name="exolab")


if __name__ == "__main__":
    main()
