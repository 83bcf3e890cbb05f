"""Fingerprints of every compiled program a set of scenarios runs: CPU-compiled HLO and CUDA StableHLO.

Proves that a refactor changes no computation. Run it on the tree before and after the change, then
compare the two folders:

    python tools/hlo_fingerprint.py dump --data DATASET --out /tmp/hlo_before   # on the old tree
    python tools/hlo_fingerprint.py dump --data DATASET --out /tmp/hlo_after    # on the new tree
    python tools/hlo_fingerprint.py compare /tmp/hlo_before /tmp/hlo_after

DATASET is an offline dataset of the demo's layout (`make demo` writes one to demo_out/dataset). The
scenarios: one training step and one validation step of every stage (the demo's `:quick` configs, and
the paper configs' freezing / optimiser at the quick sizes), and the `Predictor`'s support, cached-query
and episode programs. Every `jax.jit` program is recorded at its first call with each argument
signature: its CPU-compiled HLO (`.lower().compile().as_text()`) and its CUDA export
(`jax.export.export(..., platforms=('cuda',))`, which needs no GPU). Names are stripped before
comparing: instruction, computation and symbol names are renumbered in order of first use, and
metadata, locations and argument / result names are dropped.
"""

from __future__ import annotations

import argparse
import difflib
import json
import os
import re
import sys
import tempfile

# ------------------------------------------------------------------------------------------ canonical text


def _drop_braced(text: str, key: str) -> str:
    """`text` without every ``, key={...}`` (braces matched, quoted strings skipped)."""
    out, i = [], 0
    needle = key + "={"
    while True:
        j = text.find(needle, i)
        if j < 0:
            out.append(text[i:])
            return "".join(out)
        start = j - 2 if text[j - 2:j] == ", " else j
        out.append(text[i:start])
        k, depth, quoted = j + len(needle), 1, False
        while depth and k < len(text):
            c = text[k]
            if c == '"' and text[k - 1] != "\\":
                quoted = not quoted
            elif not quoted:
                depth += {"{": 1, "}": -1}.get(c, 0)
            k += 1
        i = k


def _renumber(text: str, pattern: str, prefix: str) -> str:
    names: dict = {}
    return re.sub(pattern, lambda m: names.setdefault(m.group(0), f"{prefix}{len(names)}"), text)


FRAME_TABLES = ("FileNames", "FunctionNames", "FileLocations", "StackFrames")


def drop_frame_tables(text: str) -> str:
    """Without the source-location tables XLA appends to a compiled module and their `stack_frame_id`s
    (they change whenever a traced line moves, not the computation)."""
    out, skipping = [], False
    for line in text.splitlines():
        if line.strip() in FRAME_TABLES:
            skipping = True
            continue
        if skipping and (not line.strip() or re.match(r"^\s*\d+ ", line)):
            continue
        skipping = False
        out.append(re.sub(r",? ?stack_frame_id=\d+", "", line))
    return "\n".join(out)


def canonical_hlo(text: str) -> str:
    text = drop_frame_tables(_drop_braced(text, "metadata"))
    text = re.sub(r"^HloModule [^,\s]+", "HloModule _", text, flags=re.M)
    return _renumber(text, r"%[\w.\-]+", "%n")




def canonical_mlir(text: str) -> str:
    text = "\n".join(line for line in text.splitlines() if not line.startswith("#loc"))
    text = re.sub(r"\s*loc\((?:[^()]|\([^()]*\))*\)", "", text)
    text = re.sub(r'(jax|mhlo)\.(result_info|arg_info) = "[^"]*",?\s*', "", text)
    text = re.sub(r"sym_name = \"[^\"]*\"", "sym_name = _", text)
    text = re.sub(r'module @[\w.\-]+', "module @_", text)
    return _renumber(text, r"@[\w.\-]+", "@f")


# ------------------------------------------------------------------------------------------ recording


