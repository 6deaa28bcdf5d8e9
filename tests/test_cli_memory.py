"""``grim-studio memory ...``: the command contract, output, exit codes and one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result
from fixtures.memory import make_entry, same_entry, tree_hash

from grim.gripper import graspnet_rows_join, internal_to_acronym
from grim.memory import MemoryStore
from grim_studio.cli import main
from grim_studio.commands.memory import memory


def run(*args: str, group=memory) -> Result:
    return CliRunner().invoke(group, list(args))


def assert_one_line_error(result: Result, *needles: str) -> None:
    assert result.exit_code == 1, result.output
    assert isinstance(result.exception, SystemExit)
    assert "Traceback" not in result.output
    err = result.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("Error: "), result.stderr
    for n in needles:
        assert n in err[0], err[0]


@pytest.fixture
def store(tmp_path) -> MemoryStore:
    s = MemoryStore(tmp_path / "mem")
    for i in range(4):
        s.add(make_entry(i))
    return s


@pytest.fixture
def cloud_file(tmp_path) -> Path:
    rng = np.random.default_rng(1)
    pts = rng.normal(scale=0.05, size=(200, 3))
    rgb = rng.integers(0, 256, size=(200, 3))
    path = tmp_path / "cloud.npy"
    np.save(path, np.hstack([pts, rgb]).astype(np.float64))
    return path


def _pose() -> np.ndarray:
    c, s = np.cos(0.3), np.sin(0.3)
    pose = np.eye(4)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [0.01, -0.02, 0.05]
    return pose


# ---- list / show -------------------------------------------------------------------------------


def test_list_prints_a_table_and_json(store):
    r = run("list", "--memory", str(store.root))
    assert r.exit_code == 0, r.output
    lines = r.stdout.splitlines()
    assert lines[0].split()[:4] == ["ID", "OBJECT", "TASK", "SOURCE"]
    assert lines[-1] == "4 entries" and any(ln.startswith("mug-00000000 ") for ln in lines)
    r = run("list", "--memory", str(store.root), "--json")
    rows = json.loads(r.stdout)
    assert [row["id"] for row in rows] == store.ids()
    assert rows[0]["feature_model"] == "test-backbone" and rows[0]["n_points"] == 64


def test_list_of_a_missing_store_is_one_clear_error_and_creates_nothing(tmp_path):
    r = run("list", "--memory", str(tmp_path / "nope"))
    assert_one_line_error(r, "not a memory store")
    assert not (tmp_path / "nope").exists()


def test_show_prints_the_entry_and_its_json_holds_the_pose(store):
    r = run("show", "mug-00000000", "--memory", str(store.root))
    assert r.exit_code == 0, r.output
    assert "object_name:" in r.stdout and "grasp pose" in r.stdout
    doc = json.loads(run("show", "mug-00000000", "--memory", str(store.root), "--json").stdout)
    e = store.get("mug-00000000")
    assert np.array_equal(np.array(doc["grasp"]["pose"]), e.grasp.pose)
    assert (doc["task"], doc["n_points"], doc["feature_dim"]) == ("pour", 64, 8)


def test_show_of_an_unknown_id_is_one_line_without_traceback(store):
    assert_one_line_error(run("show", "ghost", "--memory", str(store.root)), "no entry 'ghost'")
    assert_one_line_error(run("show", "../etc", "--memory", str(store.root)), "entry id")


# ---- add ---------------------------------------------------------------------------------------


def test_add_from_a_cloud_and_a_4x4_grasp_prints_the_new_id(tmp_path, cloud_file):
    grasp = tmp_path / "grasp.npy"
    np.save(grasp, _pose())
    mem = tmp_path / "new-mem"
    r = run(
        "add",
        "--cloud",
        str(cloud_file),
        "--grasp",
        str(grasp),
        "--task",
        "pour",
        "--object",
        "mug",
        "--source",
        "human_demo",
        "--no-features",
        "--memory",
        str(mem),
    )
    assert r.exit_code == 0, r.output
    new_id = r.stdout.strip()
    assert new_id.startswith("mug-")
    e = MemoryStore(mem, create=False).get(new_id)
    assert (e.object_name, e.task, e.source, e.revision) == ("mug", "pour", "human_demo", 1)
    np.testing.assert_allclose(e.grasp.pose, _pose(), atol=1e-12)
    np.testing.assert_allclose(e.cloud.points, np.load(cloud_file)[:, :3], atol=1e-6)
    assert e.cloud.colors is not None and "cloud.npy" in e.provenance


@pytest.mark.slow
def test_add_featurizes_with_the_default_models_by_default(tmp_path, cloud_file):
    grasp = tmp_path / "grasp.npy"
    np.save(grasp, _pose())
    mem = tmp_path / "mem"
    r = run(
        "add",
        *("--cloud", str(cloud_file), "--grasp", str(grasp)),
        *("--task", "pour", "--object", "mug", "--memory", str(mem)),
    )
    assert r.exit_code == 0, r.output
    store = MemoryStore(mem, create=False)
    e = store.get(r.stdout.strip().splitlines()[-1])
    assert e.feature_model == "efficientnet-lite0" and e.cloud.features is not None
    assert e.cloud.features.shape[0] == 200 and np.isfinite(e.cloud.features).all()
    assert e.text_model == "minilm" and e.task_embedding is not None
    idx = store.index()
    assert idx.feature_model == "efficientnet-lite0" and idx.text_model == "minilm"
    assert np.isclose(np.linalg.norm(idx.visual[0]), 1.0) and store.verify() == []


@pytest.mark.parametrize("fmt", ["graspnet", "acronym"])
def test_add_converts_outside_grasp_formats_to_the_internal_convention(tmp_path, cloud_file, fmt):
    pose = _pose()
    grasp = tmp_path / f"{fmt}.npy"
    if fmt == "graspnet":
        np.save(grasp, graspnet_rows_join(pose[None, :3, :3], pose[None, :3, 3], np.array([0.04])))
    else:
        np.save(grasp, internal_to_acronym(pose)[0])
    mem = tmp_path / "mem"
    r = run(
        "add",
        *("--cloud", str(cloud_file), "--grasp", str(grasp), "--grasp-format", fmt),
        *("--task", "hand over", "--object", "mug", "--no-features", "--memory", str(mem)),
    )
    assert r.exit_code == 0, r.output
    e = MemoryStore(mem).get(r.stdout.strip())
    np.testing.assert_allclose(e.grasp.pose, pose, atol=1e-9)


def test_add_with_a_bad_grasp_file_is_refused_and_writes_nothing(tmp_path, cloud_file, store):
    before = tree_hash(store.root)
    bad = tmp_path / "bad.npy"
    np.save(bad, np.full((4, 4), np.nan))
    args = ["--cloud", str(cloud_file), "--task", "pour", "--object", "mug", "--no-features"]
    r = run("add", *args, "--grasp", str(bad), "--memory", str(store.root))
    assert_one_line_error(r, "bad.npy")
    two = tmp_path / "two.npy"
    np.save(two, np.stack([_pose(), _pose()]))
    r = run("add", *args, "--grasp", str(two), "--memory", str(store.root))
    assert_one_line_error(r, "exactly one")
    assert tree_hash(store.root) == before
    r = run("add", *args, "--grasp", str(bad), "--memory", str(tmp_path / "fresh"))
    assert r.exit_code == 1 and not (tmp_path / "fresh").exists()


@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("--task", "pour \udcff", "task: not valid text"),  # undecodable argv bytes
        ("--task", "pour\x00", "task: control character"),
        ("--object", "m" * 201, "object_name: 201 characters"),
    ],
    ids=["non-utf8", "nul", "too-long"],
)
def test_add_with_bad_text_is_one_error_line_and_changes_nothing(
    tmp_path, cloud_file, store, field, value, message
):
    before = tree_hash(store.root)
    good = {"--task": "pour", "--object": "mug"}
    good[field] = value
    grasp = tmp_path / "g.npy"
    np.save(grasp, _pose())
    r = run(
        "add",
        *("--cloud", str(cloud_file), "--grasp", str(grasp), "--no-features"),
        *(x for kv in good.items() for x in kv),
        *("--memory", str(store.root)),
    )
    assert_one_line_error(r, message)
    assert tree_hash(store.root) == before


def test_a_cloud_of_two_points_is_refused(tmp_path, store):
    two = tmp_path / "two.npy"
    np.save(two, np.array([[0.0, 0, 0], [0.01, 0, 0]]))
    grasp = tmp_path / "g.npy"
    np.save(grasp, _pose())
    before = tree_hash(store.root)
    r = run(
        "add",
        *("--cloud", str(two), "--grasp", str(grasp), "--task", "pour", "--object", "mug"),
        *("--no-features", "--memory", str(store.root)),
    )
    assert_one_line_error(r, "2 points", "at least 3")
    assert tree_hash(store.root) == before


# ---- export / import ---------------------------------------------------------------------------


def test_export_then_import_round_trips_a_selection(tmp_path, store):
    out = tmp_path / "b.zip"
    r = run("export", "--out", str(out), "--ids", "mug-00000000,pan-00000002", "--ids",
            "knife-00000001", "--memory", str(store.root))  # fmt: skip
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("exported 3 entries")
    r = run("export", "--out", str(tmp_path / "m.zip"), "--object", "mug", "--memory",
            str(store.root))  # fmt: skip
    assert "exported 1 entries" in r.stdout
    target = tmp_path / "target"
    r = run("import", str(out), "--memory", str(target))
    assert r.exit_code == 0, r.output
    assert r.stdout.splitlines()[1:] == ["knife-00000001", "mug-00000000", "pan-00000002"]
    got = MemoryStore(target, create=False)
    for eid in got.ids():
        assert same_entry(got.get(eid), store.get(eid), provenance=False)
    before = tree_hash(target)
    r = run("import", str(out), "--memory", str(target))  # the same bundle again
    assert_one_line_error(r, "3 of its 3 entries are already in the memory")
    assert tree_hash(target) == before
    r = run("import", str(out), "--memory", str(target), "--on-duplicate", "skip")
    assert r.exit_code == 0 and "3 skipped" in r.stdout
    assert tree_hash(target) == before


def test_export_of_nothing_is_a_clear_error(tmp_path, store):
    r = run("export", "--out", str(tmp_path / "x.zip"), "--task", "juggle", "--memory",
            str(store.root))  # fmt: skip
    assert_one_line_error(r, "nothing to export")
    assert not (tmp_path / "x.zip").exists()


def test_import_of_a_bad_bundle_is_refused_and_creates_no_store(tmp_path, store):
    bad = tmp_path / "evil.zip"
    bad.write_bytes(b"not a zip at all")
    assert_one_line_error(run("import", str(bad), "--memory", str(tmp_path / "t")), "not a zip")
    assert not (tmp_path / "t").exists()
    before = tree_hash(store.root)
    assert_one_line_error(run("import", str(bad), "--memory", str(store.root)), "not a zip")
    assert tree_hash(store.root) == before


# ---- verify, revisions, delete, restore --------------------------------------------------------


def test_verify_exits_0_when_consistent_and_1_listing_each_problem(store):
    r = run("verify", "--memory", str(store.root))
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("ok: 4 entries (4 revisions), 0 in the trash, index consistent")
    npz = store.root / "entries" / "pan-00000002" / "rev-1.npz"
    npz.write_bytes(npz.read_bytes()[:-10])
    (store.root / "entries" / "knife-00000001" / "HEAD").unlink()
    r = run("verify", "--memory", str(store.root))
    assert r.exit_code == 1
    problems = [ln for ln in r.stdout.splitlines() if ln.startswith("problem: ")]
    assert len(problems) == 2
    assert any("pan-00000002" in p and "sha256" in p for p in problems)
    assert any("knife-00000001" in p and "HEAD is missing" in p for p in problems)
    assert "2 problem(s) found" in r.stderr and "Traceback" not in r.output


def test_revisions_delete_and_restore(store):
    store.correct("mug-00000000", task="drink from")
    r = run("revisions", "mug-00000000", "--memory", str(store.root), "--json")
    assert [s["task"] for s in json.loads(r.stdout)] == ["pour", "drink from"]
    assert run("delete", "mug-00000000", "--memory", str(store.root)).exit_code == 0
    assert store.deleted_ids() == ["mug-00000000"]
    assert_one_line_error(run("delete", "mug-00000000", "--memory", str(store.root)), "trash")
    assert run("restore", "mug-00000000", "--memory", str(store.root)).exit_code == 0
    assert store.get("mug-00000000").revision == 2


def test_the_main_cli_serves_the_memory_group(store):
    r = run("memory", "list", "--memory", str(store.root), "--json", group=main)
    assert r.exit_code == 0 and len(json.loads(r.stdout)) == 4
    r = run("memory", "show", "ghost", "--memory", str(store.root), group=main)
    assert_one_line_error(r, "no entry 'ghost'")
    r = run("memory", "--help", group=main)
    for cmd in ("list", "show", "add", "export", "import", "verify"):
        assert cmd in r.stdout


def _hand_keypoints() -> np.ndarray:
    """A plausible right hand (metres): wrist at the origin, fingers along +x, thumb along -y."""
    kp = np.zeros((21, 3))
    for j in range(1, 5):  # thumb
        kp[j] = [0.02 + 0.015 * j, -0.03 - 0.008 * j, 0.0]
    for f, y in zip(range(4), (-0.005, 0.005, 0.015, 0.025), strict=True):
        for k in range(4):
            kp[5 + 4 * f + k] = [0.08 + 0.02 * k, y + 0.02, 0.0]
    return kp


def test_add_from_hand_keypoints_stores_the_papers_gripper_pose(tmp_path, cloud_file):
    from grim.hand import hand_keypoints_to_grasp

    hand = tmp_path / "hand.npy"
    np.save(hand, _hand_keypoints())
    mem = tmp_path / "mem"
    r = run(
        "add", "--cloud", str(cloud_file), "--hand-keypoints", str(hand), "--task", "pour",
        "--object", "mug", "--no-features", "--memory", str(mem),
    )  # fmt: skip
    assert r.exit_code == 0, r.output
    e = MemoryStore(mem, create=False).get(r.stdout.strip())
    expected = hand_keypoints_to_grasp(_hand_keypoints())
    np.testing.assert_allclose(e.grasp.pose, expected.pose, atol=1e-12)
    assert e.grasp.width == pytest.approx(expected.width)
    assert "hand keypoints" in e.provenance


def test_add_needs_exactly_one_of_grasp_and_hand_keypoints(tmp_path, cloud_file):
    mem = tmp_path / "mem"
    r = run("add", "--cloud", str(cloud_file), "--task", "pour", "--object", "mug",
            "--no-features", "--memory", str(mem))  # fmt: skip
    assert_one_line_error(r, "exactly one of --grasp and --hand-keypoints")
    assert not mem.exists()


# ---- add-view ----------------------------------------------------------------------------------


def test_add_view_merges_a_real_second_view_and_show_reports_two_views(tmp_path, shared_data):
    from fixtures.scenes import write_scene_folder
    from fixtures.views import entry_from, featurized, real_views

    view0, cloud0 = featurized("mug/0")
    view1 = real_views().taskgrasp_mug(1)  # the command featurizes it
    store = MemoryStore(tmp_path / "mem")
    entry = store.add(entry_from(view0, cloud0))
    shown = json.loads(run("show", entry.id, "--memory", str(store.root), "--json").output)
    assert shown["views"]["count"] == 1 and shown["views"]["partial"] is True
    scene = write_scene_folder(
        view1.view, view1.mask, tmp_path / "view1", name="018_mug view 1", object_name="mug"
    )
    r = run("add-view", entry.id, "--scene", str(scene), "--memory", str(store.root), "--json")
    assert r.exit_code == 0, r.output
    added = json.loads(r.stdout)
    assert added["id"] == entry.id and added["revision"] == 2 and added["views"]["count"] == 2
    assert 0.5 < added["fitness"] <= 1 and added["new_points"] > 0
    doc = json.loads(run("show", entry.id, "--memory", str(store.root), "--json").output)
    assert doc["revision"] == 2 and doc["views"]["count"] == 2
    assert doc["n_points"] > len(cloud0) and doc["grasp"]["pose"] == entry.grasp.pose.tolist()
    text = run("show", entry.id, "--memory", str(store.root)).output
    assert "views:" in text and "2 views" in text


def test_add_view_of_another_object_is_one_line_error_and_changes_nothing(tmp_path):
    from grim.io import save_cloud

    store = MemoryStore(tmp_path / "mem")
    entry = store.add(make_entry(0, n_points=400))
    other = tmp_path / "other.npz"  # another object, with features of the entry's backbone
    save_cloud(other, make_entry(5, n_points=400).cloud)
    before = tree_hash(store.root)
    r = run("add-view", entry.id, "--scene", str(other), "--memory", str(store.root))
    assert_one_line_error(r, "does not register to the entry", "The entry was not changed")
    assert tree_hash(store.root) == before


def test_add_view_to_an_entry_without_features_or_a_missing_entry_is_refused(tmp_path, cloud_file):
    store = MemoryStore(tmp_path / "mem")
    bare = store.add(make_entry(0, feature_model=None))
    r = run("add-view", bare.id, "--scene", str(cloud_file), "--memory", str(store.root))
    assert_one_line_error(r, "the entry has no features", "memory refeaturize")
    r = run("add-view", "ghost", "--scene", str(cloud_file), "--memory", str(store.root))
    assert_one_line_error(r, "no entry 'ghost'")


def test_every_reporting_command_speaks_json(tmp_path, cloud_file, store):
    mem = ["--memory", str(store.root)]
    grasp = tmp_path / "g.npy"
    np.save(grasp, _pose())
    r = run("add", "--cloud", str(cloud_file), "--grasp", str(grasp), "--task", "pour",
            "--object", "cup", "--no-features", "--json", *mem)  # fmt: skip
    assert r.exit_code == 0, r.output
    added = json.loads(r.stdout)
    assert added["object_name"] == "cup" and added["revision"] == 1 and added["n_points"] == 200
    assert added["id"] in MemoryStore(store.root).ids()
    out = tmp_path / "b.zip"
    r = run("export", "--out", str(out), "--object", "cup", "--json", *mem)
    assert json.loads(r.stdout)["ids"] == [added["id"]] and json.loads(r.stdout)["entries"] == 1
    r = run("import", str(out), "--memory", str(tmp_path / "other"), "--json")
    assert json.loads(r.stdout)["imported"] == [added["id"]]
    r = run("delete", added["id"], "--json", *mem)
    assert json.loads(r.stdout) == {"deleted": added["id"]}
    r = run("restore", added["id"], "--json", *mem)
    assert json.loads(r.stdout) == {"restored": added["id"]}
    r = run("verify", "--json", *mem)
    assert r.exit_code == 0, r.output
    doc = json.loads(r.stdout)
    assert doc["ok"] is True and doc["problems"] == [] and doc["entries"] == len(store.ids())
    (store.root / "entries" / added["id"] / "HEAD").write_text("7\n")  # a broken entry
    r = run("verify", "--json", *mem)
    doc = json.loads(r.stdout)
    assert r.exit_code == 1 and doc["ok"] is False and doc["problems"]
