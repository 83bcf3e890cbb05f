"""Import upstream PyTorch `state_dict`s into Flax variables.

Naming convention (all fsg_jax modules follow it): **a Flax module's path, joined with '.', is the PyTorch
module's key prefix**. Flax accepts names such as ``'layer1.0'`` or ``'0'``, so ``params['layer1.0']['conv1']
['kernel']`` is ``state_dict['layer1.0.conv1.weight']`` transposed OIHW -> HWIO. With that convention one
generic converter serves every model; a model only lists the few leaves that need another transform
(transposed convolutions, for instance) in ``overrides``.

Leaf rules:
  params/kernel  4-D  <- weight (O, I, kh, kw) -> (kh, kw, I, O)
  params/kernel  2-D  <- weight (O, I) -> (I, O)                      (nn.Dense)
  params/bias         <- bias
  params/scale        <- weight                                      (BatchNorm / GroupNorm affine)
  batch_stats/mean    <- running_mean
  batch_stats/var     <- running_var
``num_batches_tracked`` entries are ignored. Nothing here imports torch unless a file is read.
"""

from __future__ import annotations

import os
from typing import Any, Callable, Mapping

import numpy as np

_LEAF_TO_TORCH = {
    ("params", "kernel"): "weight",
    ("params", "bias"): "bias",
    ("params", "scale"): "weight",
    ("batch_stats", "mean"): "running_mean",
    ("batch_stats", "var"): "running_var",
}
_IGNORED_SUFFIXES = ("num_batches_tracked",)


def to_numpy(value: Any) -> np.ndarray:
    """A torch tensor or array-like as a float32/int numpy array (no torch import needed)."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    arr = np.asarray(value)
    return arr.astype(np.float32) if arr.dtype.kind == "f" else arr


def default_transform(collection: str, leaf: str, value: np.ndarray) -> np.ndarray:
    """Torch layout -> Flax layout for one leaf (see the module docstring)."""
    if collection == "params" and leaf == "kernel":
        if value.ndim == 4:
            return np.transpose(value, (2, 3, 1, 0))
        if value.ndim == 2:
            return value.T
    return value


def conv_transpose_kernel(value: np.ndarray) -> np.ndarray:
    """torch ConvTranspose2d weight (I, O, kh, kw) -> the HWIO kernel of `nn.ConvTranspose(transpose_kernel=True)`.

    With ``transpose_kernel=True`` flax flips the kernel spatially and swaps in/out itself, exactly like
    PyTorch's gradient-of-conv definition, so only the axis order changes: (kh, kw, O, I).
    """
    return np.transpose(value, (2, 3, 1, 0))


def _flatten(tree: Mapping, prefix: tuple = ()) -> dict[tuple, Any]:
    out = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(_flatten(value, prefix + (key,)))
        else:
            out[prefix + (key,)] = value
    return out


def _unflatten(flat: Mapping[tuple, Any]) -> dict:
    out: dict = {}
    for path, value in flat.items():
        node = out
        for key in path[:-1]:
            node = node.setdefault(key, {})
        node[path[-1]] = value
    return out


def torch_key(collection: str, path: tuple[str, ...]) -> str:
    """The PyTorch state_dict key of one Flax leaf: ('layer1.0', 'bn1', 'scale') -> 'layer1.0.bn1.weight'."""
    leaf = path[-1]
    try:
        name = _LEAF_TO_TORCH[(collection, leaf)]
    except KeyError:
        raise ValueError(f"no PyTorch counterpart for the Flax leaf {collection}/{'/'.join(path)}") from None
    return ".".join(path[:-1] + (name,))


def convert_state_dict(
    template: Mapping[str, Mapping],
    state_dict: Mapping[str, Any],
    *,
    overrides: Mapping[str, Callable[[np.ndarray], np.ndarray]] | None = None,
    strict: bool = True,
    what: str = "model",
) -> dict:
    """Fill a Flax variables tree shaped like `template` (e.g. `module.init(...)`) from `state_dict`.

    `overrides` maps a torch key to the transform to use instead of the default one. With `strict`, keys of
    `state_dict` that no Flax leaf uses are an error too. Every missing, unexpected or mis-shaped key is
    listed in one ValueError.
    """
    overrides = dict(overrides or {})
    sd = {k: v for k, v in state_dict.items() if not k.endswith(_IGNORED_SUFFIXES)}
    used: set[str] = set()
    missing, shape_errors = [], []
    converted: dict[str, dict] = {}
    for collection, tree in template.items():
        flat_out = {}
        for path, leaf in _flatten(tree).items():
            key = torch_key(collection, path)
            if key not in sd:
                missing.append(key)
                continue
            used.add(key)
            value = to_numpy(sd[key])
            fn = overrides.get(key)
            value = fn(value) if fn is not None else default_transform(collection, path[-1], value)
            if tuple(value.shape) != tuple(np.shape(leaf)):
                shape_errors.append(f"{key}: checkpoint {tuple(value.shape)} vs model {tuple(np.shape(leaf))}")
                continue
            flat_out[path] = value.astype(np.asarray(leaf).dtype)
        converted[collection] = _unflatten(flat_out)
    unexpected = sorted(set(sd) - used) if strict else []
    if missing or unexpected or shape_errors:
        lines = [f"state_dict does not match {what}:"]
        lines += [f"  missing key: {k}" for k in missing]
        lines += [f"  unexpected key: {k}" for k in unexpected]
        lines += [f"  shape mismatch: {s}" for s in shape_errors]
        raise ValueError("\n".join(lines))
    return converted


def strip_prefix(state_dict: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """Entries whose key starts with `prefix`, with it removed (e.g. 'backbone_model.' of the FSG-Net heads)."""
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


def without_prefixes(state_dict: Mapping[str, Any], prefixes: tuple[str, ...]) -> dict[str, Any]:
    """Entries whose key starts with none of `prefixes` (drops embedded sub-models)."""
    return {k: v for k, v in state_dict.items() if not k.startswith(prefixes)}


def load_torch_checkpoint(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a `.pth` / `.pt` file safely (`weights_only=True`) into a flat {key: numpy array} dict.

    Handles the released files as they are: `{'state_dict': ...}` wrappers (ASGNet / PFENet) and
    DataParallel `module.` prefixes. Needs the optional extra: `pip install 'fsg_jax[torch]'`.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (PyTorch checkpoint) does not exist")
    try:
        import torch
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("reading .pth files needs PyTorch: pip install 'fsg_jax[torch]'") from err
    try:
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        raise ValueError(f"{path} is not a readable PyTorch checkpoint (weights_only=True): {err}") from err
    if isinstance(obj, Mapping) and "state_dict" in obj and isinstance(obj["state_dict"], Mapping):
        obj = obj["state_dict"]
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path} holds a {type(obj).__name__}, not a state_dict")
    out = {}
    for key, value in obj.items():
        if key.startswith("module."):
            key = key[len("module."):]
        out[key] = to_numpy(value)
    return out
