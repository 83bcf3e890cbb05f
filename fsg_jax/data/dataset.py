"""The offline dataset: one array_record example per GraspNet frame, written by tensorflow-datasets'
``GeneratorBasedBuilder`` **without TensorFlow** (images are stored as PNG bytes that we encode and decode
with OpenCV; tfds only writes and indexes the records) and read back with ``tfds.data_source``.

Example fields (see `FEATURES`): PNG bytes of rgb / depth (uint16 mm) / label / owner / angle / width,
the rect rows with their metric widths, object ids with their pixel counts, camK, scene and frame ids.
Dataset metadata (``metadata.json``): the conversion parameters, the frames of each split in order
(``frames[split][i] = [scene, ann]``; shuffling is disabled so record i is frame i), and the class index
``class_frames[split][obj_id] = [record indices where the class covers >= min_class_pixels]``.

Reading checks: the first use of a split (its frames, class index or records) checks each of its shard
files (it opens, holds the record count ``dataset_info.json`` gives, its first and last records read); a
record that cannot be read or decoded later is an error naming the shard file, the split and the record.
`OfflineDataset.check` with ``every_record`` reads and decodes everything (``fsg-jax inspect --verify``).
"""

from __future__ import annotations

import glob
import json
import os
from typing import Any, Iterator

import cv2
import numpy as np

from fsg_jax.data.graspnet import SPLIT_ORDER
from fsg_jax.data.output_files import atomic_path, remove_path, replace_path, temporary_sibling
from fsg_jax.data.shards import PNG_FIELDS, iter_shard_examples

BUILDER_NAME = "graspnet_planar"
VERSION = "1.0.0"


def encode_png(image: np.ndarray, what: str = "image") -> bytes:
    """PNG bytes of a uint8 / uint16 image (RGB images are stored as RGB, i.e. swapped for OpenCV)."""
    img = np.ascontiguousarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise ValueError(f"could not PNG-encode the {what} ({img.dtype}, {img.shape})")
    return buf.tobytes()


