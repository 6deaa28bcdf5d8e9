"""Small helpers shared by the CLI command modules."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

import click

from grim.errors import GrimError
from grim.io import GRASP_FORMATS

DEFAULT_MEMORY = "memory_store"


def _one_line(invoke: Any, self: Any, ctx: click.Context) -> Any:
    try:
        return invoke(self, ctx)
    except (GrimError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc


class GrimCommand(click.Command):
    """A command whose GrimError/OSError becomes one clear ``Error:`` line and exit 1 (also when
    the command runs on its own, outside the ``grim-studio`` group)."""

    def invoke(self, ctx: click.Context) -> Any:
        return _one_line(click.Command.invoke, self, ctx)


class GrimGroup(click.Group):
    """A group that does the same for every sub-command, and makes its sub-groups alike."""

    def invoke(self, ctx: click.Context) -> Any:
        return _one_line(click.Group.invoke, self, ctx)

    def group(self, *args: Any, **kwargs: Any) -> Any:
        kwargs.setdefault("cls", GrimGroup)
        return super().group(*args, **kwargs)


def memory_option_with(help: str) -> Any:
    """The ``--memory DIR`` option (into ``memory_dir``) with its own help text."""
    return click.option(
        "--memory",
        "memory_dir",
        type=click.Path(file_okay=False, path_type=Path),
        default=DEFAULT_MEMORY,
        show_default=True,
        help=help,
    )


memory_option = memory_option_with("Memory store folder.")


def input_file_option(flag: str, dest: str, help: str, *, required: bool = False) -> Any:
    """An option naming an existing file, passed as a :class:`~pathlib.Path` (``None`` when
    absent)."""
    return click.option(
        flag,
        dest,
        required=required,
        default=None,
        type=click.Path(exists=True, dir_okay=False, path_type=Path),
        help=help,
    )


def grasp_format_option(flag: str, help: str, default: str | None = "internal") -> Any:
    """An option choosing one of :data:`grim.io.GRASP_FORMATS`."""
    return click.option(
        flag,
        type=click.Choice(GRASP_FORMATS),
        default=default,
        show_default=default is not None,
        help=help,
    )


def echo_json(obj: Any) -> None:
    """Print ``obj`` as indented JSON on stdout."""
    click.echo(json.dumps(obj, indent=2, sort_keys=False))


def progress_enabled() -> bool:
    """Show progress bars only on an interactive stderr."""
    return sys.stderr.isatty()
