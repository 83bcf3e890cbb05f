"""A test-sized experiment config: `tiny_experiment.py:<stage>` on the in-memory toy dataset (CPU, seconds).

    fsg-jax train --config tests/train/tiny_experiment.py:backbone --workdir /tmp/w

The quick configs' recipe (experiments/<stage>.py:quick) at toy sizes.
"""

from fsg_jax.train.config import experiment_path, load_config

FILES = {"fss": "fss_asgnet.py"}  # stage -> experiments file (default <stage>.py)


def get_config(arg=None):
    stage = arg or "backbone"
    c = load_config(experiment_path(FILES.get(stage, f"{stage}.py") + ":quick"), check_stage=False)
    c.data.fold = 3 if stage == "quality" else 0
    c.init = {}
    c.model.fss_name = "prototype_fss"
    c.model.fss = {"filters": 8}
    c.model.backbone = {"filters": [4, 4, 4, 4, 4], "internal_size": 16}
    c.model.angle = {"filters": [4, 4, 4, 4, 4]}
    c.model.width = {"filters": [4, 4, 4, 4, 4]}
    c.model.quality = {"filters": [4, 4, 4], "internal_size": 16}
    c.model.ggcnn = {}  # upstream GG-CNN (62k parameters)
    c.model.grconvnet = {"filters": 4}
    c.data.toy = True
    c.data.toy_shape = [48, 64]
    c.data.toy_frames = {"train": 4, "test_seen": 4}
    c.data.image_size = 17
    c.data.shots = 2
    c.data.min_support_frames = 1
    c.data.augment = False
    c.data.workers = 0
    c.data.folds = [[0, 1], [2], [3], [4, 5]]
    c.optimizer.lr = 0.1 if stage == "fss" else 1e-2
    c.train.batch_size = 4
    c.train.num_steps = 6
    c.train.val_every = 0
    c.train.ckpt_every = 3
    c.train.log_every = 1
    c.train.fast_compile = True
    c.train.freeze_trunk = True  # the fss stage keeps its trunk frozen (tested)
    return c
