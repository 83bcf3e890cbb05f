"""`fsg-jax convert --beam`: phase 1 of the conversion (one shard per scene) as an Apache Beam pipeline.

The pipeline is ``Create(jobs) | Reshuffle | Map(worker) | ToList | Map(write report)``: each element is one
scene job of `fsg_jax.data.convert` and `worker` is its per-scene function, so a shard written here is the
shard the local converter writes (same bytes, same source record, same temporary sibling renamed into
place). The Reshuffle keeps a runner from fusing the small ``Create`` with the conversion onto one worker.
Phase 2 (the splits) stays with the caller: it copies bytes and reads every shard's index.

Deterministic input errors (`FileNotFoundError`, `ValueError`, e.g. a malformed GraspNet file) are caught
per scene and written to a report beside the shards, so that the driver raises the same one-line error as
the local converter instead of a runner's traceback (and a runner does not retry them). Anything else
fails the pipeline as the runner reports it.

Every worker reads ``--root`` and writes ``--out`` through ordinary file paths: on a cluster both must be
mounted at the same path on every worker (NFS, a GCS FUSE mount). apache-beam is the optional extra
``beam``; it is imported only when a pipeline runs.
"""

from __future__ import annotations

import json
import os
import secrets
from typing import Any, Callable, Sequence

from fsg_jax.data.graspnet import GraspNetFormatError
from fsg_jax.data.output_files import atomic_path, remove_path

_ERRORS = {e.__name__: e for e in (FileNotFoundError, GraspNetFormatError, ValueError)}


def _beam():
    try:
        import apache_beam as beam
    except ImportError:
        raise ValueError("--beam needs apache-beam: pip install -e '.[beam]'") from None
    return beam


def pipeline_args(pairs: Sequence[str], workers: int) -> list[str]:
    """Beam command-line flags from ``--beam-option KEY=VALUE`` pairs, checked by Beam's own parser. On the
    DirectRunner (the default when no ``runner`` is named) `workers` > 1 becomes ``direct_num_workers``
    worker processes unless the pairs set it; the workers log at WARNING unless the pairs say otherwise."""
    flags: dict[str, str] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        key = key.strip().lstrip("-")
        if not sep or not key:
            raise ValueError(f"--beam-option {pair!r}: expected KEY=VALUE (a Beam pipeline option, e.g. runner=DirectRunner)")
        flags[key] = value
    flags.setdefault("default_sdk_harness_log_level", "WARNING")  # Beam's workers log every step at INFO
    if flags.get("runner", "DirectRunner") in ("DirectRunner", "direct") and workers > 1:
        flags.setdefault("direct_num_workers", str(workers))
        flags.setdefault("direct_running_mode", "multi_processing")
    args = [f"--{k}={v}" for k, v in flags.items()]
    _options(args)
    return args


def _options(args: Sequence[str]):
    """Beam's PipelineOptions of `args`; ValueError naming them when Beam's parser rejects one."""
    _beam()
    from apache_beam.options.pipeline_options import PipelineOptions

    options = PipelineOptions(list(args))
    try:
        options.get_all_options()
    except (SystemExit, ValueError) as err:  # argparse exits on a malformed value
        raise ValueError(f"--beam-option: Beam rejects {list(args)} ({err})") from None
    return options


def _guarded_job(job: tuple, worker: Callable[[Any], Any]) -> dict:
    """Run one scene job; a deterministic input error becomes part of the result instead of a failure."""
    try:
        worker(job)
        return {"scene": int(job[2]), "error": None}
    except (FileNotFoundError, ValueError) as err:
        kind = next(name for name, e in _ERRORS.items() if isinstance(err, e))  # most specific first
        return {"scene": int(job[2]), "error": [kind, str(err)]}


def _write_report(results: list[dict], path: str) -> None:
    with atomic_path(path) as tmp, open(tmp, "w") as f:
        json.dump(sorted(results, key=lambda r: r["scene"]), f)


def run_scene_jobs(worker: Callable[[Any], Any], jobs: Sequence[tuple], args: Sequence[str], report_dir: str) -> None:
    """Run ``worker(job)`` for every job on the Beam runner that `args` (Beam flags) select; raise the first
    input error a job reported (by scene) as the local converter would. `jobs` are (root, out, scene, ...)
    tuples and `report_dir` a folder every worker can write."""
    beam = _beam()
    options = _options(args)
    report = os.path.join(report_dir, f".beam-report-{secrets.token_hex(4)}.json")
    try:
        with beam.Pipeline(options=options) as p:
            _ = (
                p
                | "scenes" >> beam.Create(list(jobs))
                | "spread" >> beam.Reshuffle()
                | "convert" >> beam.Map(_guarded_job, worker)
                | "collect" >> beam.combiners.ToList()
                | "report" >> beam.Map(_write_report, report)
            )
        with open(report) as f:
            results = json.load(f)
    finally:
        remove_path(report)
    for r in results:
        if r["error"] is not None:
            kind, msg = r["error"]
            raise _ERRORS[kind](msg)
