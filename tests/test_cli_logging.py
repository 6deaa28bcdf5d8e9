"""What the CLI writes to stderr: with ``-v`` one line per pipeline stage of ``predict``; without
a terminal no progress bar at all (ours or a library's); on a real pseudo-terminal a bar for
long work. Every case runs the real command in a subprocess."""

from __future__ import annotations

import ast
import fcntl
import importlib.util
import json
import os
import pty
import re
import struct
import subprocess
import sys
import termios
from pathlib import Path

import pytest
from fixtures.features import tiny_clip_dir, tiny_dinov2_dir
from fixtures.memory import make_entry

from grim.memory import MemoryStore

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "scenes" / "mug_and_bowl"
SHIPPED_MEMORY = ROOT / "memory_store"
STAGE_LINE = re.compile(r"INFO (?P<logger>[\w.]+): (?P<stage>\w+) (?P<ms>\d+) ms")


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``grim-studio ARGS`` in a fresh interpreter, stdout and stderr pipes (no terminal)."""
    return subprocess.run(
        [sys.executable, "-m", "grim_studio.cli", *args],
        capture_output=True,
        text=True,
        env=_env(),
        stdin=subprocess.DEVNULL,
        timeout=300,
    )


def _predict_args(out: Path) -> list[str]:
    return [
        "predict", "--scene", str(EXAMPLE), "--task", "pour water", "--memory",
        str(SHIPPED_MEMORY), "--n-candidates", "40", "--out", str(out), "--json",
    ]  # fmt: skip


@pytest.mark.parametrize("where", ["command", "group"])
def test_predict_verbose_logs_one_line_per_stage_with_its_time(tmp_path, where):
    """``predict -v`` and ``grim-studio -v predict``: the stages the result's ``timings_ms``
    holds, in the order they ran, ``total`` last, each once, from a module-named logger."""
    out = tmp_path / "r.json"
    args = _predict_args(out)
    args = [*args, "-v"] if where == "command" else ["-v", *args]
    res = _cli(*args)
    assert res.returncode == 0, res.stderr
    summary = json.loads(res.stdout)
    doc = json.loads(out.read_text())
    assert summary["retrieved_id"] == doc["retrieved_id"] and summary["out"] == str(out)
    lines = res.stderr.splitlines()
    matches = [STAGE_LINE.fullmatch(ln) for ln in lines]
    assert all(matches), res.stderr  # nothing else on stderr: no bars, no library chatter
    stages = [m["stage"] for m in matches if m]
    timed = [k for k in doc["timings_ms"] if k != "total"]
    assert stages == [*timed, "total"]
    assert {"featurize", "embed", "retrieval", "align", "candidates", "rerank"} <= set(stages)
    for m in matches:
        assert m is not None
        assert abs(int(m["ms"]) - doc["timings_ms"][m["stage"]]) <= 0.501  # the value recorded
        assert importlib.util.find_spec(m["logger"]) is not None  # a real module's name


def test_predict_without_verbose_and_without_a_terminal_writes_nothing_to_stderr(tmp_path):
    out = tmp_path / "r.json"
    res = _cli(*_predict_args(out))
    assert res.returncode == 0 and res.stderr == ""
    assert json.loads(res.stdout)["n_candidates"] > 0 and out.is_file()


@pytest.fixture()
def small_store(tmp_path: Path) -> Path:
    """A real store of three entries whose features come from a test backbone, so that
    ``memory refeaturize`` has work to do for each."""
    store = MemoryStore(tmp_path / "mem")
    for seed in (1, 2, 3):
        store.add(make_entry(seed, n_points=300))
    return tmp_path / "mem"


def _refeaturize(memory: Path) -> list[str]:
    return [sys.executable, "-m", "grim_studio.cli", "memory", "refeaturize", "--memory",
            str(memory), "--views", "2", "--json"]  # fmt: skip


def _in_terminal(argv: list[str]) -> tuple[int, str, str]:
    """Run ``argv`` with stderr on a real pseudo-terminal (sized like a window; a fresh one is
    0 columns wide, where a bar has no room): ``(exit code, stdout, what the terminal got)``."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))  # 24 x 100 chars
    proc = subprocess.Popen(
        argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=slave, env=_env()
    )
    os.close(slave)
    drawn = b""
    while True:  # until the child closes its end (EIO on Linux, b"" elsewhere)
        try:
            chunk = os.read(master, 4096)
        except OSError:
            break
        if not chunk:
            break
        drawn += chunk
    os.close(master)
    stdout, _ = proc.communicate(timeout=300)
    return proc.returncode, stdout.decode(), drawn.decode(errors="replace")


