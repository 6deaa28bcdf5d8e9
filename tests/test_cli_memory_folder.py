"""``grim-studio memory add --from-folder`` on a folder built from real files (tests/fixtures/
example_folder.py), its one-line errors, and resuming: a run SIGKILLed mid-batch -- of
``add --from-folder`` or of ``memory refeaturize`` -- rerun, equals an uninterrupted run."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result
from fixtures.example_folder import build_example_folder, entry_differences

from grim.batch import read_folder
from grim.io import load_cloud, load_grasps, load_scene_folder
from grim.memory import MemoryStore
from grim_studio.cli import main

ROOT = Path(__file__).resolve().parents[1]
VIEWS = "2"  # rendered views per cloud: enough to featurize, cheap on two cores

pytestmark = pytest.mark.realdata


def run(*args: str) -> Result:
    return CliRunner().invoke(main, ["memory", *args])


def assert_one_line_error(result: Result, *needles: str) -> str:
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output
    err = result.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("Error: "), result.stderr
    for n in needles:
        assert n in err[0], err[0]
    return err[0]


@pytest.fixture(scope="module")
def folder(shared_data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    return build_example_folder(shared_data, tmp_path_factory.mktemp("examples") / "f", rows=4)


@pytest.fixture(scope="module")
def added(folder: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    """One local run of the folder into a new store: ``(store folder, the --json report)``."""
    mem = tmp_path_factory.mktemp("mem") / "m"
    res = run("add", "--from-folder", str(folder), "--memory", str(mem), "--views", VIEWS, "--json")
    assert res.exit_code == 0, res.output
    return mem, json.loads(res.stdout)


def test_every_row_becomes_an_entry_with_its_cloud_grasp_task_and_features(folder, added):
    mem, report = added
    rows = read_folder(folder)
    assert report["added"] == [r.entry_id for r in rows] and report["rows"] == 4
    assert report["present"] == [] and report["in_trash"] == []
    store = MemoryStore(mem, create=False)
    for row in rows:
        e = store.get(row.entry_id)
        assert (e.object_name, e.task, e.source) == (row.object_name, row.task, "import")
        assert e.cloud.feature_model == "efficientnet-lite0" and e.text_model == "minilm"
        assert e.cloud.features.shape[0] == len(e.cloud) and e.task_embedding is not None
        grasps = load_grasps(row.grasp, row.grasp_format)  # type: ignore[arg-type]
        np.testing.assert_array_equal(e.grasp.pose, grasps.poses()[row.grasp_index or 0])
        if row.is_scene:  # the scene's target object, not the whole frame
            target = load_scene_folder(row.cloud).target
            assert target is not None
            np.testing.assert_array_equal(e.cloud.points, target.points)
        else:
            np.testing.assert_array_equal(e.cloud.points, load_cloud(row.cloud).points)
    assert [r.is_scene for r in rows] == [False, False, False, True]
    assert rows[2].grasp_index == 5  # a file of many grasps, one picked by the row
    assert rows[0].entry_id.startswith("mug-") and rows[2].entry_id.startswith("pan-")


def test_a_rerun_adds_nothing_and_the_same_rows_as_json_make_the_same_ids(
    folder, added, shared_data, tmp_path
):
    mem, first = added
    res = run("add", "--from-folder", str(folder), "--memory", str(mem), "--json")
    assert res.exit_code == 0, res.output
    again = json.loads(res.stdout)
    assert again["added"] == [] and again["present"] == first["added"]
    as_json = build_example_folder(shared_data, tmp_path / "j", rows=4, table="json")
    assert [r.entry_id for r in read_folder(as_json)] == first["added"]
    # A deleted entry stays deleted: its row is reported, not added back.
    mem2 = tmp_path / "m2"
    shutil.copytree(mem, mem2)
    assert run("delete", first["added"][1], "--memory", str(mem2)).exit_code == 0
    res = run("add", "--from-folder", str(folder), "--memory", str(mem2), "--json")
    assert json.loads(res.stdout)["in_trash"] == [first["added"][1]]


def test_a_changed_row_or_file_is_a_new_entry(folder, tmp_path):
    copy = tmp_path / "f"
    shutil.copytree(folder, copy)
    ids = [r.entry_id for r in read_folder(copy)]
    grasp = copy / "grasps" / "mug_pour.npy"
    pose = np.load(grasp)
    pose[0, 3] += 0.001
    np.save(grasp, pose)
    text = (copy / "tasks.csv").read_text().replace(",handover,", ",hand over,")
    (copy / "tasks.csv").write_text(text)
    new = [r.entry_id for r in read_folder(copy)]
    assert [a == b for a, b in zip(ids, new, strict=True)] == [True, False, False, True]


def _bad_folder(folder: Path, tmp: Path, table: str) -> Path:
    bad = tmp / "bad"
    shutil.copytree(folder, bad)
    (bad / "tasks.csv").write_text(table)
    return bad


HEADER = "cloud,grasp,grasp_index,grasp_format,task,object\n"
GOOD = "clouds/mug.ply,grasps/mug_drink.npy,,taskgrasp,drink,mug\n"


@pytest.mark.parametrize(
    ("table", "needles"),
    [
        ("cloud,grasp,task\n" + GOOD, ["the header must name the columns", "missing object"]),
        (HEADER + GOOD + GOOD, ["tasks.csv row 2: repeats row 1"]),
        (
            HEADER + GOOD + "../SECRET-x.ply,grasps/mug_drink.npy,,taskgrasp,drink,mug\n",
            ["tasks.csv row 2: cloud leaves the folder"],
        ),  # fmt: skip
        (
            HEADER + "clouds/SECRET-none.ply,grasps/mug_drink.npy,,internal,drink,mug\n",
            ["tasks.csv row 1: cloud names no file or folder"],
        ),  # fmt: skip
        (
            HEADER + GOOD + "clouds/pan.npy,grasps/pan_grasps.npy,,taskgrasp,pour,pan\n",
            ["tasks.csv row 2: grasp: the file holds", "say which with grasp_index"],
        ),  # fmt: skip
        (
            HEADER + "clouds/pan.npy,grasps/pan_grasps.npy,100000,taskgrasp,pour,pan\n",
            ["tasks.csv row 1: grasp_index 100000"],
        ),  # fmt: skip
        (
            HEADER + "clouds/mug.ply,grasps/mug_drink.npy,,SECRET,drink,mug\n",
            ["tasks.csv row 1: grasp_format must be one of internal, taskgrasp"],
        ),  # fmt: skip
        (
            HEADER + "clouds/mug.ply,grasps/mug_drink.npy,,taskgrasp, ,mug\n",
            ["tasks.csv row 1: task is missing or empty"],
        ),  # fmt: skip
        (
            HEADER + "grasps/mug_drink.npy,grasps/mug_drink.npy,,taskgrasp,drink,mug\n",
            ["tasks.csv row 1: ", "mug_drink.npy"],
        ),  # fmt: skip
    ],
)
def test_a_bad_folder_is_one_error_line_naming_the_row_and_nothing_is_written(
    folder, tmp_path, table, needles
):
    bad = _bad_folder(folder, tmp_path, table)
    mem = tmp_path / "mem"
    err = assert_one_line_error(
        run("add", "--from-folder", str(bad), "--memory", str(mem)), *needles
    )
    assert "SECRET" not in err  # a row's values are named by row and column, not quoted
    assert not mem.exists()


def test_the_folder_needs_exactly_one_table_and_excludes_the_single_entry_options(folder, tmp_path):
    both = tmp_path / "both"
    shutil.copytree(folder, both)
    (both / "tasks.json").write_text("[]")
    mem = tmp_path / "mem"
    assert_one_line_error(
        run("add", "--from-folder", str(both), "--memory", str(mem)),
        "expected exactly one of tasks.csv or tasks.json, found tasks.csv and tasks.json",
    )
    (both / "tasks.csv").unlink()
    (both / "tasks.json").write_text('{"SECRET": 1}')
    assert_one_line_error(
        run("add", "--from-folder", str(both), "--memory", str(mem)), "a JSON list of objects"
    )
    assert_one_line_error(
        run("add", "--from-folder", str(folder), "--task", "pour", "--memory", str(mem)),
        "--task: not with --from-folder",
    )
    assert_one_line_error(
        run(
            "add",
            "--cloud",
            str(folder / "clouds" / "mug.ply"),
            "--workers",
            "2",
            "--grasp",
            str(folder / "grasps" / "mug_drink.npy"),
            "--task",
            "t",
            "--object",
            "o",
            "--memory",
            str(mem),
        ),  # fmt: skip
        "--workers: only with --from-folder",
    )
    assert_one_line_error(
        run("add", "--from-folder", str(folder), "--ray-address", "auto", "--memory", str(mem)),
        "--ray-address: only with --executor ray",
    )
    res = run("add", "--task", "t", "--object", "o", "--memory", str(mem))
    assert res.exit_code == 2 and "Missing option '--cloud'" in res.output
    assert not mem.exists()


# ---- resuming after SIGKILL --------------------------------------------------------------------


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    return env


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "grim_studio.cli", *args]


def _kill_after_first_commit(args: list[str], marker: str) -> None:
    """Run ``args`` and SIGKILL it as soon as its stderr reports its first commit (``-v``
    logs one line per committed entry; reading the pipe waits for it)."""
    proc = subprocess.Popen(
        args, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, env=_env()
    )
    assert proc.stderr is not None
    seen = []
    for line in proc.stderr:
        seen.append(line)
        if marker in line:
            proc.send_signal(signal.SIGKILL)
            break
    proc.stderr.close()
    assert proc.wait(timeout=300) == -signal.SIGKILL, "".join(seen)


def _json_run(*args: str) -> dict:
    res = subprocess.run(_cli(*args), capture_output=True, text=True, env=_env(), timeout=600)
    assert res.returncode == 0, res.stderr
    return json.loads(res.stdout)


@pytest.mark.slow
def test_add_from_folder_killed_mid_run_and_rerun_equals_an_uninterrupted_run(folder, tmp_path):
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    args = ["add", "--from-folder", str(folder), "--views", VIEWS]
    _json_run("memory", *args, "--memory", str(whole), "--json")
    _kill_after_first_commit(_cli("-v", "memory", *args, "--memory", str(resumed)), "added ")
    done = MemoryStore(resumed, create=False).ids()
    assert done and not MemoryStore(resumed, create=False).problems()
    report = _json_run("memory", *args, "--memory", str(resumed), "--json")
    ids = MemoryStore(whole, create=False).ids()
    assert sorted(report["present"]) == done  # only the missing rows were featurized again
    assert sorted(report["present"] + report["added"]) == ids
    assert entry_differences(whole, resumed) == []


@pytest.mark.slow
def test_refeaturize_killed_mid_run_and_rerun_equals_an_uninterrupted_run(folder, tmp_path):
    bare = tmp_path / "bare"
    res = run("add", "--from-folder", str(folder), "--no-features", "--memory", str(bare))
    assert res.exit_code == 0, res.output
    whole, resumed = tmp_path / "whole", tmp_path / "resumed"
    shutil.copytree(bare, whole)
    shutil.copytree(bare, resumed)
    args = ["refeaturize", "--views", VIEWS]
    first = _json_run("memory", *args, "--memory", str(whole), "--json")
    assert len(first["changed"]) == 4
    _kill_after_first_commit(
        _cli("-v", "memory", *args, "--memory", str(resumed)), "re-featurized "
    )
    store = MemoryStore(resumed, create=False)
    done = [s.id for s in store.summaries() if s.feature_model == "efficientnet-lite0"]
    assert done
    report = _json_run("memory", *args, "--memory", str(resumed), "--json")
    assert report["skipped"] == done  # the entries the killed run committed are not redone
    assert sorted(report["skipped"] + report["changed"]) == store.ids()
    assert {s.revision for s in store.summaries()} == {2}  # one new revision each, as whole
    assert entry_differences(whole, resumed) == []
