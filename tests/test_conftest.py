"""tests/conftest.py: the no-skip rule. Each case runs pytest in a subprocess, with the REAL
conftest loaded as a plugin, on a tiny temporary test file."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

_FILES = {
    "test_skips.py": """
import pytest

def test_runs():
    pass

def test_skips():
    pytest.skip("no widget here")

@pytest.mark.xfail(reason="known", strict=True)
def test_expected_failure():
    raise ValueError
""",
    "test_missing_package.py": """
import pytest
pytest.importorskip("a_package_that_is_not_installed_anywhere")

def test_never_collected():
    pass
""",
}


def _run(tmp_path: Path, **env: str) -> subprocess.CompletedProcess[str]:
    for name, text in _FILES.items():
        (tmp_path / name).write_text(text)
    clean = {k: v for k, v in os.environ.items() if k not in ("CI", "GRIM_REQUIRE_ALL")}
    clean.pop("GRIM_REQUIRE_DATA", None)
    clean.pop("PYTEST_ADDOPTS", None)
    clean["PYTHONPATH"] = str(TESTS)
    clean.update(env)
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "conftest", "-p", "no:cacheprovider", "-q", "-rs"]
        + ["--continue-on-collection-errors"],
        cwd=tmp_path,
        env=clean,
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_without_the_variables_a_skip_is_a_skip_and_the_count_is_printed(tmp_path):
    r = _run(tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "1 passed, 2 skipped, 1 xfailed" in r.stdout
    assert r.stdout.rstrip().splitlines()[-1] == "skipped: 2"


@pytest.mark.parametrize(
    "env",
    [{"GRIM_REQUIRE_ALL": "1"}, {"GRIM_REQUIRE_ALL": "yes"}, {"CI": "1"}, {"CI": "true"}],
    ids=lambda e: "=".join(*e.items()),
)
def test_with_the_variable_set_every_skip_fails_the_run(tmp_path, env):
    r = _run(tmp_path, **env)
    assert r.returncode == 1, r.stdout + r.stderr
    out = r.stdout
    assert "1 failed, 1 passed, 1 xfailed, 1 error" in out, out
    assert "no widget here" in out and "a_package_that_is_not_installed_anywhere" in out
    assert "SKIPPED where nothing may be skipped" in out
    assert out.rstrip().splitlines()[-1] == "skipped: 0"


def test_a_falsy_ci_value_does_not_turn_skips_into_failures(tmp_path):
    r = _run(tmp_path, CI="false", GRIM_REQUIRE_ALL="0")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 skipped" in r.stdout
