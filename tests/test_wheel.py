"""A built wheel installs and runs anywhere: ``grim-studio serve`` and ``memory list`` work from a
fresh virtualenv, outside the repository, on the memory and example scenes the wheel carries.

Offline: the wheel is built with the running interpreter's setuptools (no build isolation, no
index), installed without dependencies, and the new venv borrows the running interpreter's
site-packages through a ``.pth`` file -- whose own ``.pth`` files (the project's editable
install among them) are not run, so nothing but the wheel provides ``grim``.
"""

from __future__ import annotations

import hashlib
import json
import os
import queue
import shutil
import signal
import site
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
import zipfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
N_SHIPPED_ENTRIES = 40

_NOT_SOURCE = shutil.ignore_patterns(
    ".git",
    ".venv",
    "build",
    "dist",
    "*.egg-info",
    "__pycache__",
    ".*_cache",
    "test-artifacts",
    "eval_results",
)


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The project's wheel, built offline from a copy of the repository (a build in the
    checkout would leave ``build/`` behind, whose stale files could slip into later wheels)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src = tmp / "src"
    shutil.copytree(ROOT, src, ignore=_NOT_SOURCE)
    out = tmp / "dist"
    built = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index"]
        + ["--disable-pip-version-check", "-q", "-w", str(out), str(src)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    # needs setuptools >= 70.1 (it builds wheels itself) in this venv: torch requires >= 77.0.3
    assert built.returncode == 0, built.stdout + built.stderr
    (found,) = out.glob("grim_studio-*.whl")
    return found


@pytest.fixture(scope="module")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh virtualenv holding the wheel; its dependencies are the running interpreter's."""
    root = tmp_path_factory.mktemp("venv") / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True)
    py = _venv_python(root)
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    borrowed = [p for p in site.getsitepackages() if Path(p).is_dir()]
    (Path(purelib) / "_grim_test_deps.pth").write_text("\n".join(borrowed) + "\n")
    installed = subprocess.run(
        [sys.executable, "-m", "pip", "--python", str(py), "install", "--no-deps", "--no-index"]
        + ["--disable-pip-version-check", "-q", str(wheel)],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert installed.returncode == 0, installed.stdout + installed.stderr
    return root


def _venv_python(root: Path) -> Path:
    return root / ("Scripts/python.exe" if os.name == "nt" else "bin/python")


def _script(root: Path) -> Path:
    return root / ("Scripts/grim-studio.exe" if os.name == "nt" else "bin/grim-studio")


def _clean_env() -> dict[str, str]:
    """The environment without PYTHONPATH, which would put the checkout before the wheel."""
    return {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}


def _installed(venv: Path, expr: str) -> str:
    code = (
        "import grim, grim_studio._resources as r\n"
        "from grim_studio.commands._common import choose_memory\n"
        f"print({expr})"
    )
    return subprocess.run(
        [str(_venv_python(venv)), "-c", code],
        check=True,
        capture_output=True,
        text=True,
        env=_clean_env(),
        cwd=venv.parent,
    ).stdout.strip()


def _tree_digest(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    }


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def test_the_wheel_carries_the_code_the_memory_and_the_scenes_but_no_tests(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in ("grim", "grim_studio"):
        for f in (ROOT / pkg).rglob("*.py"):
            assert f.relative_to(ROOT).as_posix() in names, f"{f} is missing from the wheel"
    memory = ROOT / "memory_store"
    for f in [
        "store.json",
        "index.npz",
        *(p.relative_to(memory) for p in memory.glob("entries/*/*")),
    ]:
        assert f"grim_studio/_memory_store/{Path(f).as_posix()}" in names
    heads = [n for n in names if n.startswith("grim_studio/_memory_store/entries/")]
    assert sum(n.endswith("/HEAD") for n in heads) == N_SHIPPED_ENTRIES
    scenes = sorted(p.name for p in (ROOT / "examples" / "scenes").iterdir() if p.is_dir())
    assert scenes
    for name in scenes:
        for f in ("scene.json", "color.png", "depth.png", "mask.png", "intrinsics.json"):
            assert f"grim_studio/_example_scenes/{name}/{f}" in names
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"grim", "grim_studio"}, tops
    assert not any(n.startswith(("tests/", "benchmarks/", "examples/", "tools/")) for n in names)
    assert not any(n.endswith((".lock", "/staging/")) or "/trash/" in n for n in names)


def test_the_installed_copy_is_the_one_imported(venv: Path) -> None:
    grim_file = Path(_installed(venv, "grim.__file__")).resolve()
    assert grim_file.is_relative_to(venv.resolve()), grim_file
    assert Path(_installed(venv, "r.shipped_memory()")).resolve().is_relative_to(venv.resolve())
    assert _installed(venv, "r.is_installed_shipped_memory(r.shipped_memory())") == "True"
    chosen = _installed(venv, "choose_memory(r.shipped_memory(), new=False, read_only=False)")
    assert "read_only=True" in chosen and "shipped=True" in chosen, chosen


def test_serve_and_memory_list_run_on_the_shipped_data_outside_a_checkout(
    venv: Path, tmp_path: Path
) -> None:
    memory = Path(_installed(venv, "r.shipped_memory()"))
    scenes = Path(_installed(venv, "r.example_scenes()"))
    before = _tree_digest(memory)
    work = tmp_path / "elsewhere"  # no memory_store/ here: the shipped one is the default
    work.mkdir()
    port = _free_port()
    proc = subprocess.Popen(
        [str(_script(venv)), "serve", "--port", str(port), "--no-preload"],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env=_clean_env(),
        cwd=work,
    )
    lines: queue.Queue[str | None] = queue.Queue()

    def pump() -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    log: list[str] = []
    try:
        deadline = time.monotonic() + 90
        while not any(line.startswith("GRIM Studio:") for line in log):
            try:
                line = lines.get(timeout=max(0.1, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail("serve printed no address in time:\n" + "".join(log))
            assert line is not None, "serve exited early:\n" + "".join(log)
            log.append(line)
        status = None
        while status is None:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{port}/", timeout=5) as resp:
                    status = resp.status
            except (urllib.error.URLError, ConnectionError):
                assert time.monotonic() < deadline, "the port never answered"
                with pytest.raises(subprocess.TimeoutExpired):  # still running: try again
                    proc.wait(timeout=0.2)
        assert status == 200
        text = "".join(log)
        assert f"memory: {memory} (the shipped memory, {N_SHIPPED_ENTRIES} entries, read-only)" in (
            text
        ), text
        assert "--memory DIR --new" in text
        assert f"example scenes: {scenes} (" in text and "mug_and_bowl" in text, text
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()

    listed = subprocess.run(
        [str(_script(venv)), "memory", "list", "--json", "--memory", str(memory)],
        capture_output=True,
        text=True,
        env=_clean_env(),
        cwd=work,
        timeout=120,
    )
    assert listed.returncode == 0, listed.stderr
    rows = json.loads(listed.stdout)
    assert len(rows) == N_SHIPPED_ENTRIES
    assert {r["id"] for r in rows} == {p.name for p in (ROOT / "memory_store/entries").iterdir()}
    assert _tree_digest(memory) == before, "the shipped memory was written"
    assert not list(work.iterdir()), "serve or memory list wrote into the working folder"
