"""``grim-studio``: the command line. A thin click layer over :mod:`grim`.

Every error GRIM raises on purpose becomes one clear line on stderr and exit code 1 (never a
traceback); click's own usage errors exit 2.
"""

from __future__ import annotations

import logging
import sys

import click

from grim_studio import __version__
from grim_studio.commands._common import GrimGroup, LazyGroup

__all__ = ["GrimGroup", "LazyGroup", "configure_logging", "main"]

LOG_FORMAT = "%(levelname)s %(name)s: %(message)s"
"""One line per record: its level, the logger (a module name) and the message."""


_COMMANDS: dict[str, tuple[str, str, str]] = {
    "eval": (
        "grim_studio.commands.eval",
        "eval_group",
        "Evaluate on the TaskGrasp protocol (metrics of saved scores, or a full run).",
    ),
    "featurize": (
        "grim_studio.commands.featurize",
        "featurize",
        "Lift per-point image features onto a point cloud and save them.",
    ),
    "memory": (
        "grim_studio.cli",
        "_memory_group",
        "Inspect and edit the memory store; export and import bundles.",
    ),
    "predict": (
        "grim_studio.commands.predict",
        "predict",
        "Predict a task-oriented grasp on a scene object and write it as JSON.",
    ),
    "serve": (
        "grim_studio.commands.serve",
        "serve",
        "Start GRIM Studio: inspect every step of GRIM in the browser and teach it by clicking.",
    ),
}
"""Each command: where it lives and its short help (imported only when it runs)."""


@click.group(
    cls=LazyGroup,
    lazy=_COMMANDS,
    context_settings={"help_option_names": ["-h", "--help"]},
)
@click.version_option(__version__, prog_name="grim-studio")
@click.option("-v", "--verbose", is_flag=True, help="Log progress to stderr.")
def main(verbose: bool) -> None:
    """GRIM Studio: task-oriented grasping by retrieval, semantic alignment and transfer."""
    configure_logging(verbose)


def configure_logging(verbose: bool) -> None:
    """Log to stderr, INFO and above with ``verbose`` (``-v`` on the group or on a command that
    has it), else warnings only. Safe to call twice: the second call only lowers the level."""
    root = logging.getLogger()
    if not root.handlers:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter(LOG_FORMAT))
        root.addHandler(handler)
        root.setLevel(logging.WARNING)
    if verbose:
        root.setLevel(logging.INFO)


def _memory_group() -> click.Command:
    """``memory``, with ``refeaturize`` (defined beside ``featurize``) among its commands."""
    from grim_studio.commands.featurize import refeaturize
    from grim_studio.commands.memory import memory

    if "refeaturize" not in memory.commands:
        memory.add_command(refeaturize)
    return memory


if __name__ == "__main__":  # pragma: no cover
    main()
