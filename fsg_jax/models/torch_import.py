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
``num_batches_tracked`` entries are ignored.

Files (`read_torch_file`): every release layout of the anchors, a state dict (plain, ``{'state_dict': ...}``,
``module.``-prefixed) or a whole pickled ``nn.Module`` (zip or legacy format, read by `torch_pickle`
without running anything from the file). The build overrides the weights determine are read from them
(`infer_overrides`). Nothing here imports torch unless a state-dict file is read.
"""

from __future__ import annotations

import dataclasses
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
    """torch ConvTranspose2d weight (I, O, kh, kw) -> the (kh, kw, I, O) kernel of our `ConvTranspose2d`.

    `fsg_jax.models.conv_transpose.ConvTranspose2d` flips the kernel in its forward pass (PyTorch's
    definition), so the stored kernel is the torch weight element for element, only the axes move.
    (Verified against torch.nn.ConvTranspose2d in tests/models/test_torch_import.py. The earlier
    (kh, kw, O, I) layout targeted flax's `ConvTranspose(transpose_kernel=True)`, whose padding argument
    has lax rather than PyTorch semantics; we do not use it.)
    """
    return np.transpose(value, (2, 3, 0, 1))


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
            # `leaf` may be a jax.ShapeDtypeStruct (an eval_shape template): use its dtype, not np.asarray's.
            dtype = leaf.dtype if hasattr(leaf, "dtype") else np.asarray(leaf).dtype
            flat_out[path] = value.astype(dtype)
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


@dataclasses.dataclass(frozen=True)
class TorchFile:
    """What a `.pth` file holds: its flat state dict, and for a pickled `nn.Module` its module tree."""

    state_dict: dict[str, np.ndarray]
    modules: dict[str, Any] | None = None  # {module path: torch_pickle.PickledModule}; None for a state dict


def _torch_load_safe(path: str, names: set[str]) -> Any:
    """``torch.load(weights_only=True)``; its refusals as one line naming the globals the scan found."""
    from fsg_jax.models import torch_pickle

    try:
        import torch
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("reading .pth state dicts needs PyTorch: pip install 'fsg_jax[torch]'") from err
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        unknown = sorted(n for n in names if n not in torch_pickle.REBUILD_GLOBALS)
        if unknown:
            raise torch_pickle.refusal(path, unknown) from None
        lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
        raise ValueError(f"{path} is not a readable PyTorch checkpoint: "
                         f"{lines[0] if lines else type(err).__name__}") from None


def read_torch_file(path: str | os.PathLike) -> TorchFile:
    """Read a `.pth` / `.pt` file of any release layout without running code from it.

    Layouts: a state dict, ``{'state_dict': ...}`` (ASGNet / PFENet), DataParallel ``module.`` prefixes,
    and a whole pickled ``nn.Module`` (``torch.save(model)``, zip or legacy format; GR-ConvNet, GG-CNN),
    which `torch_pickle` reads with inert stand-ins for its classes. State dicts go through
    ``torch.load(weights_only=True)`` (needs the optional extra ``pip install 'fsg_jax[torch]'``).
    Refused globals and unreadable files raise a one-line ValueError naming the file.
    """
    from fsg_jax.models import torch_pickle

    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (PyTorch checkpoint) does not exist")
    try:
        names = torch_pickle.pickle_globals(path)
    except OSError as err:
        raise ValueError(f"{path} is not a readable PyTorch checkpoint: {err}") from None
    if torch_pickle.module_classes(names) or any(n.startswith("<") for n in names):
        obj = torch_pickle.load_module_file(path)
    else:
        obj = _torch_load_safe(path, names)
    wrapped = obj.get("state_dict") if isinstance(obj, Mapping) else None
    if isinstance(wrapped, (Mapping, torch_pickle.StandIn)):  # {'state_dict': ..., 'epoch': ...}
        obj = wrapped
    modules = None
    if isinstance(obj, torch_pickle.StandIn):
        obj, modules = torch_pickle.module_tree(obj)
    if not isinstance(obj, Mapping):
        raise ValueError(f"{path} holds a {type(obj).__name__}, neither a state_dict nor a pickled nn.Module")
    out = {}
    for key, value in obj.items():
        if not isinstance(key, str) or not (hasattr(value, "shape") or hasattr(value, "detach")):
            raise ValueError(f"{path}: entry {key!r} is a {type(value).__name__}, not a tensor; not a state_dict")
        out[key[len("module."):] if key.startswith("module.") else key] = to_numpy(value)
    if modules is not None and any(k.startswith("module.") for k in modules if k):
        modules = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in modules.items()}
    return TorchFile(out, modules)


def load_torch_checkpoint(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The flat {key: numpy array} state dict of a `.pth` / `.pt` file (`read_torch_file`)."""
    return read_torch_file(path).state_dict


