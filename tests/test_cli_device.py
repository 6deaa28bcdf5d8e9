"""``--device`` on ``predict``, ``featurize``, ``serve`` and ``GrimConfig.device``: the device
reaches every model a command loads; one this machine lacks is one ``Error:`` line, exit 1,
and nothing is written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner
from fixtures.memory import make_entry

from grim.errors import InputError, ModelUnavailableError
from grim.memory import MemoryStore
from grim.pipeline import Grim, GrimConfig
from grim_studio.app import Models, create_app
from grim_studio.cli import main

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "scenes" / "mug_and_bowl"
SHIPPED_MEMORY = ROOT / "memory_store"

ABSENT = ["cuda:99"] + ([] if torch.cuda.is_available() else ["cuda", "cuda:0"])
"""Devices this machine lacks: CUDA where there is none, an index beyond any real count."""


def _error_lines(output: str) -> list[str]:
    return [ln for ln in output.splitlines() if ln.strip()]


# ---- GrimConfig ----------------------------------------------------------------------------


def test_grim_config_runs_on_the_cpu_by_default():
    assert GrimConfig().device == "cpu"


@pytest.mark.parametrize("bad", ["", "  ", "cuda:x", "CPU!", 0, None])
def test_grim_config_refuses_what_is_not_a_device_string(bad):
    with pytest.raises(InputError, match="GrimConfig.device"):
        GrimConfig(device=bad)


def test_the_configured_device_reaches_both_models_the_pipeline_builds(tmp_path):
    """``cpu:0`` (a real device here, spelled unlike the default) ends up on the backbone and
    the text encoder Grim builds from names; their weights live on the CPU."""
    grim = Grim(MemoryStore(tmp_path / "mem"), config=GrimConfig(device="cpu:0"))
    backbone, encoder = grim.backbone, grim.text_encoder
    assert backbone.device == "cpu:0" and encoder.device == "cpu:0"
    assert {p.device.type for p in backbone._net.parameters()} == {"cpu"}  # type: ignore[attr-defined]
    weights = encoder._plain._w  # type: ignore[attr-defined]
    assert {w.device.type for w in weights.values()} == {"cpu"}


@pytest.mark.parametrize("device", ABSENT)
def test_an_absent_device_is_refused_when_a_model_is_built(tmp_path, device):
    grim = Grim(MemoryStore(tmp_path / "mem"), config=GrimConfig(device=device))
    with pytest.raises(ModelUnavailableError, match=f"device '{device}'"):
        grim.backbone  # noqa: B018 - building it is the point
    with pytest.raises(ModelUnavailableError, match=f"device '{device}'"):
        grim.text_encoder  # noqa: B018


def test_the_studio_models_load_on_its_device():
    models = Models(None, None, device="cpu:0")
    assert models.backbone().device == "cpu:0" and models.text_encoder().device == "cpu:0"
    with pytest.raises(ModelUnavailableError, match="cuda:99"):
        Models(None, None, device="cuda:99").backbone()


def test_create_app_hands_its_device_to_the_models(tmp_path):
    app = create_app(tmp_path / "mem", port=0, device="cpu:0")
    try:
        assert app.config.device == "cpu:0" and app.models.device == "cpu:0"
        assert app.models.backbone().device == "cpu:0"
    finally:
        app.stop()


def test_create_app_refuses_an_absent_device_before_touching_the_memory(tmp_path):
    with pytest.raises(ModelUnavailableError, match="cuda:99"):
        create_app(tmp_path / "mem", port=0, device="cuda:99")
    assert not (tmp_path / "mem").exists()


# ---- the commands ----------------------------------------------------------------------------


def _predict(out: Path, device: str) -> tuple[int, str, str]:
    res = CliRunner().invoke(
        main,
        ["predict", "--scene", str(EXAMPLE), "--task", "pour water", "--memory",
         str(SHIPPED_MEMORY), "--n-candidates", "40", "--device", device, "--out", str(out)],
    )  # fmt: skip
    return res.exit_code, res.stdout, res.stderr


def test_predict_on_the_cpu_runs_end_to_end(tmp_path):
    out = tmp_path / "r.json"
    code, stdout, stderr = _predict(out, "cpu")
    assert code == 0, stderr
    assert out.is_file() and "mug-pour" in stdout


@pytest.mark.parametrize("device", ABSENT)
def test_predict_on_an_absent_device_is_one_error_line_and_writes_nothing(tmp_path, device):
    out = tmp_path / "r.json"
    code, stdout, stderr = _predict(out, device)
    assert code == 1 and stdout == ""
    lines = _error_lines(stderr)
    assert len(lines) == 1 and lines[0].startswith(f"Error: --device '{device}': "), stderr
    assert not out.exists()


@pytest.mark.parametrize("device", ["nonsense", "meta", ""])
def test_predict_on_a_nonsense_device_is_one_error_line(tmp_path, device):
    out = tmp_path / "r.json"
    code, _, stderr = _predict(out, device)
    assert code == 1 and len(_error_lines(stderr)) == 1, stderr
    assert stderr.startswith("Error: --device") and "Traceback" not in stderr
    assert not out.exists()


def test_featurize_on_an_absent_device_writes_nothing(tmp_path):
    cloud = tmp_path / "c.npy"
    np.save(cloud, np.random.default_rng(0).normal(size=(300, 3)) * 0.05)
    out = tmp_path / "f.npz"
    res = CliRunner().invoke(
        main, ["featurize", "--cloud", str(cloud), "--device", "cuda:99", "--out", str(out)]
    )
    assert res.exit_code == 1 and len(_error_lines(res.stderr)) == 1, res.output
    assert res.stderr.startswith("Error: ") and "cuda:99" in res.stderr
    assert not out.exists()


def test_refeaturize_on_an_absent_device_changes_no_entry(tmp_path):
    store = MemoryStore(tmp_path / "mem")
    store.add(make_entry(1, n_points=200))
    res = CliRunner().invoke(
        main, ["memory", "refeaturize", "--memory", str(tmp_path / "mem"), "--device", "cuda:99"]
    )
    assert res.exit_code == 1 and len(_error_lines(res.stderr)) == 1, res.output
    assert [e.revision for e in store.entries()] == [1]


def test_serve_on_an_absent_device_is_one_error_line_before_anything_starts(tmp_path):
    res = CliRunner().invoke(
        main, ["serve", "--memory", str(tmp_path / "mem"), "--port", "0", "--device", "cuda:99"]
    )
    lines = _error_lines(res.stderr)
    assert res.exit_code == 1 and len(lines) == 1, res.output
    assert lines[0].startswith("Error: --device 'cuda:99': ")
    assert res.stdout == "" and not (tmp_path / "mem").exists()


def test_serve_help_offers_the_device():
    res = CliRunner().invoke(main, ["serve", "--help"])
    assert res.exit_code == 0 and "--device" in res.output