def install_recorder(records: list, scenario: list):
    """Replace `jax.jit` by a wrapper that records each program at its first call per signature."""
    import jax

    original = jax.jit

    class Recorded:
        def __init__(self, fn, **kwargs):
            self._fn, self._jitted = fn, original(fn, **kwargs)
            self._name = getattr(fn, "__qualname__", getattr(fn, "__name__", "fn"))
            self._seen: set = set()

        def __call__(self, *args, **kwargs):
            leaves, tree = jax.tree.flatten((args, kwargs))
            if any(isinstance(x, jax.core.Tracer) for x in leaves):  # traced (eval_shape, an outer jit)
                return self._fn(*args, **kwargs)
            if scenario[0] is not None:
                sig = (str(tree), tuple((getattr(x, "shape", None), str(getattr(x, "dtype", type(x))),
                                         str(getattr(x, "sharding", ""))) for x in leaves))
                if sig not in self._seen:
                    self._seen.add(sig)
                    self._record(args, kwargs)
            return self._jitted(*args, **kwargs)

        def _record(self, args, kwargs):
            cpu = canonical_hlo(self._jitted.lower(*args, **kwargs).compile().as_text())
            try:
                cuda = canonical_mlir(jax.export.export(self._jitted, platforms=("cuda",))(*args, **kwargs)
                                      .mlir_module())
            except Exception as err:  # noqa: BLE001 (recorded: a program that cannot be exported)
                cuda = f"export failed: {type(err).__name__}: {err}"
            try:  # XLA's estimate for the CUDA program (no GPU needed): flops and bytes accessed
                ca = self._jitted.trace(*args, **kwargs).lower(lowering_platforms=("cuda",)).cost_analysis()
                cost = {k: float(ca[k]) for k in ("flops", "bytes accessed") if k in ca}
            except Exception as err:  # noqa: BLE001 (recorded: no estimate)
                cost = {"error": f"{type(err).__name__}: {err}"}
            records.append({"scenario": scenario[0], "name": self._name.split(".")[-1], "cpu": cpu, "cuda": cuda,
                            "cuda_cost": cost})

        def __getattr__(self, name):
            return getattr(self._jitted, name)

    def jit(fn=None, **kwargs):
        if fn is None:
            return lambda f: Recorded(f, **kwargs)
        return Recorded(fn, **kwargs)

    jax.jit = jit


# ------------------------------------------------------------------------------------------ scenarios

# (scenario, experiments file:arg, overrides): the demo's quick stages, then the paper configs' freezing and
# optimiser at the quick model sizes
QUICK_SIZES = [
    "--config.model.fss={'layers': [1, 1, 1, 1], 'width': 8, 'stem_width': 8, 'reduce_dim': 64, "
    "'feat_dropout_rate': 0.1, 'build_layer4': False}",
    "--config.model.backbone={'filters': [4, 8, 16, 32, 64], 'internal_size': 64}",
    "--config.model.angle={'filters': [4, 8, 16, 32, 64]}", "--config.model.width={'filters': [4, 8, 16, 32, 64]}",
    "--config.model.quality={'filters': [8, 8, 8], 'internal_size': None}",
    "--config.data.image_size=97", "--config.data.crop_size=None", "--config.train.num_epochs=None",
    "--config.init.allow_random=True", "--config.train.batch_size=2", "--config.data.depth_span_mm=50"]
SCENARIOS = [(s, f"{s}.py:quick", []) for s in ("backbone", "angle", "width", "quality", "joint", "ggcnn", "grconvnet")]
SCENARIOS += [(f"fss_{m}", f"fss_{m}.py:quick,fold=3", []) for m in ("asgnet", "pfenet", "scl")]
SCENARIOS += [("quality_ce", "quality.py:quick,loss=ce", []),
              ("paper_fss_asgnet", "fss_asgnet.py:fold=3", QUICK_SIZES),
              ("paper_quality", "quality.py", QUICK_SIZES), ("paper_angle", "angle.py", QUICK_SIZES)]


