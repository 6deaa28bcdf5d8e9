"""The Ray executor on a real local Ray cluster (two CPUs, started once for the module): input
order, a bounded window, worker errors; and ``memory add --from-folder``, ``memory
refeaturize`` and ``eval taskgrasp`` on Ray give byte-for-byte the stores and scores of the
local executor. Both sides run one torch thread per worker (Ray's actors by construction, the
local processes through ``OMP_NUM_THREADS=1``): at equal thread counts featurization is
bit-identical across processes; between thread counts the features differ in the last float32
bits (~5e-7), see grim.executor."""

from __future__ import annotations

import functools
import json
import operator
import os
import shutil
import subprocess
import sys
from contextlib import closing
from pathlib import Path

import pytest
from click.testing import CliRunner, Result
from fixtures.example_folder import build_example_folder, entry_differences
from fixtures.taskgrasp_tree import build_tree

from grim.errors import InputError
from grim.executor import RayExecutor
from grim.types import check_text
from grim_studio.cli import main

ROOT = Path(__file__).resolve().parents[1]
VIEWS = "2"

pytestmark = [pytest.mark.slow, pytest.mark.realdata]


@pytest.fixture(scope="module")
def ray_address(request: pytest.FixtureRequest) -> str:
    """A local Ray cluster of 2 CPUs for this module; its GCS address (for --ray-address)."""
    import ray

    ctx = ray.init(
        num_cpus=2,
        include_dashboard=False,
        object_store_memory=100 * 1024 * 1024,
        log_to_driver=False,
    )
    request.addfinalizer(ray.shutdown)
    return str(ctx.address_info["address"])


@pytest.fixture(autouse=True)
def one_thread_per_local_worker(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def cli(*args: str) -> Result:
    res = CliRunner().invoke(main, list(args))
    assert res.exit_code == 0, res.output
    return res


def test_results_keep_input_order_and_the_window_bounds_what_is_read(ray_address) -> None:
    pulled: list[int] = []

    def items():
        for i in range(40):
            pulled.append(i)
            yield i

    ex = RayExecutor(2, window=3)
    setup = functools.partial(int, "10")  # each actor's state: 10
    with closing(ex.imap(setup, operator.add, items())) as results:
        assert next(results) == 10
        assert len(pulled) <= 3
        assert list(results) == [10 + i for i in range(1, 40)]


def test_a_workers_error_comes_back_as_itself(ray_address) -> None:
    # check_text(state, item) -- a GRIM error raised inside the actor, one clear message.
    with pytest.raises(InputError, match="task"):
        list(RayExecutor(2).imap(functools.partial(str, ""), check_text, ["task"]))
    with pytest.raises(ZeroDivisionError):
        list(RayExecutor(1).imap(functools.partial(int, "1"), operator.truediv, [1, 0, 2]))


@pytest.fixture(scope="module")
def folder(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_example_folder(shared_data, tmp_path_factory.mktemp("examples") / "f", rows=4)


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def test_add_from_folder_on_a_joined_cluster_equals_the_local_run(ray_address, folder, tmp_path):
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    args = ["memory", "add", "--from-folder", str(folder), "--views", VIEWS, "--workers", "2"]
    cli(*args, "--memory", str(local))
    # Another process joins this module's cluster, as a driver on a real cluster would.
    joined = ["--memory", str(on_ray), "--json", "--executor", "ray", "--ray-address", ray_address]
    res = subprocess.run(
        [sys.executable, "-m", "grim_studio.cli", *args, *joined],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=600,
    )
    assert res.returncode == 0, res.stderr
    assert len(json.loads(res.stdout)["added"]) == 4
    assert entry_differences(local, on_ray) == []


def test_refeaturize_on_ray_equals_the_local_run(ray_address, folder, tmp_path):
    bare = tmp_path / "bare"
    cli("memory", "add", "--from-folder", str(folder), "--no-features", "--memory", str(bare))
    local, on_ray = tmp_path / "local", tmp_path / "ray"
    shutil.copytree(bare, local)
    shutil.copytree(bare, on_ray)
    args = ["memory", "refeaturize", "--views", VIEWS, "--workers", "2", "--json"]
    a = json.loads(cli(*args, "--memory", str(local)).stdout)
    b = json.loads(cli(*args, "--memory", str(on_ray), "--executor", "ray").stdout)
    assert a == b and len(a["changed"]) == 4
    assert entry_differences(local, on_ray) == []


def test_eval_taskgrasp_on_ray_gives_the_local_scores(
    ray_address, folder, shared_data, tmp_path
) -> None:
    """The real pipeline (method grim) on a small official-layout tree, with the folder's
    entries as the memory: every pair's 25 scores are the same numbers."""
    mem = tmp_path / "mem"
    cli("memory", "add", "--from-folder", str(folder), "--views", VIEWS, "--memory", str(mem))
    tree = build_tree(shared_data, tmp_path / "tg", max_points=800)
    base = ["eval", "taskgrasp", "--root", str(tree.root), "--split", "o", "--fold", "0"]
    base += ["--method", "grim", "--memory", str(mem), "--views", "1", "--image-size", "128"]
    base += ["--workers", "2", "--json"]
    a = json.loads(cli(*base, "--out", str(tmp_path / "a")).stdout)
    b = json.loads(cli(*base, "--out", str(tmp_path / "b"), "--executor", "ray").stdout)
    assert a["n_pairs"] == b["n_pairs"] > 0 and a["mean"] == b["mean"]
    cached = sorted((tmp_path / "a" / "cache" / "grim" / "o" / "0").glob("*.json"))
    assert cached
    for f in cached:
        x = json.loads(f.read_text())
        y = json.loads((tmp_path / "b" / f.relative_to(tmp_path / "a")).read_text())
        assert [p["scores"] for p in x["pairs"]] == [p["scores"] for p in y["pairs"]], f.name
