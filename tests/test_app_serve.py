"""``grim-studio serve`` (grim_studio.commands.serve)."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import click
import pytest
from click.testing import CliRunner

from grim import InputError, MemoryStore, MemoryStoreError
from grim_studio.cli import GrimGroup
from grim_studio.commands._common import choose_memory
from grim_studio.commands.serve import serve

ROOT = Path(__file__).resolve().parents[1]


def _cli() -> click.Group:
    group = GrimGroup()  # the same error handling as grim_studio.cli.main
    group.add_command(serve)
    return group


def test_help_lists_the_options() -> None:
    result = CliRunner().invoke(_cli(), ["serve", "--help"])
    assert result.exit_code == 0, result.output
    for opt in (
        "--memory",
        "--scene",
        "--task",
        "--host",
        "--port",
        "--token",
        "--allow-path",
        "--read-only",
        "--new",
    ):
        assert opt in result.output
    assert "127.0.0.1" in result.output


def test_bad_arguments_are_one_line_errors(tmp_path: Path) -> None:
    runner = CliRunner()
    bad_port = runner.invoke(_cli(), ["serve", "--port", "99999", "--memory", str(tmp_path / "m")])
    assert bad_port.exit_code == 2 and "99999" in bad_port.output
    missing = runner.invoke(
        _cli(), ["serve", "--read-only", "--memory", str(tmp_path / "none"), "--port", "0"]
    )
    assert missing.exit_code == 1, missing.output
    assert "does not exist" in missing.output and "Traceback" not in missing.output
    no_scene = runner.invoke(
        _cli(), ["serve", "--scene", str(tmp_path / "nope.ply"), "--port", "0"]
    )
    assert no_scene.exit_code == 2


def test_serve_answers_http_until_interrupted(tmp_path: Path) -> None:
    code = "from grim_studio.commands.serve import serve; serve()"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [
            sys.executable,
            "-c",
            code,
            "--memory",
            str(tmp_path / "mem"),
            "--new",
            "--port",
            "0",
            "--no-preload",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=env,
        cwd=tmp_path,
    )
    try:
        url = None
        deadline = time.monotonic() + 60
        assert proc.stdout is not None
        while url is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            m = re.search(r"GRIM Studio: (http://127\.0\.0\.1:\d+)", line)
            url = m.group(1) if m else None
        assert url, "the server never printed its address"
        with urllib.request.urlopen(url, timeout=10) as resp:
            assert resp.status == 200
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_an_empty_token_is_a_one_line_error(tmp_path: Path) -> None:
    result = CliRunner().invoke(
        _cli(), ["serve", "--memory", str(tmp_path / "m"), "--new", "--port", "0", "--token", ""]
    )
    assert result.exit_code == 1, result.output
    assert result.output.strip().splitlines()[-1] == "Error: token: must not be empty"
    assert "Traceback" not in result.output


def test_a_missing_memory_folder_is_an_error_that_says_how_to_create_one(tmp_path: Path) -> None:
    missing = tmp_path / "typo"
    result = CliRunner().invoke(_cli(), ["serve", "--memory", str(missing), "--port", "0"])
    assert result.exit_code == 1, result.output
    assert result.output.strip().splitlines() == [
        f"Error: memory folder {missing} does not exist; start with `--memory {missing} --new` "
        "to create an empty store there, or fill one with `grim-studio memory add` or "
        "`memory import`"
    ]
    assert not missing.exists()


def test_a_folder_without_a_store_is_refused_unless_new(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MemoryStoreError, match="is not a memory store.*--new"):
        choose_memory(empty, new=False, read_only=False)
    assert not list(empty.iterdir())
    chosen = choose_memory(empty, new=True, read_only=False)
    assert (chosen.path, chosen.read_only, chosen.shipped) == (empty, False, False)


def test_new_cannot_go_with_read_only(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="--new .* --read-only"):
        choose_memory(tmp_path / "m", new=True, read_only=True)
    result = CliRunner().invoke(
        _cli(), ["serve", "--memory", str(tmp_path / "m"), "--new", "--read-only", "--port", "0"]
    )
    assert result.exit_code == 1 and result.output.startswith("Error: --new "), result.output
    assert not (tmp_path / "m").exists()


def test_without_memory_the_local_store_wins_else_the_shipped_one_read_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    shipped = choose_memory(None, new=False, read_only=False)
    assert (shipped.path, shipped.read_only, shipped.shipped) == (
        ROOT / "memory_store",
        True,
        True,
    )
    assert not (tmp_path / "memory_store").exists()
    fresh = choose_memory(None, new=True, read_only=False)  # --new alone: ./memory_store
    assert (fresh.path, fresh.read_only, fresh.shipped) == (Path("memory_store"), False, False)
    MemoryStore(tmp_path / "memory_store")
    local = choose_memory(None, new=False, read_only=False)
    assert (local.path, local.read_only, local.shipped) == (Path("memory_store"), False, False)