def _folds(data: str) -> list:
    from fsg_jax import demo

    return demo.demo_folds(data)


def run_stage(name: str, spec: str, overrides: list, data: str, folds: list, work: str) -> None:
    from fsg_jax.train.config import experiment_path, load_config
    from fsg_jax.train.trainer import train

    base = load_config(experiment_path(spec), list(overrides), check_stage=False)
    extra = [f"--config.data.path={data}", f"--config.data.folds={folds}", "--config.train.num_steps=1",
             "--config.train.val_every=1", "--config.train.val_every_epochs=None", "--config.train.val_steps=1",
             "--config.train.ckpt_every=1",
             "--config.data.workers=0", "--config.data.min_support_frames=1"]
    for module in [k for k in (base.get("init") or {}).keys() if k != "allow_random"]:
        extra.append(f"--config.init.{module}=")
    if base.stage == "quality" or base.stage == "joint":
        extra.append("--config.data.quality_classes=all")
    config = load_config(experiment_path(spec), list(overrides) + extra)
    train(config, os.path.join(work, name), progress=False)


def run_predictor(data: str) -> None:
    import jax
    import numpy as np

    from fsg_jax import models
    from fsg_jax.inference import Predictor

    parts = dict(backbone={"filters": (4, 8, 16, 32, 64), "internal_size": 64}, angle={"filters": (4, 8, 16, 32, 64)},
                 width={"filters": (4, 8, 16, 32, 64)}, quality={"filters": (8, 8, 8)})
    fss = {"layers": (1, 1, 1, 1), "width": 8, "stem_width": 8, "reduce_dim": 64, "build_layer4": False}
    try:
        fsg = models.build("fsgnet", fss_name="asgnet", fss=fss, **parts)
    except (TypeError, ValueError):
        fsg = models.build("fsgnet", fss="asgnet", fss_overrides=fss, **parts)
    s, k = 97, 5
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (1, s, s, 3)).astype(np.float32)
    depth = rng.uniform(300, 700, (1, s, s)).astype(np.float32)
    supports = rng.integers(0, 256, (1, k, s, s, 3)).astype(np.float32)
    masks = np.zeros((1, k, s, s), np.float32)
    masks[..., 30:60, 30:60] = 1
    seeds = np.zeros((1, k, 5, 2), np.int32)
    variables = fsg.init(jax.random.PRNGKey(0), rgb, depth[..., None], supports, masks, seeds)
    cam = np.array([[300.0, 0, s / 2], [0, 300.0, s / 2], [0, 0, 1]])
    p = Predictor(fsg, variables, batch_size=2)
    code = p.encode_support(supports[0], masks[0])
    p.predict(rgb, depth, code, cam)
    p.predict_episodes(rgb, depth, supports, masks, None, cam)


