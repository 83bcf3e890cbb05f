"""`fsg-jax sim-trials`: the simulated robot trials of a model, an oracle or a random policy, and their report.

    fsg-jax sim-trials --checkpoint W[,W2,...] [--model fsgnet|backbone_fss|ggcnn_fss|grconvnet_fss]
        [--synthetic-root ROOT] [--trials 10] [--objects 10] [--seed S] --out DIR
    fsg-jax sim-trials --model oracle --out DIR          # ground-truth mask + antipodal rule (upper bound)
    fsg-jax sim-trials --model random --out DIR          # a random object of the scene (lower bound)

Models. `--checkpoint` = the work dirs of the model's Table II row (experiments/table2.py: fsgnet and
backbone_fss = quality,angle,width; ggcnn_fss = fss_fold3,ggcnn; grconvnet_fss = fss_fold3,grconvnet),
loaded and run exactly as `fsg-jax tables` does (`fsg_jax.sim.policies.ModelPolicy`).

Matching the training data. The trials are only meaningful when they look like the frames the model was
trained on: the same class library (else the "novel" objects are other shapes and textures), resolution
and camera. `--synthetic-root ROOT` takes them from the `fsg-jax synth` root (`synthetic_settings`);
otherwise `--classes` / `--library-seed` / `--resolution` must be given to match (defaults 88 / 0 like
`fsg-jax synth`, 640 x 360 for speed).

The protocol is `fsg_jax.sim.protocol` (its knobs: `TrialConfig`), the report `fsg_jax.sim.report`.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import os

import numpy as np

from fsg_jax.data import synth_library, synth_render
from fsg_jax.data.output_files import check_replaceable
from fsg_jax.models import KINDS
from fsg_jax.sim import policies
from fsg_jax.sim.gripper import PhysicsConfig
from fsg_jax.sim.protocol import TrialConfig, run_protocol
from fsg_jax.sim.report import table_markdown, write_report

# ---------------------------------------------------------------------------------------------------------
# entry points

BUILTIN_POLICIES = ("oracle", "random")
MODELS = KINDS  # the evaluation's model kinds (`fsg_jax.models`)


def make_policy(policy_or_checkpoint, model_name: str, seed: int = 0, frame_width: int = 1280):
    """A policy from a callable (returned as is), a built-in name ('oracle' / 'random') or a checkpoint: work
    dirs for every model kind, or an orbax FSG-Net variables dir (`fsg_jax.sim.policies.model_policy`)."""
    if callable(policy_or_checkpoint):
        return policy_or_checkpoint
    if model_name == "oracle" or policy_or_checkpoint == "oracle":
        return policies.OraclePolicy()
    if model_name == "random" or policy_or_checkpoint == "random":
        return policies.RandomObjectPolicy(seed)
    if model_name not in MODELS:
        raise ValueError(f"--model {model_name!r}: expected one of {', '.join(MODELS + BUILTIN_POLICIES)}")
    if not policy_or_checkpoint:
        raise ValueError(f"--model {model_name} needs --checkpoint: the work dir(s) of its Table II row, e.g. "
                         f"{ROW_CHECKPOINTS[model_name]}")
    return policies.model_policy(policy_or_checkpoint, model_name, frame_width)


# the work dirs of each Table II row (experiments/table2.py), for the --checkpoint help and errors
ROW_CHECKPOINTS = {"fsgnet": "runs/quality,runs/angle,runs/width (or an exported runs/fsgnet)",
                   "backbone_fss": "runs/quality,runs/angle,runs/width",
                   "ggcnn_fss": "runs/fss_fold3,runs/ggcnn", "grconvnet_fss": "runs/fss_fold3,runs/grconvnet"}


def run_trials(policy_or_checkpoint, model_name: str = "fsgnet", trials: int = 10, objects: int = 10, seed: int = 0,
               out_dir: str | None = None, progress: bool = True, **config) -> dict:
    """The demo's entry point: run the protocol for one policy / checkpoint and write its report to `out_dir`.

    `policy_or_checkpoint`: a policy callable, 'oracle' / 'random', or checkpoint work dir(s) (see
    `make_policy`). Extra keywords override `TrialConfig` fields (`physics=PhysicsConfig(...)`,
    `resolution=(W, H)`, `**synthetic_settings(root)`, ...). Returns the results dict (summary, attempts,
    timings, config) with 'paths' of the written files when `out_dir` is given."""
    cfg = TrialConfig(trials=trials, objects=objects, seed=seed, **config)
    policy = make_policy(policy_or_checkpoint, model_name, seed, cfg.frame_width)
    results = run_protocol(policy, cfg, out_dir, progress)
    if out_dir:
        results["paths"] = write_report(results, model_name, out_dir)
    return results


def synthetic_settings(root: str) -> dict:
    """`TrialConfig` fields that make the trials look like a `fsg-jax synth` dataset (ROOT/synthetic.json):
    its class library (classes, seed), resolution (hence camK) and frame width, and its scenes' geometry —
    the camera at the middle of the generator's 0.32-0.40 m / 5-35 deg views, objects dropped on its
    0.08 m disc (`synth_render.settle_objects`' default)."""
    path = os.path.join(root, "synthetic.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (--synthetic-root) is missing — give the root `fsg-jax synth --out` wrote")
    try:
        with open(path) as f:
            meta = json.load(f)
        w, h = (int(v) for v in meta["resolution"])
        out = {"num_classes": int(meta["classes"]), "library_seed": int(meta["seed"]), "resolution": (w, h),
               "frame_width": w}
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: no usable classes / seed / resolution ({err!r}) — not written by `fsg-jax synth`?") from None
    written = [c.get("mesh") for c in meta.get("class_specs", [])]
    rebuilt = [c.mesh for c in synth_library.build_class_specs(out["num_classes"], out["library_seed"])]
    if written and written != rebuilt:
        raise ValueError(f"{path}: its class library differs from the one this checkout builds for --classes "
                         f"{out['num_classes']} --seed {out['library_seed']} (generator changed since?); the trials' "
                         "objects would not be the classes the model saw")
    out["camera_height_m"] = round(float(np.mean(synth_render.CAMERA_DISTANCE_M)), 3)
    out["camera_tilt_deg"] = 20.0
    out["spread_m"] = 0.08
    return out


def _parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution expects WxH such as 640x360, got {text!r}") from None
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None, help="model checkpoint: the `fsg-jax train` work dir(s) of the "
                        "model's Table II row, comma-separated, later ones overriding earlier ones module by module: "
                        + "; ".join(f"{m}: {p}" for m, p in ROW_CHECKPOINTS.items())
                        + "; fsgnet also takes an orbax FSG-Net variables dir. Not needed for --model oracle/random")
    parser.add_argument("--model", default="fsgnet", choices=MODELS + BUILTIN_POLICIES,
                        help="policy: a model, run through the same Predictor as `fsg-jax tables` "
                        "(fsg_jax.inference), or oracle / random (default fsgnet)")
    parser.add_argument("--synthetic-root", default=None, help="the `fsg-jax synth` root the model was trained on: "
                        "take its class library, resolution and scene geometry (camera 0.36 m / 20 deg, 0.08 m "
                        "spread) from ROOT/synthetic.json; the flags below override it")
    parser.add_argument("--trials", type=int, default=10, help="trials (scenes), default 10")
    parser.add_argument("--objects", type=int, default=10, help="novel objects per trial, each grasped once (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; same seed, same outcomes (default 0)")
    parser.add_argument("--classes", type=int, default=None, help="class library size, as `fsg-jax synth --classes` (default 88)")
    parser.add_argument("--library-seed", type=int, default=None, help="the synthetic dataset's --seed (its class library; default 0)")
    parser.add_argument("--resolution", type=_parse_resolution, default=None,
                        help="query / support image size WxH, Kinect camK scaled to it (default 640x360)")
    parser.add_argument("--camera-height", type=float, default=None,
                        help="query camera distance from the table centre along its axis, m (default 0.40)")
    parser.add_argument("--camera-tilt", type=float, default=None,
                        help="query camera tilt from the vertical in degrees (default 0 = overhead; the grasp still "
                        "approaches along the camera axis)")
    parser.add_argument("--spread", type=float, default=None, help="radius of the disc the objects are dropped on, m (default 0.15)")
    parser.add_argument("--depth-noise", action="store_true", help="Azure-Kinect-like depth noise on the query")
    parser.add_argument("--strip-attempts", type=int, default=4, help="attempts drawn in strip.png (default 4)")
    parser.add_argument("--physics", action="append", default=[], metavar="KEY=VALUE",
                        help="a PhysicsConfig override, e.g. grip_force_n=20 or object_mass_kg=0.3; repeatable")
    parser.add_argument("--out", required=True, help="report directory (table.md/.csv, results.json, attempts.csv, strip.png)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_overrides(args: argparse.Namespace) -> dict:
    """`TrialConfig` keywords from the CLI: --synthetic-root's settings, then the explicit flags."""
    out = synthetic_settings(args.synthetic_root) if args.synthetic_root else {}
    for key, value in (("num_classes", args.classes), ("library_seed", args.library_seed),
                       ("resolution", args.resolution), ("camera_height_m", args.camera_height),
                       ("camera_tilt_deg", args.camera_tilt), ("spread_m", args.spread)):
        if value is not None:
            out[key] = tuple(value) if key == "resolution" else value
    return out


def physics_config(overrides: list[str]) -> PhysicsConfig:
    """PhysicsConfig with 'key=value' overrides (values as Python literals)."""
    known = {f.name: f.type for f in dataclasses.fields(PhysicsConfig)}
    values = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or key not in known:
            raise ValueError(f"--physics {item!r}: expected KEY=VALUE with KEY one of {', '.join(known)}")
        try:
            values[key] = type(getattr(PhysicsConfig(), key))(ast.literal_eval(value))
        except (ValueError, SyntaxError):
            raise ValueError(f"--physics {item!r}: {value!r} is not a number") from None
    return dataclasses.replace(PhysicsConfig(), **values)


def run(args: argparse.Namespace) -> int:
    if args.trials < 1 or args.objects < 1:
        raise ValueError(f"--trials and --objects must be >= 1, got {args.trials}, {args.objects}")
    check_replaceable(args.out, "--out", ("results.json", "table.md"), resumable=True)  # a rerun rewrites its report
    results = run_trials(args.checkpoint, args.model, args.trials, args.objects, args.seed, args.out,
                         progress=not args.no_progress, physics=physics_config(args.physics),
                         depth_noise=args.depth_noise, strip_attempts=args.strip_attempts, **config_overrides(args))
    print(table_markdown({args.model: results}), end="")
    t = results["timing_s"]
    print(f"wall {t['total']:.1f} s (scene layout + query render {t['settle']:.1f}, supports {t['supports']:.1f}, "
          f"policy {t['policy']:.1f}, physics {t['physics']:.1f}); wrote {args.out}")
    return 0
