"""grim.executor's local executor on real processes: results in input order, one state per
worker, a bounded window, worker errors and deaths, and the choices (the Ray executor on a real
local cluster: tests/test_executor_ray.py)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from contextlib import closing

import pytest

from grim.errors import InputError, ModelUnavailableError
from grim.executor import EXECUTORS, LocalExecutor, RayExecutor, WorkerLostError, make_executor


def _setup() -> dict[str, int]:
    """A worker's state: the process that built it (so a test can tell whose state it used)."""
    return {"pid": os.getpid()}


def _task(state: dict[str, int], item: int) -> tuple[int, int, int]:
    return state["pid"], os.getpid(), item * item


def _fails_on_three(state: object, item: int) -> int:
    if item == 3:
        raise InputError(f"item {item}: refused")
    return item


def _dies_on_two(state: object, item: int) -> int:
    if item == 2:
        os.kill(os.getpid(), signal.SIGKILL)
    return item


@pytest.mark.parametrize("workers", [1, 2])
def test_results_come_back_in_input_order_from_the_state_of_the_worker_that_ran_them(
    workers: int,
) -> None:
    got = list(LocalExecutor(workers).imap(_setup, _task, range(12)))
    assert [sq for _, _, sq in got] == [i * i for i in range(12)]
    assert all(state_pid == pid for state_pid, pid, _ in got)  # each worker built its own
    pids = {pid for _, pid, _ in got}
    if workers == 1:
        assert pids == {os.getpid()}
    else:
        assert os.getpid() not in pids and 1 <= len(pids) <= workers


def test_no_more_than_the_window_is_taken_from_the_items_before_a_result_is_handed_back() -> None:
    pulled: list[int] = []

    def items():
        for i in range(50):
            pulled.append(i)
            yield i

    with closing(LocalExecutor(2, window=3).imap(_setup, _task, items())) as results:
        assert next(results)[2] == 0
        assert len(pulled) == 3  # a long batch is never read into memory all at once
        assert [sq for _, _, sq in results] == [i * i for i in range(1, 50)]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_workers_own_error_reaches_the_caller_as_itself(workers: int) -> None:
    with pytest.raises(InputError, match="item 3: refused"):
        list(LocalExecutor(workers).imap(_setup, _fails_on_three, range(6)))


def test_a_worker_killed_mid_batch_is_a_worker_lost_error() -> None:
    with pytest.raises(WorkerLostError, match="worker process died"):
        list(LocalExecutor(2).imap(_setup, _dies_on_two, range(6)))


def test_the_choices_are_checked_and_listed() -> None:
    assert EXECUTORS == ("local", "ray")
    with pytest.raises(InputError, match="use one of local, ray"):
        make_executor("dask")
    with pytest.raises(InputError, match="only for the ray executor"):
        make_executor("local", address="auto")
    for bad in (0, -1, 1.5, True):
        with pytest.raises(InputError, match="workers: must be a positive integer"):
            LocalExecutor(bad)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="window: must be an integer >= workers"):
        LocalExecutor(4, window=2)
    with pytest.raises(InputError, match="cpus_per_worker"):
        RayExecutor(1, cpus_per_worker=0)
    assert isinstance(make_executor("ray", workers=3), RayExecutor)  # no Ray started yet


def _python(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
    )


def test_importing_the_executors_and_running_locally_never_imports_ray() -> None:
    code = (
        "import sys\n"
        "import grim.batch, grim.executor\n"
        "from grim.executor import LocalExecutor\n"
        "assert list(LocalExecutor(1).imap(int, lambda s, i: s + i, range(3))) == [0, 1, 2]\n"
        "print('ray' in sys.modules)\n"
    )
    res = _python(code)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"


def test_without_ray_installed_the_ray_executor_says_how_to_get_it() -> None:
    code = (
        "import sys\n"
        "sys.modules['ray'] = None  # what an interpreter without Ray installed sees\n"
        "from grim.executor import RayExecutor\n"
        "try:\n"
        "    list(RayExecutor(1).imap(int, lambda s, i: i, range(2)))\n"
        "except Exception as exc:\n"
        "    print(type(exc).__name__, exc)\n"
    )
    res = _python(code)
    assert res.returncode == 0, res.stderr
    assert res.stdout.startswith(ModelUnavailableError.__name__), res.stdout
    assert "pip install 'grim-studio[ray]'" in res.stdout


def test_the_batch_commands_refuse_a_ray_address_without_the_ray_executor(tmp_path) -> None:
    from click.testing import CliRunner
    from fixtures.memory import make_entry, tree_hash

    from grim.memory import MemoryStore
    from grim_studio.cli import main

    MemoryStore(tmp_path / "mem").add(make_entry(1, n_points=50))
    before = tree_hash(tmp_path / "mem")
    args = ["memory", "refeaturize", "--memory", str(tmp_path / "mem"), "--ray-address", "auto"]
    res = CliRunner().invoke(main, args)
    assert res.exit_code == 1 and "Traceback" not in res.output
    assert res.stderr.strip() == "Error: --ray-address: only with --executor ray"
    assert tree_hash(tmp_path / "mem") == before
    res = CliRunner().invoke(main, [*args[:4], "--executor", "dask"])
    assert res.exit_code == 2 and "'local', 'ray'" in res.output