def dump(args) -> int:
    records: list = []
    scenario: list = [None]
    install_recorder(records, scenario)
    import jax

    # the recorder's `.lower().compile()` and the program's own first call then compile once, not twice
    jax.config.update("jax_compilation_cache_dir", tempfile.mkdtemp(prefix="hlo_cache_"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    from fsg_jax import malloc_tuning

    malloc_tuning.apply_if_enabled()
    os.makedirs(args.out, exist_ok=True)
    folds = _folds(args.data)
    only = set(args.only.split(",")) if args.only else None
    with tempfile.TemporaryDirectory() as work:
        todo = [s for s in SCENARIOS if not only or s[0] in only]
        for i, (name, spec, overrides) in enumerate(todo):
            print(f"[{i + 1}/{len(todo) + 1}] {name}", file=sys.stderr, flush=True)
            scenario[0] = name
            run_stage(name, spec, overrides, args.data, folds, work)
        if not only or "predictor" in only:
            print(f"[{len(todo) + 1}/{len(todo) + 1}] predictor", file=sys.stderr, flush=True)
            scenario[0] = "predictor"
            run_predictor(args.data)
    scenario[0] = None
    counts: dict = {}
    index = []
    for r in records:
        n = counts.setdefault(r["scenario"], 0)
        counts[r["scenario"]] = n + 1
        stem = f"{r['scenario']}__{n:02d}_{r['name']}"
        for kind in ("cpu", "cuda"):
            with open(os.path.join(args.out, f"{stem}.{kind}.txt"), "w") as f:
                f.write(r[kind])
        index.append({"scenario": r["scenario"], "name": r["name"], "stem": stem, "cuda_cost": r.get("cuda_cost")})
    with open(os.path.join(args.out, "index.json"), "w") as f:
        json.dump(index, f, indent=1)
    print(f"{len(records)} programs -> {args.out}", file=sys.stderr)
    return 0


# ------------------------------------------------------------------------------------------ comparing


def _read(folder: str, stem: str, kind: str) -> list[str]:
    """A recorded program's lines (CPU ones without frame tables, also for dumps made before they were dropped)."""
    with open(os.path.join(folder, f"{stem}.{kind}.txt")) as f:
        text = f.read()
    return (drop_frame_tables(text) if kind == "cpu" else text).splitlines()


def compare(args) -> int:
    """Pairs the programs of each scenario by name (in order) and prints the differing lines of each pair."""
    def load(folder):
        with open(os.path.join(folder, "index.json")) as f:
            index = json.load(f)
        out: dict = {}
        for e in index:
            out.setdefault((e["scenario"], e["name"]), []).append(e["stem"])
            costs[(folder, e["stem"])] = e.get("cuda_cost") or {}
        return out

    def cost_ratio(stem_a: str, stem_b: str) -> str:
        ca, cb = costs[(args.before, stem_a)], costs[(args.after, stem_b)]
        parts = [f"{k} x{cb[k] / ca[k]:.3f}" for k in ("flops", "bytes accessed") if ca.get(k) and k in cb]
        return f"; XLA estimate after / before: {', '.join(parts)}" if parts else ""

    costs: dict = {}
    a, b = load(args.before), load(args.after)
    total, rows = 0, []
    for key in sorted(set(a) | set(b)):
        sa, sb = a.get(key, []), b.get(key, [])
        if args.only_names and key[1] not in args.only_names.split(","):
            continue
        for i in range(max(len(sa), len(sb))):
            for kind in ("cpu", "cuda"):
                if i >= len(sa) or i >= len(sb):
                    rows.append((key, i, kind, "missing " + ("before" if i >= len(sa) else "after")))
                    total += 1
                    continue
                ta, tb = (_read(folder, stem, kind) for folder, stem in ((args.before, sa[i]), (args.after, sb[i])))
                diff = [ln for ln in difflib.unified_diff(ta, tb, lineterm="", n=0)
                        if ln[:1] in "+-" and not ln.startswith(("+++", "---"))]
                total += len(diff)
                rows.append((key, i, kind, f"{len(diff)} differing lines ({len(ta)} / {len(tb)} lines)"
                             + (cost_ratio(sa[i], sb[i]) if kind == "cuda" and diff else "")))
                if diff and args.show:
                    print("\n".join(diff[: args.show]))
    for (scn, name), i, kind, what in rows:
        print(f"{scn:18s} {name:16s} #{i} {kind:4s} {what}")
    print(f"total differing lines: {total}")
    return 0 if total == 0 else 1


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("dump")
    d.add_argument("--data", required=True)
    d.add_argument("--out", required=True)
    d.add_argument("--only", default=None, help="comma-separated scenarios")
    c = sub.add_parser("compare")
    c.add_argument("before")
    c.add_argument("after")
    c.add_argument("--show", type=int, default=40, help="differing lines to print per program")
    c.add_argument("--only-names", default=None, help="comma-separated program names")
    args = p.parse_args(argv)
    return dump(args) if args.cmd == "dump" else compare(args)


if __name__ == "__main__":
    sys.exit(main())
