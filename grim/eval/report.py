"""Reports of TaskGrasp runs: JSON, a Markdown table (method x setting) with the paper's numbers
beside ours, and precision-recall plots (PNG).

One *run* is one method on one split over one or more folds (:func:`run_report`). Its JSON holds
every fold's four metrics, the mean (and spread) over folds, and the uniform-random baseline on
the same labels (5 seeds: each seed's metric averaged over folds, then mean and sample std over
seeds). :func:`write_run` writes ``report_<method>_<split>.json`` / ``.md`` / ``.png``;
:func:`write_summary` gathers every ``report_*.json`` of a folder into ``report.md`` and
``report.json`` (method x setting).

The headline metric is GRIM's "mAP over object-task pairs" (``per_pair_mAP``), the one the GRIM
paper reports; the pooled TaskGrasp/GraspGPT metrics are listed beside it. The paper's numbers
are reference values only -- they were measured on the authors' 210-entry memory, which is not
available here.

Plots use matplotlib's Agg canvas directly (no pyplot, no display); matplotlib is needed only
here (the ``eval`` extra).
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from grim.errors import InputError, LoadError
from grim.eval.metrics import METRIC_NAMES, precision_recall_curve
from grim.eval.runner import FoldResult, write_json_atomic

log = logging.getLogger(__name__)

SETTINGS: tuple[tuple[str, str], ...] = (
    ("i", "All data"),
    ("o", "Held-out objects"),
    ("t", "Held-out tasks"),
)
"""Split mode -> the column it fills in the paper's Table (``i`` = all data)."""

PAPER_RESULTS: Mapping[str, Mapping[str, float]] = {
    "GRIM (paper)": {"i": 0.67, "o": 0.65, "t": 0.64},
    "GraspMolmo (paper)": {"i": 0.62, "o": 0.57, "t": 0.55},
    "RTAGrasp (paper)": {"i": 0.58, "o": 0.52, "t": 0.51},
    "Random (paper)": {"i": 0.49, "o": 0.41, "t": 0.43},
    "GRIM w/o semantic alignment (paper)": {"i": 0.50},
    "GRIM w/o grasp refinement (paper)": {"i": 0.59},
}
"""The GRIM paper's mAP over object-task pairs (Tables "mAP on TaskGrasp" and "Ablation")."""

PAPER_ROW_FOR_METHOD: Mapping[str, str] = {
    "grim": "GRIM (paper)",
    "random": "Random (paper)",
    "no-semantic": "GRIM w/o semantic alignment (paper)",
    "no-refine": "GRIM w/o grasp refinement (paper)",
}

METRIC_LABELS: Mapping[str, str] = {
    "per_pair_mAP": "mAP over pairs",
    "instance_mAP": "instance mAP",
    "class_mAP": "class mAP",
    "task_mAP": "task mAP",
}


def _fmt(x: float | None, std: float | None = None) -> str:
    if x is None or not np.isfinite(x):
        return "–"
    return f"{x:.3f}" if std is None else f"{x:.3f} ± {std:.3f}"


def run_report(results: Sequence[FoldResult], dataset: str = "") -> dict[str, Any]:
    """The JSON-able report of one run (one method, one split, its folds)."""
    if not results:
        raise InputError("run_report: no fold results")
    methods = {r.method for r in results}
    splits = {r.split for r in results}
    if len(methods) != 1 or len(splits) != 1:
        raise InputError(
            f"run_report: one method and one split per run, got {sorted(methods)} x "
            f"{sorted(splits)}"
        )
    method, split = results[0].method, results[0].split
    table = np.array([[getattr(r.metrics, m) for m in METRIC_NAMES] for r in results])
    # Random baseline: each seed's metric averaged over folds, then mean/std over seeds.
    seeds = results[0].random.seeds
    per_seed = np.array(
        [[[getattr(run, m) for m in METRIC_NAMES] for run in r.random.runs] for r in results]
    ).mean(axis=0)  # (seeds, metrics)
    rnd_std = per_seed.std(axis=0, ddof=1) if len(seeds) > 1 else np.zeros(len(METRIC_NAMES))
    return {
        "kind": "grim-taskgrasp-run",
        "method": method,
        "split": split,
        "setting": dict(SETTINGS)[split],
        "dataset": dataset,
        "folds": [r.fold for r in results],
        "per_fold": [
            {
                "fold": r.fold,
                "metrics": r.metrics.as_dict(),
                "random": r.random.as_dict(),
                "seconds": r.seconds,
                "reused_objects": r.reused,
            }
            for r in results
        ],
        "mean": dict(zip(METRIC_NAMES, np.nanmean(table, axis=0).tolist(), strict=True)),
        "std_over_folds": dict(
            zip(
                METRIC_NAMES,
                (table.std(axis=0, ddof=1) if len(results) > 1 else np.zeros(4)).tolist(),
                strict=True,
            )
        ),
        "random": {
            "seeds": list(seeds),
            "mean": dict(zip(METRIC_NAMES, per_seed.mean(axis=0).tolist(), strict=True)),
            "std": dict(zip(METRIC_NAMES, rnd_std.tolist(), strict=True)),
        },
        "n_pairs": int(sum(r.metrics.n_pairs for r in results)),
        "seconds": float(sum(r.seconds for r in results)),
        "paper": {
            "row": PAPER_ROW_FOR_METHOD[method],
            "per_pair_mAP": PAPER_RESULTS[PAPER_ROW_FOR_METHOD[method]].get(split),
        },
    }


