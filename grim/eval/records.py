"""What the runner and the scorers share: the method names, a scorer's answer for one pair and
the scorer protocol. A leaf of :mod:`grim.eval` (it imports neither the runner nor the scorers),
so both import it and neither imports the other."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, get_args

import numpy as np

from grim.eval.taskgrasp import HeldOut

Method = Literal["grim", "random", "no-semantic", "no-refine"]
"""The evaluated methods: GRIM, the uniform-random baseline and the paper's two ablations."""
METHODS: tuple[str, ...] = get_args(Method)
PIPELINE_METHODS: tuple[str, ...] = tuple(m for m in METHODS if m != "random")
"""The methods that run the GRIM pipeline (:class:`grim.eval.scorers.GrimScorer`)."""


@dataclass(frozen=True, eq=False)
class PairScore:
    """A scorer's answer for one pair.

    Attributes:
        scores: ``(K,)`` float64 finite scores of the scan's grasps, in grasp-id order.
        info: JSON-able extras kept in the cache and report (retrieved entry, timings ...).
    """

    scores: np.ndarray
    info: Mapping[str, Any] = field(default_factory=dict)


class PairScorer(Protocol):
    """Scores the annotated grasps of one scan for one task under a held-out setting."""

    needs_scan: bool
    """False when the scorer ignores the cloud and grasps (then scans are not loaded)."""

    def fingerprint(self) -> dict[str, Any]:
        """JSON-able identity of the scorer (method, configuration, memory); a cached result
        is reused only when it was made by a scorer with the same fingerprint."""
        ...

    def score_pair(self, scan: Any, task: str, held_out: HeldOut) -> PairScore | np.ndarray:
        """Scores ``(K,)`` for ``scan``'s grasps (grasp-id order), for ``task``."""
        ...
