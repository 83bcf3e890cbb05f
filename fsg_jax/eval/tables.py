"""The paper's tables from our results: Table II (grasping) and the few-shot module comparison.

Input is a plain dict (JSON-able), produced by the evaluation runs (or written by hand):

```
results = {
  "meta": {"dataset": "synthetic", ...},                       # optional, printed under the tables
  "table2": {                                                  # model key -> split -> metric -> cell
    "fsgnet": {"test_similar": {"A_Sem": {"correct": 51, "n": 100}, "A_Loc": {...}, "A_SemGR": {...},
                                "A_AgnGR": {...}, "episodes": 100, "unscorable": 3, "unscorable_rule": "fail"},
               "test_novel": {...}},
    "ggcnn_fss": {...}, "grconvnet_fss": {...}, "backbone_fss": {...},
  },
  "fss": {                                                     # module key -> per-fold mean IoU in [0, 1]
    "asgnet": {"fold_miou": {"0": 0.41, "1": 0.38, "2": 0.44, "3": 0.35}, "n_episodes": {"0": 1000, ...},
               "fold_fb_iou": {...},                           # optional; fss_module_result() builds an entry
               "fold_val_miou": {"0": 0.45, ...}, "fold_val_view": {"0": "letterbox", ...},  # optional: the
               "fold_val_episodes": {"0": 2000, ...}, "shots": 5},  # best/ checkpoint's own validation
    "pfenet": {...}, "scl_pfenet": {...},
  },
}
```

A Table II cell needs ``correct`` and ``n`` (``AccuracyTable.results()`` gives exactly this, plus the
derived fields, which are recomputed here). Rows or cells that are absent are printed as "—"; the paper's
numbers are always printed beside ours, in their own, labelled columns. A_Sem is the paper's literal
reading (IoU > 0 with a GT rect of the target, the 30 deg angle test kept); A_Loc, the location-only
reading (no angle test), has no paper column: the paper prints one A_Sem. ``unscorable`` counts a row's
episodes whose target has no GT rect in the view (`fsg_jax.eval.metrics`), ``unscorable_rule`` says
whether they failed ('fail') or left the semantic denominators ('exclude').

Outputs of :func:`write_tables`: ``tables.md`` (both tables), ``table2.csv``, ``fss_miou.csv``,
``tables.json`` (the input plus every derived number and the paper's), ``table2.png`` (bar chart).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path
from typing import Mapping

from fsg_jax.data.output_files import save_figure
from fsg_jax.eval.metrics import METRICS, SegmentationIoU, accuracy_cell

# Table II row order and labels, as in the paper.
TABLE2_MODELS = (
    ("ggcnn_fss", "GGCNN + FSS"),
    ("grconvnet_fss", "GR-ConvNet + FSS"),
    ("backbone_fss", "FSG-Net Backbone + FSS"),
    ("fsgnet", "FSG-Net"),
)
SPLITS = (("test_similar", "Similar"), ("test_novel", "Novel"))
METRIC_LABELS = {"A_Sem": "A_Sem", "A_Loc": "A_Loc", "A_SemGR": "A_SemGR", "A_AgnGR": "A_AgnGR"}
# The caption of Table II: which A_Sem is which, and what "unscorable" means.
TABLE2_READINGS = (
    "A_Sem = IoU > 0 with a GT rect of the target **with** the 30° angle test — the paper's literal reading "
    "(it relaxes only \"the first condition\", IoU > 0.25 → 0); A_Loc = IoU > 0 with a GT rect of the target "
    "**without** the angle test — the location-only reading of what the paper says A_Sem is for (\"to correctly "
    "locate the right target, without taking into account the grasp success\"); the paper prints one A_Sem, so "
    "A_Loc has no paper column. Unscorable = episodes whose target has no GT rect in the view: they ")
UNSCORABLE_TEXT = {"fail": "count as failures of A_Sem, A_Loc and A_SemGR (eval.unscorable = 'fail')",
                   "exclude": "are left out of the A_Sem, A_Loc and A_SemGR denominators (eval.unscorable = "
                              "'exclude'); A_AgnGR keeps them"}

# Barcellona et al., "FSG-Net: a Deep Learning model for Semantic Robot Grasping through Few-Shot
# Learning", ICRA 2023, Table II (GraspNet-1Billion, Kinect; accuracy in %).
PAPER_TABLE2_SOURCE = "Barcellona et al., ICRA 2023, Table II (GraspNet-1Billion, Kinect)"
PAPER_TABLE2 = {
    "test_similar": {
        "ggcnn_fss": {"A_Sem": 41.83, "A_SemGR": 30.24, "A_AgnGR": 89.19},
        "grconvnet_fss": {"A_Sem": 34.57, "A_SemGR": 23.62, "A_AgnGR": 69.76},
        "backbone_fss": {"A_Sem": 32.95, "A_SemGR": 19.45, "A_AgnGR": 69.91},
        "fsgnet": {"A_Sem": 51.54, "A_SemGR": 43.51, "A_AgnGR": 93.88},
    },
    "test_novel": {
        "ggcnn_fss": {"A_Sem": 43.32, "A_SemGR": 34.09, "A_AgnGR": 87.13},
        "grconvnet_fss": {"A_Sem": 40.05, "A_SemGR": 28.04, "A_AgnGR": 73.74},
        "backbone_fss": {"A_Sem": 30.42, "A_SemGR": 18.77, "A_AgnGR": 67.95},
        "fsgnet": {"A_Sem": 49.44, "A_SemGR": 40.95, "A_AgnGR": 94.42},
    },
}

PAPER_METRICS = ("A_Sem", "A_SemGR", "A_AgnGR")  # the paper's Table II columns (no A_Loc)

# The few-shot comparison (paper §V-A, "Few-Shot Module fine-tuning"): the paper prints no table, only that
# ASGNet "achieved the best results with an IoU of 0.459 on Graspnet" (a mean over the four folds of
# Table I, by the FSS protocol it cites). PFENet's and SCL-PFENet's numbers and all per-fold numbers are not
# reported.
FSS_MODULES = (("pfenet", "PFENet"), ("scl_pfenet", "SCL-PFENet"), ("asgnet", "ASGNet"))
FOLDS = (0, 1, 2, 3)
PAPER_FSS_SOURCE = "Barcellona et al., ICRA 2023, §V-A (text; no table)"
PAPER_FSS_MIOU = {"pfenet": None, "scl_pfenet": None, "asgnet": 45.9}  # mean IoU in %, None = not reported

_DASH = "—"


# --------------------------------------------------------------------------------------------------------
# Derived numbers
# --------------------------------------------------------------------------------------------------------


def table2_records(results: Mapping) -> list[dict]:
    """One record per (model, split, metric) in the paper's order, ours (if present) and the paper's."""
    ours = results.get("table2", {})
    records = []
    for split, _ in SPLITS:
        for model, label in TABLE2_MODELS:
            for metric in METRICS:
                cell = ours.get(model, {}).get(split, {}).get(metric)
                entry = ours.get(model, {}).get(split, {})
                rec = {"model": model, "label": label, "split": split, "metric": metric,
                       "paper_pct": PAPER_TABLE2[split][model].get(metric),  # None: A_Loc (not in the paper)
                       "episodes": entry.get("episodes"), "unscorable": entry.get("unscorable"),
                       "unscorable_rule": entry.get("unscorable_rule")}
                if cell is not None and int(cell["n"]) > 0:
                    c = accuracy_cell(int(cell["correct"]), int(cell["n"]))
                    rec.update(correct=c["correct"], n=c["n"], accuracy_pct=100 * c["accuracy"],
                               ci_low_pct=100 * c["ci_low"], ci_high_pct=100 * c["ci_high"])
                else:
                    rec.update(correct=None, n=None, accuracy_pct=None, ci_low_pct=None, ci_high_pct=None)
                records.append(rec)
    unknown = set(ours) - {m for m, _ in TABLE2_MODELS}
    if unknown:
        raise ValueError(f"results['table2'] has unknown model keys {sorted(unknown)}; "
                         f"expected some of {[m for m, _ in TABLE2_MODELS]}")
    return records


def fss_records(results: Mapping) -> list[dict]:
    """One record per few-shot module: per-fold mIoU (%), their mean, episodes per fold, the paper's mean."""
    ours = results.get("fss", {})
    unknown = set(ours) - {m for m, _ in FSS_MODULES}
    if unknown:
        raise ValueError(f"results['fss'] has unknown module keys {sorted(unknown)}; "
                         f"expected some of {[m for m, _ in FSS_MODULES]}")
    records = []
    for module, label in FSS_MODULES:
        entry = ours.get(module, {})
        fold = {f: _fold_value(entry.get("fold_miou", {}), f) for f in FOLDS}
        n_ep = {f: _fold_value(entry.get("n_episodes", {}), f) for f in FOLDS}
        fb = [_fold_value(entry.get("fold_fb_iou", {}), f) for f in FOLDS]
        val = [_fold_value(entry.get("fold_val_miou", {}), f) for f in FOLDS]
        present = [v for v in fold.values() if v is not None]
        records.append({
            "module": module, "label": label,
            **{f"fold{f}_pct": (None if fold[f] is None else 100 * fold[f]) for f in FOLDS},
            **{f"fold{f}_episodes": (None if n_ep[f] is None else int(n_ep[f])) for f in FOLDS},
            # The mean is printed only over all four folds, the protocol's number.
            "mean_pct": 100 * sum(present) / len(FOLDS) if len(present) == len(FOLDS) else None,
            "fb_iou_mean_pct": 100 * sum(fb) / len(FOLDS) if all(v is not None for v in fb) else None,
            "val_mean_pct": 100 * sum(val) / len(FOLDS) if all(v is not None for v in val) else None,
            "val_protocol": _val_protocol(entry),
            "paper_mean_pct": PAPER_FSS_MIOU[module],
        })
    return records


