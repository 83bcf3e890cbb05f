"""`make demo`: the synthetic end-to-end demo — data, every training stage and baseline, Table II.

    python -m fsg_jax.demo --out demo_out [--skip-train] [--episodes 384] [--fss-folds 3] [--fss-modules asgnet,pfenet,scl]

Phases (each resumable: rerunning the command skips finished phases and resumes an interrupted stage
from its checkpoint or an interrupted evaluation from its episode files):

1. data: a small synthetic GraspNet-format dataset (pybullet clutter, 46 scenes x 6 views at 320 x 180,
   4 objects per scene, 32 classes: train 0-23, test_seen 100-105, test_similar 130-137, test_novel
   160-167; the similar / novel splits hold 4 classes each) and its conversion to the offline dataset;
2. train, with the `:quick` configs: backbone, angle, width, the few-shot module (fold 3, plus the folds of
   ``--fss-folds``), quality, and the GG-CNN / GR-ConvNet baselines; the few-shot folds deal every train
   class into four (`demo_folds`); with ``--fss-modules``, PFENet / SCL-PFENet at fold 3 too, for the
   few-shot table. The Quality module trains on every train class (``data.quality_classes='all'``), and
   the few-shot and Quality modules on disjoint train scenes (`FSS_SCENES` / `QUALITY_SCENES`);
3. evaluate test_similar and test_novel (``--episodes`` per split) for the four Table II rows, write the
   tables (Markdown / CSV / JSON / bar chart) and Fig. 3-style pictures, export the full FSG-Net to
   ``OUT/runs/fsgnet`` (for `fsg-jax predict`) and print Table II with the demo's checks (FSG-Net's
   A_SemGR above every baseline; A_Sem above the random-object reference);
4. simulate (`simulate`, skipped with ``--skip-sim``): the paper's robot protocol (§VI-C) in pybullet
   (`fsg_jax.sim`) for FSG-Net and the best baseline (`best_baseline`: the highest test_novel A_SemGR of
   this run's Table II), on the demo data's look (`sim.trials.synthetic_settings`); all 4 novel classes in
   each of 25 trials, 100 attempts per model like the paper's 10 x 10. Per model ``OUT/sim/<model>/``, and
   ``OUT/sim/sim_table.{md,csv,json}``, printed after Table II.

A failed check ends the demo with exit status 1 and names the check (``--no-strict``: report only). Why
the demo's data and recipe differ from the paper's, as measured: docs/fidelity.md.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

from fsg_jax import malloc_tuning
from fsg_jax.data import synthetic
from fsg_jax.data.convert import ConvertParams, convert
from fsg_jax.data.dataset import OfflineDataset, dataset_dir
from fsg_jax.data.synth_library import class_groups
from fsg_jax.eval.checkpoints import export_modules
from fsg_jax.eval.run_tables import load_table_config, run_tables
from fsg_jax.eval.tables import table2_markdown
from fsg_jax.models import BASELINE_MODULES, FSGNET_MODULES
from fsg_jax.sim import report, trials as sim_trials
from fsg_jax.train.config import experiment_path, load_config
from fsg_jax.train.trainer import train

TRAIN_SCENES = list(range(24))  # the synthetic generator cycles 6 groups of 4 train classes over scene ids
FSS_SCENES, QUALITY_SCENES = TRAIN_SCENES[:12], TRAIN_SCENES[12:]  # disjoint, every train class twice in each
# test_seen 100-105 show every train class once (6 frames each): every fold validates on 6 classes
TEST_SEEN_SCENES = [100, 101, 102, 103, 104, 105]
# 8 scenes per test split (48 frames, ~190 query-target pairs; 384 episodes draw each about twice), so that
# the checks do not come down to a few episodes (docs/fidelity.md)
TEST_SIMILAR_SCENES, TEST_NOVEL_SCENES = list(range(130, 138)), list(range(160, 168))
DEMO_SCENES = TRAIN_SCENES + TEST_SEEN_SCENES + TEST_SIMILAR_SCENES + TEST_NOVEL_SCENES
DEMO_EPISODES = 384  # per split and row: 95 % Wilson intervals of about +-5 points
FSS_VAL_STEPS = None  # one pass of the demo's validation fold: 24 episodes
DEMO_SYNTH = dict(frames=6, objects=4, classes=32, points=16, resolution=(320, 180))
# Demo conversion setting (the paper default stays 0.1 rad): with 16 grasp points per synthetic model a wider
# approach cone keeps grasps on every object (docs/fidelity.md)
DEMO_MAX_APPROACH_ANGLE = 0.5
STAGES = ("backbone", "angle", "width", "fss_fold3", "quality")
DEMO_SIM_TRIALS = 25  # x the library's 4 novel classes = 100 attempts per model, as the paper's 10 x 10
# few-shot module -> its work dirs' prefix (+ fold), as experiments/table2.py names them; config fss_<module>.py
FSS_MODULES = {"asgnet": "fss_fold", "pfenet": "fss_pfenet_fold", "scl": "fss_scl_fold"}


def _phase(name: str):
    print(f"\n== {name} ==", flush=True)
    return time.perf_counter()


def generate(root: str, seed: int, workers: int, progress: bool = True) -> None:
    if os.path.isfile(os.path.join(root, "synthetic.json")):
        print(f"kept {root}")
        return
    synthetic.generate(root, DEMO_SCENES, seed=seed, workers=workers, force=True, frames=DEMO_SYNTH["frames"],
                       objects=DEMO_SYNTH["objects"], num_classes=DEMO_SYNTH["classes"],
                       points=DEMO_SYNTH["points"], resolution=DEMO_SYNTH["resolution"], progress=progress)


def demo_folds(data: str, shots: int = 5) -> list[list[int]]:
    """Four few-shot folds over **every** class of the train split (PASCAL-5i style).

    The classes test_seen can validate (>= shots + 1 frames there) are dealt out first, so every fold's
    held-out classes include some that the few-shot stage can validate on; the other train classes follow
    round-robin, so the fold-3 few-shot module learns from three quarters of them.
    """
    ds = OfflineDataset(data)
    cf = ds.class_frames("test_seen")
    validated = sorted(c for c, f in cf.items() if len(f) >= shots + 1)
    if len(validated) < 4:
        raise ValueError(f"test_seen of {data} indexes classes {sorted(cf)} (>= {shots + 1} frames: {validated}): "
                         "too few to validate four folds")
    rest = sorted(c for c in set(ds.class_frames("train")) | set(cf) if c not in validated)
    classes = validated + rest
    return [classes[i::4] for i in range(4)]


def config_spec(name: str) -> tuple[str, str]:
    """Work-dir name -> (experiments file, its quick argument): 'fss_pfenet_fold3' -> ('fss_pfenet.py',
    'quick,fold=3'), 'backbone' -> ('backbone.py', 'quick')."""
    for module, prefix in FSS_MODULES.items():
        if name.startswith(prefix) and name[len(prefix):].isdigit():
            return f"fss_{module}.py", f"quick,fold={name[len(prefix):]}"
    return f"{name}.py", "quick"


def stage_config(name: str, data: str, runs: str, folds):
    file, arg = config_spec(name)
    cfg = load_config(experiment_path(f"{file}:{arg}"))
    cfg.data.path = data
    cfg.data.folds = [list(f) for f in folds]
    for module in [k for k in cfg.init.keys() if k != "allow_random"]:
        src = {"backbone": "backbone", "fss": "fss_fold3"}.get(module, module)
        cfg.init[module] = os.path.join(runs, src)
    if cfg.stage in ("fss", "quality"):
        cfg.data.train_scenes = list(FSS_SCENES if cfg.stage == "fss" else QUALITY_SCENES)
    if cfg.stage == "fss":
        cfg.train.val_steps = FSS_VAL_STEPS
    if cfg.stage == "quality":
        cfg.data.quality_classes = "all"  # the paper-size rule leaves it 6 classes here (docs/fidelity.md)
    return cfg


def _done(workdir: str) -> bool:
    return os.path.isfile(os.path.join(workdir, "DONE"))


def train_all(data: str, runs: str, folds, fss_folds=(3,), progress: bool = True, fss_modules=("asgnet",)) -> dict:
    """Train every demo stage into `runs`; `fss_modules` other than ASGNet (FSG-Net's) are trained at fold 3
    after everything else, for the few-shot table only."""
    times = {}
    names = list(STAGES[:3]) + [f"fss_fold{f}" for f in sorted(set(fss_folds) | {3})] + ["quality"] + list(BASELINE_MODULES)
    names += [f"{FSS_MODULES[m]}3" for m in fss_modules if m != "asgnet"]
    for i, name in enumerate(names):
        wd = os.path.join(runs, name)
        if _done(wd):
            print(f"[{i + 1}/{len(names)}] {name}: done (kept {wd})")
            continue
        print(f"[{i + 1}/{len(names)}] {name} -> {wd}", flush=True)
        t = time.perf_counter()
        cfg = stage_config(name, data, runs, folds)
        out = train(cfg, wd, progress=progress)
        times[name] = time.perf_counter() - t
        last = ", ".join(f"{k} {v:.3g}" for k, v in out["last_metrics"].items() if k in ("loss", "acc", "iou"))
        val = out.get("val") or {}
        print(f"    {name}: {out['step']} steps in {times[name]:.0f} s; train {last}"
              + (f"; val loss {val.get('loss', float('nan')):.3g}" + (f", IoU {val['iou']:.3f}" if "iou" in val else "")
                 if val else ""), flush=True)
        with open(os.path.join(wd, "DONE"), "w") as f:
            json.dump({"seconds": times[name], "step": out["step"]}, f)
    return times


def checks(results: dict) -> list[str]:
    """The issue's two demo checks, as printed lines."""
    t2, meta = results["table2"], results["meta"]
    lines = []
    for split in ("test_similar", "test_novel"):
        if "fsgnet" not in t2:
            lines.append(f"{split}: FSG-Net row missing")
            continue
        ours = t2["fsgnet"][split]
        base = best_baseline(t2, split)
        if base is not None:
            theirs = t2[base][split]["A_SemGR"]["accuracy"]
            ok = ours["A_SemGR"]["accuracy"] > theirs
            lines.append(f"{split}: FSG-Net A_SemGR {100 * ours['A_SemGR']['accuracy']:.1f} % vs best baseline "
                         f"{base} {100 * theirs:.1f} % -> {'PASS' if ok else 'FAIL'}")
        rnd = meta.get(f"random_object_A_Sem_{split}_pct")
        lo = 100 * ours["A_Sem"]["ci_low"]
        ok = rnd is not None and lo > rnd
        lines.append(f"{split}: FSG-Net A_Sem {100 * ours['A_Sem']['accuracy']:.1f} % (95 % CI low {lo:.1f}) vs "
                     f"random object {rnd} % -> {'PASS' if ok else 'FAIL'}")
    return lines


def verdict(lines: list[str], strict: bool = True) -> int:
    """The demo's exit status from its check lines: 1 if one did not pass (named on stderr) and `strict`."""
    failed = [x for x in lines if not x.endswith("PASS")]
    if failed:
        print("\ndemo checks failed (rerunning the demo resumes from its finished phases):\n  " + "\n  ".join(failed),
              file=sys.stderr)
    return 1 if strict and failed else 0


def best_baseline(table2: dict, split: str = "test_novel") -> str | None:
    """The baseline row (not fsgnet) with the highest A_SemGR on `split`; ties: higher A_Sem, then row order."""
    rows = [r for r in table2 if r != "fsgnet" and split in table2[r]]
    if not rows:
        return None
    key = lambda r: (table2[r][split]["A_SemGR"]["accuracy"], table2[r][split]["A_Sem"]["accuracy"])  # noqa: E731
    return max(rows, key=key)  # max keeps the first of equal keys


def simulate(out: str, root: str, rows: dict, table2: dict, trials: int = DEMO_SIM_TRIALS, seed: int = 0,
             progress: bool = True, **overrides) -> dict:
    """Phase 4: the simulated trials of FSG-Net and `best_baseline(table2)` (work dirs from `rows`, {row:
    [work dir, ...]} as in the Table II config), every novel class of `root`'s library in each trial.

    Resumable: a model whose ``OUT/sim/<model>/results.json`` exists is reloaded, not rerun; a model's report
    is written to ``<model>.partial`` and renamed when complete. `overrides`: `TrialConfig` fields (tests use
    a smaller resolution). Returns {'results': {model: results}, 'paths', 'markdown', 'seconds': {model: s}}."""
    sim_dir = os.path.join(out, "sim")
    settings = {**sim_trials.synthetic_settings(root), **overrides}
    objects = len(class_groups(settings["num_classes"])["novel"])
    base = best_baseline(table2)
    print(f"models: fsgnet and the best baseline on test_novel A_SemGR ({base or 'none evaluated'}); {trials} trials "
          f"x {objects} novel objects, {settings['resolution'][0]}x{settings['resolution'][1]}", flush=True)
    results, seconds = {}, {}
    for model in ["fsgnet"] + ([base] if base else []):
        final = os.path.join(sim_dir, model)
        if os.path.isfile(os.path.join(final, "results.json")):
            with open(os.path.join(final, "results.json")) as f:
                results[model] = json.load(f)
            seconds[model] = results[model]["timing_s"]["total"]
            print(f"{model}: done (kept {final})")
            continue
        workdirs = list(rows.get(model) or [])
        missing = [p for p in workdirs if not os.path.isdir(p)]
        if not workdirs or missing:
            print(f"{model}: skipped, work dir(s) {missing or workdirs} missing")
            continue
        partial = final + ".partial"
        shutil.rmtree(partial, ignore_errors=True)
        t = time.perf_counter()
        results[model] = sim_trials.run_trials(",".join(workdirs), model, trials, objects, seed, partial, progress, **settings)
        seconds[model] = time.perf_counter() - t  # with loading and compiling the model
        shutil.rmtree(final, ignore_errors=True)
        os.replace(partial, final)
        print(f"{model}: {seconds[model]:.0f} s -> {final}", flush=True)
    if not results:
        return {"results": {}, "paths": {}, "markdown": "", "seconds": {}}
    return {"results": results, "paths": report.write_tables(results, sim_dir), "markdown": report.table_markdown(results),
            "seconds": seconds}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description="fsg_jax synthetic end-to-end demo")
    ap.add_argument("--out", default="demo_out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--episodes", type=int, default=DEMO_EPISODES, help="evaluation episodes per split and row")
    ap.add_argument("--fss-folds", default="3", help="few-shot folds to train (3 is needed; '0,1,2,3' fills the FSS table)")
    ap.add_argument("--fss-modules", default="asgnet",
                    help="few-shot modules for the few-shot table, comma-separated from asgnet,pfenet,scl; the "
                         "extra ones are trained at fold 3 after the Table II stages")
    ap.add_argument("--skip-train", action="store_true", help="only data + evaluation of existing work dirs")
    ap.add_argument("--skip-sim", action="store_true", help="no simulated robot trials (phase 4)")
    ap.add_argument("--no-progress", action="store_true")
    ap.add_argument("--strict", action=argparse.BooleanOptionalAction, default=True,
                    help="exit 1 when a Table II check fails (default; --no-strict only reports it)")
    args = ap.parse_args(argv)
    malloc_tuning.apply_if_enabled()  # the demo is a program: it opts in, as the fsg-jax CLI does
    fss_modules = [m.strip() for m in args.fss_modules.split(",") if m.strip()]
    unknown = sorted(set(fss_modules) - set(FSS_MODULES))
    if unknown:
        ap.error(f"--fss-modules: unknown module(s) {unknown}; known: {', '.join(FSS_MODULES)}")
    t_all = time.perf_counter()
    root, data, runs = (os.path.join(args.out, x) for x in ("graspnet", "dataset", "runs"))
    progress = not args.no_progress

    t = _phase("1/4 data: synthetic GraspNet-format scenes -> offline dataset")
    generate(root, args.seed, args.workers, progress)
    try:
        dataset_dir(data)
        print(f"kept {data}")
    except FileNotFoundError:
        convert(root, data, params=ConvertParams(min_class_pixels=256, max_approach_angle=DEMO_MAX_APPROACH_ANGLE),
                workers=args.workers, progress=progress)
    folds = demo_folds(data)
    print(f"data ready ({time.perf_counter() - t:.0f} s); few-shot folds {folds}")

    t = _phase("2/4 train: every stage + baselines (:quick configs)")
    if not args.skip_train:
        train_all(data, runs, folds, [int(f) for f in args.fss_folds.split(",") if f.strip()], progress, fss_modules)
    print(f"training done ({time.perf_counter() - t:.0f} s)")

    t = _phase("3/4 evaluate: Table II rows on test_similar + test_novel, tables, pictures")
    cfg = load_table_config(experiment_path(f"table2.py:quick,runs={runs}"), [f"--config.data_path={data}"])
    for row in cfg.rows.values():  # demo work dirs carry no _quick suffix
        row.workdirs = [p[:-len("_quick")] if p.endswith("_quick") else p for p in row.workdirs]
    for module, fd in cfg.fss.items():
        cfg.fss[module] = {f: (p[:-len("_quick")] if p.endswith("_quick") else p) for f, p in fd.items()}
    cfg.eval.episodes = args.episodes
    tables_dir = os.path.join(args.out, "tables")
    r = run_tables(cfg, tables_dir, progress=progress, log=lambda m: print(m, flush=True))
    fsg = os.path.join(runs, "fsgnet")
    if all(os.path.isdir(p) for p in cfg.rows.fsgnet.workdirs) and not os.path.isdir(os.path.join(fsg, "best")):
        export_modules(fsg, list(cfg.rows.fsgnet.workdirs), list(FSGNET_MODULES))
    print(f"evaluation done ({time.perf_counter() - t:.0f} s)\n")
    sim = None
    if not args.skip_sim:
        t = _phase("4/4 simulate: robot trials in pybullet for FSG-Net + the best baseline")
        sim = simulate(args.out, root, {k: list(v.workdirs) for k, v in cfg.rows.items()}, r["results"]["table2"],
                       seed=args.seed, progress=progress)
        print(f"simulated trials done ({time.perf_counter() - t:.0f} s)\n")
    print(table2_markdown(r["results"]))
    lines = checks(r["results"])
    print("\n".join(lines))
    if sim and sim["markdown"]:
        print(f"\n### Simulated robot trials (pybullet, novel objects; {os.path.join(args.out, 'sim')})\n\n{sim['markdown']}")
    print(f"\ndemo done in {time.perf_counter() - t_all:.0f} s: tables in {tables_dir} (tables.md, table2.png), "
          f"pictures in {os.path.join(tables_dir, 'pictures')}, FSG-Net for `fsg-jax predict` in {fsg}")
    return verdict(lines, args.strict)


if __name__ == "__main__":
    sys.exit(main())