# --------------------------------------------------------------------------------------------------------
# Registry-level conversion: convert(name, state_dict, **build_overrides)
# --------------------------------------------------------------------------------------------------------

# Sub-models that the released FSG-Net head checkpoints embed (the head module holds them as attributes):
# the Angle / Width / Quality files carry `backbone_model.*`, the Quality file also `few_shot_model.*`.
# They are copies of the standalone modules (with BatchNorm statistics drifted by upstream's train-mode
# "frozen" modules, docs/fidelity.md), so a head import ignores them; import the backbone and the
# few-shot module from their own files (or pass strip_prefix(sd, 'backbone_model.') explicitly).
EMBEDDED_PREFIXES = ("backbone_model.", "few_shot_model.")
_HEAD_NAMES = ("angle", "width", "quality")
_FEW_SHOT_NAMES = ("asgnet", "pfenet", "scl", "prototype_fss")
EXAMPLE_SIZE = 65  # any size works for parameter shapes; 65 satisfies ASGNet's (H - 1) % 8 == 0


def example_inputs(name: str, module) -> tuple:
    """Dummy inputs (jnp zeros) for `module.init` of registry model `name` (shapes only matter)."""
    import jax.numpy as jnp

    if hasattr(module, "example_inputs"):  # a module may declare its own
        return tuple(module.example_inputs())
    s = EXAMPLE_SIZE
    z = lambda *shape, dtype=jnp.float32: jnp.zeros(shape, dtype)  # noqa: E731
    cin = getattr(module, "in_channels", None)
    if name == "backbone":
        return (z(1, s, s, cin),)
    if name in ("angle", "width"):
        return (z(1, s, s, 1), z(1, s, s, cin - 1))
    if name == "quality":
        return (z(1, s, s, 2), z(1, s, s, 2))
    if name in ("ggcnn", "ggcnn2", "grconvnet"):
        return (z(1, 96, 96, cin),)
    if name in _FEW_SHOT_NAMES or name == "fsgnet":
        k = int(getattr(module, "shots", 1) or 1)
        fs = (z(1, s, s, 3), z(1, k, s, s, 3), z(1, k, s, s), z(1, k, 5, 2, dtype=jnp.int32))
        return fs if name != "fsgnet" else (fs[0], z(1, s, s, 1)) + fs[1:]
    if name == "resnet50_v2":
        return (z(1, s, s, 3),)
    raise ValueError(f"no example inputs for model {name!r}")


def template(name: str, module, inputs: tuple | None = None) -> tuple[dict, dict[str, Any]]:
    """(abstract variables of `module.init`, torch-key overrides for its transposed convolutions).

    `jax.eval_shape` computes nothing. The ConvTranspose2d leaves are found by intercepting the modules
    while tracing init, so any model using `fsg_jax.models.conv_transpose.ConvTranspose2d` is handled.
    """
    import flax.linen as nn
    import jax

    from fsg_jax.models.conv_transpose import ConvTranspose2d

    inputs = example_inputs(name, module) if inputs is None else inputs
    transposed: set[str] = set()

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, ConvTranspose2d) and context.method_name == "__call__":
            transposed.add(".".join(context.module.scope.path))
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        variables = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *inputs, train=False))
    variables = {k: v for k, v in variables.items() if k in ("params", "batch_stats")}
    overrides = {f"{p}.weight": conv_transpose_kernel for p in transposed}
    return variables, overrides


def prepare_state_dict(name: str, state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """Released-file quirks, per model: `module.` prefixes, embedded sub-models (see EMBEDDED_PREFIXES)."""
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in state_dict.items()}
    if name in _HEAD_NAMES:
        return without_prefixes(sd, EMBEDDED_PREFIXES)
    if name == "backbone" and any(k.startswith("backbone_model.") for k in sd):
        return strip_prefix(sd, "backbone_model.")  # the backbone embedded in a head file
    if name in _FEW_SHOT_NAMES and any(k.startswith("few_shot_model.") for k in sd):
        return strip_prefix(sd, "few_shot_model.")  # the few-shot module embedded in a Quality head file
    return sd


