"""``import grim`` and ``grim-studio --help`` load no numerical stack; the lazy names and the
lazy commands are the real ones."""

from __future__ import annotations

import subprocess
import sys

import click
from click.testing import CliRunner

import grim

HEAVY = ("numpy", "scipy", "torch", "open3d", "trimesh", "viser", "cv2")


def _loaded_after(code: str) -> list[str]:
    """The heavy modules a fresh interpreter holds after running ``code``."""
    probe = f"{code}\nimport sys\nprint(' '.join(m for m in {HEAVY!r} if m in sys.modules))"
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120
    )
    return out.stdout.split()


def test_import_grim_loads_no_numerical_stack():
    assert _loaded_after("import grim") == []


def test_cli_help_loads_no_numerical_stack_and_lists_every_command():
    code = (
        "import contextlib, io\n"
        "from grim_studio.cli import main\n"
        "buf = io.StringIO()\n"
        "with contextlib.redirect_stdout(buf), contextlib.suppress(SystemExit):\n"
        "    main(['--help'])\n"
        "assert all(n in buf.getvalue() for n in ('eval', 'featurize', 'memory', 'predict', 'serve'))"
    )
    assert _loaded_after(code) == []


def test_every_lazy_name_is_the_object_its_module_defines():
    import importlib

    assert set(grim.__all__) == set(grim._LAZY)
    for name, module in grim._LAZY.items():
        assert getattr(grim, name) is getattr(importlib.import_module(module), name), name


def test_a_submodule_import_does_not_replace_the_function_of_the_same_name():
    import grim.align.core  # noqa: F401  (sets the attribute on a plain package)
    import grim.retrieve  # noqa: F401

    assert callable(grim.align) and grim.align.__name__ == "align"
    assert callable(grim.retrieve) and grim.retrieve.__name__ == "retrieve"


def test_an_unknown_name_is_an_attribute_error():
    try:
        grim.no_such_thing  # noqa: B018
    except AttributeError as exc:
        assert "no_such_thing" in str(exc)
    else:
        raise AssertionError("grim.no_such_thing resolved")


def test_the_lazy_short_helps_are_the_commands_own():
    from grim_studio.cli import _COMMANDS, main

    ctx = click.Context(main)
    assert main.list_commands(ctx) == sorted(_COMMANDS)
    for name, (_, _, short) in _COMMANDS.items():
        cmd = main.get_command(ctx, name)
        assert cmd is not None and cmd.name == name
        assert short == cmd.get_short_help_str(1000)
    assert "refeaturize" in main.get_command(ctx, "memory").commands  # type: ignore[union-attr]


def test_help_shows_the_same_table_before_and_after_the_commands_load():
    from grim_studio.cli import main

    before = CliRunner().invoke(main, ["--help"]).output
    for name in main.lazy:
        main.get_command(click.Context(main), name)
    after = CliRunner().invoke(main, ["--help"]).output
    assert before == after and "Commands:" in after
