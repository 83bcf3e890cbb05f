"""Flax Linen modules of FSG-Net, its few-shot modules and the planar-grasp baselines (NHWC).

`build(name, **overrides)` is the one way to make a module by name; every module is then called as
``module.apply(variables, *inputs, train=False)``. Modules are imported lazily, inside `build`. `build`
passes each module that has such a field the ops of `fsg_jax.models.cpu` (``conv``, ``norm``,
``map_images``): the plain ops, except where a program is lowered for the CPU; an override replaces them
(``conv=flax.linen.Conv`` gives the plain one everywhere).

| name          | class                                   | inputs (NHWC)                                   | output |
|---------------|-----------------------------------------|-------------------------------------------------|--------|
| backbone      | fsgnet.Backbone                         | depth (B,H,W,1)                                 | (B,H,W,2) logits |
| angle         | fsgnet.Angle                            | depth (B,H,W,1), backbone logits (B,H,W,2)      | (B,H,W,18) logits |
| width         | fsgnet.Width (15 mm bins; 16 px upstream) | depth, backbone logits                        | (B,H,W,15) logits |
| quality       | fsgnet.Quality                          | backbone logits, few-shot logits (B,H,W,2)      | (B,H,W,1) |
| asgnet        | asgnet.ASGNet                           | query, supports, support_masks, seeds           | (B,H,W,2) logits |
| pfenet / scl  | pfenet.PFENet / scl.SCLPFENet           | same                                            | same |
| prototype_fss | prototype_fss.PrototypeFSS (tiny)       | same                                            | same |
| ggcnn/ggcnn2  | ggcnn.GGCNN / GGCNN2                    | depth (B,H,W,1)                                 | dict pos/cos/sin/width |
| grconvnet     | grconvnet.GRConvNet                     | [depth, RGB] (B,H,W,4)                          | dict pos/cos/sin/width |
| resnet50_v2   | resnet.ResNet (deep stem, dilated)      | RGB (B,H,W,3)                                   | features |
| fsgnet        | fsgnet.FSGNet                           | rgb, depth, supports, masks, seeds              | dict of maps |

Common overrides (where the class has the field): ``num_classes``, ``filters``, ``in_channels``,
``internal_size``, ``dtype`` ('float32' / 'bfloat16' or a dtype). `fsgnet` takes the names of an
experiment's ``config.model`` section: ``fss_name`` (a few-shot registry name, default 'asgnet'), ``fss``
(its overrides) and per-part dicts ``backbone``, ``angle``, ``width``, ``quality``; plus
``dtype``, ``internal_size`` (Backbone and Quality) and ``width_classes`` (Width's bins).
`build_modules(section, names)` builds named modules from such a section (a config's, or a checkpoint's
meta['model']).
"""

from __future__ import annotations

import dataclasses
import importlib
from typing import Any

