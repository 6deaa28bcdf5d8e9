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
from click.testing import CliRunner

from grim_studio.cli import GrimGroup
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
        _cli(), ["serve", "--memory", str(tmp_path / "m"), "--port", "0", "--token", ""]
    )
    assert result.exit_code == 1, result.output
    assert result.output.strip().splitlines()[-1] == "Error: token: must not be empty"
    assert "Traceback" not in result.output