def decode_png(data: bytes, what: str = "image", rgb: bool = False) -> np.ndarray:
    """The image of PNG bytes as stored (colour as RGB); `rgb` = an 8-bit RGB image (what `encode_png` writes
    for the rgb field), decoded straight to RGB order without a second pass."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR_RGB if rgb else cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"corrupt PNG bytes ({what})")
    if img.ndim == 3 and not rgb:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def decode_example(example: dict, fields: tuple[str, ...] | None = None) -> dict:
    """A record from `tfds.data_source` with its PNG fields decoded to arrays (other fields unchanged);
    `fields` (names of `PNG_FIELDS`) decodes only those and drops the other PNG fields (None = every one)."""
    out = dict(example)
    for name in PNG_FIELDS:
        key = f"{name}_png"
        if key in out:
            data = out.pop(key)
            if fields is None or name in fields:
                out[name] = decode_png(data, key, rgb=name == "rgb")
    return out


def _features():
    import tensorflow_datasets as tfds

    f = tfds.features
    png = {f"{name}_png": f.Tensor(shape=(), dtype=np.object_) for name in PNG_FIELDS}
    return f.FeaturesDict(
        {
            **png,
            "rects": f.Tensor(shape=(None, 7), dtype=np.float32),
            "rect_widths_m": f.Tensor(shape=(None,), dtype=np.float32),
            "object_ids": f.Tensor(shape=(None,), dtype=np.int32),
            "object_pixels": f.Tensor(shape=(None,), dtype=np.int32),
            "camK": f.Tensor(shape=(3, 3), dtype=np.float64),
            "scene_id": np.int32,
            "ann_id": np.int32,
        }
    )


def _builder_class():
    """The builder class, created on first use so that importing this module does not import tfds."""
    global _BUILDER_CLASS
    if _BUILDER_CLASS is not None:
        return _BUILDER_CLASS
    import tensorflow_datasets as tfds

    class LocalInfo(tfds.core.DatasetInfo):
        def initialize_from_bucket(self) -> None:
            """Our datasets are never on the TFDS bucket: tfds's version asks GCS over the network and
            leaves an empty ``/tmp/tmp*tfds`` folder behind for every new builder."""

    class GraspnetPlanar(tfds.core.GeneratorBasedBuilder):
        """GraspNet-format frames with their planar grasp rects and owner/angle/width maps."""

        VERSION = tfds.core.Version(VERSION)
        name = BUILDER_NAME

        def __init__(self, *, split_sources: dict[str, list[str]], metadata: dict[str, Any], **kwargs):
            self._split_sources = split_sources
            self._metadata = metadata
            super().__init__(**kwargs)

        def _info(self):
            return LocalInfo(
                builder=self,
                features=_features(),
                metadata=tfds.core.MetadataDict(self._metadata),
                disable_shuffling=True,  # record i == frames[split][i]
            )

        def _split_generators(self, dl_manager):
            return {split: self._generate_examples(paths) for split, paths in self._split_sources.items()}

        def _generate_examples(self, paths: list[str]) -> Iterator[tuple[str, dict]]:
            for path in paths:
                yield from iter_shard_examples(path)

    GraspnetPlanar.__module__ = __name__  # tfds resolves the builder's code path from its module
    _BUILDER_CLASS = GraspnetPlanar
    return GraspnetPlanar


_BUILDER_CLASS = None


def make_builder(data_dir: str, split_sources: dict[str, list[str]], metadata: dict[str, Any]):
    """A tfds builder whose splits read the per-scene shards listed in `split_sources`."""
    return _builder_class()(split_sources=split_sources, metadata=metadata, data_dir=data_dir, file_format="array_record")


def canonical_records(path: str, chunk: int = 64) -> None:
    """Rewrite an array_record file with every tf.train.Example serialized deterministically. Protobuf
    writes a map's entries (an example's features) in an order that changes from process to process, and
    tfds serializes without asking for a fixed order, so two identical conversions would differ in bytes."""
    from array_record.python import array_record_module as ar
    from tensorflow_datasets.proto import tf_example_pb2

    reader = ar.ArrayRecordReader(path)
    try:
        n, options = reader.num_records(), reader.writer_options_string()
        with atomic_path(path) as tmp:
            writer = ar.ArrayRecordWriter(tmp, options)
            try:
                for start in range(0, n, chunk):
                    for rec in reader.read(start, min(n, start + chunk)):
                        writer.write(tf_example_pb2.Example.FromString(rec).SerializeToString(deterministic=True))
            finally:
                writer.close()
    finally:
        reader.close()


def write_dataset(out: str, split_sources: dict[str, list[str]], metadata: dict[str, Any]) -> str:
    """Build the dataset of `split_sources` in a temporary sibling of ``out/graspnet_planar`` and move it
    into place (replacing an earlier build only once the new one is complete); returns its folder."""
    final = os.path.join(out, BUILDER_NAME)
    stage = temporary_sibling(final, is_dir=True)
    try:
        builder = make_builder(stage, split_sources, metadata)
        builder.download_and_prepare()
        for path in sorted(glob.glob(os.path.join(stage, BUILDER_NAME, VERSION, "*.array_record-*"))):
            canonical_records(path)
        replace_path(os.path.join(stage, BUILDER_NAME), final)
    finally:
        remove_path(stage)  # tfds' download area and, after a failure, the partial build
    return dataset_dir(out)


def dataset_dir(out: str) -> str:
    """The versioned folder of the dataset written under `out` by `fsg-jax convert`."""
    path = os.path.join(out, BUILDER_NAME, VERSION)
    if not os.path.isfile(os.path.join(path, "dataset_info.json")):
        found = sorted(glob.glob(os.path.join(out, "**", "dataset_info.json"), recursive=True))
        if not found:
            raise FileNotFoundError(f"{path} (offline dataset) does not exist — run `fsg-jax convert --out {out}` first")
        path = os.path.dirname(found[0])
    return path


def _first_line(err) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def check_shard(path: str, records: int, split: str, every_record: bool = False) -> None:
    """Raise ValueError naming `path` and `split` unless the array_record shard opens, holds `records`
    records and its first and last (with `every_record`: all) records read back."""
    from array_record.python import array_record_module as ar

    where = f"{path} (split {split!r})"
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{where}: shard file is missing; convert the dataset again")
    if every_record:
        spans = [(lo, min(lo + 64, records)) for lo in range(0, records, 64)]
    else:
        spans = [(0, 1), (records - 1, records)] if records else []
    reader = ar.ArrayRecordReader(path)
    problem, count = None, None
    try:
        if reader.ok():
            count = reader.num_records()
            if count == records:
                for lo, hi in spans:
                    reader.read(lo, hi)
    except RuntimeError as err:
        problem = err
    try:
        reader.close()
    except RuntimeError as err:  # a reader that failed to open says why here
        problem = problem or err
    if problem is not None or count is None:
        raise ValueError(f"{where}: corrupt or truncated array_record shard ({_first_line(problem or 'unreadable')}); "
                         f"convert the dataset again")
    if count != records:
        raise ValueError(f"{where}: holds {count} records, dataset_info.json says {records}; convert the dataset "
                         f"again")


class _NamedReads:
    """A split's tfds data source whose read errors name the shard file, the split and the record."""

    def __init__(self, source, split: str, shards: list[tuple[str, int]]):
        self.source, self.split, self.shards = source, split, shards

    def __len__(self) -> int:
        return len(self.source)

    def where(self, index: int) -> str:
        first = 0
        for path, n in self.shards:
            if index < first + n:
                return f"{path} (split {self.split!r}, record {index})"
            first += n
        return f"split {self.split!r}, record {index}"

    def __getitem__(self, index: int) -> dict:
        try:
            return self.source[index]
        except IndexError:
            raise
        except Exception as err:  # noqa: BLE001 - Riegeli, protobuf and tfds decoding each raise their own
            raise ValueError(f"{self.where(index)}: corrupt record ({_first_line(err)}); convert the dataset "
                             f"again") from None


