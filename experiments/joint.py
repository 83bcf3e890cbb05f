"""Optional joint fine-tune (upstream's E2E loss, not in its train.py): backbone, angle, width and quality
trained together from their stage checkpoints (sum of their losses), the few-shot module frozen.

Paper setting (GraspNet offline dataset at data.path)::

    fsg-jax train --config experiments/joint.py --workdir runs/joint --config.data.path=/data/graspnet_offline

Quick (synthetic dataset of `make quick-data`, CPU, minutes)::

    fsg-jax train --config experiments/joint.py:quick --workdir runs/joint_quick

Every key is described in `fsg_jax/train/config.py`; why the quick values differ: docs/fidelity.md.
"""

import ml_collections

from fsg_jax.train.config import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, quick=False)
    c = ml_collections.ConfigDict()
    c.stage = "joint"
    c.seed = 0

    c.data = dict(
        path="graspnet_offline", train_split="train", val_split="test_seen",
        image_size=721, crop_size=721, shots=5, max_sp=5,
        # the paper's Table I: the four few-shot folds of GraspNet's seen classes
        folds=[[0, 2, 5, 7, 8, 9, 11], [14, 17, 18, 20, 21, 22, 26], [27, 29, 30, 38, 41, 48, 51],
               [52, 58, 60, 61, 62, 63, 66]],
        fold=3, classes=None, exclude_classes=[], quality_classes="paper", min_support_frames=None,
        train_scenes=None, frame_list=None, val_frame_list=None,
        train_views_per_scene=36, val_views_per_scene=50, augment=True, depth_span_mm=400, workers=4, prefetch=2,
        worker_kind="thread", query_scale_rotate=False, val_view="crop")
    c.model = dict(fss_name="asgnet", fss={}, backbone={}, angle={}, width={}, quality={})
    # the grasp stages' Adam at a tenth of their lr: a fine-tune of trained modules
    c.optimizer = dict(name="adam", lr=1e-5, momentum=0.0, weight_decay=1e-5, schedule="constant", power=0.9,
                       decoupled=False, clip_norm=None, head_lr_mult=1.0)
    c.loss = dict(aux_weight=1.0, angle_weights=None, width_bin_weights="paper", background_bins=False,
                  fss_fg_weight=None, quality_pos_weight=None, quality_loss="smooth_l1")
    c.train = dict(num_epochs=None, num_steps=200_000, batch_size=4, log_every=50, val_every=2000,
                   val_every_epochs=None, val_steps=200,
                   ckpt_every=2000, max_to_keep=2, data_parallel=True, best_metric="loss", fast_compile=False)
    c.train.compute_dtype = "float32"  # "bfloat16" on a GPU: bf16 compute, float32 parameters (docs/performance.md)
    c.train.frozen = [r"^fss/"]  # regexes over variable names (fsg_jax/train/stages.py)
    c.init = dict(allow_random=False, fss="runs/fss_fold3", backbone="runs/backbone", angle="runs/angle",
                  width="runs/width", quality="runs/quality")  # work dirs of the earlier stages

    if arg.quick:  # 97 px synthetic data, small networks, a few minutes on a CPU
        c.data.path = "synthetic_out"
        c.data.train_views_per_scene = c.data.val_views_per_scene = None  # every view of the small scenes
        c.data.image_size, c.data.crop_size = 97, None
        c.data.folds = [[0, 1], [2, 3], [4, 5], [6, 7, 8]]  # `fsg-jax synth --classes 12` seen classes
        c.data.depth_span_mm, c.data.workers = 50, 2
        c.model.fss = dict(layers=[1, 1, 1, 1], width=8, stem_width=8, reduce_dim=64, feat_dropout_rate=0.1,
                           build_layer4=False)
        c.model.backbone = dict(filters=[4, 8, 16, 32, 64], internal_size=64)  # upstream's doubling, smaller
        c.model.angle = dict(filters=[4, 8, 16, 32, 64])
        c.model.width = dict(filters=[4, 8, 16, 32, 64])
        c.model.quality = dict(filters=[8, 8, 8], internal_size=None)
        c.optimizer.lr = 3e-3 / 10  # a tenth of the quick stages' lr
        c.loss.fss_fg_weight, c.loss.quality_pos_weight = 5.0, 20.0  # tiny targets (docs/fidelity.md)
        c.train.num_steps = 150
        c.train.log_every, c.train.val_every, c.train.val_steps, c.train.ckpt_every = 5, 50, 3, 50
        c.init.allow_random = True  # the quick modules are small and new: nothing upstream to import
        c.init.fss, c.init.backbone = "runs/fss_fold3_quick", "runs/backbone_quick"
        c.init.angle, c.init.width, c.init.quality = "runs/angle_quick", "runs/width_quick", "runs/quality_quick"
    return c
