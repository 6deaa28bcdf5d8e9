"""``grim-studio``: the command line. A thin click layer over :mod:`grim`.

Every error GRIM raises on purpose becomes one clear line on stderr and exit code 1 (never a
traceback); click's own usage errors exit 2.
"""

from __future__ import annotations

import logging
import sys

import click

from grim_studio import __version__
from grim_studio.commands._common import GrimGroup


@click.group(cls=GrimGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(__version__, prog_name="grim-studio")
@click.option("-v", "--verbose", is_flag=True, help="Log progress to stderr.")
def main(verbose: bool) -> None:
    """GRIM Studio: task-oriented grasping by retrieval, semantic alignment and transfer."""
    logging.basicConfig(
        level=logging.INFO if verbose else logging.WARNING,
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def _register() -> None:
    from grim_studio.commands.eval import eval_group
    from grim_studio.commands.featurize import featurize, refeaturize
    from grim_studio.commands.memory import memory
    from grim_studio.commands.predict import predict
    from grim_studio.commands.serve import serve

    memory.add_command(refeaturize)
    main.add_command(memory)
    main.add_command(featurize)
    main.add_command(predict)
    main.add_command(serve)
    main.add_command(eval_group)


_register()

if __name__ == "__main__":  # pragma: no cover
    main()
