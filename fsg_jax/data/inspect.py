"""`fsg-jax inspect`: what is in an offline dataset, and a picture of one frame with its maps."""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

from fsg_jax.data.dataset import OfflineDataset
from fsg_jax.data.heatmaps import compact_patch_corners
from fsg_jax.data.output_files import check_output_file, save_figure
from fsg_jax.data.plausibility import depth_warnings


def summary(ds) -> str:
    """Split sizes, classes with frame counts and mean pixel counts, rect counts."""
    lines = [f"dataset: {ds.path}", f"params:  {ds.metadata['params']}"]
    for split in ds.splits:
        src = ds.raw(split)
        n = len(src)
        class_frames = ds.class_frames(split)
        pixels: dict[int, list[int]] = {}
        rects = 0
        for i in range(n):
            ex = src[i]
            rects += len(ex["rects"])
            for oid, px in zip(ex["object_ids"].tolist(), ex["object_pixels"].tolist()):
                pixels.setdefault(oid, []).append(px)
        scenes = sorted({s for s, _ in ds.frames(split)})
        lines.append(f"\n[{split}] {n} frames from {len(scenes)} scenes, {rects} rects ({rects / max(n, 1):.0f} per frame)")
        lines.append(f"  {'class':>5} {'frames':>6} {'>=min px':>8} {'mean px':>9}")
        for oid in sorted(pixels):
            px = pixels[oid]
            lines.append(f"  {oid:>5} {len(px):>6} {len(class_frames.get(oid, [])):>8} {np.mean(px):>9.0f}")
    return "\n".join(lines)


def draw_frame(ex: dict, path: str, title: str = "") -> str:
    """A 2x3 panel PNG: RGB with rect centres, depth, label, owner, angle and width maps."""
    from matplotlib.figure import Figure  # no pyplot: the caller's backend and figure list are left alone

    fig = Figure(figsize=(15, 6.5))
    axes = fig.subplots(2, 3)
    owner = ex["owner"]
    mask = owner > 0
    rows, cols = np.nonzero((ex["label"] > 0) | mask)
    if rows.size:  # zoom on the objects, with a margin
        m = 40
        r0, r1 = max(rows.min() - m, 0), min(rows.max() + m, owner.shape[0])
        c0, c1 = max(cols.min() - m, 0), min(cols.max() + m, owner.shape[1])
    else:
        r0, r1, c0, c1 = 0, owner.shape[0], 0, owner.shape[1]
    panels = [
        ("rgb + compact patches", ex["rgb"], None),
        ("depth (mm)", np.where(ex["depth"] > 0, ex["depth"], np.nan), "viridis"),
        ("label (object id + 1)", np.where(ex["label"] > 0, ex["label"], np.nan), "tab20"),
        ("owner (object id + 1)", np.where(mask, owner, np.nan), "tab20"),
        ("angle bin (0..17)", np.where(mask, ex["angle"], np.nan), "twilight"),
        ("width bin (0..14, 10 mm)", np.where(mask, ex["width"], np.nan), "magma"),
    ]
    for ax, (name, img, cmap) in zip(axes.ravel(), panels):
        if cmap is None:
            ax.imshow(img)
            corners = compact_patch_corners(ex["rects"]) if len(ex["rects"]) else np.zeros((0, 4, 2))
            step = max(1, len(corners) // 400)
            for c in corners[::step]:
                ax.fill(c[:, 0], c[:, 1], facecolor="none", edgecolor="yellow", linewidth=0.4)
        else:
            im = ax.imshow(img, cmap=cmap, interpolation="nearest")
            fig.colorbar(im, ax=ax, fraction=0.03)
        ax.set_xlim(c0 - 0.5, c1 - 0.5)
        ax.set_ylim(r1 - 0.5, r0 - 0.5)
        ax.set_title(name)
        ax.set_axis_off()
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path, dpi=80)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dataset", help="folder given to `fsg-jax convert --out`")
    p.add_argument("--split", default=None, help="split of the frame to draw (default: the first)")
    p.add_argument("--index", type=int, default=0, help="record index of the frame to draw")
    p.add_argument("--png", default=None, help="where to write the picture (default: <dataset>/inspect.png)")
    p.add_argument("--verify", action="store_true",
                   help="first read and decode every record of every split (a corrupt shard is named)")


def run(args: argparse.Namespace) -> int:
    png = args.png or os.path.join(args.dataset, "inspect.png")
    ds = OfflineDataset(args.dataset)
    check_output_file(png, "--png")
    if args.verify:
        for split in ds.splits:
            n = ds.check(split, every_record=True)
            print(f"verified [{split}]: {n} records in {len(ds.shards(split))} shard(s)", file=sys.stderr)
    print(summary(ds))
    split = args.split or ds.splits[0]
    n = len(ds.raw(split))
    if not 0 <= args.index < n:
        raise ValueError(f"--index {args.index} is outside 0..{n - 1} for split {split}")
    ex = ds.example(split, args.index)
    for line in depth_warnings(ex["depth"], f"{split} #{args.index} (scene {ex['scene_id']} frame {ex['ann_id']})"):
        print(line, file=sys.stderr)
    draw_frame(ex, png, f"{split} #{args.index}: scene {ex['scene_id']} frame {ex['ann_id']}, {len(ex['rects'])} rects")
    print(f"\nwrote {png}", file=sys.stderr)
    return 0
