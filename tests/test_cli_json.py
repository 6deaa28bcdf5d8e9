"""``--json``: every command that reports something offers it (walked from ``grim-studio``'s
own command tree, so a new command without it fails here), and ``predict --out --json``
prints a summary that a script can parse and that agrees with the file written."""

from __future__ import annotations

import json
from pathlib import Path

import click
from click.testing import CliRunner

from grim_studio.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "scenes" / "mug_and_bowl"
SHIPPED_MEMORY = ROOT / "memory_store"

WITHOUT_JSON = {"serve": "a server: its one start-up line (the URL) is for the person at it"}
"""Commands that report nothing a script would parse, and why."""


def _leaf_commands() -> dict[str, click.Command]:
    """``{"memory list": <command>, ...}``: every runnable command under ``grim-studio``."""
    found: dict[str, click.Command] = {}

    def walk(cmd: click.Command, ctx: click.Context, path: tuple[str, ...]) -> None:
        if isinstance(cmd, click.Group):
            for name in cmd.list_commands(ctx):
                sub = cmd.get_command(ctx, name)
                assert sub is not None, name
                walk(sub, click.Context(sub, parent=ctx, info_name=name), (*path, name))
        else:
            found[" ".join(path)] = cmd

    walk(main, click.Context(main, info_name="grim-studio"), ())
    return found


def test_every_reporting_command_has_json():
    commands = _leaf_commands()
    assert {"predict", "featurize", "memory list", "memory refeaturize", "eval metrics"} <= set(
        commands
    )
    missing = [
        name
        for name, cmd in commands.items()
        if name not in WITHOUT_JSON
        and "--json" not in {opt for p in cmd.params for opt in getattr(p, "opts", ())}
    ]
    assert missing == []
    assert set(WITHOUT_JSON) <= set(commands)  # no stale exemption


def test_predict_out_json_prints_a_parsable_summary_of_the_file_written(tmp_path):
    out = tmp_path / "r.json"
    res = CliRunner().invoke(
        main,
        ["predict", "--scene", str(EXAMPLE), "--task", "pour water", "--memory",
         str(SHIPPED_MEMORY), "--geometry-only", "--alpha", "0", "--n-candidates", "40",
         "--out", str(out), "--json"],
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout)
    doc = json.loads(out.read_text())
    assert summary == {
        "out": str(out),
        "retrieved_id": doc["retrieved_id"],
        "chosen_from": doc["chosen_from"],
        "chosen_index": doc["chosen_index"],
        "n_candidates": doc["n_candidates"],
        "total_ms": doc["timings_ms"]["total"],
    }


def test_predict_without_out_prints_the_whole_result_json_with_or_without_the_flag(tmp_path):
    args = ["predict", "--scene", str(EXAMPLE), "--task", "pour water", "--memory",
            str(SHIPPED_MEMORY), "--geometry-only", "--alpha", "0", "--n-candidates", "0"]  # fmt: skip
    plain, flagged = (CliRunner().invoke(main, a) for a in (args, [*args, "--json"]))
    assert plain.exit_code == flagged.exit_code == 0, plain.output + flagged.output
    a, b = json.loads(plain.stdout), json.loads(flagged.stdout)
    assert a.keys() == b.keys() and a["retrieved_id"] == b["retrieved_id"]
    assert "chosen_grasp" in b