def convert(name: str, state_dict: Mapping[str, Any], *, strict: bool = True, trunk_only: bool = False,
            **build_overrides) -> dict:
    """Upstream `state_dict` -> Flax variables ``{'params', 'batch_stats'}`` for registry model `name`.

    Builds ``fsg_jax.models.build(name, **build_overrides)`` (the sizes `infer_overrides` reads from
    `state_dict` fill in the overrides not given, so ``convert('grconvnet', sd)`` builds the file's
    channel size; a given override wins and a contradiction shows up as shape mismatches), takes its
    init's shapes as the template and
    converts with `convert_state_dict`; any missing / unexpected / mis-shaped key raises one ValueError
    listing all of them. A module class may define ``torch_overrides() -> {torch_key: fn}`` and
    ``prepare_torch_state_dict(sd) -> sd`` for model-specific quirks.

    `fsgnet` takes a mapping ``{'fss', 'backbone', 'angle', 'width', 'quality'} -> state_dict`` (each part
    converted as its own registry name; the few-shot part as `build_overrides['fss_name']`, default 'asgnet').

    `resnet50_v2` reads PSPNet's `resnet50_v2.pth` as it is (its `fc.*` classifier is dropped; with
    ``stem_layout='sequential'`` the stem keys are renamed to `layer0.N`). `trunk_only=True` (few-shot
    models) converts only the ResNet trunk ('layer0'..'layer4' entries of the variables) from either a
    `resnet50_v2.pth`-style file or a full few-shot checkpoint: the ImageNet initialisation of upstream's
    training, to be merged into the model's variables.
    """
    from fsg_jax import models

    if name == "fsgnet":
        if trunk_only:
            raise ValueError("trunk_only applies to the few-shot models (asgnet, pfenet, scl), not fsgnet")
        return _convert_fsgnet(state_dict, strict=strict, **build_overrides)
    inferred = infer_trunk_overrides(state_dict) if trunk_only else infer_overrides(name, state_dict)
    module = models.build(name, **{**inferred, **build_overrides})
    return convert_module(name, module, state_dict, strict=strict, trunk_only=trunk_only)


def convert_module(name: str, module, state_dict: Mapping[str, Any], *, strict: bool = True,
                   trunk_only: bool = False) -> dict:
    """`convert` for an already-built `module` of registry kind `name`."""
    from fsg_jax.models import resnet

    variables, overrides = template(name, module)
    sd = prepare_state_dict(name, state_dict)
    if name == "resnet50_v2":
        if getattr(module, "stem_layout", "pspnet") == "sequential":
            sd = resnet.pspnet_to_sequential_keys(sd)
        else:
            sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    if trunk_only:
        if name not in ("asgnet", "pfenet", "scl"):
            raise ValueError(f"trunk_only applies to the few-shot models (asgnet, pfenet, scl), not {name!r}")
        if "conv1.weight" in sd:  # resnet50_v2.pth: PSPNet stem names
            sd = resnet.pspnet_to_sequential_keys(sd)
        sd = {k: v for k, v in sd.items() if k.startswith("layer")}
        variables = resnet.trunk_only(variables)
    if hasattr(module, "prepare_torch_state_dict"):
        sd = module.prepare_torch_state_dict(sd)
    if hasattr(module, "torch_overrides"):
        overrides.update(module.torch_overrides())
    what = f"{name} ({type(module).__name__}{', trunk only' if trunk_only else ''})"
    out = convert_state_dict(variables, sd, overrides=overrides, strict=strict, what=what)
    out.setdefault("batch_stats", {})
    return out


def _convert_fsgnet(parts: Mapping[str, Mapping[str, Any]], *, strict: bool = True, **build_overrides) -> dict:
    from fsg_jax import models

    expected = ("fss", "backbone", "angle", "width", "quality")
    missing = [p for p in expected if p not in parts]
    if missing:
        raise ValueError(f"fsgnet import needs state_dicts for {list(expected)}; missing {missing}")
    model = models.build("fsgnet", **build_overrides)
    fss_name = build_overrides.get("fss_name", "asgnet")
    out: dict = {"params": {}, "batch_stats": {}}
    for part in expected:
        kind = fss_name if part == "fss" else part
        v = convert_module(kind, getattr(model, part).clone(parent=None), parts[part], strict=strict)
        out["params"][part] = v.get("params", {})
        out["batch_stats"][part] = v.get("batch_stats", {})
    return out