class OfflineDataset:
    """Read access to a converted dataset: ``ds.split('train')[i]`` is a decoded example."""

    def __init__(self, out: str):
        import tensorflow_datasets as tfds

        self.out, self.path = out, dataset_dir(out)
        self.builder = tfds.builder_from_directory(self.path)
        meta_path = os.path.join(self.path, "metadata.json")
        with open(meta_path) as f:
            self.metadata = json.load(f)
        self._sources: dict[str, Any] = {}

    def __reduce__(self):
        """Pickled as its folder (a loader's worker processes open their own readers)."""
        return OfflineDataset, (self.out,)

    @property
    def splits(self) -> list[str]:
        return [s for s in SPLIT_ORDER if s in self.builder.info.splits] + sorted(
            s for s in self.builder.info.splits if s not in SPLIT_ORDER
        )

    def shards(self, split: str) -> list[tuple[str, int]]:
        """(file, record count) of each shard of `split`, in record order."""
        if split not in self.builder.info.splits:
            raise ValueError(f"split {split!r} is not in {self.path}; it has {self.splits}")
        info = self.builder.info.splits[split]
        return [(os.fspath(p), int(n)) for p, n in zip(info.filepaths, info.shard_lengths)]

    def check(self, split: str, every_record: bool = False) -> int:
        """Check every shard of `split` (`check_shard`; with `every_record` also decode every record);
        returns the number of records. Errors name the shard file and the split."""
        shards = self.shards(split)
        for path, n in shards:
            check_shard(path, n, split, every_record)
        if every_record:
            for i in range(len(self.raw(split))):
                self.example(split, i)
        return sum(n for _, n in shards)

    def raw(self, split: str):
        if split not in self._sources:
            self.check(split)  # the first use of a split: before a sampler is built on it, before training
            self._sources[split] = _NamedReads(self.builder.as_data_source(split=split), split, self.shards(split))
        return self._sources[split]

    def __len__(self) -> int:
        return sum(len(self.raw(s)) for s in self.splits)

    def example(self, split: str, index: int, fields: tuple[str, ...] | None = None) -> dict:
        """Record `index` of `split`, decoded; `fields` = only those PNG fields (`decode_example`)."""
        source = self.raw(split)
        try:
            return decode_example(source[index], fields)
        except ValueError as err:
            if str(err).startswith("corrupt PNG"):
                raise ValueError(f"{source.where(index)}: {err}; convert the dataset again") from None
            raise

    def frames(self, split: str) -> list[tuple[int, int]]:
        self.raw(split)
        return [tuple(x) for x in self.metadata["frames"][split]]

    def class_frames(self, split: str) -> dict[int, list[int]]:
        """obj_id -> record indices of `split` where the class covers >= min_class_pixels ({} for a split the
        dataset does not have)."""
        if split in self.builder.info.splits:
            self.raw(split)
        return {int(k): v for k, v in self.metadata["class_frames"].get(split, {}).items()}