def fss_module_result(folds: Mapping[int, SegmentationIoU], fold_classes: Mapping[int, list] | None = None) -> dict:
    """One ``results['fss'][module]`` entry from each fold's accumulator (mean over the fold's classes)."""
    return {
        "fold_miou": {int(f): seg.mean_iou(None if fold_classes is None else fold_classes[f]) for f, seg in folds.items()},
        "fold_fb_iou": {int(f): seg.fb_iou() for f, seg in folds.items()},
        "n_episodes": {int(f): seg.n_episodes for f, seg in folds.items()},
        "fold_class_iou": {int(f): seg.class_iou() for f, seg in folds.items()},
    }


def _val_protocol(entry: Mapping) -> str | None:
    """'letterbox, 2000 episodes' (the folds' training validations, as recorded), None when not recorded."""
    views, eps = entry.get("fold_val_view") or {}, entry.get("fold_val_episodes") or {}
    if not views:
        return None
    kinds = sorted({f"{views[f]}, {eps.get(f) or '?'} episodes" for f in views})
    return "; ".join(kinds)


def _fold_value(d: Mapping, fold: int):
    """Folds may be keyed by int or by str (after a JSON round trip)."""
    v = d.get(fold, d.get(str(fold)))
    return None if v is None else float(v)


# --------------------------------------------------------------------------------------------------------
# Markdown
# --------------------------------------------------------------------------------------------------------


