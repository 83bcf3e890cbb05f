"""Issue 30's input pipeline: cheaper items give the batches the earlier code gave (digests of the code
before the change), items of an `OfflineDataset` decode only what they use, and process workers give the
batches threads and the sampler give, for 1 and 2 workers, and leave no process or file behind."""

import dataclasses
import glob
import hashlib
import multiprocessing
import os
import pickle
import signal
import time

import numpy as np
import pytest

from fsg_jax.data import augment, episodes
from fsg_jax.data.episodes import EpisodeSampler, EpisodeSpec, InMemoryDataset, toy_dataset
from fsg_jax.data.loader import SHM_PREFIX, BatchLoader, _shm_dir, remove_stale_batch_files

# sha256 (first 16 hex digits) of batches (epoch 0, step 0) and (epoch 1, step 1) of each spec over the toy
# dataset below, computed by the code before issue 30's changes (commit 3e29fad) with constraints.txt's
# OpenCV / scipy / numpy: every key, dtype, shape and byte of every batch.
SPECS = {
    "fss": (33, dict(shots=5, query_scale_rotate=True, seed=3)),
    "quality": (57, dict(shots=5, crop_size=40, seed=4)),  # a crop smaller than the frame, resized up
    "agnostic": (33, dict(class_agnostic=True, with_supports=False, continuous_grasp=True, seed=5)),
    "eval": (33, dict(shots=5, augment=False, seed=6)),
}
BEFORE = {
    "fss": ["4d693e9eb40b453e", "2a7bf9dda4ac82d9"],
    "quality": ["67fb770630948cab", "505c8abd44bbed70"],
    "agnostic": ["0d9fa08e070e4eb1", "c77fe00ef09b58d3"],
    "eval": ["2993f5e362b1b02e", "f30052c1215bef21"],
}


def digest(batch: dict) -> str:
    h = hashlib.sha256()
    for k in sorted(batch):
        v = np.ascontiguousarray(batch[k])
        h.update(f"{k}{v.dtype}{v.shape}".encode())
        h.update(v.tobytes())
    return h.hexdigest()[:16]


@pytest.fixture(scope="module")
def ds():
    return toy_dataset(seed=0, classes=tuple(range(8)), frames={"train": 24, "test_seen": 8})


@pytest.fixture(scope="module")
def offline(fixture_root, tmp_path_factory):
    from fsg_jax.data.convert import ConvertParams, convert
    from fsg_jax.data.dataset import OfflineDataset

    out = str(tmp_path_factory.mktemp("offline_loader"))
    convert(fixture_root[0], out, params=ConvertParams(min_class_pixels=1), progress=False)
    return OfflineDataset(out)


OFFLINE_SPEC = EpisodeSpec("train", 1, 33, shots=5, min_support_frames=1, depth_span_mm=20, query_scale_rotate=True)


@pytest.mark.parametrize("name", sorted(SPECS))
def test_batches_equal_those_of_the_code_before_the_cheaper_items(ds, name):
    size, kw = SPECS[name]
    sp = EpisodeSampler(ds, EpisodeSpec("train", 4, size, **kw))
    assert [digest(sp.batch(e, s)) for e, s in ((0, 0), (1, 1))] == BEFORE[name]


def test_items_decode_only_the_fields_they_use(offline):
    """Supports decode RGB and label only; the batches equal those over the fully decoded frames."""
    assert set(offline.example("train", 0, ("rgb", "label"))) & {"depth", "owner", "angle", "width"} == set()
    full = [offline.example("train", i) for i in range(len(offline.frames("train")))]
    part = offline.example("train", 1, episodes.SUPPORT_FIELDS)
    for k in ("rgb", "label", "rects", "object_ids"):
        np.testing.assert_array_equal(part[k], full[1][k])
    held = InMemoryDataset({"train": full}, min_class_pixels=1)
    assert held.class_frames("train") == offline.class_frames("train")
    a, b = EpisodeSampler(offline, OFFLINE_SPEC), EpisodeSampler(held, OFFLINE_SPEC)
    for step in range(a.steps_per_epoch):
        assert digest(a.batch(1, step)) == digest(b.batch(1, step))


MASK_KEYS = {"query_rgb", "fss_label", "supports", "support_masks", "support_frames", "seeds", "target_id", "frame"}


