"""Loading the evaluated modules from stage work dirs (and a `Predictor` of them), and exporting them as
one FSG-Net work dir.

Variables come back in the one layout ``{collection: {module: ...}}`` (`fsg_jax.models.variables`), whatever
layout the checkpoint was written in (`fsg_jax.train.checkpoint.restore` converts older ones).
"""

from __future__ import annotations

import json
import os
from typing import Callable, Sequence

from fsg_jax import models as models_lib
from fsg_jax.inference import Predictor, plain_program
from fsg_jax.models import MODULES_OF_KIND, import_cli
from fsg_jax.models import variables as variables_layout
from fsg_jax.train import checkpoint as ckpt

# The model view of a run whose meta does not record it (an import-weights dir has no data section)
DEFAULT_VIEW = {"image_size": 65, "crop_size": None, "shots": 5, "max_sp": 5}


def imported_module(path: str) -> tuple[str, dict, dict] | None:
    """(FSG-Net module, its ``config.model`` entries, variables) of an `fsg-jax import-weights` dir (None when
    `path` is none): its meta's model name and build overrides, e.g. a released Width head's
    ``{'width': {'num_classes': 16, 'unit': 'px', ...}}``, so its unit travels as a work dir's does."""
    imported = import_cli.read_meta(path)
    if not imported:
        return None
    model = dict(imported.get("model") or {})
    name = model.pop("name", None)
    if imported.get("trunk_only") or name not in models_lib.HEAD_MODULES + models_lib.FEW_SHOT_NAMES:
        what = "a trunk-only import" if imported.get("trunk_only") else f"--name {name!r}"
        raise ValueError(f"{path}: an import-weights dir of {what}, not one of FSG-Net's modules "
                         f"({', '.join(models_lib.HEAD_MODULES)} or a few-shot model)")
    section = {"fss_name": name, "fss": model} if name in models_lib.FEW_SHOT_NAMES else {name: model}
    module = "fss" if name in models_lib.FEW_SHOT_NAMES else name
    return module, section, import_cli.load_variables(path)


def load_modules(paths: Sequence[str], needed: Sequence[str] | None = None) -> tuple[dict, dict, dict]:
    """(models, variables, meta) from stage work dirs (trainer layout, best/ then ckpt/), an exported
    FSG-Net dir or `fsg-jax import-weights` dirs of single modules (`imported_module`); later paths override
    earlier ones module by module. Models are rebuilt from each checkpoint's meta['model'] (the stage
    config's model section, or the import's model name and overrides)."""
    models, variables, meta = {}, {}, {}
    for path in paths:
        kind, mngr = ckpt.find_module_checkpoint(path)
        if kind != "workdir":
            found = imported_module(path)
            if found is None:
                raise FileNotFoundError(f"{path} is not a work dir with a best/ or ckpt/ checkpoint, nor an "
                                        f"import-weights dir (with {import_cli.META_FILE})")
            module, section, module_vars = found
            models[module] = models_lib.build_module(section, module)
            variables = variables_layout.with_module(variables, module, module_vars)
            meta.setdefault("model", {}).update(section)
            continue
        r = ckpt.restore_workdir(path, mngr)
        mc = r["meta"].get("model") or {}
        for name in variables_layout.modules_of(r["params"]):
            models[name] = models_lib.build_module(mc, name)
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


def model_view(meta: dict) -> dict:
    """{image_size, crop_size, shots, max_sp, uses_seeds} of the run `meta` describes: its data section's
    view (DEFAULT_VIEW where it records none), and whether its few-shot module takes host-placed support seeds (ASGNet's)."""
    data = meta.get("data") or {}
    view = {k: data.get(k) or v for k, v in DEFAULT_VIEW.items()}
    return {**view, "uses_seeds": models_lib.fss_name(meta.get("model") or {}) in models_lib.HOST_SEEDS}


def load_predictor(paths: Sequence[str], kind: str = "fsgnet", batch_size: int = 1,
                   program: Callable = plain_program) -> Predictor:
    """The `Predictor` of model `kind` from work dirs (`load_modules`), with the evaluation's model view and
    seeds (`model_view`) and programs: what `fsg-jax tables`, `fsg-jax predict` and the simulated trials run."""
    if kind not in MODULES_OF_KIND:
        raise ValueError(f"unknown model kind {kind!r}; known: {tuple(MODULES_OF_KIND)}")
    models, variables, meta = load_modules(list(paths), MODULES_OF_KIND[kind])
    view = model_view(meta)
    return Predictor(models, variables, batch_size, kind=kind, image_size=int(view["image_size"]),
                     crop_size=view["crop_size"], max_sp=int(view["max_sp"]), uses_seeds=view["uses_seeds"],
                     program=program)


def load_imported_predictor(path: str, model_config: dict | None = None, variables=None,
                            program: Callable = plain_program) -> Predictor:
    """An FSG-Net `Predictor` from an orbax variables directory (`fsg-jax import-weights` layout, e.g.
    converted upstream weights); `model_config` = `models.build('fsgnet', ...)` overrides, over the 'model'
    section of a config.json next to the weights. No model view is recorded there: the view is the frame's
    centred square at its own resolution."""
    if variables is None:
        found = dict((ckpt.read_workdir_config(path) or {}).get("model") or {})
        variables = import_cli.load_variables(path)
        model_config = {**found, **(model_config or {})}
    cfg = {k: v for k, v in dict(model_config or {}).items() if k != "name"}
    return Predictor.from_config({"name": "fsgnet", **cfg}, variables, 1, program=program)


def is_workdir(path: str) -> bool:
    """Whether `path` is a `fsg-jax train` work dir (best/ or ckpt/ with a saved step)."""
    return ckpt.find_module_checkpoint(path)[0] == "workdir"
