"""Few-shot fine-tune (stage 1) of SCL-PFENet on one fold, for the few-shot table (`experiments/table2.py`,
work dirs ``fss_scl_fold<N>``). ASGNet's recipe (`fss_asgnet.py`), except that SCL trains 1-shot, as upstream
(its self-guided support passes take one support; there is no k-shot training code): `data.shots` = 1 here,
and the table evaluates it 5-shot (`eval.fss_shots`) with SCL's inference-only cross-guided fusion. The loss
adds both support passes' CE + aux CE (`losses.scl_support_loss`).

Paper setting (COCO SCL weights imported with `fsg-jax import-weights --name scl` first)::

    fsg-jax train --config experiments/fss_scl.py:fold=3 --workdir runs/fss_scl_fold3 \
        --config.data.path=/data/graspnet_offline --config.init.fss=weights/scl_coco_1shot

Quick (synthetic dataset of `make quick-data`, CPU; PFENet's quick trunk, with layer4)::

    fsg-jax train --config experiments/fss_scl.py:quick,fold=3 --workdir runs/fss_scl_fold3_quick

Every key is described in `fsg_jax/train/config.py`; why the quick values differ: docs/fidelity.md.
"""

import ml_collections

from fsg_jax.train.config import parse_arg


def get_config(arg=None):
    arg = parse_arg(arg, quick=False, fold=3)  # fold 3: the few-shot module FSG-Net's later stages use
    c = ml_collections.ConfigDict()
    c.stage = "fss"
    c.seed = 0

    c.data = dict(
        path="graspnet_offline", train_split="train", val_split="test_seen",
        image_size=721, crop_size=721, shots=1, max_sp=5,
        # the paper's Table I: the four few-shot folds of GraspNet's seen classes
        folds=[[0, 2, 5, 7, 8, 9, 11], [14, 17, 18, 20, 21, 22, 26], [27, 29, 30, 38, 41, 48, 51],
               [52, 58, 60, 61, 62, 63, 66]],
        fold=arg.fold, classes=None, exclude_classes=[], quality_classes="paper", min_support_frames=None,
        train_scenes=None, frame_list=None, val_frame_list=None,
        train_views_per_scene=32, val_views_per_scene=None, augment=True, depth_span_mm=400, workers=4, prefetch=2,
        worker_kind="thread", query_scale_rotate=True,  # ASGNet's query scale / rotation too (the supports always get it)
        val_view="letterbox")  # ASGNet's validation: whole frames letterboxed to crop_size (label 255 around)
    c.model = dict(fss_name="scl", fss={}, backbone={}, angle={}, width={}, quality={})
    # ASGNet's recipe (every few-shot module gets it): SGD momentum 0.9, wd 1e-4, poly 0.9, base lr 0.005 with
    # x10 on every layer outside the ResNet trunk (which is frozen), 15 epochs at batch 8 (the steps follow from
    # the epoch's episode count, printed at the start); best/ = the best class mIoU over the fold's classes
    c.optimizer = dict(name="sgd", lr=0.005, head_lr_mult=10.0, momentum=0.9, weight_decay=1e-4, schedule="poly",
                       power=0.9, decoupled=False, clip_norm=None)
    c.loss = dict(aux_weight=1.0, angle_weights=None, width_bin_weights="paper", background_bins=False,
                  fss_fg_weight=None, quality_pos_weight=None, quality_loss="smooth_l1")
    c.train = dict(num_epochs=15, num_steps=0, batch_size=8, log_every=50, val_every=0, val_every_epochs=1,
                   val_steps=250,  # ASGNet: every epoch, 2,000 episodes (250 batches of 8)
                   ckpt_every=2000, max_to_keep=2, data_parallel=True, best_metric="miou", fast_compile=False)
    c.train.compute_dtype = "float32"  # "bfloat16" on a GPU: bf16 compute, float32 parameters (docs/performance.md)
    c.train.frozen = [r"^fss/layer[0-4][./]"]  # the ResNet trunk (regexes over variable names: fsg_jax/train/stages.py)
    c.init = dict(allow_random=False)  # work dirs of the earlier stages: none

    if arg.quick:  # 97 px synthetic data, small networks, a few minutes on a CPU
        c.data.path = "synthetic_out"
        c.data.train_views_per_scene = c.data.val_views_per_scene = None  # every view of the small scenes
        c.data.image_size, c.data.crop_size = 97, None
        c.data.folds = [[0, 1], [2, 3], [4, 5], [6, 7, 8]]  # `fsg-jax synth --classes 12` seen classes
        c.data.depth_span_mm, c.data.workers = 50, 2
        c.data.query_scale_rotate = False  # the demo's measured recipe (docs/fidelity.md)
        c.model.fss = dict(layers=[1, 1, 1, 1], width=8, stem_width=8, reduce_dim=64,
                           feat_dropout_rate=0.1)  # with layer4: PFENet's prior reads it
        c.model.backbone = dict(filters=[4, 8, 16, 32, 64], internal_size=64)  # upstream's doubling, smaller
        c.model.angle = dict(filters=[4, 8, 16, 32, 64])
        c.model.width = dict(filters=[4, 8, 16, 32, 64])
        c.model.quality = dict(filters=[8, 8, 8], internal_size=None)
        c.optimizer.clip_norm = 5.0  # the from-scratch trunk diverged once without it
        c.loss.fss_fg_weight, c.loss.quality_pos_weight = 5.0, 20.0  # tiny targets (docs/fidelity.md)
        c.train.num_steps = 600  # the val IoU still rose after 300 steps
        c.train.log_every, c.train.val_every, c.train.val_steps, c.train.ckpt_every = 5, 50, 3, 50
        c.train.val_every_epochs, c.data.val_view = None, "crop"  # every 50 steps, 3 batches of crops
        c.train.frozen = []  # the quick few-shot trunk is random, not pretrained: it trains
        c.optimizer.lr, c.optimizer.head_lr_mult = 0.05, 1.0  # the trunk trains too: one lr for all
        c.train.num_epochs, c.train.batch_size = None, 4
        c.train.best_metric = "iou"  # pooled IoU: a quick fold holds 2 - 3 classes, a few episodes each
        c.init.allow_random = True  # the quick modules are small and new: nothing upstream to import
    return c