def test_refeaturize_draws_a_bar_on_a_terminal(small_store: Path):
    """The bar counts the three entries to the end."""
    code, stdout, text = _in_terminal(_refeaturize(small_store))
    assert code == 0, text
    assert len(json.loads(stdout)["changed"]) == 3
    assert "featurizing with efficientnet-lite0" in text and "3/3" in text, text


def _featurize(tmp_path: Path) -> list[str]:
    """``featurize`` of a shipped entry's cloud from three rendered views."""
    from grim.io import save_cloud
    from grim.types import FeatureCloud

    entry = MemoryStore(SHIPPED_MEMORY, create=False).get("mug-drink")
    save_cloud(tmp_path / "mug.ply", FeatureCloud(entry.cloud.points, colors=entry.cloud.colors))
    return [sys.executable, "-m", "grim_studio.cli", "featurize", "--cloud",
            str(tmp_path / "mug.ply"), "--views", "3", "--out", str(tmp_path / "f.npz"),
            "--json"]  # fmt: skip


def test_featurize_draws_a_bar_over_its_views_on_a_terminal_and_none_in_a_pipe(tmp_path):
    code, stdout, text = _in_terminal(_featurize(tmp_path))
    assert code == 0, text
    assert json.loads(stdout)["views"] == 3
    assert "featurizing with efficientnet-lite0" in text and "3/3" in text, text
    res = subprocess.run(
        _featurize(tmp_path), capture_output=True, text=True, env=_env(), timeout=300
    )
    assert res.returncode == 0 and res.stderr == "", res.stderr


@pytest.mark.realdata
def test_add_from_folder_draws_a_bar_over_its_rows_on_a_terminal_and_none_in_a_pipe(
    shared_data: Path, tmp_path: Path
):
    from fixtures.example_folder import build_example_folder

    folder = build_example_folder(shared_data, tmp_path / "f", rows=2)

    def add(memory: str) -> list[str]:
        return [sys.executable, "-m", "grim_studio.cli", "memory", "add", "--from-folder",
                str(folder), "--no-features", "--memory", str(tmp_path / memory)]  # fmt: skip

    code, stdout, text = _in_terminal(add("a"))
    assert code == 0, text
    assert len(stdout.split()) == 2  # the two new ids
    assert "adding entries" in text and "2/2" in text, text
    res = subprocess.run(add("b"), capture_output=True, text=True, env=_env(), timeout=300)
    assert res.returncode == 0 and len(res.stdout.split()) == 2
    # in a pipe only the closing report line, no bar
    assert "adding entries" not in res.stderr and "\r" not in res.stderr, res.stderr
    assert res.stderr.startswith("added 2 of 2 entries"), res.stderr


def test_refeaturize_without_a_terminal_is_silent(small_store: Path):
    res = subprocess.run(
        _refeaturize(small_store), capture_output=True, text=True, env=_env(), timeout=300
    )
    assert res.returncode == 0 and res.stderr == ""
    assert len(json.loads(res.stdout)["changed"]) == 3


def test_the_transformers_loaders_print_no_bars_or_loading_lines():
    """DINOv2 and CLIP load through transformers, whose own "Loading weights" bar would
    otherwise land on stderr."""
    code = (
        "import sys\n"
        "from grim.features import get_backbone, get_text_encoder\n"
        "get_backbone('dinov2', weights=sys.argv[1])\n"
        "get_text_encoder('clip', weights=sys.argv[2])\n"
        "print('loaded')\n"
    )
    res = subprocess.run(
        [sys.executable, "-c", code, str(tiny_dinov2_dir()), str(tiny_clip_dir())],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=300,
    )
    assert res.returncode == 0 and res.stdout == "loaded\n", res.stderr
    assert res.stderr == ""


def _logger_names_not_module(path: Path) -> list[str]:
    """``file:line`` of each ``logging.getLogger(NAME)`` in ``path`` whose NAME is not
    ``__name__`` (the root logger, ``getLogger()``, is configured, never logged to)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    bad = []
    for node in ast.walk(tree):
        if (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Attribute)
            and node.func.attr == "getLogger"
            and (node.args or node.keywords)
            and not (
                len(node.args) == 1
                and isinstance(node.args[0], ast.Name)
                and node.args[0].id == "__name__"
            )
        ):
            bad.append(f"{path.relative_to(ROOT)}:{node.lineno}")
    return bad


def test_every_logger_is_named_after_its_module():
    """So ``-v`` lines say which module spoke (``grim.memory.store``, not a shared name or a
    lambda's qualified name) and a caller can tune one module's level."""
    sources = sorted((ROOT / "grim").rglob("*.py")) + sorted((ROOT / "grim_studio").rglob("*.py"))
    assert len(sources) > 20
    assert [bad for path in sources for bad in _logger_names_not_module(path)] == []
