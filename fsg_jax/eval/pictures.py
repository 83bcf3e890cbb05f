"""Fig. 3-style pictures of evaluation episodes (paper Fig. 3): one PNG per episode.

Top row: the query frame with the target's GT rects (green), the other objects' GT rects (grey) and the
predicted grasp (red, jaw edges thick), then the support images with their masks outlined. Bottom row (model
view): few-shot foreground and background probability, the few-shot mask (argmax), the map the grasp was
taken from (Q for FSG-Net) and the GT target mask.
"""

from __future__ import annotations

import os
from typing import Mapping

import numpy as np

from fsg_jax.data.output_files import save_figure
from fsg_jax.data.rects import rect_corners
from fsg_jax.eval.evaluate import episode_record
from fsg_jax.eval.metrics import pred_rect


def _poly(ax, rows, colour, lw=1.0, alpha=1.0):
    if len(rows) == 0:
        return
    for c in rect_corners(np.asarray(rows)[:, :5]):
        closed = np.vstack([c, c[:1]])
        ax.plot(closed[:, 0], closed[:, 1], color=colour, lw=lw, alpha=alpha)


def draw_episode(path: str, example: Mapping, item: Mapping, maps: Mapping, record: Mapping | None = None,
                 title: str = "") -> str:
    """Write one episode's picture. `example`: the decoded query frame; `item`: the episode (model view,
    supports); `maps`: the runner's maps of this episode; `record`: its `episode_record` (grasp, outcomes)."""
    from matplotlib.figure import Figure  # no pyplot: the caller's backend and figure list are left alone

    supports = np.asarray(item["supports"])
    masks = np.asarray(item["support_masks"])
    k = supports.shape[0]
    panels_bottom = ["fss fg", "fss bg", "fss mask", "Q / score", "GT target"]
    ncols = max(2 + k, len(panels_bottom))
    fig = Figure(figsize=(2.3 * ncols, 4.9))
    axes = fig.subplots(2, ncols, squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    target = int(item["target_id"])
    gs = axes[0, 0].get_gridspec()
    axes[0, 0].remove()
    axes[0, 1].remove()
    ax = fig.add_subplot(gs[0, 0:2])  # the query spans two columns (frames are wider than tall)
    ax.axis("off")
    ax.imshow(example["rgb"])
    rects = np.asarray(example["rects"])
    if rects.size:
        is_t = np.rint(rects[:, 6]).astype(int) == target
        _poly(ax, rects[~is_t], "0.75", 0.6, 0.6)
        _poly(ax, rects[is_t], "lime", 0.8)
    if record is not None:
        g = record["grasp"]
        row = pred_rect(g["x"], g["y"], g["theta"], g["width_px"], g["jaw_px"])[None]
        _poly(ax, row, "red", 2.0)
        ax.plot([g["x"]], [g["y"]], "r+", ms=8)
        ok = "✓" if record.get("sem_gr") else "✗"
        ax.set_title(f"query, target {target}  SemGR {ok}\nSem {int(record['sem'])} AgnGR {int(record['agn_gr'])} "
                     f"IoU {record['max_iou_target']:.2f}", fontsize=8)
    else:
        ax.set_title(f"query, target {target}", fontsize=8)
    h, w = example["rgb"].shape[:2]
    ax.set_xlim(-0.5, w - 0.5)
    ax.set_ylim(h - 0.5, -0.5)
    for j in range(k):
        a = axes[0, 2 + j]
        a.imshow(supports[j].astype(np.uint8))
        a.contour(masks[j], levels=[0.5], colors="yellow", linewidths=1.0)
        a.set_title(f"support {j + 1}", fontsize=8)
    fg = np.asarray(maps.get("fss_fg", np.zeros_like(maps["score"])), np.float32)
    score = np.asarray(maps["score"], np.float64)
    finite = np.isfinite(score)
    shown = np.where(finite, score, np.nan)
    label = np.asarray(item["fss_label"]).astype(np.float32)
    label[label == 255] = np.nan
    imgs = [(fg, "magma", (0, 1)), (1 - fg, "magma", (0, 1)),
            (np.asarray(maps.get("fss_mask", fg > 0.5), np.float32), "gray", (0, 1)),
            (shown, "viridis", None), (label, "gray", (0, 1))]
    for j, ((img, cmap, lim), name) in enumerate(zip(imgs, panels_bottom)):
        a = axes[1, j]
        kw = {} if lim is None else {"vmin": lim[0], "vmax": lim[1]}
        a.imshow(img, cmap=cmap, **kw)
        if record is not None and j == 3:
            a.plot([record["grasp"]["u"]], [record["grasp"]["v"]], "r+", ms=8)
        a.set_title(name, fontsize=8)
    if title:
        fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    return save_figure(fig, path, dpi=90)


def draw_episodes(ds, sink: Mapping[int, Mapping], spec, out_dir: str, split: str, records: Mapping | None = None) -> list[str]:
    """Pictures of the episodes kept by `evaluate(..., keep_maps=..., maps_sink=sink)`."""
    paths = []
    for i, entry in sorted(sink.items()):
        item, maps = entry["item"], entry["maps"]
        ex = ds.example(spec.split, int(item["frame"]))
        rec = episode_record(i, item, maps, ex, spec)
        paths.append(draw_episode(os.path.join(out_dir, f"{split}_episode{i:03d}.png"), ex, item, maps, rec,
                                  title=f"{split} episode {i}: scene {rec['scene_id']} frame {rec['ann_id']}"))
    return paths
