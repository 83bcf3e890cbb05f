"""Every Table II row and FSS-table entry of a tables config (`fsg-jax tables`, `fsg_jax.eval.cli`).

For each Table II row of the config (``config.rows.<key> = {kind, workdirs}``) and each split of
``config.splits``, the row's modules are loaded from its work dirs (`checkpoints.load_modules`) and
`evaluate.evaluate` runs (or resumes, or just reloads) ``config.eval.episodes`` episodes; per-episode
outcomes go to ``DIR/episodes/<row>__<split>.jsonl``. For each few-shot module of ``config.fss``
(``{module: {fold: workdir}}``) the fold's work dir is evaluated on ``config.fss_split`` (test_seen) with
the fold's held-out classes (``data.folds[fold]`` of that work dir's config.json) as targets, with
``config.eval.fss_shots`` support shots (None = the work dir's training shots).
A row or fold whose work dir does not exist is skipped with a note and printed as "—"; when no row or fold
is left, or none could be computed, the command fails (nothing is written). Every split that will be read
is checked (`OfflineDataset.check`) before any evaluation starts. ``config.eval.unscorable`` = 'fail' (the
default) counts an episode whose target has no GT rect in the view as a failure of A_Sem / A_Loc /
A_SemGR, 'exclude' leaves it out of their denominators (`fsg_jax.eval.metrics.AccuracyTable`); every row
reports how many there were.

A tables config holds every key of `TABLE_KEYS`, `EVAL_KEYS` (``config.eval``) and `ROW_KEYS` (each row) and
no other (`experiments/table2.py` writes them all); `check_table_config` names a missing or unknown one.

Outputs (DIR): ``results.json`` (the `fsg_jax.eval.tables` input + per-row summaries), the files of
`write_tables` (tables.md, table2.csv, fss_miou.csv, tables.json, table2.png) and, with
``config.pictures > 0``, Fig. 3-style PNGs of the first episodes of the FSG-Net row in ``DIR/pictures``.

Several processes (``--coordinator HOST:PORT --num-processes N --process-id I``, docs/scale-out.md): every
process loads the rows and runs its share of each evaluation's episode batches (`evaluate.evaluate`'s
``share``) on its own devices; DIR is shared; process 0 merges the episode records and writes the tables,
which equal a single-process run's.
"""

from __future__ import annotations

import json
import os
import time

from fsg_jax.data.dataset import OfflineDataset
from fsg_jax.eval import evaluate as ev
from fsg_jax.eval import runners
from fsg_jax.eval.checkpoints import load_modules, model_view
from fsg_jax.eval.evaluate import EvalSpec
from fsg_jax.eval.metrics import METRICS, UNSCORABLE_RULES
from fsg_jax.eval.pictures import draw_episodes
from fsg_jax.eval.tables import write_tables
from fsg_jax.models import FSS_KIND, KINDS
from fsg_jax.train import checkpoint as ckpt
from fsg_jax.train import distributed
from fsg_jax.train.config import load_config

TABLES_MARKERS = ("results.json", "episodes", "pictures")  # what run_tables writes into --out
# Every key of a tables config, each written in the config file: the top level, config.eval, one row
TABLE_KEYS = ("data_path", "splits", "eval", "rows", "fss", "fss_split", "pictures", "oracle")
EVAL_KEYS = ("episodes", "fss_episodes", "fss_shots", "seed", "batch_size", "image_size", "crop_size",
             "min_support_frames", "unscorable")
ROW_KEYS = ("kind", "workdirs")


def _exists(paths) -> list[str]:
    return [p for p in paths if not os.path.isdir(p)]


def _check_keys(section, keys: tuple[str, ...], where: str) -> None:
    have = set(section.keys()) if hasattr(section, "keys") else set()
    missing, unknown = [k for k in keys if k not in have], sorted(have - set(keys))
    if missing or unknown:
        found = [f"missing {', '.join(missing)}"] * bool(missing) + [f"unknown {', '.join(unknown)}"] * bool(unknown)
        raise ValueError(f"{where}: {'; '.join(found)} (its keys: {', '.join(keys)})")