def test_mask_only_items_are_the_full_items_without_depth_and_grasp_maps(ds, offline):
    """`grasp_maps=False` (the few-shot stage): the same bytes for every key it keeps, from a query decoded to
    RGB and label only (the random draws do not depend on which maps an item carries), in training, crop and
    letterbox views, over the toy and an offline dataset."""
    letterbox = (33, dict(augment=False, view="letterbox", crop_size=40, shots=5, seed=6))
    for size, kw in (SPECS["fss"], SPECS["eval"], letterbox):
        full = EpisodeSampler(ds, EpisodeSpec("train", 4, size, **kw))
        part = EpisodeSampler(ds, EpisodeSpec("train", 4, size, grasp_maps=False, **kw))
        for e, s in ((0, 0), (1, 1)):
            a, b = full.batch(e, s), part.batch(e, s)
            assert set(b) == MASK_KEYS and set(a) - set(b) == {"query_depth_mm", "grasp", "angle", "width", "quality"}
            assert digest(b) == digest({k: a[k] for k in b})
    spec = dataclasses.replace(OFFLINE_SPEC, grasp_maps=False)
    a, b = EpisodeSampler(offline, OFFLINE_SPEC).batch(0, 0), EpisodeSampler(offline, spec).batch(0, 0)
    assert digest(b) == digest({k: a[k] for k in b})
    with pytest.raises(ValueError, match="continuous_grasp needs grasp_maps"):
        EpisodeSampler(ds, EpisodeSpec("train", 4, 33, class_agnostic=True, with_supports=False,
                                       continuous_grasp=True, grasp_maps=False))


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16, np.float32, np.bool_])
@pytest.mark.parametrize("channels", [0, 1, 3])
def test_flip_image_is_numpys_flip(dtype, channels):
    x = (np.random.default_rng(channels).random((5, 7) + ((channels,) if channels else ())) * 200).astype(dtype)
    for axis in (0, 1):
        y = augment.flip_image(x, axis)
        np.testing.assert_array_equal(y, np.flip(x, axis))
        assert y.dtype == x.dtype and y.flags.c_contiguous


def wait_until_ignoring_sigint(pid: int, timeout_s: float = 60.0) -> None:
    """Until process `pid` has started (its SIGINT disposition is 'ignore', /proc/<pid>/status)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with open(f"/proc/{pid}/status") as f:
            ignored = next(int(line.split()[1], 16) for line in f if line.startswith("SigIgn:"))
        if ignored & (1 << (signal.SIGINT - 1)):
            return
        time.sleep(0.05)
    raise AssertionError(f"worker {pid} did not start within {timeout_s} s")


def test_process_workers_give_the_samplers_batches_for_any_count(offline):
    sp = EpisodeSampler(offline, OFFLINE_SPEC)
    start = sp.steps_per_epoch - 1  # across an epoch boundary
    want = [digest(sp.batch(*sp.position(start + i))) for i in range(6)]
    for workers in (1, 2):
        with BatchLoader(sp, start, workers=workers, prefetch=1, kind="process") as loader:
            held = next(loader)  # kept while later batches reuse the other slots
            if workers == 2:  # Ctrl-C reaches the whole process group: workers leave it to the parent
                for child in multiprocessing.active_children():
                    wait_until_ignoring_sigint(child.pid)
                    os.kill(child.pid, signal.SIGINT)
            got = [digest(held)] + [digest(next(loader)) for _ in range(5)]  # each dropped at once
            assert digest(held) == want[0], "a batch in use must keep its slot"
            assert len(loader.processes.slots) <= workers + 2  # the in-flight batches, the held one, one spare
        assert got == want, f"{workers} process workers"
        held["query_rgb"][...] = 0  # writable, and still mapped after the loader closed
        assert multiprocessing.active_children() == []
    assert not glob.glob(os.path.join(_shm_dir(), f"{SHM_PREFIX}{os.getpid()}_*"))
    assert digest(pickle.loads(pickle.dumps(offline)).example("train", 0)) == digest(offline.example("train", 0))


def test_stale_batch_files_of_dead_processes_are_removed(tmp_path):
    dead = multiprocessing.get_context("spawn").Process(target=os.getpid)
    dead.start()
    dead.join()
    stale = tmp_path / f"{SHM_PREFIX}{dead.pid}_x"
    live = tmp_path / f"{SHM_PREFIX}{os.getpid()}_x"
    stale.write_bytes(b"1")
    live.write_bytes(b"1")
    assert remove_stale_batch_files(str(tmp_path)) == [str(stale)]
    assert live.exists()


def test_unknown_worker_kind_is_refused(ds):
    with pytest.raises(ValueError, match="data.worker_kind"):
        BatchLoader(EpisodeSampler(ds, EpisodeSpec("train", 4, 17)), kind="fork")


def test_process_rows_are_rows_of_the_batch(ds):
    from fsg_jax.train.distributed import ProcessRows

    sp = EpisodeSampler(ds, EpisodeSpec("train", 4, 17, seed=2))
    whole, part = sp.batch(1, 2), ProcessRows(sp, 1, 3).batch(1, 2)
    for k in whole:
        np.testing.assert_array_equal(part[k], whole[k][1:3])
