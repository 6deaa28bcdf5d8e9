"""Small helpers shared by the CLI command modules."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

DEFAULT_MEMORY = "memory_store"

memory_option = click.option(
    "--memory",
    "memory_dir",
    type=click.Path(file_okay=False, path_type=Path),
    default=DEFAULT_MEMORY,
    show_default=True,
    help="Memory store folder.",
)


def echo_json(obj: Any) -> None:
    """Print ``obj`` as indented JSON on stdout."""
    click.echo(json.dumps(obj, indent=2, sort_keys=False))


def progress_enabled() -> bool:
    """Show progress bars only on an interactive stderr."""
    return sys.stderr.isatty()
