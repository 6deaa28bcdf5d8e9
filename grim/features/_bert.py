"""A BERT encoder in plain torch, read straight from ``model.safetensors`` and ``tokenizer.json``.

The MiniLM text model is a six-layer BERT. Loading it through transformers costs seconds of
imports and model-class machinery on every cold start (a CLI ``predict`` pays them each time);
the forward pass itself is a few matrix products. This module runs the same computation as
transformers' ``BertModel`` (post-LayerNorm blocks, exact GELU, absolute positions, token type 0)
from the same files, with the fast tokenizer of the ``tokenizers`` package. Equality with
transformers' output is a test (``tests/test_features_text.py``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from grim.errors import ModelUnavailableError

_SUPPORTED = {"model_type": "bert", "hidden_act": "gelu", "position_embedding_type": "absolute"}


def plain_bert_supported(folder: Path) -> bool:
    """Whether ``folder`` holds a BERT this module can run (else use transformers)."""
    cfg_path = folder / "config.json"
    if not (cfg_path.is_file() and (folder / "model.safetensors").is_file()):
        return False
    if not (folder / "tokenizer.json").is_file():
        return False
    try:
        cfg = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return all(cfg.get(k, v) == v for k, v in _SUPPORTED.items())


class PlainBert:
    """``BertModel``'s last hidden state, mean-pooled over the attention mask.

    Args:
        folder: a model folder with ``config.json``, ``model.safetensors``, ``tokenizer.json``.
        device: torch device string.
        max_length: tokens per text (longer texts are truncated).
    """

    def __init__(self, folder: Path, *, device: str = "cpu", max_length: int = 128) -> None:
        import torch
        from safetensors.torch import load_file
        from tokenizers import Tokenizer

        try:
            cfg = json.loads((folder / "config.json").read_text(encoding="utf-8"))
            weights = load_file(str(folder / "model.safetensors"), device="cpu")
            tok = Tokenizer.from_file(str(folder / "tokenizer.json"))
        except Exception as exc:  # any unreadable file is one clear error
            raise ModelUnavailableError(f"{folder}: cannot read the BERT model ({exc})") from exc
        tok.enable_truncation(max_length=int(max_length))
        tok.enable_padding(pad_id=int(cfg.get("pad_token_id", 0)))
        self._tok = tok
        self._heads = int(cfg["num_attention_heads"])
        self._layers = int(cfg["num_hidden_layers"])
        self._eps = float(cfg.get("layer_norm_eps", 1e-12))
        self.dim = int(cfg["hidden_size"])
        self.device = device
        self._w = {k: v.to(device=device, dtype=torch.float32) for k, v in weights.items()}

    def _layer_norm(self, x: Any, name: str) -> Any:
        import torch.nn.functional as F

        w = self._w
        return F.layer_norm(x, (self.dim,), w[f"{name}.weight"], w[f"{name}.bias"], self._eps)

    def _linear(self, x: Any, name: str) -> Any:
        import torch.nn.functional as F

        return F.linear(x, self._w[f"{name}.weight"], self._w[f"{name}.bias"])

    def _attention(self, x: Any, bias: Any, p: str) -> Any:
        n, length, _ = x.shape
        d = self.dim // self._heads

        def heads(name: str) -> Any:
            return self._linear(x, f"{p}.attention.self.{name}").view(n, length, self._heads, d)

        q, k, v = (heads(s).transpose(1, 2) for s in ("query", "key", "value"))
        scores = q @ k.transpose(-1, -2) / math.sqrt(d) + bias
        ctx = (scores.softmax(-1) @ v).transpose(1, 2).reshape(n, length, self.dim)
        out = self._linear(ctx, f"{p}.attention.output.dense")
        return self._layer_norm(out + x, f"{p}.attention.output.LayerNorm")

    def _block(self, x: Any, bias: Any, i: int) -> Any:
        import torch.nn.functional as F

        p = f"encoder.layer.{i}"
        x = self._attention(x, bias, p)
        hidden = F.gelu(self._linear(x, f"{p}.intermediate.dense"))
        out = self._linear(hidden, f"{p}.output.dense")
        return self._layer_norm(out + x, f"{p}.output.LayerNorm")

    def embed(self, texts: list[str]) -> np.ndarray:
        """``(len(texts), dim)`` mean-pooled last hidden states (not normalised)."""
        import torch

        enc = self._tok.encode_batch(texts)
        ids = torch.tensor([e.ids for e in enc], device=self.device)
        mask = torch.tensor([e.attention_mask for e in enc], device=self.device)
        w = self._w
        with torch.inference_mode():
            pos = torch.arange(ids.shape[1], device=self.device)
            x = (
                w["embeddings.word_embeddings.weight"][ids]
                + w["embeddings.position_embeddings.weight"][pos][None]
                + w["embeddings.token_type_embeddings.weight"][0]
            )
            x = self._layer_norm(x, "embeddings.LayerNorm")
            bias = (1.0 - mask[:, None, None, :].float()) * torch.finfo(torch.float32).min
            for i in range(self._layers):
                x = self._block(x, bias, i)
            m = mask.unsqueeze(-1).float()
            pooled = (x * m).sum(1) / m.sum(1).clamp(min=1e-9)
        return pooled.cpu().numpy()
