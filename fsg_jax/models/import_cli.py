"""`fsg-jax import-weights --name N --pth F --out DIR`: an upstream PyTorch checkpoint -> an orbax checkpoint.

Examples (the released FSG-Net files and the baselines):

    fsg-jax import-weights --name backbone --pth epoch_54_val_error_0.12_statedict.pt --out ckpt/backbone
    fsg-jax import-weights --name width --pth width_head.pt --out ckpt/width     # 16 bins, read from the file
    fsg-jax import-weights --name grconvnet --pth epoch_30_iou_0.97 --out ckpt/grconvnet  # a pickled nn.Module
    fsg-jax import-weights --name ggcnn --pth ggcnn_epoch_23_cornell_statedict.pt --out ckpt/ggcnn
    fsg-jax import-weights --name asgnet --pth asgnet_fold0_resnet50_5shot.pth --out ckpt/asgnet
    fsg-jax import-weights --name resnet50_v2 --pth initmodel/resnet50_v2.pth --out ckpt/resnet50_v2
    fsg-jax import-weights --name asgnet --trunk-only --pth initmodel/resnet50_v2.pth --out ckpt/asgnet_trunk
    fsg-jax import-weights --name asgnet --trunk-only --pth initmodel/resnet101_v2.pth --out ckpt/asgnet101_trunk

The file may be a state dict (plain, ``{'state_dict': ...}``, ``module.``-prefixed) or a whole pickled
``nn.Module`` (``torch.save(model)``, zip or legacy format), read without running code from it
(`torch_import.read_torch_file`). The build overrides the weights determine (channel sizes, input and
output channels, dropout) are read from them (`torch_import.infer_overrides`); ``--override`` adds others.

The written tree is ``{'params', 'batch_stats'}`` (empty sub-trees dropped: orbax cannot store them);
`load_variables(DIR)` restores it with both collections present. JAX is imported only inside `run`.
"""

from __future__ import annotations

import argparse
import ast
import os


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
    parser.add_argument("--force", action="store_true", help="overwrite --out if it exists")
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


def save_variables(path: str, variables: dict, force: bool = False) -> str:
    import orbax.checkpoint as ocp

    path = os.path.abspath(path)
    if os.path.exists(path) and not force:
        raise ValueError(f"{path} (output checkpoint) exists; pass --force to overwrite")
    ckpt = ocp.StandardCheckpointer()
    ckpt.save(path, prune_empty(variables), force=force)
    ckpt.wait_until_finished()
    return path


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


def import_file(name: str, pth: str, explicit: dict | None = None, trunk_only: bool = False):
    """(variables, TorchFile, overrides read from the weights) of one upstream file, as `run` imports it."""
    from fsg_jax.models import torch_import

    f = torch_import.read_torch_file(pth)
    inferred = (torch_import.infer_trunk_overrides(f.state_dict) if trunk_only
                else torch_import.infer_overrides(name, f.state_dict, f.modules))
    overrides = torch_import.resolve_overrides(name, inferred, explicit or {}, pth)
    return torch_import.convert(name, f.state_dict, trunk_only=trunk_only, **overrides), f, inferred


def run(args: argparse.Namespace) -> int:
    import jax
    import numpy as np

    variables, f, inferred = import_file(args.name, args.pth, parse_overrides(args.override),
                                         getattr(args, "trunk_only", False))
    out = save_variables(args.out, variables, force=args.force)
    n = sum(int(np.prod(np.shape(x))) for x in jax.tree.leaves(variables["params"]))
    kind = "pickled nn.Module" if f.modules is not None else "state_dict"
    read = ", ".join(f"{k}={v!r}" for k, v in inferred.items())
    print(f"{args.name}: {len(f.state_dict)} tensors ({kind}) from {args.pth} -> {n:,} parameters in {out}"
          + (f"; from the weights: {read}" if read else ""))
    return 0