# name -> ("module:Class", default overrides). Upstream-compatible defaults unless noted.
REGISTRY: dict[str, tuple[str, dict]] = {
    "backbone": ("fsg_jax.models.fsgnet:Backbone", {}),
    "angle": ("fsg_jax.models.fsgnet:Angle", {}),
    "width": ("fsg_jax.models.fsgnet:Width", {}),
    "quality": ("fsg_jax.models.fsgnet:Quality", {}),
    "asgnet": ("fsg_jax.models.asgnet:ASGNet", {}),
    "pfenet": ("fsg_jax.models.pfenet:PFENet", {}),
    "scl": ("fsg_jax.models.scl:SCLPFENet", {}),
    "prototype_fss": ("fsg_jax.models.prototype_fss:PrototypeFSS", {}),
    "ggcnn": ("fsg_jax.models.ggcnn:GGCNN", {}),
    "ggcnn2": ("fsg_jax.models.ggcnn:GGCNN2", {}),
    "grconvnet": ("fsg_jax.models.grconvnet:GRConvNet", {}),
    "resnet50_v2": ("fsg_jax.models.resnet:ResNet", {}),
    "fsgnet": ("fsg_jax.models.fsgnet:FSGNet", {}),
}
FEW_SHOT_NAMES = ("asgnet", "pfenet", "scl", "prototype_fss")
DEFAULT_FSS = "asgnet"  # FSG-Net's few-shot module (the paper's) when a model section names none
HOST_SEEDS = ("asgnet",)  # few-shot modules whose support seeds are placed on the host (`fsg_jax.data.seeds`)
# The sub-trees of the variables: FSG-Net's five modules, then the class-agnostic Table II baselines. A
# module's index in MODULES is fixed (its init and dropout rngs are folded in with it).
FSGNET_MODULES = ("fss", "backbone", "angle", "width", "quality")
HEAD_MODULES = FSGNET_MODULES[1:]  # FSG-Net's grasp heads, wired by `FSGNet.heads`
BASELINE_MODULES = ("ggcnn", "grconvnet")
MODULES = FSGNET_MODULES + BASELINE_MODULES
GRASP_NETWORKS = ("ggcnn", "ggcnn2", "grconvnet")  # the standalone planar-grasp networks (`fsg_jax.baselines`)
# The model kinds of the evaluation, `predict` and the simulator, and the modules each runs
# (`fsg_jax.inference.maps_fn`); FSS_KIND is the few-shot module alone (the FSS table: no grasp heads).
FSS_KIND = "fss"
MODULES_OF_KIND = {"fsgnet": FSGNET_MODULES, "backbone_fss": FSGNET_MODULES[:-1], "ggcnn_fss": ("fss", "ggcnn"),
                   "grconvnet_fss": ("fss", "grconvnet"), FSS_KIND: ("fss",)}
KINDS = tuple(k for k in MODULES_OF_KIND if k != FSS_KIND)  # the kinds that return a grasp
# {field: op} that `build` passes to every module with that field
DEFAULT_OPS = "fsg_jax.models.cpu:OPS"
EXAMPLE_SIZE = 65  # parameter shapes do not depend on the image size; 65 satisfies ASGNet's (H - 1) % 8 == 0


def resolve_dtype(dtype: Any):
    """'float32' / 'bfloat16' / 'float16' or a dtype -> a jnp dtype."""
    import jax.numpy as jnp

    if isinstance(dtype, str):
        try:
            return {"float32": jnp.float32, "bfloat16": jnp.bfloat16, "float16": jnp.float16}[dtype]
        except KeyError:
            raise ValueError(f"dtype must be 'float32', 'bfloat16' or 'float16', got {dtype!r}") from None
    return dtype


def example_inputs(name: str, module, size: int = EXAMPLE_SIZE, shots: int | None = None,
                   max_sp: int | None = None) -> tuple:
    """Zero inputs (batch 1, `size` square) of ``module.init`` for registry model or module slot `name`
    (the table above; only their shapes matter). `shots` / `max_sp` default to the module's, or 1."""
    import jax.numpy as jnp

    z = lambda *shape, dtype=jnp.float32: jnp.zeros(shape, dtype)  # noqa: E731
    s, cin = size, getattr(module, "in_channels", None)
    if name in ("backbone", "resnet50_v2", *BASELINE_MODULES, "ggcnn2"):  # depth, [depth, RGB] or RGB
        return (z(1, s, s, cin or 3),)
    if name in ("angle", "width"):  # depth, backbone logits
        return (z(1, s, s, 1), z(1, s, s, cin - 1))
    if name == "quality":  # backbone logits, few-shot logits
        return (z(1, s, s, 2), z(1, s, s, 2))
    if name in ("fss", "fsgnet", *FEW_SHOT_NAMES):  # query (fsgnet: + depth), supports, masks, seeds
        k = shots or getattr(module, "shots", None) or 1
        sp = max_sp or getattr(getattr(module, "fss", module), "max_sp", None) or 1  # ASGNet's seed slots
        depth = (z(1, s, s, 1),) if name == "fsgnet" else ()
        return (z(1, s, s, 3), *depth, z(1, k, s, s, 3), z(1, k, s, s, dtype=jnp.int32),
                z(1, k, sp, 2, dtype=jnp.int32))
    raise ValueError(f"no example inputs for model {name!r}")


