"""Experiment configs: the shared defaults `base_config(stage, variant)` and `load_config('file.py:arg')`.

Keys (all overridable with ``--config.key=value``):

  stage                          fss | backbone | angle | width | quality | joint | ggcnn | grconvnet
  seed                           data order, augmentation, init and dropout all derive from it
  data.path                      offline dataset folder (`fsg-jax convert --out`)
  data.train_split / val_split   'train' / 'test_seen' (SPEC §3.5)
  data.image_size / crop_size    model input side / query crop side before the resize (None = min(H, W))
  data.shots, data.max_sp        5 supports, 5 ASGNet seeds per support
  data.folds, data.fold          few-shot folds (Table I by default) and the held-out fold of the fss stage
  data.classes / exclude_classes extra class rules on top of the stage's (None / [])
  data.quality_classes           quality / joint targets: 'unused' (SPEC 3.5: every class but folds 0-2) | 'all'
  data.min_support_frames        None = `shots` distinct frames; smaller allows repeats on tiny datasets
  data.train_scenes              None = every scene of train_split; a list = only those scenes' frames (the
                                 demo trains the few-shot module and the Quality module on disjoint scenes)
  data.augment, depth_span_mm    training augmentation on/off, depth translation span
  data.workers, data.prefetch    loader threads and batches in flight
  model.fss_name                 asgnet | pfenet | scl | prototype_fss
  model.<module>                 overrides of `fsg_jax.models.build(module, **overrides)`
  optimizer.name/lr/weight_decay/momentum/schedule/power/decoupled, optimizer.clip_norm (global; None = none)
  loss.aux_weight, loss.angle_weights, loss.width_weights, loss.background_bins
  train.num_steps, batch_size, log_every, val_every, val_steps, ckpt_every, max_to_keep
  train.trainable                modules to train (default: the stage's), train.freeze (extra regexes)
  train.freeze_trunk             the fss stage's frozen ResNet trunk (stage regex); False trains all of it
  train.data_parallel            shard the batch over the local devices
  train.best_metric              validation metric of the best/ checkpoint (what `init` loads): 'iou' (max) for
                                 fss, as upstream ASGNet / PFENet keep their best val mIoU; 'loss' (min) otherwise
  train.fast_compile             XLA -O0 for the steps (compile 5x faster, run slower: tests / tiny runs)
  init.<module>                  an earlier stage's work dir (or an import-weights dir) to load that module from
"""

from __future__ import annotations

import ast
import importlib.util
import os

import ml_collections

from fsg_jax.data.episodes import TABLE_I_FOLDS

# Quick (synthetic, CPU) defaults: `fsg-jax synth --classes 12` has seen classes 0..8; four small folds.
QUICK_FOLDS = ((0, 1), (2, 3), (4, 5), (6, 7, 8))
QUICK_DATA = "synthetic_out"  # the offline dataset of `make quick-data` (fsg-jax synth + convert)