def run_markdown(report: Mapping[str, Any]) -> str:
    """A Markdown page for one run: per-fold metrics, the mean, random, the paper."""
    lines = [
        f"## {report['method']} — {report['setting']} (split `{report['split']}`, folds "
        f"{', '.join(map(str, report['folds']))})",
        "",
        "| fold | pairs | " + " | ".join(METRIC_LABELS[m] for m in METRIC_NAMES) + " |",
        "|---|---|" + "---|" * len(METRIC_NAMES),
    ]
    for f in report["per_fold"]:
        m = f["metrics"]
        lines.append(
            f"| {f['fold']} | {m['n_pairs']} | "
            + " | ".join(_fmt(m[k]) for k in METRIC_NAMES)
            + " |"
        )
    std = report["std_over_folds"] if len(report["folds"]) > 1 else {}
    lines.append(
        "| **mean** | "
        + str(report["n_pairs"])
        + " | "
        + " | ".join(_fmt(report["mean"][k], std.get(k)) for k in METRIC_NAMES)
        + " |"
    )
    rnd = report["random"]
    lines.append(
        f"| random ({len(rnd['seeds'])} seeds) | | "
        + " | ".join(_fmt(rnd["mean"][k], rnd["std"][k]) for k in METRIC_NAMES)
        + " |"
    )
    paper = report["paper"]
    lines += [
        "",
        f"Paper ({paper['row']}), mAP over pairs in this setting: "
        f"{_fmt(paper['per_pair_mAP'])} — measured on the authors' own 210-entry memory, "
        "which is not available here; a reference, not a target this run reproduces.",
        "",
    ]
    return "\n".join(lines)


def _collect(results: Sequence[FoldResult]) -> tuple[np.ndarray, np.ndarray]:
    labels = np.concatenate([p.labels for r in results for p in r.pairs])
    scores = np.concatenate([p.scores for r in results for p in r.pairs])
    return labels, scores