def _load(target: str, what: str):
    mod_name, attr = target.split(":")
    try:
        mod = importlib.import_module(mod_name)
    except ModuleNotFoundError as err:
        raise ValueError(f"{what} needs {mod_name}, which is not available here: {err}") from err
    return getattr(mod, attr)


def module_class(name: str):
    """The class registered under `name` (imports its module)."""
    if name not in REGISTRY:
        raise ValueError(f"unknown model name {name!r}; known: {', '.join(REGISTRY)}")
    return _load(REGISTRY[name][0], f"model {name!r}")


def _fields(cls) -> set[str]:
    return {f.name for f in dataclasses.fields(cls)} - {"parent", "name"}


def build(name: str, **overrides):
    """Build the registered module `name` with `overrides` of its fields (see the module docstring)."""
    if name == "fsgnet":
        return _build_fsgnet(**overrides)
    cls = module_class(name)
    ops = {k: v for k, v in _load(DEFAULT_OPS, "build").items() if k in _fields(cls)}
    kwargs = {**ops, **REGISTRY[name][1], **overrides}
    if "dtype" in kwargs:
        kwargs["dtype"] = resolve_dtype(kwargs["dtype"])
    if "filters" in kwargs and isinstance(kwargs["filters"], list):
        kwargs["filters"] = tuple(kwargs["filters"])
    unknown = sorted(set(kwargs) - _fields(cls))
    if unknown:
        raise ValueError(f"{name} ({cls.__name__}) has no field(s) {unknown}; fields: {sorted(_fields(cls))}")
    return cls(**kwargs)


def build_module(section, name: str):
    """Module `name` of MODULES from a ``config.model``-style section: the few-shot module is
    ``build(section['fss_name'], **section['fss'])``, any other ``build(name, **section[name])``."""
    if name not in MODULES:
        raise ValueError(f"unknown module {name!r}; modules: {', '.join(MODULES)}")
    if name == "fss":
        return build(fss_name(section), **dict(section.get("fss") or {}))
    return build(name, **dict(section.get(name) or {}))


def fss_name(section) -> str:
    """The few-shot registry name of a ``config.model``-style section (DEFAULT_FSS when it names none)."""
    return section.get("fss_name") or DEFAULT_FSS


def build_modules(section, names) -> dict:
    """{name: module} of `names` (see `build_module`)."""
    return {name: build_module(section, name) for name in names}


def _build_fsgnet(fss_name: str = DEFAULT_FSS, fss: Any = None, dtype: Any = None, internal_size: Any = None,
                  width_classes: int | None = None, **parts):
    unknown = sorted(set(parts) - set(HEAD_MODULES))
    if unknown:
        raise ValueError(f"fsgnet has no override(s) {unknown}; use fss_name, fss, dtype, internal_size, "
                         f"width_classes or per-part dicts {list(HEAD_MODULES)}")
    common = {} if dtype is None else {"dtype": dtype}
    if fss_name not in FEW_SHOT_NAMES:
        raise ValueError(f"fss_name must be one of {FEW_SHOT_NAMES}, got {fss_name!r}")
    fss = build(fss_name, **{**common, **dict(fss or {})})
    kwargs = {}
    for part in HEAD_MODULES:
        o = dict(common)
        if internal_size is not None and part in ("backbone", "quality"):
            o["internal_size"] = internal_size
        if width_classes is not None and part == "width":
            o["num_classes"] = width_classes
        o.update(parts.get(part) or {})
        kwargs[part] = build(part, **o)
    return module_class("fsgnet")(fss=fss, **kwargs)