def _fmt(v, digits=1):
    return _DASH if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"


def _ours_cell(rec):
    if rec["accuracy_pct"] is None:
        return _DASH
    return f"{rec['accuracy_pct']:.1f} [{rec['ci_low_pct']:.1f}, {rec['ci_high_pct']:.1f}]"


def table2_markdown(results: Mapping) -> str:
    records = table2_records(results)
    rules = sorted({r["unscorable_rule"] for r in records if r["unscorable_rule"] is not None}) or ["fail"]
    lines = ["## Table II — few-shot semantic grasping accuracy (%)", "",
             "Ours: accuracy with its 95 % Wilson interval over n episodes. "
             f"Paper: {PAPER_TABLE2_SOURCE}, for reference only.", "",
             TABLE2_READINGS + "; ".join(UNSCORABLE_TEXT[r] for r in rules) + ".", ""]
    for split, split_label in SPLITS:
        lines += [f"### {split_label} ({split})", ""]
        head = ["Model", "n"]
        for metric in METRICS:
            head += [f"{METRIC_LABELS[metric]} ours"] + ([f"{METRIC_LABELS[metric]} paper"] if metric in PAPER_METRICS
                                                         else [])
        head.append("unscorable")
        lines += ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
        for model, label in TABLE2_MODELS:
            recs = {r["metric"]: r for r in records if r["split"] == split and r["model"] == model}
            ns = {recs[m]["n"] for m in METRICS if recs[m]["n"] is not None}
            n_text = _DASH if not ns else "/".join(str(n) for n in sorted(ns))
            row = [label, n_text]
            for metric in METRICS:
                paper = recs[metric]["paper_pct"]
                row += [_ours_cell(recs[metric])] + ([] if paper is None else [f"{paper:.2f}"])
            k, n = recs[METRICS[0]]["unscorable"], recs[METRICS[0]]["episodes"]
            row.append(_DASH if k is None else f"{k} / {n}")
            lines.append("| " + " | ".join(row) + " |")
        lines.append("")
    return "\n".join(lines)


