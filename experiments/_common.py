"""Shared helpers of the experiment configs (not a config itself): the variant parser, `stage_config` (a
stage's `base_config` with its init work dirs) and the few-shot fine-tune recipe shared by `fss_asgnet.py`,
`fss_pfenet.py` and `fss_scl.py`."""

from __future__ import annotations


def parse_arg(arg: str | None) -> tuple[str | None, dict]:
    """'quick' / 'quick,fold=2' / None -> (variant, {key: value})."""
    variant, kv = None, {}
    for part in filter(None, (arg or "").split(",")):
        if "=" in part:
            k, v = part.split("=", 1)
            kv[k.strip()] = v.strip()
        else:
            variant = part.strip()
    return variant, kv


def workdir(name: str, variant: str | None) -> str:
    """The conventional work dir of a stage run: runs/<name> (paper) or runs/<name>_quick."""
    return f"runs/{name}" + ("_quick" if variant == "quick" else "")


def stage_config(arg: str | None, stage: str, what: str, init: dict | None = None, keys: tuple = ()):
    """(`base_config(stage, variant)` with ``config.init[module] = workdir(run)`` for each module -> run of
    `init`, variant, the ``key=value`` arguments). Keys other than `keys` are an error naming `what`."""
    from fsg_jax.train.config import base_config

    variant, kv = parse_arg(arg)
    unknown = sorted(set(kv) - set(keys))
    if unknown:
        raise ValueError(f"{what}: unknown argument(s) {unknown}; it takes e.g. "
                         + ("':quick," + ",".join(f"{k}=..." for k in keys) + "'" if keys else "':quick'"))
    config = base_config(stage, variant)
    for module, run in (init or {}).items():
        config.init[module] = workdir(run, variant)
    return config, variant, kv


def fss_config(arg: str | None, fss_name: str, quick_model: dict | None, what: str):
    """The few-shot fine-tune (stage 1) of module `fss_name` on the fold of ``arg`` ('quick,fold=2'; fold
    3 by default, the fold FSG-Net's later stages use): trains on the other folds' classes, validates on
    the fold's (test_seen). Every module gets the same recipe (`base_config('fss')`: SGD momentum 0.9, wd
    1e-4, poly 0.9), so the few-shot table compares modules, not optimisers. `quick_model` replaces
    ``config.model.fss`` in the quick variant (None keeps base_config's quick ASGNet)."""
    config, variant, kv = stage_config(arg, "fss", what, keys=("fold",))
    try:
        fold = int(kv.get("fold", 3))
    except ValueError:
        raise ValueError(f"{what}: fold must be an integer, got {kv['fold']!r}") from None
    if not 0 <= fold < len(config.data.folds):
        raise ValueError(f"{what}: fold must be in 0..{len(config.data.folds) - 1}, got {fold}")
    config.data.fold = fold
    config.model.fss_name = fss_name
    if variant == "quick" and quick_model is not None:
        config.model.fss = dict(quick_model)
    return config