def check_table_config(config) -> None:
    """The keys of a tables config (all present, none unknown), its row kinds and counts, each error naming
    its key (ValueError)."""
    _check_keys(config, TABLE_KEYS, "config")
    _check_keys(config.eval, EVAL_KEYS, "config.eval")
    for key, shape in (("rows", "{row: {kind, workdirs}}"), ("fss", "{module: {fold: workdir}}")):
        if not hasattr(config[key], "items"):
            raise ValueError(f"config.{key} must be a dict {shape} ({{}} for none), got {config[key]!r}")
    for row, rc in config.rows.items():
        _check_keys(rc, ROW_KEYS, f"config.rows.{row}")
        if rc.kind not in KINDS:
            raise ValueError(f"config.rows.{row}.kind must be one of {', '.join(KINDS)}, got {rc.kind!r}")
    counts = {"eval.episodes": (config.eval.episodes, 1), "eval.batch_size": (config.eval.batch_size, 1),
              "pictures": (config.pictures, 0)}
    if config.fss:
        counts["eval.fss_episodes"] = (config.eval.fss_episodes, 1)
    for key, (value, low) in counts.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ValueError(f"config.{key} must be an integer >= {low}, got {value!r}")
    if config.eval.unscorable not in UNSCORABLE_RULES:
        raise ValueError(f"config.eval.unscorable must be one of {', '.join(map(repr, UNSCORABLE_RULES))}, got "
                         f"{config.eval.unscorable!r}")


def _planned(config) -> tuple[list[str], list[str], list[str]]:
    """(rows whose work dirs exist, 'module fold' of folds whose work dir exists, every missing work dir)."""
    rows, folds, missing = [], [], []
    for row, rc in config.rows.items():
        gone = _exists(rc.workdirs)
        missing += gone
        if not gone:
            rows.append(row)
    for module, by_fold in config.fss.items():
        for fold, wd in by_fold.items():
            if _exists([wd]):
                missing.append(wd)
            else:
                folds.append(f"{module} {fold}")
    return rows, folds, missing


def check_splits(config, ds) -> None:
    """Fail before any evaluation when no row can run, or when a split that will be read is unreadable."""
    rows, folds, missing = _planned(config)
    missing = list(dict.fromkeys(missing))
    if not rows and not folds:
        raise ValueError(f"no row to compute: every work dir of config.rows and config.fss is missing "
                         f"({', '.join(missing[:3]) or 'none configured'}{', ...' if len(missing) > 3 else ''}); "
                         f"train them first or fix the work dirs")
    splits = (list(config.splits) if rows else []) + ([config.fss_split] if folds else [])
    check = getattr(ds, "check", None)  # an in-memory dataset has no files to check
    for split in dict.fromkeys(splits):
        if check is not None:
            check(split)
        elif split not in ds.splits:
            raise ValueError(f"split {split!r} is not in the dataset; it has {ds.splits}")


def _spec(config, split, meta, classes=None):
    view, e = model_view(meta), config.eval
    return EvalSpec(split=split, episodes=int(e.episodes), image_size=int(e.image_size or view["image_size"]),
                    crop_size=e.crop_size or view["crop_size"], shots=int(view["shots"]),
                    max_sp=int(view["max_sp"]), seed=int(e.seed), batch_size=int(e.batch_size),
                    asgnet_seeds=view["uses_seeds"], classes=classes, min_support_frames=e.min_support_frames,
                    unscorable=str(e.unscorable))