# --------------------------------------------------------------------------------------------------------
# Build overrides read from the weights: infer_overrides(name, state_dict, modules) / resolve_overrides
# --------------------------------------------------------------------------------------------------------


def _dim(sd: Mapping[str, Any], key: str, axis: int) -> int:
    v = sd[key]
    return int((v.shape if hasattr(v, "shape") else np.shape(v))[axis])


def _blocks(sd: Mapping[str, Any], layer: str) -> int:
    return len({k.split(".")[1] for k in sd if k.startswith(f"{layer}.") and k.endswith(".conv1.weight")})


def _attr(modules, path: str, name: str, default=None):
    m = (modules or {}).get(path)
    return m.attributes.get(name, default) if m is not None else default


def _infer_grconvnet(sd, modules):
    out = {"in_channels": _dim(sd, "conv1.weight", 1), "filters": _dim(sd, "conv1.weight", 0),
           "num_classes": _dim(sd, "pos_output.weight", 0)}
    if modules is not None:  # dropout lives in the module's attributes, not in the weights
        out["dropout"] = bool(_attr(modules, "", "dropout", False))
        out["dropout_prob"] = float(_attr(modules, "dropout_pos", "p", 0.0))
    return out


def _infer_ggcnn(sd, modules):
    filters = [_dim(sd, f"conv{i}.weight", 0) for i in (1, 2, 3)]
    filters += [_dim(sd, f"convt{i}.weight", 1) for i in (1, 2, 3)]  # ConvTranspose2d weight: (in, out, ...)
    return {"in_channels": _dim(sd, "conv1.weight", 1), "filters": tuple(filters)}


def _infer_ggcnn2(sd, modules):
    decoder, last = ("upsample", "features.18") if "features.18.weight" in sd else ("transpose", "features.16")
    last_out = _dim(sd, f"{last}.weight", 0 if decoder == "upsample" else 1)
    out = {"in_channels": _dim(sd, "features.0.weight", 1), "decoder": decoder,
           "filters": (_dim(sd, "features.0.weight", 0), _dim(sd, "features.5.weight", 0),
                       _dim(sd, "features.10.weight", 0), last_out),
           "l3_kernel": _dim(sd, "features.10.weight", 2)}
    d = [_attr(modules, f"features.{i}", "dilation") for i in (10, 12)]
    if all(d):
        out["dilations"] = (int(d[0][0]), int(d[1][0]))
    return out


def _infer_unet(sd, modules, levels):
    f = [_dim(sd, "inc.double_conv.0.weight", 0)]
    f += [_dim(sd, f"{d}.maxpool_conv.1.double_conv.3.weight", 0) for d in levels[:-1]]
    f.append(2 * _dim(sd, f"{levels[-1]}.maxpool_conv.1.double_conv.3.weight", 0))  # bilinear Up: f_last // 2
    return {"in_channels": _dim(sd, "inc.double_conv.0.weight", 1), "filters": tuple(f),
            "num_classes": _dim(sd, "outc.conv.weight", 0)}


def _infer_trunk(sd, modules=None):
    """The ResNet trunk's sizes: blocks per layer (resnet50_v2: 3, 4, 6, 3; resnet101_v2: 3, 4, 23, 3), width
    and stem width, from PSPNet's stem names (conv1, ...) or the few-shot models' (layer0.N)."""
    sd = {(k[len("module."):] if k.startswith("module.") else k): v for k, v in sd.items()}
    stem = "layer0.0.weight" if "layer0.0.weight" in sd else "conv1.weight"
    return {"layers": tuple(_blocks(sd, f"layer{i}") for i in range(1, 5)),
            "width": _dim(sd, "layer1.0.conv1.weight", 0), "stem_width": _dim(sd, stem, 0)}


def infer_trunk_overrides(state_dict: Mapping[str, Any]) -> dict:
    """`_infer_trunk` of a file (the overrides of a ``trunk_only`` import); {} when a key is absent."""
    try:
        return _infer_trunk(state_dict)
    except KeyError:
        return {}


