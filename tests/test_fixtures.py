"""tests/fixtures: the helpers other tests rely on do what they promise."""

from __future__ import annotations

import threading

import pytest
from fixtures import load_script, run_threads


def test_run_threads_returns_every_result_in_order_and_runs_them_at_once():
    barrier = threading.Barrier(3, timeout=60)  # only passes if all three run concurrently
    assert run_threads([lambda i=i: (barrier.wait(), i)[1] for i in range(3)]) == [0, 1, 2]


def test_an_exception_of_any_type_in_a_thread_is_raised_in_the_caller():
    def crash() -> None:
        raise KeyError("boom in a thread")

    with pytest.raises(KeyError, match="boom in a thread"):
        run_threads([lambda: 1, crash])


def test_a_failed_assertion_in_a_thread_fails_the_caller():
    def check() -> None:
        assert 1 == 2, "wrong in a thread"

    with pytest.raises(AssertionError, match="wrong in a thread"):
        run_threads([check])


def test_load_script_imports_a_tool_by_path():
    mod = load_script("tools/mutate.py")
    assert mod.MUTATIONS and all(m.tests for m in mod.MUTATIONS)
