"""The one layout of FSG-Net's variables: Flax's ``{collection: {module: ...}}``.

I.e. ``{'params': {'fss': ..., 'backbone': ...}, 'batch_stats': {...}}``, the layout `FSGNet` and every
module of it use, and the one the trainer, the checkpoints, the evaluation and the `Predictor` hold.
`module_variables` takes one module's own ``{'params', 'batch_stats'}`` out of it (what that module's
`apply` takes); flat paths (`flax.traverse_util.flatten_dict`) are ``(collection, module, ...)``.
"""

from __future__ import annotations

from flax import traverse_util

COLLECTIONS = ("params", "batch_stats")


def leaf_name(path: tuple) -> str:
    _collection, module, *rest = path
    return "/".join((module, *rest))


def module_of(path: tuple) -> str:
    """The module a flat variables path (collection, module, ...) belongs to."""
    return path[1]


def modules_of(tree: dict) -> list[str]:
    """The modules holding variables in `tree`, in first-seen order."""
    return list(dict.fromkeys(m for t in tree.values() for m in t))


def module_variables(tree: dict, module: str) -> dict:
    """One module's own variables ``{'params': ..., 'batch_stats': ...}`` (what its `apply` takes)."""
    return {c: t[module] for c, t in tree.items() if module in t}


def with_module(tree: dict, module: str, variables: dict) -> dict:
    """`tree` with `module`'s variables replaced by `variables` (its own ``{'params', 'batch_stats'}``)."""
    out = {c: {m: v for m, v in t.items() if m != module} for c, t in tree.items()}
    for c, t in variables.items():
        out.setdefault(c, {})[module] = t
    return {c: t for c, t in out.items() if t}


def from_modules(per_module: dict) -> dict:
    """``{module: {collection: ...}}`` (checkpoints written before the layouts were unified) -> the layout."""
    out: dict = {}
    for m, v in per_module.items():
        out = with_module(out, m, v)
    return out


def count(tree: dict) -> int:
    return int(sum(getattr(v, "size", 1) for v in traverse_util.flatten_dict(tree).values()))
