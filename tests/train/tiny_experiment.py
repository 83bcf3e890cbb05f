"""A test-sized experiment config: `tiny_experiment.py:<stage>`, the quick recipe at toy sizes (CPU, seconds).

Its dataset is in memory, not a converted folder: `tiny_dataset(config)` builds it from the config's
``toy`` section (a key of this file only), and `train` passes it to the trainer:

    from tiny_experiment import train
    train(load_config("tests/train/tiny_experiment.py:backbone"), "/tmp/w")

`fsg-jax train --config tests/train/tiny_experiment.py:...` needs `serve_tiny_datasets()` first in the
same process.
"""

import os

from fsg_jax.data.episodes import toy_dataset
from fsg_jax.train import trainer
from fsg_jax.train.config import experiment_path, load_config

FILES = {"fss": "fss_asgnet.py"}  # stage -> experiments file (default <stage>.py)
TOY_PATH = "<tiny_experiment toy dataset>"  # data.path of this file's configs


def get_config(arg=None):
    stage = arg or "backbone"
    c = load_config(experiment_path(FILES.get(stage, f"{stage}.py") + ":quick"), check_stage=False)
    c.data.path = TOY_PATH
    c.toy = dict(seed=0, shape=[48, 64], frames={"train": 4, "test_seen": 4})
    c.data.fold = 3 if stage == "quality" else 0
    c.init = dict(allow_random=True)  # tiny random modules; tests add the earlier stages' work dirs
    c.model.fss_name = "prototype_fss"
    c.model.fss = {"filters": 8}
    c.model.backbone = {"filters": [4, 4, 4, 4, 4], "internal_size": 16}
    c.model.angle = {"filters": [4, 4, 4, 4, 4]}
    c.model.width = {"filters": [4, 4, 4, 4, 4]}
    c.model.quality = {"filters": [4, 4, 4], "internal_size": 16}
    c.model.ggcnn = {}  # upstream GG-CNN (62k parameters)
    c.model.grconvnet = {"filters": 4}
    c.data.image_size = 17
    c.data.shots = 2
    c.data.min_support_frames = 1
    c.data.augment = False
    c.data.workers = 0
    c.data.folds = [[0, 1], [2], [3], [4, 5]]
    c.optimizer.lr = {"fss": 0.1, "grconvnet": 1e-3}.get(stage, 1e-2)  # grconvnet oscillates at 1e-2
    c.train.batch_size = 4
    c.train.num_steps = 6
    c.train.val_every = 0
    c.train.ckpt_every = 3
    c.train.log_every = 1
    c.train.fast_compile = True
    if stage == "fss":
        c.train.frozen = [r"^fss/layer[0-4][./]"]  # the fss stage keeps its trunk frozen (tested)
    return c


def tiny_dataset(config):
    """The in-memory toy dataset of a config of this file."""
    t = config.toy
    return toy_dataset(seed=t.seed, shape=tuple(t.shape), frames=dict(t.frames))


def train(config, workdir, **kwargs):
    """`trainer.train` on the config's toy dataset."""
    return trainer.train(config, os.fspath(workdir), dataset=tiny_dataset(config), **kwargs)


def serve_tiny_datasets(setattr_=setattr):
    """Make `trainer.train` (what `fsg-jax train` calls) train this file's configs on their toy dataset;
    `setattr_` = pytest's `monkeypatch.setattr` to undo it after a test."""
    original = trainer.train

    def train_on_toy(config, workdir, **kwargs):
        if config.data.path == TOY_PATH and kwargs.get("dataset") is None:
            kwargs["dataset"] = tiny_dataset(config)
        return original(config, workdir, **kwargs)

    setattr_(trainer, "train", train_on_toy)