def fss_markdown(results: Mapping) -> str:
    records = fss_records(results)
    meta = results.get("meta", {})
    head = (["Module"] + [f"fold {f}" for f in FOLDS]
            + ["mean ours", "mean paper", "FB-IoU ours", "episodes / fold", "val mean (training)", "val protocol"])
    shots = sorted({int(e["shots"]) for e in results.get("fss", {}).values() if e.get("shots") is not None})
    shots_text = "/".join(map(str, shots)) or "the work dirs' training"
    lines = ["## Few-shot modules — mean IoU (%) per fold (novel classes of each fold, PASCAL-5i protocol)", "",
             "Class IoU = foreground intersection / union summed over the class's episodes; a fold's mIoU is "
             "the mean over its classes; FB-IoU (extra) = mean of background and foreground IoU, averaged over "
             "the folds.", "",
             f"Protocol. Ours (fold columns): each fold's best/ checkpoint evaluated on "
             f"{meta.get('fss_split', 'test_seen')}, the episodes per fold given, "
             f"{shots_text} shots, the deterministic crop view (the "
             "crop_size square holding the target). Val mean (training): the mean over the four folds of the "
             "class mIoU the best/ checkpoint reached in its own training validation, in the view and episode "
             "count of 'val protocol' — in the paper configs ASGNet's (whole frames letterboxed to 721, "
             "2,000 episodes, every epoch, the best epoch kept; the validation split is the test split), the "
             "protocol of the paper's 0.459.", "",
             f"Paper: {PAPER_FSS_SOURCE}; it reports only ASGNet's IoU (0.459), "
             "so the other paper cells are n/r (not reported).", "",
             "| " + " | ".join(head) + " |", "|" + "|".join(["---"] + ["---:"] * (len(head) - 1)) + "|"]
    for r in records:
        eps = [r[f"fold{f}_episodes"] for f in FOLDS]
        eps_text = _DASH if all(e is None for e in eps) else "/".join(_DASH if e is None else str(e) for e in eps)
        paper = "n/r" if r["paper_mean_pct"] is None else f"{r['paper_mean_pct']:.1f}"
        row = ([r["label"]] + [_fmt(r[f"fold{f}_pct"]) for f in FOLDS]
               + [_fmt(r["mean_pct"]), paper, _fmt(r["fb_iou_mean_pct"]), eps_text, _fmt(r["val_mean_pct"]),
                  r["val_protocol"] or _DASH])
        lines.append("| " + " | ".join(row) + " |")
    lines.append("")
    return "\n".join(lines)


def tables_markdown(results: Mapping) -> str:
    meta = results.get("meta", {})
    parts = ["# FSG-Net reproduction — results", ""]
    if meta:
        parts += ["Run: " + ", ".join(f"{k} = {v}" for k, v in sorted(meta.items())), ""]
    return "\n".join(parts + [table2_markdown(results), fss_markdown(results)])


# --------------------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------------------

TABLE2_CSV_FIELDS = ("split", "model", "label", "metric", "correct", "n", "accuracy_pct", "ci_low_pct",
                     "ci_high_pct", "paper_pct", "episodes", "unscorable", "unscorable_rule")
FSS_CSV_FIELDS = (("module", "label") + tuple(f"fold{f}_pct" for f in FOLDS) + ("mean_pct", "paper_mean_pct")
                  + ("fb_iou_mean_pct",) + tuple(f"fold{f}_episodes" for f in FOLDS) + ("val_mean_pct", "val_protocol"))


def _write_csv(path: Path, fields, records):
    def text(v):  # empty for "not available"; derived floats rounded to 4 decimals (no 42.50000000000001)
        return "" if v is None else (round(v, 4) if isinstance(v, float) else v)

    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(fields), extrasaction="ignore")
        w.writeheader()
        for r in records:
            w.writerow({k: text(r[k]) for k in fields})


def tables_json(results: Mapping) -> dict:
    return {
        "results": results,
        "table2": table2_records(results),
        "fss": fss_records(results),
        "paper": {"table2_source": PAPER_TABLE2_SOURCE, "table2_pct": PAPER_TABLE2,
                  "fss_source": PAPER_FSS_SOURCE, "fss_mean_miou_pct": PAPER_FSS_MIOU},
    }


