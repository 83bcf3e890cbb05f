"""Import upstream PyTorch `state_dict`s into Flax variables.

Naming convention (all fsg_jax modules follow it): **a Flax module's path, joined with '.', is the PyTorch
module's key prefix**, so ``params['layer1.0']['conv1']['kernel']`` is ``state_dict['layer1.0.conv1.weight']``
transposed OIHW -> HWIO. One generic converter serves every model; a model lists the few leaves that need
another transform (transposed convolutions) in ``overrides``.

Leaf rules: params/kernel <- weight (4-D: (O, I, kh, kw) -> (kh, kw, I, O); 2-D: (O, I) -> (I, O)),
params/bias <- bias, params/scale <- weight (norm affine), batch_stats/mean <- running_mean,
batch_stats/var <- running_var; ``num_batches_tracked`` is ignored.

Files are read by `torch_pickle.read_torch_file`; `infer_overrides` reads the build overrides the weights
determine.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping

import flax.linen as nn
import jax
import numpy as np
from flax.traverse_util import flatten_dict, unflatten_dict

from fsg_jax import models
from fsg_jax.data.bins import UPSTREAM_WIDTH_BINS
from fsg_jax.models import resnet
from fsg_jax.models.conv_transpose import ConvTranspose2d
from fsg_jax.models.torch_pickle import normalise_keys, to_numpy

_LEAF_TO_TORCH = {("params", "kernel"): "weight", ("params", "bias"): "bias", ("params", "scale"): "weight",
                  ("batch_stats", "mean"): "running_mean", ("batch_stats", "var"): "running_var"}
_IGNORED_SUFFIX = "num_batches_tracked"
MAX_PROBLEM_LINES = 5  # a mismatch names its first key, then at most this many lines in all


def conv_transpose_kernel(value: np.ndarray) -> np.ndarray:
    """torch ConvTranspose2d weight (I, O, kh, kw) -> the (kh, kw, I, O) kernel of our `ConvTranspose2d`,
    which flips the kernel in its forward pass (PyTorch's definition): only the axes move."""
    return np.transpose(value, (2, 3, 0, 1))


def torch_key(collection: str, path: tuple[str, ...]) -> str:
    """The PyTorch state_dict key of one Flax leaf: ('layer1.0', 'bn1', 'scale') -> 'layer1.0.bn1.weight'."""
    name = _LEAF_TO_TORCH.get((collection, path[-1]))
    if name is None:
        raise ValueError(f"no PyTorch counterpart for the Flax leaf {collection}/{'/'.join(path)}")
    return ".".join(path[:-1] + (name,))


class KeyMismatch(ValueError):
    """A state dict that does not fit a model: its first offending key first, then a few more lines."""

    def __init__(self, what: str, problems: list[str], model_keys: int):
        self.problems, self.model_keys = problems, model_keys
        more = len(problems) - MAX_PROBLEM_LINES
        lines = [f"state_dict does not match {what}: {problems[0]}"]
        lines += [f"  {p}" for p in problems[1:MAX_PROBLEM_LINES]]
        lines += [f"  ... and {more} more"] if more > 0 else []
        super().__init__("\n".join(lines))


def convert_state_dict(template: Mapping[str, Mapping], state_dict: Mapping[str, Any], *,
                       overrides: Mapping[str, Callable[[np.ndarray], np.ndarray]] | None = None,
                       strict: bool = True, what: str = "model", log: Callable[[str], None] | None = None) -> dict:
    """Fill a Flax variables tree shaped like `template` (e.g. `module.init(...)`) from `state_dict`.

    `overrides` maps a torch key to the transform to use instead of the default one. With `strict`, keys no
    Flax leaf uses are an error too. Missing / unexpected / mis-shaped keys raise one `KeyMismatch`; a
    non-finite tensor a ValueError naming it. `log` is told (one line) about dtype casts.
    """
    overrides = overrides or {}
    sd = {k: v for k, v in state_dict.items() if not k.endswith(_IGNORED_SUFFIX)}
    missing, shapes, casts, out, used = [], [], {}, {}, set()
    for (collection, *path), leaf in flatten_dict(dict(template)).items():
        key = torch_key(collection, tuple(path))
        if key not in sd:
            missing.append(f"missing key: {key}")
            continue
        used.add(key)
        value = to_numpy(sd[key])
        if key in overrides:
            value = overrides[key](value)
        elif collection == "params" and path[-1] == "kernel" and value.ndim in (2, 4):  # OIHW -> HWIO, (O, I) -> (I, O)
            value = value.T if value.ndim == 2 else np.transpose(value, (2, 3, 1, 0))
        if tuple(value.shape) != tuple(np.shape(leaf)):
            shapes.append(f"shape mismatch: {key}: checkpoint {tuple(value.shape)} vs model {tuple(np.shape(leaf))}")
            continue
        dtype = np.dtype(leaf.dtype)  # a jax.ShapeDtypeStruct of an eval_shape template, or an array
        if value.dtype != dtype:
            casts.setdefault(f"{value.dtype} -> {dtype}", []).append(key)
            value = value.astype(dtype)
        if value.dtype.kind in "fcV" and not np.isfinite(value.astype(np.float32) if value.dtype.kind == "V"
                                                         else value).all():
            raise ValueError(f"{key} holds non-finite values (NaN or inf); refusing to import it ({what})")
        out[(collection, *path)] = value
    unexpected = [f"unexpected key: {k}" for k in sorted(set(sd) - used)] if strict else []
    if missing or shapes or unexpected:
        raise KeyMismatch(what, missing + shapes + unexpected, len(used) + len(missing))
    if casts and log is not None:
        log(f"{what}: cast " + "; ".join(f"{len(keys)} {kind} tensor(s) (first {keys[0]})"
                                         for kind, keys in casts.items()))
    return unflatten_dict(out)


def strip_prefix(state_dict: Mapping[str, Any], prefix: str) -> dict[str, Any]:
    """Entries whose key starts with `prefix`, with it removed (e.g. 'backbone_model.' of the FSG-Net heads)."""
    return {k[len(prefix):]: v for k, v in state_dict.items() if k.startswith(prefix)}


# ------------------------------------------------------------------- registry models: convert(name, sd)

# Sub-models the released FSG-Net head files embed: `backbone_model.*` (Angle / Width / Quality) and
# `few_shot_model.*` (Quality), copies of the standalone modules with drifted BatchNorm statistics
# (docs/fidelity.md). A head import ignores them; a backbone / few-shot import of such a file uses them.
EMBEDDED = {"backbone": "backbone_model.", "fss": "few_shot_model."}
TRUNK_NAMES = ("asgnet", "pfenet", "scl")  # the few-shot models with a ResNet trunk (`trunk_only` imports)


def template(name: str, module, inputs: tuple | None = None) -> tuple[dict, dict[str, Any]]:
    """(abstract variables of `module.init`, torch-key overrides for its transposed convolutions).

    `jax.eval_shape` computes nothing; the `ConvTranspose2d` leaves are found by intercepting the modules
    while tracing init.
    """
    inputs = models.example_inputs(name, module) if inputs is None else inputs
    transposed: set[str] = set()

    def record(next_fun, args, kwargs, context):
        if isinstance(context.module, ConvTranspose2d) and context.method_name == "__call__":
            transposed.add(".".join(context.module.scope.path))
        return next_fun(*args, **kwargs)

    with nn.intercept_methods(record):
        variables = jax.eval_shape(lambda: module.init(jax.random.PRNGKey(0), *inputs, train=False))
    variables = {k: v for k, v in variables.items() if k in ("params", "batch_stats")}
    return variables, {f"{p}.weight": conv_transpose_kernel for p in transposed}


def prepare_state_dict(name: str, state_dict: Mapping[str, Any]) -> dict[str, Any]:
    """Released-file quirks, per model: `module.` prefixes, embedded sub-models (see EMBEDDED)."""
    sd = normalise_keys(state_dict)
    if name in models.HEAD_MODULES[1:]:  # angle, width, quality: drop the embedded copies
        return {k: v for k, v in sd.items() if not k.startswith(tuple(EMBEDDED.values()))}
    prefix = EMBEDDED["backbone" if name == "backbone" else "fss"]
    if (name == "backbone" or name in models.FEW_SHOT_NAMES) and any(k.startswith(prefix) for k in sd):
        return strip_prefix(sd, prefix)
    return sd


def convert(name: str, state_dict: Mapping[str, Any], *, strict: bool = True, trunk_only: bool = False,
            log: Callable[[str], None] | None = None, **build_overrides) -> dict:
    """Upstream `state_dict` -> Flax variables ``{'params', 'batch_stats'}`` for registry model `name`:
    ``models.build(name, **infer_overrides(...), **build_overrides)``'s init shapes filled by
    `convert_state_dict`.

    `fsgnet` takes ``{'fss', 'backbone', 'angle', 'width', 'quality'} -> state_dict``. `resnet50_v2` reads
    PSPNet's `resnet50_v2.pth` (`fc.*` dropped); `trunk_only` (asgnet / pfenet / scl) converts only the ResNet
    trunk (layer0..layer4) from such a file or a few-shot checkpoint: upstream's ImageNet initialisation.
    """
    if trunk_only and name not in TRUNK_NAMES:
        raise ValueError(f"trunk_only applies to the few-shot models (asgnet, pfenet, scl), not {name!r}")
    if name == "fsgnet":
        return _convert_fsgnet(state_dict, strict=strict, log=log, **build_overrides)
    inferred = infer_overrides(name, state_dict, trunk_only=trunk_only)
    module = models.build(name, **{**inferred, **build_overrides})
    return convert_module(name, module, state_dict, strict=strict, trunk_only=trunk_only, log=log)


def convert_module(name: str, module, state_dict: Mapping[str, Any], *, strict: bool = True,
                   trunk_only: bool = False, log: Callable[[str], None] | None = None) -> dict:
    """`convert` for an already-built `module` of registry kind `name`."""
    variables, overrides = template(name, module)
    sd = prepare_state_dict(name, state_dict)
    if (trunk_only or getattr(module, "stem_layout", "") == "sequential") and "conv1.weight" in sd:
        sd = resnet.pspnet_to_sequential_keys(sd)  # resnet50_v2.pth's PSPNet stem names -> layer0.N
    if name == "resnet50_v2":
        sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    if trunk_only:
        sd = {k: v for k, v in sd.items() if k.startswith("layer")}
        variables = resnet.trunk_only(variables)
    what = f"{name} ({type(module).__name__}{', trunk only' if trunk_only else ''})"
    out = convert_state_dict(variables, sd, overrides=overrides, strict=strict, what=what, log=log)
    out.setdefault("batch_stats", {})
    return out


def _convert_fsgnet(parts: Mapping[str, Mapping[str, Any]], *, strict: bool = True, log=None,
                    **build_overrides) -> dict:
    missing = [p for p in models.FSGNET_MODULES if p not in parts]
    if missing:
        raise ValueError(f"fsgnet import needs state_dicts for {list(models.FSGNET_MODULES)}; missing {missing}")
    model = models.build("fsgnet", **build_overrides)
    out: dict = {"params": {}, "batch_stats": {}}
    for part in models.FSGNET_MODULES:
        kind = models.fss_name(build_overrides) if part == "fss" else part
        v = convert_module(kind, getattr(model, part).clone(parent=None), parts[part], strict=strict, log=log)
        out["params"][part], out["batch_stats"][part] = v.get("params", {}), v.get("batch_stats", {})
    return out


# ------------------------------------------------------------- build overrides read from the weights


def _dim(sd: Mapping[str, Any], key: str, axis: int) -> int:
    return int(np.shape(sd[key])[axis])


def _attr(modules, path: str, name: str, default=None):
    m = (modules or {}).get(path)
    return m.attributes.get(name, default) if m is not None else default


def _trunk(sd, modules=None) -> dict:
    """A ResNet trunk's blocks per layer (resnet50_v2: 3, 4, 6, 3; resnet101_v2: 3, 4, 23, 3), width and stem
    width, from PSPNet's stem names (conv1, ...) or the few-shot models' (layer0.N)."""
    blocks = [len({k.split(".")[1] for k in sd if k.startswith(f"layer{i}.") and k.endswith(".conv1.weight")})
              for i in range(1, 5)]
    stem = "layer0.0.weight" if "layer0.0.weight" in sd else "conv1.weight"
    return {"layers": tuple(blocks), "width": _dim(sd, "layer1.0.conv1.weight", 0), "stem_width": _dim(sd, stem, 0)}


def _few_shot(reduce_key: str):
    def infer(sd, modules):
        if "conv1.weight" in sd and "layer0.0.weight" not in sd:
            raise KeyError("layer0.0.weight")  # a resnet50_v2.pth trunk file: no few-shot layers to read
        return {**_trunk(sd), "reduce_dim": _dim(sd, reduce_key, 0)}
    return infer


def _unet(levels: tuple[str, ...], in_channels: bool = True):
    def infer(sd, modules):
        f = [_dim(sd, "inc.double_conv.0.weight", 0)]
        f += [_dim(sd, f"{d}.maxpool_conv.1.double_conv.3.weight", 0) for d in levels[:-1]]
        f.append(2 * _dim(sd, f"{levels[-1]}.maxpool_conv.1.double_conv.3.weight", 0))  # bilinear Up: f // 2
        out = {"filters": tuple(f), "num_classes": _dim(sd, "outc.conv.weight", 0)}
        return {"in_channels": _dim(sd, "inc.double_conv.0.weight", 1), **out} if in_channels else out
    return infer


def _width(sd, modules):
    """The Width head's UNet, and the unit of its bins: a 16-class head is upstream's released layout, whose
    bins are 10 px of image opening (>= 150 px in bin 15), so it decodes in 'px' (`fsg_jax.data.bins`)."""
    out = _unet(_DOWN4)(sd, modules)
    return {**out, "unit": "px"} if out["num_classes"] == UPSTREAM_WIDTH_BINS else out


def _grconvnet(sd, modules):
    out = {"in_channels": _dim(sd, "conv1.weight", 1), "filters": _dim(sd, "conv1.weight", 0),
           "num_classes": _dim(sd, "pos_output.weight", 0)}
    if modules is not None:  # dropout lives in the module's attributes, not in the weights
        out["dropout"] = bool(_attr(modules, "", "dropout", False))
        out["dropout_prob"] = float(_attr(modules, "dropout_pos", "p", 0.0))
    return out


def _ggcnn(sd, modules):
    filters = [_dim(sd, f"conv{i}.weight", 0) for i in (1, 2, 3)]
    filters += [_dim(sd, f"convt{i}.weight", 1) for i in (1, 2, 3)]  # ConvTranspose2d weight: (in, out, ...)
    return {"in_channels": _dim(sd, "conv1.weight", 1), "filters": tuple(filters)}


def _ggcnn2(sd, modules):
    decoder, last = ("upsample", "features.18") if "features.18.weight" in sd else ("transpose", "features.16")
    out = {"in_channels": _dim(sd, "features.0.weight", 1), "decoder": decoder,
           "filters": (_dim(sd, "features.0.weight", 0), _dim(sd, "features.5.weight", 0),
                       _dim(sd, "features.10.weight", 0), _dim(sd, f"{last}.weight", 0 if decoder == "upsample" else 1)),
           "l3_kernel": _dim(sd, "features.10.weight", 2)}
    d = [_attr(modules, f"features.{i}", "dilation") for i in (10, 12)]
    if all(d):
        out["dilations"] = (int(d[0][0]), int(d[1][0]))
    return out


_DOWN4 = ("down1", "down2", "down3", "down4")
_INFER = {"grconvnet": _grconvnet, "ggcnn": _ggcnn, "ggcnn2": _ggcnn2,
          "backbone": _unet(_DOWN4), "angle": _unet(_DOWN4), "width": _width,
          "quality": _unet(("down3", "down4"), in_channels=False),
          "asgnet": _few_shot("down_conv.0.weight"), "pfenet": _few_shot("down_query.0.weight"),
          "scl": _few_shot("down_query.0.weight"), "prototype_fss": lambda sd, m: {"filters": _dim(sd, "layer0.0.weight", 0)},
          "resnet50_v2": _trunk}  # resnet101_v2.pth too: its depth is read from the file


def infer_overrides(name: str, state_dict: Mapping[str, Any], modules=None, trunk_only: bool = False) -> dict:
    """The build overrides of registry model `name` that its weights determine (channel sizes, input and
    output channels, decoder kind, a released Width head's unit; dropout and dilations from a pickled module's attributes); with
    `trunk_only`, the ResNet trunk's. {} without a rule or when a key it reads is absent (`convert` names it)."""
    rule = _trunk if trunk_only else _INFER.get(name)
    try:
        return rule(prepare_state_dict(name, state_dict), modules) if rule else {}
    except KeyError:
        return {}


LAYOUTS = tuple(_INFER)  # the registry names whose layout is read from the weights
