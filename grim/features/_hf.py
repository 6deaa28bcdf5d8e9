"""Helpers shared by the model loaders: devices, local-vs-hub sources, error messages, and the
by-name lookup both registries (backbones, text encoders) use."""

from __future__ import annotations

import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from grim.errors import InputError, ModelUnavailableError

_HUB_ID = re.compile(r"[A-Za-z0-9][\w.-]*(/[A-Za-z0-9][\w.-]*)?")


def check_device(device: str, name: str = "device") -> str:
    """``device`` as torch spells it (``"cuda"`` stays ``"cuda"``), once it is known to exist
    here: a torch device string, CUDA only where torch sees a GPU (and an index below the
    count), another accelerator only where a tensor can be made on it. Raises InputError for
    a string that is not a device, ModelUnavailableError for one this machine lacks; ``name``
    (e.g. ``"--device"``) begins their messages."""
    import torch

    if not isinstance(device, str) or not device.strip():
        raise InputError(
            f"{name}: expected a torch device such as 'cpu' or 'cuda:0', got {device!r}"
        )
    try:
        dev = torch.device(device.strip())
    except (RuntimeError, TypeError) as exc:
        raise InputError(
            f"{name} {device!r}: not a torch device; use 'cpu', 'cuda' or 'cuda:N'"
        ) from exc
    if dev.type == "cpu":
        return str(dev)
    if dev.type == "meta":
        raise InputError(f"{name} {device!r}: holds no data, so no model can run on it; use 'cpu'")
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise ModelUnavailableError(f"{name} {device!r}: CUDA is not available here; use 'cpu'")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ModelUnavailableError(
                f"{name} {device!r}: this machine has {torch.cuda.device_count()} CUDA "
                "device(s), numbered from 0"
            )
        return str(dev)
    try:
        torch.empty(0, device=dev)
    except Exception as exc:
        raise ModelUnavailableError(f"{name} {device!r}: not available here; use 'cpu'") from exc
    return str(dev)


def quiet_hf() -> None:
    """Silence transformers' and huggingface_hub's own output before a model loads: their
    progress bars and "Loading weights" lines would land on the caller's stderr, where GRIM
    draws its own progress (on a terminal only) and scripts read errors."""
    import os

    os.environ.setdefault("HF_HUB_DISABLE_PROGRESS_BARS", "1")
    os.environ.setdefault("TRANSFORMERS_NO_ADVISORY_WARNINGS", "1")
    try:
        from huggingface_hub.utils import disable_progress_bars

        disable_progress_bars()
    except ImportError:  # pragma: no cover - a dependency of transformers
        pass
    from transformers.utils import logging as hf_logging

    hf_logging.set_verbosity_error()
    hf_logging.disable_progress_bar()


def hf_error(kind: str, source: str, exc: Exception) -> ModelUnavailableError:
    return ModelUnavailableError(
        f"{kind}: cannot load {source!r} ({type(exc).__name__}: {exc}). Pass a local folder "
        "that holds the model (config.json + weights), or a Hugging Face hub id if this machine "
        "may download it"
    )


def resolve_hf_source(weights: str | Path | None, default_hub_id: str) -> tuple[str, bool, str]:
    """Return (source for from_pretrained, local_files_only, short name for the id)."""
    if weights is None:
        # No explicit choice: only what is already on disk (the HF cache), never the network.
        return default_hub_id, True, default_hub_id
    text = str(weights).strip()
    path = Path(text).expanduser()
    if path.is_dir():
        return str(path), True, path.resolve().name
    if path.exists():
        raise ModelUnavailableError(f"{text}: expected a model folder, got a file")
    if not _HUB_ID.fullmatch(text):
        raise ModelUnavailableError(f"{text}: no such model folder (and not a hub id)")
    # A hub id, named by the user: downloading (if not cached) is their choice.
    return text, False, text


def choices_text(available: dict[str, str], hf_name: str) -> str:
    """What a registry offers on this machine, for an error message; ``hf_name`` (the model
    loaded from a folder or hub id) is listed with its syntax when it is not cached."""
    lines = [f"{name} ({desc})" for name, desc in available.items()]
    if hf_name not in available:
        lines.append(f"{hf_name} with weights=FOLDER_OR_HUB_ID (or '{hf_name}:FOLDER_OR_HUB_ID')")
    return "; ".join(lines)


def split_model_name(
    kind: str, name: Any, weights: str | Path | None, choices: Callable[[], str]
) -> tuple[str, str | Path | None]:
    """``(registry key, weights)`` of a model name that may carry its weights after a colon
    (``"dinov2:/models/dinov2-small"``); ``kind`` names the registry in messages."""
    if not isinstance(name, str) or not name.strip():
        raise ModelUnavailableError(f"{kind} {name!r}: expected a name; available: {choices()}")
    key, sep, inline = name.strip().partition(":")
    if sep:
        if weights is not None:
            raise InputError(f"{kind} {name!r}: weights given twice (in the name and weights=)")
        if not inline:
            raise ModelUnavailableError(f"{kind} {name!r}: empty weights after ':'")
        weights = inline
    return key, weights


def hf_cached(hub_id: str) -> bool:
    """Whether ``hub_id`` has a config in the local Hugging Face cache (no network)."""
    try:
        from huggingface_hub import try_to_load_from_cache

        hit: Any = try_to_load_from_cache(hub_id, "config.json")
    except Exception:
        return False
    return isinstance(hit, str)