def _json_safe(obj):
    """nan / inf -> None, numpy scalars -> Python numbers, int dict keys -> str (what JSON would do)."""
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy arrays and scalars
        obj = obj.tolist()
    if isinstance(obj, Mapping):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def plot_table2(results: Mapping, path: Path) -> Path:
    """Grouped bar chart of Table II: per split, per metric, ours (with 95 % CI) beside the paper's."""
    from matplotlib.figure import Figure  # no pyplot: the caller's backend and figure list are left alone

    records = table2_records(results)
    colors = ["#4C72B0", "#DD8452", "#55A868", "#C44E52"]
    fig = Figure(figsize=(13, 5.2))
    axes = fig.subplots(1, len(SPLITS), sharey=True)
    n_models = len(TABLE2_MODELS)
    width = 0.8 / (2 * n_models)
    for ax, (split, split_label) in zip(axes, SPLITS):
        for i, (model, label) in enumerate(TABLE2_MODELS):
            recs = [next(r for r in records if r["split"] == split and r["model"] == model and r["metric"] == m)
                    for m in METRICS]
            xs = [j + (2 * i - n_models + 0.5) * width for j in range(len(METRICS))]
            ours = [r["accuracy_pct"] if r["accuracy_pct"] is not None else math.nan for r in recs]
            err = [[r["accuracy_pct"] - r["ci_low_pct"] if r["accuracy_pct"] is not None else math.nan for r in recs],
                   [r["ci_high_pct"] - r["accuracy_pct"] if r["accuracy_pct"] is not None else math.nan for r in recs]]
            ax.bar(xs, ours, width, yerr=err, capsize=2, color=colors[i], label=f"{label} (ours)")
            for x, v in zip(xs, ours):
                if math.isnan(v):  # not run (yet): say so rather than draw a zero
                    ax.text(x, 1, "n/a", rotation=90, ha="center", va="bottom", fontsize=6, color=colors[i])
            paper = [math.nan if r["paper_pct"] is None else r["paper_pct"] for r in recs]  # no paper A_Loc
            ax.bar([x + width for x in xs], paper, width, color=colors[i], alpha=0.35,
                   hatch="//", edgecolor=colors[i], label=f"{label} (paper)")
        ax.set_xticks(range(len(METRICS)))
        ax.set_xticklabels([METRIC_LABELS[m] for m in METRICS])
        ax.set_title(f"{split_label} ({split})")
        ax.set_ylim(0, 105)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_ylabel("accuracy (%)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle("Table II: ours (solid, 95 % Wilson CI) vs paper (hatched; Barcellona et al., ICRA 2023)")
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    save_figure(fig, str(path), dpi=110)
    return path


def write_tables(results: Mapping, out_dir, plot: bool = True) -> dict[str, Path]:
    """Write ``tables.md``, ``table2.csv``, ``fss_miou.csv``, ``tables.json`` and (``plot``) ``table2.png``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "markdown": out / "tables.md",
        "table2_csv": out / "table2.csv",
        "fss_csv": out / "fss_miou.csv",
        "json": out / "tables.json",
        "png": out / "table2.png",
    }
    paths["markdown"].write_text(tables_markdown(results))
    _write_csv(paths["table2_csv"], TABLE2_CSV_FIELDS, table2_records(results))
    _write_csv(paths["fss_csv"], FSS_CSV_FIELDS, fss_records(results))
    with open(paths["json"], "w") as f:
        json.dump(_json_safe(tables_json(results)), f, indent=2, allow_nan=False)
    if plot:
        plot_table2(results, paths["png"])
    else:
        del paths["png"]
    return paths


def main(argv: list[str] | None = None) -> int:
    """``python -m fsg_jax.eval.tables RESULTS.json OUT_DIR``: write the tables of a stored results dict.

    Accepts either a results dict or a ``tables.json`` written earlier (its ``results`` entry is used).
    """
    parser = argparse.ArgumentParser(prog="python -m fsg_jax.eval.tables", description=main.__doc__.splitlines()[0])
    parser.add_argument("results", type=Path, help="results JSON (see the fsg_jax.eval.tables docstring)")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--no-plot", action="store_true", help="skip the PNG bar chart")
    args = parser.parse_args(argv)
    if not args.results.is_file():
        raise SystemExit(f"{args.results} (results JSON) does not exist")
    data = json.loads(args.results.read_text())
    if "results" in data and "paper" in data:  # a tables.json
        data = data["results"]
    paths = write_tables(data, args.out_dir, plot=not args.no_plot)
    print(paths["markdown"].read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
