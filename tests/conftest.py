"""Shared fixtures and the no-skip rule.

Real data lives in ../shared/data (see its README); tests that need it, the browser tests
(Chromium) and the tests of optional packages (``importorskip``) skip with a reason when what
they need is absent. Where everything must be there -- CI -- a skip hides a test that did not
run, so with ``GRIM_REQUIRE_ALL`` set (``1``/``true``/``yes``; ``.ci/run`` exports it) or ``CI``
set to anything truthy, EVERY skip, wherever it comes from (a fixture, ``pytest.skip``,
``importorskip``, a skipped module), is reported as a failure instead. ``GRIM_REQUIRE_DATA=1``
is the older name and means the same. Expected failures (``xfail``) are left alone.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("GRIM_SHARED_DATA", ROOT.parent / "shared" / "data"))

REQUIRE_ENV = ("GRIM_REQUIRE_ALL", "GRIM_REQUIRE_DATA", "CI")
"""Variables any of which, set truthy, turns every skip into a failure."""


def _truthy(value: str | None) -> bool:
    return value is not None and value.strip().lower() not in ("", "0", "false", "no", "off")


def require_all() -> bool:
    """Whether a skip must fail the run (module docstring)."""
    return any(_truthy(os.environ.get(name)) for name in REQUIRE_ENV)


def _fail_skip(report: pytest.TestReport | pytest.CollectReport) -> None:
    if not report.skipped or hasattr(report, "wasxfail"):
        return
    reason = report.longrepr[2] if isinstance(report.longrepr, tuple) else str(report.longrepr)
    report.outcome = "failed"
    report.longrepr = (
        f"SKIPPED where nothing may be skipped ({' / '.join(REQUIRE_ENV)} is set): {reason}"
    )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    outcome = yield
    if require_all():
        _fail_skip(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Iterator[None]:
    outcome = yield
    if require_all():
        _fail_skip(outcome.get_result())


def pytest_unconfigure(config: pytest.Config) -> None:
    """Print the skip count as the very last line, so that ``make test`` always ends with it."""
    reporter = config.pluginmanager.get_plugin("terminalreporter")
    if reporter is not None:
        reporter.write_line(f"skipped: {len(reporter.stats.get('skipped', []))}")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """``../shared/data``; skips (a failure under the no-skip rule) when it is missing."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real data folder {SHARED_DATA} is absent")
    return SHARED_DATA


@pytest.fixture(scope="session")
def mug_scan(shared_data: Path) -> Path:
    """The real TaskGrasp 018_mug scan folder."""
    return shared_data / "taskgrasp" / "scans" / "018_mug"


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)
