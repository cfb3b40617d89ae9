"""The ``latentshield`` command line: the command group, with one sub-command per pipeline stage.

The commands live in `latentshield.commands`, one module per stage (`commands.data`,
`commands.groundtruth`, `commands.worldmodels`, `commands.margins`, `commands.reach`,
`commands.policies`, `commands.filters`, `commands.demo`); what they share (progress bars, JSON
summaries, parsers, guards, the error mapping) is `commands.common`.
"""

from __future__ import annotations

import click

from latentshield import __version__
from latentshield.commands import (
    data,
    demo,
    filters,
    groundtruth,
    margins,
    policies,
    reach,
    worldmodels,
)
from latentshield.commands.common import MainGroup


@click.group(cls=MainGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="latentshield")
def main() -> None:
    """latentshield: safety filters for image-based robot policies, learned in latent space.

    Stages: render → collect → gt (ground truth) → … Each writes a self-describing folder.
    """


for _module in (data, groundtruth, demo, worldmodels, margins, policies, reach, filters):
    for _command in _module.COMMANDS:
        main.add_command(_command)


if __name__ == "__main__":  # pragma: no cover
    main()