def base_config(stage: str, variant: str | None = None) -> ml_collections.ConfigDict:
    quick = variant == "quick"
    c = ml_collections.ConfigDict(type_safe=False)
    c.stage = stage
    c.seed = 0
    c.data = dict(path=QUICK_DATA if quick else "graspnet_offline", train_split="train", val_split="test_seen",
                  image_size=97 if quick else 721, crop_size=None if quick else 721, shots=5, max_sp=5,
                  folds=[list(f) for f in (QUICK_FOLDS if quick else TABLE_I_FOLDS)], fold=3 if stage == "quality" else 0,
                  classes=None, exclude_classes=[], quality_classes="unused", min_support_frames=None,
                  train_scenes=None, augment=True,
                  depth_span_mm=50 if quick else 400, workers=2 if quick else 4, prefetch=2, toy=False,
                  toy_shape=[48, 64], toy_frames={"train": 16, "test_seen": 8})
    c.model = dict(fss_name="asgnet",
                   # quick few-shot trunk: upstream's Dropout2d(0.5) after the 1x1 reduction drops whole channels of the
                   # features both prototypes and query come from; at reduce_dim 16 that left the cosine matching
                   # so noisy the module fitted not even its training classes (demo: train-class IoU 29 %, novel
                   # 16 %); 64 channels with p = 0.1 reach 55 % / 34 % in the same time
                   fss=dict(layers=[1, 1, 1, 1], width=8, stem_width=8, reduce_dim=64, feat_dropout_rate=0.1,
                            build_layer4=False) if quick else {},
                   # quick UNets keep upstream's doubling (f, 2f, 4f, 8f, 16f) so the PyTorch reference
                   # of benchmarks/train_step.py can build the same network
                   backbone=dict(filters=[4, 8, 16, 32, 64], internal_size=64) if quick else {},
                   # quick angle / width learn only their bins' marginal on the demo data (measured: angle CE
                   # 2.88 = the marginal entropy 2.882, ~ln 18; width 1.61 vs its marginal 1.544, acc 0.49 vs
                   # majority 0.43). Not a target / loss / wiring bug: 600 steps, lr 1e-2 or 16x the filters
                   # stay at val CE 2.88, and the painted angle is ~independent of the visible shape (kNN on
                   # depth patches and the object's shortest chord: acc30 0.41-0.43 vs chance 0.39). An
                   # oracle angle moves demo A_SemGR by <= 3 points (192 episodes), so no recipe change here
                   angle=dict(filters=[4, 8, 16, 32, 64]) if quick else {},
                   width=dict(filters=[4, 8, 16, 32, 64]) if quick else {},
                   # quick quality: at 97 px the 97 -> 64 -> 97 round trip of [4, 4, 4] left border artefacts
                   # that won the argmax (FSG-Net A_AgnGR 7 %); [8, 8, 8] at the view's own size does not
                   quality=dict(filters=[8, 8, 8], internal_size=None) if quick else {})
    if stage == "fss":  # ASGNet recipe: SGD momentum 0.9, wd 1e-4, poly 0.9, effective lr 10 x 0.005
        # quick: the trunk trains from scratch at the head's lr; on --seed 1 demo data SGD diverged at step 17-23
        # (grad norm 18 -> 287 -> 2.5e6, loss NaN) while the steady norm is 1-2.5, so the quick recipe clips at 5
        c.optimizer = dict(name="sgd", lr=0.05, momentum=0.9, weight_decay=1e-4,
                           schedule="poly", power=0.9, decoupled=False, clip_norm=5.0 if quick else None)
    else:  # upstream grasp stages: Adam lr 1e-4, weight decay 1e-5 (coupled L2, as torch.optim.Adam)
        c.optimizer = dict(name="adam", lr=3e-3 if quick else 1e-4, momentum=0.0, weight_decay=1e-5,
                           schedule="constant", power=0.9, decoupled=False, clip_norm=None)
    c.loss = dict(aux_weight=1.0, angle_weights=None, width_weights=None, background_bins=False,
                  fss_fg_weight=None, quality_pos_weight=None)
    if quick:
        # Deviations of the quick (tiny synthetic, random-init trunk) recipe, measured on the demo data: the
        # target covers ~3 % of the view and plain CE collapses to all-background (val IoU 0), so the
        # few-shot CE weighs foreground 5x; the blurred quality target covers < 1 % of the pixels and the
        # plain smooth-L1 mean is minimised by ~0 everywhere, so its pixels are weighted 1 + 20 x target.
        c.loss.fss_fg_weight = 5.0
        c.loss.quality_pos_weight = 20.0
    c.train = dict(num_steps=150 if quick else 200_000, batch_size=4,
                   log_every=5 if quick else 50, val_every=50 if quick else 2000, val_steps=3 if quick else 200,
                   ckpt_every=50 if quick else 2000, max_to_keep=2, trainable=None, freeze=[],
                   # the fss stage freezes the (pretrained) ResNet trunk; the quick trunk is random, so train it
                   freeze_trunk=not quick, data_parallel=True,
                   best_metric="iou" if stage == "fss" else "loss",
                   fast_compile=False)
    if quick and stage == "fss":
        c.train.num_steps = 600  # demo: val IoU still rose between 300 and 600 steps (0.11 -> 0.21)
    c.init = {}
    return c


def parse_value(text: str):
    """A Python literal if it parses as one ('3', '1e-4', '[1, 2]', 'None', 'True'), else the string."""
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text


def apply_override(config: ml_collections.ConfigDict, key: str, value) -> None:
    parts = key.split(".")
    node = config
    for p in parts[:-1]:
        if p not in node:
            raise ValueError(f"--config.{key}: no key {p!r} (known: {sorted(node.keys())})")
        node = node[p]
    leaf = parts[-1]
    if leaf not in node and not (parts[0] == "init" or parts[:2] == ["model", parts[1]] and len(parts) > 2):
        raise ValueError(f"--config.{key}: no key {leaf!r} (known: {sorted(node.keys())})")
    node[leaf] = value


def load_config(spec: str, overrides: list[str] = (), *, what: str = "experiment config",
                check_stage: bool = True) -> ml_collections.ConfigDict:
    """`path/to/file.py[:arg]` -> the file's get_config(arg), then `--config.key=value` overrides.

    With `check_stage` (training configs) an unknown `config.stage` is an error before anything is built.
    """
    path, _, arg = spec.partition(":")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} ({what}) does not exist")
    mod_spec = importlib.util.spec_from_file_location(f"_fsg_config_{abs(hash(path))}", path)
    module = importlib.util.module_from_spec(mod_spec)
    mod_spec.loader.exec_module(module)
    if not hasattr(module, "get_config"):
        raise ValueError(f"{path} has no get_config(arg)")
    config = module.get_config(arg or None)
    for item in overrides:
        if not item.startswith("--config.") or "=" not in item:
            raise ValueError(f"override {item!r} must look like --config.key=value")
        key, _, value = item[len("--config."):].partition("=")
        apply_override(config, key, parse_value(value))
    if check_stage:
        from fsg_jax.train.stages import get_stage

        get_stage(config.stage)
    return config
