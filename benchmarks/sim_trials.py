"""Simulated-trials benchmark: the full 10 x 10 protocol for the reference policies, timed.

    python benchmarks/sim_trials.py [--trials 10] [--objects 10] [--seed 0] [--out benchmarks/results/sim_trials.json]

Runs `fsg_jax.sim.trials.run_trials` for the oracle (ground-truth mask + antipodal rule) and the
random-object policy, plus the support-set rendering a model policy adds (11 novel classes x 5 views),
and writes the physical table, the wall / CPU time of each run and the machine load to --out (and a
Markdown table next to it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--objects", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results", "sim_trials.json"))
    args = p.parse_args(argv)

    import pybullet as pb

    from fsg_jax.sim import protocol, report, trials

    results, record = {}, {"trials": args.trials, "objects": args.objects, "seed": args.seed, "cpus": os.cpu_count(),
                           "runs": {}}
    for name in ("oracle", "random"):
        load0, cpu0, t0 = os.getloadavg()[0], time.process_time(), time.perf_counter()
        with tempfile.TemporaryDirectory() as tmp:
            res = trials.run_trials(name, name, args.trials, args.objects, args.seed, tmp, progress=True)
        results[name] = res
        record["runs"][name] = {"wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(time.process_time() - cpu0, 1),
                                "load_avg_1min_before": round(load0, 2), "timing_s": res["timing_s"],
                                "table": report.table_rows({name: res})[0]}
    cfg = protocol.TrialConfig(seed=args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        lib = protocol.Library(cfg.num_classes, cfg.library_seed, tmp)
        t0, cpu0 = time.perf_counter(), time.process_time()
        for c in lib.novel:
            protocol.support_set(pb, lib, c, cfg)
        record["support_sets"] = {"classes": len(lib.novel), "shots": cfg.shots, "resolution": list(cfg.resolution),
                                  "wall_s": round(time.perf_counter() - t0, 1), "cpu_s": round(time.process_time() - cpu0, 1)}
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        json.dump(record, f, indent=1)
    md = report.table_markdown(results)
    with open(os.path.splitext(args.out)[0] + ".md", "w") as f:
        f.write(md)
    print(md + json.dumps({k: {kk: v[kk] for kk in ("wall_s", "cpu_s", "load_avg_1min_before")} for k, v in record["runs"].items()})
          + f"\nsupport sets: {record['support_sets']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
