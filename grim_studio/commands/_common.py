"""Small helpers shared by the CLI command modules."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import click

from grim.errors import GrimError, InputError, MemoryStoreError
from grim_studio import _resources

DEFAULT_MEMORY = "memory_store"


def _one_line(invoke: Any, self: Any, ctx: click.Context) -> Any:
    try:
        return invoke(self, ctx)
    except (GrimError, OSError) as exc:
        raise click.ClickException(str(exc)) from exc
    except MemoryError as exc:  # an input that asks for more memory than there is
        raise click.ClickException(
            "out of memory: the input needs more memory than this machine has"
            + (f" ({exc})" if str(exc) else "")
        ) from exc
    except RecursionError as exc:
        raise click.ClickException("input nested too deeply to process") from exc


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


class LazyGroup(GrimGroup):
    """A :class:`GrimGroup` whose commands are imported on first use: ``lazy`` maps each name
    to ``(module, attribute, short help)`` -- the attribute a command, or a function that
    returns one --, so ``--help`` lists them without importing grim's numerical stack.
    ``tests/test_cli_lazy.py`` keeps the short helps equal to the commands' own."""

    def __init__(self, *args: Any, lazy: dict[str, tuple[str, str, str]], **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.lazy = dict(lazy)

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted(set(super().list_commands(ctx)) | set(self.lazy))

    def get_command(self, ctx: click.Context, cmd_name: str) -> click.Command | None:
        if cmd_name in self.lazy and cmd_name not in self.commands:
            import importlib

            module, attr, _ = self.lazy[cmd_name]
            found = getattr(importlib.import_module(module), attr)
            self.add_command(found if isinstance(found, click.Command) else found(), cmd_name)
        return super().get_command(ctx, cmd_name)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = []
        for name in self.list_commands(ctx):
            if name in self.commands:
                cmd = self.commands[name]
                if cmd.hidden:
                    continue
                rows.append((name, cmd.get_short_help_str(formatter.width - 6 - len(name))))
            else:
                limit = formatter.width - 6 - len(name)
                stand_in = click.Command(name, help=self.lazy[name][2])  # click's own shortening
                rows.append((name, stand_in.get_short_help_str(limit)))
        if rows:
            with formatter.section("Commands"):
                formatter.write_dl(rows)


def memory_option_with(help: str, *, default: str | None = DEFAULT_MEMORY) -> Any:
    """The ``--memory DIR`` option (into ``memory_dir``) with its own help text (``default=None``:
    the command resolves the folder itself, see :func:`choose_memory`)."""
    return click.option(
        "--memory",
        "memory_dir",
        type=click.Path(file_okay=False, path_type=Path),
        default=default,
        show_default=default is not None,
        help=help,
    )


@dataclass(frozen=True)
class MemoryChoice:
    """The memory store a studio opens, and how.

    Attributes:
        path: the store folder.
        read_only: open it read-only (asked for, or forced: the shipped memory of an installed
            copy is never written).
        shipped: ``path`` is the shipped memory (the default without ``./memory_store``, or an
            installed copy's named with ``--memory``).
    """

    path: Path
    read_only: bool
    shipped: bool


def choose_memory(given: Path | None, *, new: bool, read_only: bool) -> MemoryChoice:
    """The store ``serve`` opens: ``--memory`` as given, else ``./memory_store`` where it exists
    (or ``--new`` makes it), else the shipped memory, read-only. A folder holding no store is an
    error unless ``new`` -- a typo must not quietly start an empty memory.

    Raises:
        InputError: ``new`` with ``read_only``, or with the shipped memory of an installed copy.
        MemoryStoreError: no store at the folder and no ``new``; the message says how to make one.
    """
    if new and read_only:
        raise InputError("--new creates a memory store to write to; it cannot go with --read-only")
    path = Path(DEFAULT_MEMORY) if given is None else given
    shipped = _resources.shipped_memory()
    if given is None and not new and not path.exists() and shipped is not None:
        return MemoryChoice(shipped, read_only=True, shipped=True)
    if _resources.is_installed_shipped_memory(path):
        if new:
            raise InputError(f"--new: {path} is the shipped memory, which is never written")
        return MemoryChoice(path, read_only=True, shipped=True)
    if not new and not (path / "store.json").is_file():
        how = (
            f"start with `--memory {path} --new` to create an empty store there, or fill one "
            "with `grim-studio memory add` or `memory import`"
        )
        if not path.exists():
            raise MemoryStoreError(f"memory folder {path} does not exist; {how}")
        raise MemoryStoreError(f"{path} is not a memory store (no store.json); {how}")
    return MemoryChoice(path, read_only=read_only, shipped=False)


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
    from grim.io import GRASP_FORMATS  # here: importing a command module stays cheap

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