def run_tables(config, out: str, progress: bool = True, log=print, ds=None) -> dict:
    check_table_config(config)
    ds = OfflineDataset(config.data_path) if ds is None else ds
    check_splits(config, ds)
    primary = distributed.is_primary()
    if not primary:  # process 0 logs, shows progress and writes the tables
        log, progress = (lambda m: None), False
    split_over = {"share": (distributed.process_index(), distributed.process_count()), "sync": distributed.sync}
    ep_dir = os.path.join(out, "episodes")
    results = {"meta": {"dataset": config.data_path, "episodes_per_split": int(config.eval.episodes),
                        "fss_split": config.fss_split, "fss_episodes": int(config.eval.fss_episodes or 0),
                        "seed": int(config.eval.seed), "unscorable": str(config.eval.unscorable)},
               "table2": {}, "fss": {}}
    summaries = {}
    summaries_meta: dict = {}
    picture_sink: dict = {}
    for row, rc in config.rows.items():
        missing = _exists(rc.workdirs)
        if missing:
            log(f"[tables] {row}: skipped, work dir(s) {missing} missing (train them first)")
            continue
        t = time.perf_counter()
        models, variables, meta = load_modules(list(rc.workdirs))
        runner = runners.make_runner(rc.kind, models, variables)
        for split in config.splits:
            spec = _spec(config, split, meta)
            summaries_meta[split] = meta
            keep = range(int(config.pictures)) if rc.kind == "fsgnet" else ()
            sink = picture_sink.setdefault(split, {}) if keep else None
            s = ev.evaluate(ds, runner, spec, out_dir=ep_dir, row=row, progress=progress, keep_maps=keep,
                            maps_sink=sink, **split_over)
            results["table2"].setdefault(row, {})[split] = s["accuracy"]
            summaries.setdefault(row, {})[split] = {k: v for k, v in s.items() if k != "records"}
            results["meta"][f"random_object_A_Sem_{split}_pct"] = round(100 * s["random_object_A_Sem"], 1)
            acc = s["accuracy"]
            log(f"[tables] {row:14s} {split:12s} n={s['n']:4d}  "
                + "  ".join(f"{m} {100 * acc[m]['accuracy']:5.1f}" for m in METRICS)
                + f"  unscorable {s['unscorable']} ({config.eval.unscorable})  FSS mIoU {100 * s['fss']['miou']:5.1f}"
                f"  (random object A_Sem {100 * s['random_object_A_Sem']:.1f})")
        log(f"[tables] {row}: {time.perf_counter() - t:.0f} s")
        if rc.kind == "fsgnet" and keep and primary:
            for split, sink in picture_sink.items():
                draw_episodes(ds, sink, _spec(config, split, meta), os.path.join(out, "pictures"), split)
    if config.oracle and results["table2"]:  # GT maps through the same path: an upper bound
        any_meta = {"data": {}}
        for split in config.splits:
            spec = _spec(config, split, summaries_meta.get(split, any_meta))
            s = ev.evaluate(ds, runners.oracle_runner, spec, out_dir=ep_dir, row="oracle", progress=progress,
                            **split_over)
            for m in METRICS:
                results["meta"][f"oracle_{m}_{split}_pct"] = round(100 * s["accuracy"][m]["accuracy"], 1)
            log(f"[tables] oracle (GT maps) {split}: " + ", ".join(
                f"{m} {100 * s['accuracy'][m]['accuracy']:.1f}" for m in METRICS) + f", unscorable {s['unscorable']}")
    for module, folds in config.fss.items():
        entry = {"fold_miou": {}, "fold_fb_iou": {}, "n_episodes": {}, "fold_class_iou": {}, "fold_val_miou": {},
                 "fold_val_view": {}, "fold_val_episodes": {}}
        for fold, wd in folds.items():
            if _exists([wd]):
                log(f"[tables] fss {module} fold {fold}: skipped, {wd} missing")
                continue
            models, variables, meta = load_modules([wd], ["fss"])
            wcfg = ckpt.read_workdir_config(wd) or {}
            classes = tuple(int(c) for c in wcfg["data"]["folds"][int(fold)])
            indexed = set(ds.class_frames(config.fss_split))
            classes = tuple(c for c in classes if c in indexed)
            if not classes:
                log(f"[tables] fss {module} fold {fold}: no class of the fold in {config.fss_split}; skipped")
                continue
            runner = runners.make_runner(FSS_KIND, models, variables)
            spec = _spec(config, config.fss_split, meta, classes)
            shots = config.eval.fss_shots or spec.shots  # one protocol for every module (SCL trains 1-shot)
            spec = type(spec)(**{**spec.__dict__, "episodes": int(config.eval.fss_episodes), "shots": int(shots)})
            s = ev.evaluate(ds, runner, spec, out_dir=ep_dir, row=f"fss_{module}_fold{fold}", progress=progress,
                            **split_over)
            entry["fold_miou"][str(fold)] = s["fss"]["miou"]
            entry["fold_fb_iou"][str(fold)] = s["fss"]["fb_iou"]
            entry["n_episodes"][str(fold)] = s["n"]
            entry["shots"] = int(shots)
            entry["fold_class_iou"][str(fold)] = s["fss"]["class_iou"]
            # the best/ checkpoint's own validation (ASGNet's protocol in the paper configs), as its work dir ran it
            entry["fold_val_miou"][str(fold)] = (meta.get("val") or {}).get("miou")
            entry["fold_val_view"][str(fold)] = (wcfg.get("data") or {}).get("val_view", "crop")
            entry["fold_val_episodes"][str(fold)] = ((wcfg.get("data_summary") or {}).get("val") or {}).get("episodes")
            log(f"[tables] fss {module} fold {fold}: mIoU {100 * s['fss']['miou']:.1f} over classes {classes} "
                f"({s['n']} episodes)")
        if entry["fold_miou"]:
            results["fss"][module] = entry
    if not results["table2"] and not results["fss"]:
        raise ValueError("no row computed (every row and fold was skipped: see the notes above); nothing written")
    if not primary:
        return {"results": results, "summaries": summaries, "paths": {}}
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump({"results": results, "summaries": summaries}, f, indent=2, default=float)
    paths = write_tables(results, out)
    return {"results": results, "summaries": summaries, "paths": paths}


def load_table_config(spec: str, overrides=()):
    """`experiments/table2.py[:arg]` -> its get_config(arg) with `--config.key=value` overrides (no stage)."""
    config = load_config(spec, overrides, what="tables config", check_stage=False)
    check_table_config(config)
    return config
