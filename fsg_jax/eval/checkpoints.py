"""Loading the evaluated modules from stage work dirs, and exporting them as one FSG-Net work dir.

Variables come back in the one layout ``{collection: {module: ...}}`` (`fsg_jax.train.partition`), whatever
layout the checkpoint was written in (`fsg_jax.train.checkpoint.restore` converts older ones).
"""

from __future__ import annotations

import json
import os
from typing import Sequence


def load_modules(paths: Sequence[str], needed: Sequence[str] | None = None) -> tuple[dict, dict, dict]:
    """(models, variables, meta) from stage work dirs (trainer layout, best/ then ckpt/) or an exported
    FSG-Net dir; later paths override earlier ones module by module. Models are rebuilt from each
    checkpoint's meta['model'] (the stage config's model section)."""
    from fsg_jax.models import build
    from fsg_jax.train import checkpoint as ckpt
    from fsg_jax.models import variables as variables_layout

    models, variables, meta = {}, {}, {}
    for path in paths:
        kind, mngr = ckpt.find_module_checkpoint(path)
        if kind != "workdir":
            raise FileNotFoundError(f"{path} is not a work dir with a best/ or ckpt/ checkpoint")
        r = ckpt.restore_workdir(path, mngr)
        mc = r["meta"].get("model") or {}
        for name in variables_layout.modules_of(r["params"]):
            over = dict(mc.get(name) or {})
            if name == "fss":
                models[name] = build(mc.get("fss_name", "asgnet"), **over)
            else:
                models[name] = build(name, **over)
            variables = variables_layout.with_module(variables, name, variables_layout.module_variables(r["params"], name))
        meta = {**meta, **{k: v for k, v in r["meta"].items() if k != "model"}}
        meta.setdefault("model", {}).update(mc)
        cfg = ckpt.read_workdir_config(path)
        if cfg is not None:
            data = cfg.get("data", {})
            meta.setdefault("data", {}).update({k: data[k] for k in ("image_size", "crop_size", "shots", "max_sp")
                                                 if k in data})
    if needed:
        missing = [m for m in needed if m not in models]
        if missing:
            raise ValueError(f"work dirs {list(paths)} hold modules {sorted(models)}; missing {missing}")
    return models, variables, meta


def export_modules(out: str, paths: Sequence[str], modules: Sequence[str] | None = None) -> str:
    """One work-dir-layout checkpoint (``out/best/<step>``) holding the modules of `paths` (e.g. the full
    FSG-Net for `fsg-jax predict --checkpoint out`)."""
    from fsg_jax.train import checkpoint as ckpt

    _, variables, meta = load_modules(paths, modules)
    if modules:
        variables = {c: {m: t[m] for m in modules if m in t} for c, t in variables.items()}
    mngr = ckpt.manager(os.path.join(out, "best"), 1, items=("params", "meta"))
    ckpt.save(mngr, 0, variables, {"step": 0, "stage": "export", "model": meta.get("model", {}),
                                   "data": meta.get("data", {}), "sources": list(paths)})
    mngr.close()
    with open(os.path.join(out, "config.json"), "w") as fh:
        json.dump({"data": meta.get("data", {}), "model": meta.get("model", {}), "sources": list(paths)}, fh, indent=2)
    return out