def plot_precision_recall(results: Sequence[FoldResult], path: Path | str) -> Path:
    """PNG of the precision-recall curve of a run: all candidates of all its pairs pooled
    (micro-average), with the chance level (the positive rate) and, per pair, the spread of
    per-pair curves as a faint band of the pairs' own curves."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if not results:
        raise InputError("plot_precision_recall: no fold results")
    path = Path(path)
    labels, scores = _collect(results)
    fig = Figure(figsize=(5.0, 4.2), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    for r in results:
        for p in r.pairs:
            if p.has_positive:
                pp, rr, _ = precision_recall_curve(p.labels, p.scores)
                ax.step(rr, pp, where="post", color="0.75", lw=0.5, alpha=0.5)
    method, split = results[0].method, results[0].split
    if labels.any():
        prec, rec, _ = precision_recall_curve(labels, scores)
        ax.step(rec, prec, where="post", color="C0", lw=2.0, label=f"{method}, pooled")
        ax.axhline(labels.mean(), color="C3", ls="--", lw=1.0, label="chance (positive rate)")
    ax.plot([], [], color="0.75", lw=0.8, label="single pairs")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("recall")
    ax.set_ylabel("precision")
    folds = ",".join(str(r.fold) for r in results)
    ax.set_title(f"TaskGrasp {dict(SETTINGS)[split].lower()} (split {split}, folds {folds})")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    return path


def write_run(results: Sequence[FoldResult], out: Path | str, dataset: str = "") -> dict[str, Path]:
    """Write ``report_<method>_<split>.{json,md}`` and ``pr_<method>_<split>.png`` under
    ``out``, then refresh the folder's summary (:func:`write_summary`). Returns the paths
    written (without ``"png"`` when matplotlib is not installed: a warning is logged)."""
    out = Path(out)
    report = run_report(results, dataset)
    stem = f"report_{report['method']}_{report['split']}"
    paths = {
        "json": out / f"{stem}.json",
        "md": out / f"{stem}.md",
        "png": out / f"pr_{report['method']}_{report['split']}.png",
    }
    write_json_atomic(paths["json"], report)
    paths["md"].write_text(run_markdown(report) + "\n", encoding="utf-8")
    try:
        plot_precision_recall(results, paths["png"])
    except ImportError:  # matplotlib is the `eval` extra; the numbers do not need it
        log.warning(
            "matplotlib is not installed: no precision-recall plot (pip install "
            "'grim-studio[eval]')"
        )
        del paths["png"]
    paths.update(write_summary(out))
    return paths


def load_run_reports(out: Path | str) -> list[dict[str, Any]]:
    """Every run report (``report_*_*.json``) in ``out``, sorted by method and split."""
    reports = []
    for f in sorted(Path(out).glob("report_*_*.json")):
        try:
            rep = json.loads(f.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise LoadError(f"{f}: not a readable report ({exc})") from exc
        if isinstance(rep, dict) and rep.get("kind") == "grim-taskgrasp-run":
            reports.append(rep)
    return reports


def summary_markdown(reports: Sequence[Mapping[str, Any]]) -> str:
    """The method x setting table (mAP over pairs; ours, random on our labels, the paper)."""
    cols = [name for _, name in SETTINGS]
    head = "| method | " + " | ".join(cols) + " |"
    rule = "|---|" + "---|" * len(cols)
    ours: dict[str, dict[str, str]] = {}
    rnd: dict[str, str] = {}
    for rep in reports:
        std = rep["std_over_folds"]["per_pair_mAP"] if len(rep["folds"]) > 1 else None
        ours.setdefault(rep["method"], {})[rep["split"]] = (
            _fmt(rep["mean"]["per_pair_mAP"], std) + f" ({len(rep['folds'])} fold"
            f"{'s' if len(rep['folds']) > 1 else ''})"
        )
        r = rep["random"]
        rnd.setdefault(rep["split"], _fmt(r["mean"]["per_pair_mAP"], r["std"]["per_pair_mAP"]))
    lines = [
        "# TaskGrasp evaluation — mAP over object-task pairs",
        "",
        "Ours (this run, mean over folds ± std over folds where several):",
        "",
        head,
        rule,
    ]
    for method, by_split in sorted(ours.items()):
        lines.append(
            f"| {method} | " + " | ".join(by_split.get(s, "–") for s, _ in SETTINGS) + " |"
        )
    lines.append(
        "| uniform random on the same labels (5 seeds) | "
        + " | ".join(rnd.get(s, "–") for s, _ in SETTINGS)
        + " |"
    )
    lines += ["", "The GRIM paper (reference; its 210-entry memory is not available here):", ""]
    lines += [head, rule]
    for row, vals in PAPER_RESULTS.items():
        lines.append(f"| {row} | " + " | ".join(_fmt(vals.get(s)) for s, _ in SETTINGS) + " |")
    lines += [
        "",
        "All four metrics per run (pooled metrics as in TaskGrasp / GraspGPT):",
        "",
        "| method | setting | folds | pairs | "
        + " | ".join(METRIC_LABELS[m] for m in METRIC_NAMES)
        + " |",
        "|---|---|---|---|" + "---|" * len(METRIC_NAMES),
    ]
    for rep in reports:
        lines.append(
            f"| {rep['method']} | {rep['setting']} | {','.join(map(str, rep['folds']))} | "
            f"{rep['n_pairs']} | " + " | ".join(_fmt(rep["mean"][m]) for m in METRIC_NAMES) + " |"
        )
    return "\n".join(lines) + "\n"


def write_summary(out: Path | str) -> dict[str, Path]:
    """Gather the run reports of ``out`` into ``report.md`` and ``report.json``."""
    out = Path(out)
    reports = load_run_reports(out)
    md, js = out / "report.md", out / "report.json"
    md.write_text(summary_markdown(reports), encoding="utf-8")
    write_json_atomic(
        js,
        {
            "kind": "grim-taskgrasp-summary",
            "runs": [
                {
                    "method": r["method"],
                    "split": r["split"],
                    "folds": r["folds"],
                    "mean": r["mean"],
                    "random": r["random"]["mean"],
                }
                for r in reports
            ],
            "paper": {k: dict(v) for k, v in PAPER_RESULTS.items()},
        },
    )
    return {"summary_md": md, "summary_json": js}
