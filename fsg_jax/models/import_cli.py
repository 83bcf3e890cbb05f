"""`fsg-jax import-weights --name N --pth F --out DIR`: an upstream PyTorch checkpoint -> an orbax checkpoint.

Examples (the released FSG-Net files and the baselines):

    fsg-jax import-weights --name backbone --pth epoch_54_val_error_0.12_statedict.pt --out ckpt/backbone
    fsg-jax import-weights --name width --pth width_head.pt --out ckpt/width     # 16 bins of 10 px: unit='px'
    fsg-jax import-weights --name grconvnet --pth epoch_30_iou_0.97 --out ckpt/grconvnet  # a pickled nn.Module
    fsg-jax import-weights --name ggcnn --pth ggcnn_epoch_23_cornell_statedict.pt --out ckpt/ggcnn
    fsg-jax import-weights --name asgnet --pth asgnet_fold0_resnet50_5shot.pth --out ckpt/asgnet
    fsg-jax import-weights --name resnet50_v2 --pth initmodel/resnet50_v2.pth --out ckpt/resnet50_v2
    fsg-jax import-weights --name asgnet --trunk-only --pth initmodel/resnet50_v2.pth --out ckpt/asgnet_trunk
    fsg-jax import-weights --name asgnet --trunk-only --pth initmodel/resnet101_v2.pth --out ckpt/asgnet101_trunk

The file may be a state dict (plain, ``{'state_dict': ...}``, ``module.``-prefixed) or a whole pickled
``nn.Module`` (``torch.save(model)``, zip or legacy format), read without running code from it
(`torch_pickle.read_torch_file`). The build overrides the weights determine (channel sizes, input and
output channels, dropout) are read from them (`torch_import.infer_overrides`); ``--override`` adds others.

The written folder holds the orbax tree ``{'params', 'batch_stats'}`` (empty sub-trees dropped: orbax
cannot store them) and `META_FILE`, which records the model name and every build override used (read from the
weights or given), so a later reader builds the same model without looking at the weights
(`read_meta`); it is also what marks the folder as ours, the only kind ``--force`` replaces. A released
16-class Width head is recorded with ``unit='px'`` (upstream's bins: 10 px of image opening, >= 150 px in bin
15), which the `Predictor`, `fsg-jax tables` and `fsg-jax predict` decode in (`eval.checkpoints.load_modules`
takes such a folder as that module's).
`load_variables(DIR)` restores the tree with both collections present. JAX is imported only inside `run`.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import sys

from fsg_jax import models
from fsg_jax.data.output_files import (check_replaceable, make_dirs, read_json_object, remove_created, remove_path,
                                       replace_path, temporary_sibling)
from fsg_jax.models import torch_pickle

META_FILE = "import_weights.json"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--name", required=True, help="registry model name (backbone, angle, width, quality, "
                        "asgnet, pfenet, scl, ggcnn, ggcnn2, grconvnet, resnet50_v2, ...)")
    parser.add_argument("--pth", required=True, help="the PyTorch .pth / .pt file: a state dict or a whole pickled "
                        "nn.Module (zip or legacy format); read without running code from it")
    parser.add_argument("--out", required=True, help="output directory of the orbax checkpoint")
    parser.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                        help="a build override, e.g. dtype=bfloat16 or internal_size=256; repeatable. Channel "
                             "sizes, input/output channels and dropout are read from the weights; an override "
                             "that contradicts them is an error")
    parser.add_argument("--force", action="store_true",
                        help=f"replace --out if it is an earlier import-weights output (it holds {META_FILE}); "
                             "anything else is never replaced")
    parser.add_argument("--trunk-only", action="store_true",
                        help="asgnet/pfenet/scl: convert only the ResNet trunk (layer0..4), e.g. from PSPNet's "
                             "resnet50_v2.pth (the ImageNet initialisation)")


def parse_overrides(items: list[str]) -> dict:
    """['num_classes=16', 'dtype=bfloat16'] -> {'num_classes': 16, 'dtype': 'bfloat16'}."""
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--override {item!r}: expected KEY=VALUE")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value  # a bare string such as bfloat16
    return out


def prune_empty(tree):
    """Drop empty dict sub-trees (orbax cannot save them)."""
    if not isinstance(tree, dict):
        return tree
    pruned = {k: prune_empty(v) for k, v in tree.items()}
    return {k: v for k, v in pruned.items() if not (isinstance(v, dict) and not v)}


def save_variables(path: str, variables: dict, meta: dict | None = None, force: bool = False) -> str:
    """Write `variables` and `meta` (`META_FILE`) as the folder `path`, all or nothing: into a temporary
    sibling, then renamed into place. An existing `path` is replaced only with `force` and only when it is an
    earlier output of this function (`check_replaceable`)."""
    import orbax.checkpoint as ocp

    path = os.path.abspath(path)
    check_replaceable(path, "--out", (META_FILE,), force)
    created = make_dirs(os.path.dirname(path))
    tmp = temporary_sibling(path, is_dir=True)
    try:
        os.rmdir(tmp)  # orbax creates the folder itself
        ckpt = ocp.StandardCheckpointer()
        ckpt.save(tmp, prune_empty(variables))
        ckpt.wait_until_finished()
        with open(os.path.join(tmp, META_FILE), "w") as f:
            json.dump({"format": 1, **(meta or {})}, f, indent=1, default=str)
        replace_path(tmp, path)
    except BaseException:
        remove_path(tmp)
        remove_created(created)
        raise
    return path


def _tuples(value):
    if isinstance(value, dict):
        return {k: _tuples(v) for k, v in value.items()}
    return tuple(_tuples(v) for v in value) if isinstance(value, list) else value


def read_meta(path: str) -> dict:
    """`META_FILE` of an import-weights folder (JSON lists back as tuples); {} when it has none."""
    meta = read_json_object(os.path.join(path, META_FILE), "import-weights metadata")
    return {} if meta is None else _tuples(meta)


def load_variables(path: str) -> dict:
    """Restore a checkpoint written by `import-weights` as ``{'params', 'batch_stats'}``."""
    import orbax.checkpoint as ocp

    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(f"{path} (orbax checkpoint directory) does not exist")
    restored = dict(ocp.StandardCheckpointer().restore(path))
    restored.setdefault("params", {})
    restored.setdefault("batch_stats", {})
    return restored


def _plain(value):
    return tuple(_plain(v) for v in value) if isinstance(value, (list, tuple)) else value


def resolve_overrides(name: str, inferred: dict, explicit: dict, what: str) -> dict:
    """`explicit` build overrides on top of the `inferred` ones; an explicit value the weights contradict
    is one ValueError line naming it (`what` names the file)."""
    wrong = [f"{k}={explicit[k]!r} but the weights have {k}={inferred[k]!r}"
             for k in explicit if k in inferred and _plain(explicit[k]) != _plain(inferred[k])]
    if wrong:
        raise ValueError(f"{what}: --override {'; '.join(wrong)} ({name})")
    return {**inferred, **explicit}


def closest_layouts(state_dict: dict, modules=None) -> list[str]:
    """Registry names whose layout fits `state_dict` best (key overlap with the model their rule builds from
    it; more than half); [] when none does. What a file holds, for an error message."""
    from flax.traverse_util import flatten_dict

    from fsg_jax.models import torch_import as ti

    keys, scores = {k for k in torch_pickle.normalise_keys(state_dict) if not k.endswith("num_batches_tracked")}, {}
    for name in ti.LAYOUTS:
        overrides = ti.infer_overrides(name, state_dict, modules)
        if not overrides:
            continue  # its rule does not find its keys
        try:
            variables, _ = ti.template(name, models.build(name, **overrides))
        except Exception:  # noqa: BLE001 - the weights' sizes do not build this model
            continue
        want = {ti.torch_key(c, tuple(p)) for c, *p in flatten_dict(variables)}
        have = set(ti.prepare_state_dict(name, dict.fromkeys(keys)))
        scores[name] = len(want & have) / len(want | have)
    best = max(scores.values(), default=0.0)
    return [n for n, s in scores.items() if s == best and s > 0.5]


def _looks_like(name: str, f, mismatch) -> str:
    """What a file that does not fit --name holds: its pickled class, the registry layouts its keys fit."""
    fits = closest_layouts(f.state_dict, f.modules)
    parts = [f"it holds a pickled {f.class_name}"] if f.class_name else []
    if fits and name not in fits:
        parts.append(f"its keys fit --name {' or '.join(fits)}")
    elif not fits and len(mismatch.problems) > mismatch.model_keys / 2:  # not a few damaged keys of `name`
        parts.append("its keys fit none of the supported layouts")
    return ", ".join(parts)


def import_file(name: str, pth: str, explicit: dict | None = None, trunk_only: bool = False, log=None):
    """(variables, TorchFile, build overrides used, overrides read from the weights) of one upstream file.

    Errors name the file: a mismatch names its first key then a few lines, and what the file holds."""
    from fsg_jax.models import torch_import

    f = torch_pickle.read_torch_file(pth)
    inferred = torch_import.infer_overrides(name, f.state_dict, f.modules, trunk_only=trunk_only)
    overrides = resolve_overrides(name, inferred, explicit or {}, pth)
    try:
        variables = torch_import.convert(name, f.state_dict, trunk_only=trunk_only, log=log, **overrides)
    except torch_import.KeyMismatch as err:
        if inferred and not trunk_only:  # a damaged key misleads the sizes read from it: is the default build closer?
            try:
                torch_import.convert_module(name, models.build(name, **(explicit or {})), f.state_dict)
            except torch_import.KeyMismatch as plain:
                err = plain if len(plain.problems) < len(err.problems) else err
            except ValueError:
                pass
        first, *rest = str(err).split("\n")
        looks = "" if trunk_only else _looks_like(name, f, err)
        raise ValueError("\n".join([f"{pth}: {first}" + (f" ({looks})" if looks else "")] + rest)) from None
    except ValueError as err:
        raise ValueError(f"{pth}: {err}") from None
    return variables, f, overrides, inferred


def run(args: argparse.Namespace) -> int:
    import jax
    import numpy as np

    trunk_only = getattr(args, "trunk_only", False)
    check_replaceable(args.out, "--out", (META_FILE,), args.force)  # before any work
    warn = lambda msg: print(f"warning: {args.pth}: {msg}", file=sys.stderr)  # noqa: E731
    variables, f, overrides, inferred = import_file(args.name, args.pth, parse_overrides(args.override),
                                                    trunk_only, log=warn)
    meta = {"model": {"name": args.name, **overrides}, "trunk_only": trunk_only,
            "source": os.path.abspath(args.pth), "kind": "pickled nn.Module" if f.modules is not None else "state_dict"}
    out = save_variables(args.out, variables, meta, force=args.force)
    n = sum(int(np.prod(np.shape(x))) for x in jax.tree.leaves(variables["params"]))
    read = ", ".join(f"{k}={v!r}" for k, v in inferred.items())
    print(f"{args.name}: {len(f.state_dict)} tensors ({meta['kind']}) from {args.pth} -> {n:,} parameters in {out}"
          + (f"; from the weights: {read}" if read else ""))
    return 0
