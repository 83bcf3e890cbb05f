"""`fsg-jax plot W [--out PNG]`: training curves of a work dir (its metrics.jsonl) drawn to a PNG."""

from __future__ import annotations

import argparse
import json
import os

from fsg_jax.data.output_files import check_output_file, save_figure


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("workdir", nargs="+", help="work dir(s) with a metrics.jsonl")
    parser.add_argument("--out", default=None, help="PNG path (default: W/curves.png of the first work dir)")


def read_metrics(workdir: str) -> list[dict]:
    path = os.path.join(workdir, "metrics.jsonl")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (training metrics) does not exist - has `fsg-jax train` run in {workdir}?")
    rows = []
    with open(path) as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                row = json.loads(line)
            except ValueError as err:
                raise ValueError(f"{path} line {n} is not JSON ({err})") from None
            if not isinstance(row, dict) or not isinstance(row.get("step"), int) or "split" not in row:
                raise ValueError(f"{path} line {n} is not a metrics row (a JSON object with 'step' and 'split')")
            rows.append(row)
    return rows


def plot_curves(workdirs: list[str], out: str) -> str:
    runs = [(w, read_metrics(w)) for w in workdirs]  # every input and the output checked before drawing
    check_output_file(out, "--out")
    from matplotlib.figure import Figure  # no pyplot: the caller's backend and figure list are left alone

    fig = Figure(figsize=(7, 4))
    ax = fig.subplots()
    for w, rows in runs:
        name = os.path.basename(os.path.normpath(w))
        colour = None
        for split, style in (("train", "-"), ("val", "o--")):
            pts = [(r["step"], r["loss"]) for r in rows if r["split"] == split and "loss" in r]
            if pts:
                (line,) = ax.plot(*zip(*pts), style, label=f"{name} {split}", markersize=4, color=colour)
                colour = line.get_color()  # a run's validation points take its training curve's colour
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return save_figure(fig, out, dpi=100)


def run(args: argparse.Namespace) -> int:
    out = args.out or os.path.join(args.workdir[0], "curves.png")
    print(plot_curves(args.workdir, out))
    return 0
