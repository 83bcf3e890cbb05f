"""Frame lists in upstream's format and the per-scene subset: the sampler draws exactly the listed frames, an
upstream-sized list gives upstream's 913 steps per epoch, bad lists are one line naming the list and line."""

from __future__ import annotations

import numpy as np
import pytest

from fsg_jax.data import frame_lists
from fsg_jax.data.episodes import EpisodeSampler, EpisodeSpec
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
