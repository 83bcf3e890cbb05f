"""Paper-size smoke run (`make paper-smoke`): every paper-size stage for 2 steps at 721 px, then the tables.

    python benchmarks/paper_smoke.py [--out /tmp/paper_smoke] [--batch-size 1] [--episodes 4]

1. `fsg-jax synth` a small synthetic dataset rendered at 1280 x 720 and convert it;
2. upstream-layout weight files with random values (PyTorch's default init): ASGNet's COCO release layout
   (``{'state_dict': {'module.<key>': ...}}``, full size) and PSPNet's ``resnet50_v2.pth``, each read by
   `fsg-jax import-weights` (the few-shot stage starts from the ASGNet import);
3. `fsg-jax train` of every stage's paper config (`experiments/<stage>.py`, no :quick) for 2 steps at the
   config's 721 px, each stage initialised from the earlier ones' work dirs, with a validation and a
   checkpoint at step 2; only the dataset path, its small folds, the batch size and the step counts are
   overridden;
4. `fsg-jax tables` for a few episodes.

Prints each stage's time of its second step (from metrics.jsonl; the first compiles), its wall time and
the peak resident memory of its process (`os.wait4`'s ru_maxrss). It fails on the first command that fails.
Not part of `make test` (minutes per stage on a CPU). The batch size defaults to 1: the paper's (8 for the
few-shot stage, 4 for the others) needs tens of GB at 721 px on a CPU; pass --batch-size 0 for them.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time

ROOT = os.path.normpath(os.path.join(os.path.dirname(__file__), ".."))
FOLDS = "[[0, 1], [2, 3], [4, 5], [6, 7, 8]]"  # the synthetic dataset's seen classes (as the :quick configs)
# (work dir name, experiment file, config.init of the stage)
STAGES = (
    ("fss_fold3", "fss_asgnet.py", {"fss": "weights/asgnet_coco_5shot"}),
    ("backbone", "backbone.py", {}),
    ("angle", "angle.py", {"backbone": "runs/backbone"}),
    ("width", "width.py", {"backbone": "runs/backbone"}),
    ("quality", "quality.py", {"backbone": "runs/backbone", "fss": "runs/fss_fold3"}),
    ("joint", "joint.py", {"fss": "runs/fss_fold3", "backbone": "runs/backbone", "angle": "runs/angle",
                           "width": "runs/width", "quality": "runs/quality"}),
    ("ggcnn", "ggcnn.py", {}),
    ("grconvnet", "grconvnet.py", {}),
)


def fsg(*argv) -> list[str]:
    return [sys.executable, "-m", "fsg_jax.cli", *argv]


def run(cmd: list[str], what: str) -> tuple[float, float]:
    """Run `cmd`; (wall seconds, peak RSS GiB of its process). Exits on failure."""
    print(f"[paper-smoke] {what}: {' '.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT)
    _, status, usage = os.wait4(proc.pid, 0)
    proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    if proc.returncode:
        sys.exit(f"[paper-smoke] {what} failed (exit {proc.returncode}) after {wall:.0f} s")
    return wall, usage.ru_maxrss / 2**20  # ru_maxrss is in KiB on Linux


def make_data(out: str) -> str:
    root, data = os.path.join(out, "synthetic_root"), os.path.join(out, "dataset")
    if not os.path.isdir(data):
        run(fsg("synth", "--out", root, "--scene-ids", "0,1,2,100,130,160", "--frames", "3", "--objects", "3",
                "--classes", "12", "--points", "8", "--resolution", "1280x720", "--no-progress", "--force"), "synth")
        run([sys.executable, "-c", "from fsg_jax.data.convert import convert, ConvertParams; "
             f"convert({root!r}, {data!r}, params=ConvertParams(min_class_pixels=256), progress=False)"], "convert")
    return data


def make_weights(out: str) -> None:
    """Random values in the upstream layouts, then `import-weights` of each."""
    import torch

    from fsg_jax.testing.torch_fewshot import ASGNetRef, pspnet_state_dict

    wdir = os.path.join(out, "weights")
    os.makedirs(wdir, exist_ok=True)
    torch.manual_seed(0)
    ref = ASGNetRef((3, 4, 6, 3), 64, 64).eval()  # ASGNet-ResNet-50 as released, PyTorch's default init
    files = {"s2_5s_resnet50.pth": {"state_dict": {f"module.{k}": v for k, v in ref.state_dict().items()}},
             "resnet50_v2.pth": pspnet_state_dict(ref, fc_classes=1000)}
    for name, sd in files.items():
        torch.save(sd, os.path.join(wdir, name))
    for dest, extra in (("asgnet_coco_5shot", ["--pth", os.path.join(wdir, "s2_5s_resnet50.pth")]),
                        ("asgnet_trunk", ["--trunk-only", "--pth", os.path.join(wdir, "resnet50_v2.pth")])):
        run(fsg("import-weights", "--name", "asgnet", *extra, "--out", os.path.join(wdir, dest), "--force"),
            f"import {dest}")


def step_seconds(workdir: str) -> float:
    rows = [json.loads(ln) for ln in open(os.path.join(workdir, "metrics.jsonl")) if ln.strip()]
    rate = [r["steps_per_s"] for r in rows if r["split"] == "train" and r["step"] == 2]
    return 1.0 / rate[-1] if rate and rate[-1] > 0 else float("nan")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="/tmp/paper_smoke", help="scratch folder (dataset, weights, runs, tables)")
    p.add_argument("--batch-size", type=int, default=1, help="per-step batch; 0 = each paper config's own")
    p.add_argument("--episodes", type=int, default=4, help="episodes per table row")
    p.add_argument("--stages", default=",".join(s for s, _, _ in STAGES), help="comma-separated subset")
    args = p.parse_args(argv)
    out = os.path.abspath(args.out)
    os.makedirs(out, exist_ok=True)
    data = make_data(out)
    make_weights(out)
    report = []
    wanted = args.stages.split(",")
    for name, file, init in STAGES:
        if name not in wanted:
            continue
        workdir = os.path.join(out, "runs", name)
        if os.path.isdir(workdir):
            shutil.rmtree(workdir)  # a fresh 2-step run, not a resume
        overrides = [f"--config.data.path={data}", f"--config.data.folds={FOLDS}", "--config.data.min_support_frames=1",
                     "--config.data.workers=1", "--config.train.num_epochs=None", "--config.train.num_steps=2",
                     "--config.train.val_every=2", "--config.train.val_every_epochs=None", "--config.train.val_steps=1",
                     "--config.train.ckpt_every=2",
                     "--config.train.log_every=1", "--config.train.data_parallel=False"]
        overrides += [f"--config.init.{m}={os.path.join(out, path)}" for m, path in init.items()]
        if args.batch_size:
            overrides.append(f"--config.train.batch_size={args.batch_size}")
        wall, rss = run(fsg("train", "--config", os.path.join(ROOT, "experiments", file), "--workdir", workdir,
                            "--no-progress", *overrides), f"train {name}")
        report.append((name, step_seconds(workdir), wall, rss))
        print(f"[paper-smoke] {name}: step 2 {report[-1][1]:.2f} s, wall {wall:.0f} s, peak RSS {rss:.2f} GiB",
              flush=True)
    if "tables" in wanted or args.stages == p.get_default("stages"):
        wall, rss = run(fsg("tables", "--config", os.path.join(ROOT, "experiments", f"table2.py:runs={out}/runs"),
                            "--out", os.path.join(out, "tables"), "--no-progress", f"--config.data_path={data}",
                            f"--config.eval.episodes={args.episodes}", f"--config.eval.fss_episodes={args.episodes}",
                            "--config.eval.batch_size=1", "--config.eval.min_support_frames=1",
                            "--config.pictures=0"), "tables")
        report.append(("tables", float("nan"), wall, rss))
    print(f"\n[paper-smoke] 721 px, batch {args.batch_size or 'paper'}, {os.cpu_count()} CPUs")
    print(f"{'stage':<10} {'step 2 (s)':>11} {'wall (s)':>9} {'peak RSS (GiB)':>15}")
    for name, step, wall, rss in report:
        print(f"{name:<10} {step:>11.2f} {wall:>9.0f} {rss:>15.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