def _infer_few_shot(sd, modules, reduce_key):
    stem = "layer0.0.weight" if "layer0.0.weight" in sd else "conv1.weight"
    return {"layers": tuple(_blocks(sd, f"layer{i}") for i in range(1, 5)),
            "width": _dim(sd, "layer1.0.conv1.weight", 0), "stem_width": _dim(sd, stem, 0),
            "reduce_dim": _dim(sd, reduce_key, 0)}


_INFER = {
    "grconvnet": _infer_grconvnet,
    "ggcnn": _infer_ggcnn,
    "ggcnn2": _infer_ggcnn2,
    "backbone": lambda sd, m: _infer_unet(sd, m, ("down1", "down2", "down3", "down4")),
    "angle": lambda sd, m: _infer_unet(sd, m, ("down1", "down2", "down3", "down4")),
    "width": lambda sd, m: _infer_unet(sd, m, ("down1", "down2", "down3", "down4")),
    "quality": lambda sd, m: {k: v for k, v in _infer_unet(sd, m, ("down3", "down4")).items() if k != "in_channels"},
    "asgnet": lambda sd, m: _infer_few_shot(sd, m, "down_conv.0.weight"),
    "pfenet": lambda sd, m: _infer_few_shot(sd, m, "down_query.0.weight"),
    "scl": lambda sd, m: _infer_few_shot(sd, m, "down_query.0.weight"),
    "prototype_fss": lambda sd, m: {"filters": _dim(sd, "layer0.0.weight", 0)},
    "resnet50_v2": _infer_trunk,  # resnet101_v2.pth too: its depth is read from the file
}


def infer_overrides(name: str, state_dict: Mapping[str, Any], modules=None) -> dict:
    """The build overrides of registry model `name` that its weights determine (channel sizes, input and
    output channels, decoder kind; dropout and dilations from a pickled module's attributes).

    Returns {} for models without a rule, or when a key a rule reads is absent (then `convert` lists the
    missing keys). `state_dict` is the file's, before `prepare_state_dict`.
    """
    fn = _INFER.get(name)
    if fn is None:
        return {}
    sd = prepare_state_dict(name, state_dict)
    if name in ("asgnet", "pfenet", "scl") and "conv1.weight" in sd and "layer0.0.weight" not in sd:
        return {}  # a resnet50_v2.pth trunk file (trunk_only): no few-shot layers to read
    try:
        return fn(sd, modules)
    except KeyError:
        return {}


def _same(a: Any, b: Any) -> bool:
    if isinstance(a, (list, tuple)) or isinstance(b, (list, tuple)):
        return isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)) and len(a) == len(b) and all(
            _same(x, y) for x, y in zip(a, b))
    return a == b


def resolve_overrides(name: str, inferred: Mapping[str, Any], explicit: Mapping[str, Any], what: str) -> dict:
    """`explicit` build overrides on top of the `inferred` ones; an explicit value the weights contradict
    is one ValueError line naming it (`what` names the file)."""
    wrong = [f"{k}={explicit[k]!r} but the weights have {k}={inferred[k]!r}"
             for k in explicit if k in inferred and not _same(explicit[k], inferred[k])]
    if wrong:
        raise ValueError(f"{what}: --override {'; '.join(wrong)} ({name})")
    return {**inferred, **explicit}


def infer_overrides_from_variables(name: str, variables: Mapping[str, Mapping]) -> dict:
    """`infer_overrides` of already imported Flax variables (an `import-weights` checkpoint): each leaf's
    shape is taken back to its PyTorch layout, then the same rules apply."""
    from fsg_jax import models

    _, transposed = template(name, models.build(name))  # which torch keys are ConvTranspose2d weights
    shapes = {}
    for collection, tree in variables.items():
        if collection not in ("params", "batch_stats"):
            continue
        for path, leaf in _flatten(tree).items():
            key, shape = torch_key(collection, path), tuple(np.shape(leaf))
            if key in transposed:  # (kh, kw, I, O) <- torch (I, O, kh, kw)
                shape = (shape[2], shape[3], shape[0], shape[1])
            elif collection == "params" and path[-1] == "kernel" and len(shape) in (2, 4):
                shape = shape[::-1] if len(shape) == 2 else (shape[3], shape[2], shape[0], shape[1])
            shapes[key] = _ShapeOnly(shape)
    return infer_overrides(name, shapes)


@dataclasses.dataclass(frozen=True)
class _ShapeOnly:
    """An array's shape, all `infer_overrides` reads."""

    shape: tuple
