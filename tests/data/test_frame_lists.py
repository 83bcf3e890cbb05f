"""Frame lists in upstream's format and the per-scene subset: the sampler draws exactly the listed frames, an
upstream-sized list gives upstream's 913 steps per epoch, bad lists are one line naming the list and line; the
paper configs validate once per epoch (the trainer's `validation_plan` and `record_data_summary`)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from fsg_jax.data import frame_lists
from fsg_jax.data.episodes import EpisodeSampler, EpisodeSpec
from fsg_jax.train import trainer
from fsg_jax.train.config import experiment_path, load_config
from fsg_jax.train.stages import get_stage


class Frames:
    """A dataset index only: `scenes` x `views` frames of the train split, kinect, no classes."""

    def __init__(self, scenes, views, camera="kinect"):
        self._frames = [(s, v) for s in scenes for v in range(views)]
        self.metadata = {"params": {"camera": camera}}

    def frames(self, split):
        return list(self._frames)

    def class_frames(self, split):
        return {}


def write_list(path, frames, camera="kinect"):
    path.write_text("".join(f"scene_{s:04d}/{camera}/rgb/{a:04d}.png scene_{s:04d}/{camera}/label/{a:04d}.png "
                            f"scene_{s:04d}/{camera}/depth/{a:04d}.png scene_{s:04d}/{camera}/rect/{a:04d}.npy\n"
                            for s, a in frames))
    return str(path)


def spec(**kw):
    return EpisodeSpec(split="train", batch_size=2, image_size=17, class_agnostic=True, with_supports=False, **kw)


def test_sampler_draws_exactly_the_listed_frames(tmp_path):
    ds = Frames(scenes=[3, 4, 7], views=10)
    listed = [(3, 1), (3, 9), (4, 0), (7, 5), (7, 6)]
    s = EpisodeSampler(ds, spec(frame_list=write_list(tmp_path / "train_split.txt", listed)))
    drawn = sorted(ds.frames("train")[s.queries[i][0]] for i in s.order(0))
    assert drawn == listed and s.steps_per_epoch == 2 and s.frames_used == 5
    both = EpisodeSampler(ds, spec(frame_list=str(tmp_path / "train_split.txt"), scenes=(7,)))  # and the scene rule
    assert sorted(ds.frames("train")[q[0]] for q in both.queries) == [(7, 5), (7, 6)]


def test_an_upstream_sized_list_gives_upstreams_steps_per_epoch(tmp_path):
    """3,655 frames of scenes 0-99 (upstream's lists/train_split.txt), batch 4: upstream's `norm = 913`."""
    rng = np.random.default_rng(0)
    counts = np.full(100, 36)
    counts[rng.choice(100, 55, replace=False)] += 1  # 3,655 = 100 x 36 + 55, 25-52 views a scene upstream
    listed = [(s, int(a)) for s in range(100) for a in sorted(rng.choice(256, counts[s], replace=False))]
    config = load_config(experiment_path("backbone.py"))
    config.data.frame_list = write_list(tmp_path / "train_split.txt", listed)
    s = EpisodeSampler(Frames(range(100), 256), get_stage("backbone").episode_spec(config, "train", True))
    assert len(listed) == 3655 and s.steps_per_epoch == 913
    config.data.frame_list = None  # no list: the paper config's 36 views of each scene
    s = EpisodeSampler(Frames(range(100), 256), get_stage("backbone").episode_spec(config, "train", True))
    assert s.frames_used == 3600 and s.steps_per_epoch == 900


def test_per_scene_subset_is_fixed_and_per_scene():
    frames = [(s, v) for s in (5, 9) for v in range(40)]
    a = frame_lists.per_scene_subset(frames, 7)
    assert a == frame_lists.per_scene_subset(frames, 7) and len(a) == 14
    alone = frame_lists.per_scene_subset([f for f in frames if f[0] == 9], 7)  # scene 9 drawn on its own
    assert [frames[i] for i in a if frames[i][0] == 9] == [(9, i) for i in alone]  # alone: index i is view i
    assert frame_lists.per_scene_subset(frames[:5], 7) == [0, 1, 2, 3, 4]  # fewer views than asked: all of them


@pytest.mark.parametrize("line, needle", [
    ("scene_0003/kinect/rgb/0001.png x y z\nnot a frame\n", r"line 2 \(frame list\): expected 'scene_XXXX/<camera>/rgb"),
    ("scene_0003/realsense/rgb/0001.png\n", r"line 1 \(frame list\): a realsense frame, but the dataset holds kinect"),
    ("scene_0003/kinect/rgb/0001.png\n\nscene_0099/kinect/rgb/0001.png\n",
     r"line 3 \(frame list\): scene 0099 frame 0001 is not in split 'train' of the dataset"),
    ("\n", r"lists no frame"),
])
def test_bad_lists_name_the_list_and_line(tmp_path, line, needle):
    path = tmp_path / "bad.txt"
    path.write_text(line)
    with pytest.raises(ValueError, match=needle) as err:
        EpisodeSampler(Frames([3], 4), spec(frame_list=str(path)))
    assert str(path) in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(FileNotFoundError, match=r"missing.txt \(frame list\) does not exist"):
        EpisodeSampler(Frames([3], 4), spec(frame_list=str(tmp_path / "missing.txt")))


class SceneFrames(Frames):
    """Frames of two splits (train: scenes 0-99, test_seen: 100-129, 256 views each); every frame shows
    `classes[split]` (a class index only)."""

    def __init__(self, classes):
        self._by_split = {"train": [(s, v) for s in range(100) for v in range(256)],
                          "test_seen": [(s, v) for s in range(100, 130) for v in range(256)]}
        self._classes = classes
        self.metadata = {"params": {"camera": "kinect"}}

    def frames(self, split):
        return list(self._by_split[split])

    def class_frames(self, split):
        return {c: list(range(len(self._by_split[split]))) for c in self._classes.get(split, ())}


def _summary(config, ds, tmp_path):
    stage = get_stage(config.stage)
    sampler = trainer.make_sampler(ds, config, stage, config.data.train_split, True)
    val = trainer.make_sampler(ds, config, stage, config.data.val_split, False)
    plan = trainer.validation_plan(config.train, sampler, val)
    out = trainer.record_data_summary(str(tmp_path), sampler, val, True, lambda m: None, plan)
    assert json.loads((tmp_path / "config.json").read_text())["data_summary"] == out
    return out, plan


def test_the_paper_configs_validate_once_per_epoch(tmp_path):
    """The backbone paper config with upstream-sized lists (3,655 training frames, 1,506 validation frames):
    validation every 913 steps (one epoch) on the whole validation list (376 batches of 4 = 1,504 episodes,
    the last partial batch dropped). The ASGNet paper config: every epoch (32 views x 100 scenes / 8 = 400
    steps), 2,000 letterboxed episodes of the held-out fold; its :quick variant keeps 50 steps and 3 crops."""
    rng = np.random.default_rng(1)
    counts = np.full(100, 36)
    counts[rng.choice(100, 55, replace=False)] += 1
    train_list = [(s, int(a)) for s in range(100) for a in sorted(rng.choice(256, counts[s], replace=False))]
    val_counts = np.full(30, 50)
    val_counts[:6] += 1  # 1,506 = 30 x 50 + 6
    val_list = [(100 + s, int(a)) for s in range(30) for a in sorted(rng.choice(256, val_counts[s], replace=False))]
    config = load_config(experiment_path("backbone.py"))
    config.data.frame_list = write_list(tmp_path / "train_split.txt", train_list)
    config.data.val_frame_list = write_list(tmp_path / "validation_split.txt", val_list)
    summary, plan = _summary(config, SceneFrames({}), tmp_path)
    assert summary["train"]["steps_per_epoch"] == 913 and summary["val"]["query_frames"] == 1506
    assert summary["val"]["every_steps"] == 913 and (plan["batches"], summary["val"]["episodes"]) == (376, 1504)

    fss = load_config(experiment_path("fss_asgnet.py"))  # fold 3 held out: trains on folds 0-2
    ds = SceneFrames({"train": [0], "test_seen": [52]})
    summary, plan = _summary(fss, ds, tmp_path)
    assert summary["train"]["steps_per_epoch"] == 400 and summary["val"]["every_steps"] == 400
    assert summary["val"]["episodes"] == 2000 and plan["batches"] == 250
    assert get_stage("fss").episode_spec(fss, "test_seen", False).view == "letterbox"
    assert get_stage("fss").episode_spec(fss, "train", True).view == "crop"
    quick = load_config(experiment_path("fss_asgnet.py:quick"))
    quick.data.path, quick.data.folds = fss.data.path, fss.data.folds
    _, plan = _summary(quick, ds, tmp_path)
    assert plan["every_steps"] == 50 and plan["episodes"] == 12
    assert get_stage("fss").episode_spec(quick, "test_seen", False).view == "crop"
