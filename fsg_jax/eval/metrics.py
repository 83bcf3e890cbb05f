"""The paper's metrics, exactly: rectangle IoU, A_Sem (and A_Loc) / A_SemGR / A_AgnGR, Wilson intervals, few-shot IoU.

Rectangle IoU (paper §VI-B, the metric of GG-CNN's ``GraspRectangle.iou``)
---------------------------------------------------------------------------
A predicted rectangle and a GT rectangle have IoU 0 when their angles differ by more than 30 deg modulo pi
(GG-CNN: ``|((tp - tg + pi/2) mod pi) - pi/2| > pi/6``; exactly 30 deg still passes, as in GG-CNN). Otherwise
the IoU is that of the pixel sets of the two **full** rectangles, each filled with the inclusive polygon rule
of ``skimage.draw.polygon`` on an unclipped canvas (pixels with a negative row or column are not drawn,
nothing else is clipped), ``|P & G| / |P | G|``.

How the corners are built. A grid point can lie exactly on a rectangle's edge (an integer centre and a
30 deg angle already produce some), so which float corners we rasterise decides single pixels. We build
them the way GG-CNN does for a rect row (reference notes §6, "Mapping a GraspNet rect row to a GG-CNN
rectangle"): ``(cx, cy, ox, oy, h) -> Grasp(center=(cy, cx), theta=rect_angle, length=2|o - c|,
width=h).as_gr``, with ``as_gr``'s corner formulas in the same float order (:func:`grasp_corners`). The
angle used by the 30 deg test is, as in GG-CNN, re-measured from the corners (p1 - p0). graspnetAPI's own
drawing (``c +- a +- n``, :func:`fsg_jax.data.rects.rect_corners`) is the same rectangle; it differs from
these corners only in the last bits.

A prediction can be scored as a rect row (:func:`grasp_iou` of :func:`pred_rect`) or from its own
parameters (:func:`predicted_grasp_iou`, GG-CNN's ``Grasp(peak, angle, length, width).as_gr``). The two
agree except for such on-edge grid points, because the detour through ``(ox, oy)`` moves the corners by a few
ulps: the reference vector "L = 120, W = 60" is 0.166505 on the grasp path and 0.166528 (one pixel) on the
rect-row path — which is exactly what GG-CNN itself gives for the rect rows. Both are GG-CNN-exact for their
input.

What we mirror about GG-CNN's centre truncation: ``GraspRectangle.center`` truncates with ``astype(int)``,
but ``iou`` reads the corner ``points`` directly and never the centre, so GT rectangles here keep their float
centre ``(cy, cx)``. Truncation would only enter if a GT rectangle loaded from a file were converted back
into a ``Grasp`` (``as_grasp``) before the IoU, which neither GG-CNN's nor our metric does.

The accuracies (paper §VI-B)
----------------------------
For one episode (a query frame, a target object id and one predicted grasp) with the frame's GT rects:

* ``sem_gr`` (A_SemGR): max IoU over the GT rects **of the target** ``> 0.25``;
* ``sem`` (A_Sem): the same with the threshold lowered to 0, i.e. IoU ``> 0`` (target located; the 30 deg
  angle condition still holds, since a failed angle test gives IoU 0). The paper's literal reading: it
  relaxes "the first condition" (the IoU threshold) only;
* ``loc`` (A_Loc): IoU ``> 0`` with a GT rect of the target **without** the angle test — the location-only
  reading of the paper's purpose ("to evaluate the ability of the network to correctly locate the right
  target, without taking into account the grasp success"); ``sem`` implies ``loc``;
* ``agn_gr`` (A_AgnGR): max IoU over the GT rects of **any** object ``> 0.25``.

An episode is ``scorable`` when the target has at least one GT rect in the scored set (the view's); an
unscorable one fails A_Sem, A_Loc and A_SemGR whatever the prediction. `AccuracyTable` counts them per
row and, with ``unscorable='exclude'``, leaves them out of those three denominators (A_AgnGR keeps every
episode: any object's rect scores it).

Thresholds are strict (``>``) as GG-CNN's ``calculate_iou_match``. The paper writes ``|dtheta| < 30 deg``;
GG-CNN lets exactly 30 deg pass and we follow GG-CNN (a measure-zero difference). An episode without a
prediction (the predictor found no grasp) fails all three.

The predicted rectangle's size: opening = the decoded width in pixels, jaw = GraspNet's 0.02 m finger
projected at the grasp's depth (`fsg_jax.data.decode.jaw_px_at_depth`). Upstream FSG-Net's ``calculate_iou_match`` in its
FSS mode instead overwrote the predicted jaw with each compared GT's jaw (``overwrite_w``); we do not, so
the prediction is one fixed rectangle, as in GG-CNN (whose jaw is length / 2).

Negative coordinates: pixels with a negative row or column are dropped (skimage's ``polygon`` without a
shape; reference notes §6). Upstream FSG-Net's notes mention them wrapping around with an older
skimage; we do not reproduce that.

The GT set: all rect rows of the query frame after the **same** filters as the training targets — the
friction threshold (keep ``score >= 1.1 - mu_max``; GraspNet's column 5 is ``1.1 - mu``) and the approach
filter (camera-frame approach within the training cone of the viewing ray) — with the object id in column 6.
It is the caller's job (the data layer) to apply them; this module takes the rows as given.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Iterable, Mapping

import numpy as np

from fsg_jax.data.rects import rasterize_polygons, rect_angle, rect_opening_px
from fsg_jax.data.rect_spans import is_degenerate, mask_overlap, pixel_counts, row_spans

ANGLE_THRESHOLD = np.pi / 6  # 30 deg, GG-CNN's default
GRASP_IOU_THRESHOLD = 0.25  # GG-CNN's hard-coded threshold, strict
METRICS = ("A_Sem", "A_Loc", "A_SemGR", "A_AgnGR")
_OUTCOME_KEY = {"A_Sem": "sem", "A_Loc": "loc", "A_SemGR": "sem_gr", "A_AgnGR": "agn_gr"}
SEMANTIC_METRICS = ("A_Sem", "A_Loc", "A_SemGR")  # need a GT rect of the target (module docstring)
UNSCORABLE_RULES = ("fail", "exclude")  # an unscorable episode fails the semantic metrics / leaves them
NO_ANGLE_TEST = np.pi / 2  # angle_difference is at most pi/2: every angle passes (A_Loc)


# --------------------------------------------------------------------------------------------------------
# Predicted grasp -> rect row
# --------------------------------------------------------------------------------------------------------


def pred_rect(x, y, theta, opening_px, jaw_px, score: float = np.nan, object_id: float = -1.0) -> np.ndarray:
    """The rect row ``[cx, cy, ox, oy, height_px, score, object_id]`` of a predicted grasp.

    ``(x, y)`` is the grasp centre (column, row), ``theta`` the angle in fsg_jax's convention
    (``atan2(-(oy - cy), ox - cx)``, counter-clockwise in the image), ``opening_px`` the full opening and
    ``jaw_px`` the jaw size. The open point is ``o = c + opening/2 * (cos theta, -sin theta)``, so
    ``rect_angle(row) == wrap_angle(theta)`` and ``rect_opening_px(row) == opening_px`` (up to rounding).
    """
    half = 0.5 * float(opening_px)
    t = float(theta)
    return np.array(
        [x, y, x + half * np.cos(t), y - half * np.sin(t), jaw_px, score, object_id], np.float64
    )


# --------------------------------------------------------------------------------------------------------
# Rectangle IoU
# --------------------------------------------------------------------------------------------------------


def rect_to_grasp(rects: np.ndarray) -> np.ndarray:
    """Rect rows (N, >=5) -> grasps (N, 5) ``[center_row, center_col, theta, length_px, width_px]``.

    GG-CNN's parameters (reference notes §6 mapping): centre (cy, cx), theta = ``rect_angle``, length =
    full opening ``2 |o - c|``, width = jaw size ``height_px``.
    """
    rects = np.atleast_2d(np.asarray(rects, np.float64))
    if rects.shape[1] < 5:
        raise ValueError(f"rect rows need at least 5 columns [cx, cy, ox, oy, height_px], got {rects.shape}")
    return np.stack(
        [rects[:, 1], rects[:, 0], rect_angle(rects), rect_opening_px(rects), rects[:, 4]], axis=1
    )


def grasp_corners(grasps: np.ndarray) -> np.ndarray:
    """Corners (N, 4, 2) as (row, col) of grasps ``[row, col, theta, length, width]`` — GG-CNN's ``as_gr``.

    The same float operations in the same order as ``Grasp.as_gr`` (see the module docstring for why that
    matters): ``p0 = (y1 - w/2 xo, x1 - w/2 yo)``, ``p1 = (y2 - w/2 xo, x2 - w/2 yo)``,
    ``p2 = (y2 + w/2 xo, x2 + w/2 yo)``, ``p3 = (y1 + w/2 xo, x1 + w/2 yo)`` with ``xo = cos theta``,
    ``yo = sin theta``, ``y1 = r + l/2 yo``, ``x1 = c - l/2 xo``, ``y2 = r - l/2 yo``, ``x2 = c + l/2 xo``.
    """
    g = np.atleast_2d(np.asarray(grasps, np.float64))
    row, col, theta, length, width = g.T
    xo, yo = np.cos(theta), np.sin(theta)
    hl, hw = length / 2, width / 2
    y1, x1 = row + hl * yo, col - hl * xo
    y2, x2 = row - hl * yo, col + hl * xo
    rows = np.stack([y1 - hw * xo, y2 - hw * xo, y2 + hw * xo, y1 + hw * xo], axis=1)
    cols = np.stack([x1 - hw * yo, x2 - hw * yo, x2 + hw * yo, x1 + hw * yo], axis=1)
    return np.stack([rows, cols], axis=2)


def corners_angle(corners_rc: np.ndarray) -> np.ndarray:
    """GG-CNN's ``GraspRectangle.angle`` of (N, 4, 2) (row, col) corners, in [-pi/2, pi/2)."""
    c = np.asarray(corners_rc, np.float64)
    with np.errstate(invalid="ignore"):  # non-finite rows give nan, which fails the angle test
        dx = c[:, 1, 1] - c[:, 0, 1]
        dy = c[:, 1, 0] - c[:, 0, 0]
        return (np.arctan2(-dy, dx) + np.pi / 2) % np.pi - np.pi / 2


def angle_difference(theta_a, theta_b) -> np.ndarray:
    """|theta_a - theta_b| modulo pi, in [0, pi/2] (GG-CNN's form)."""
    return np.abs((np.asarray(theta_a) - np.asarray(theta_b) + np.pi / 2) % np.pi - np.pi / 2)


def corners_iou(
    pred_rc: np.ndarray, gts_rc: np.ndarray, angle_threshold: float = ANGLE_THRESHOLD, max_cells: int = 1 << 21
) -> np.ndarray:
    """IoU of one rectangle (4, 2) against many (M, 4, 2), all corners as (row, col): ``GraspRectangle.iou``.

    Only GT rectangles that pass the angle test and whose corner box meets the prediction's pixels are
    measured (others have IoU 0: empty intersection); their pixels are counted row by row
    (:mod:`fsg_jax.data.rect_spans`, identical pixel sets to ``rasterize_polygons``).
    """
    pred_rc = np.asarray(pred_rc, np.float64).reshape(1, 4, 2)
    gts_rc = np.asarray(gts_rc, np.float64).reshape(-1, 4, 2)
    m = gts_rc.shape[0]
    ious = np.zeros(m, np.float64)
    if m == 0:
        return ious
    ok = angle_difference(corners_angle(pred_rc), corners_angle(gts_rc)) <= angle_threshold
    _, pr, pc = rasterize_polygons(pred_rc[..., ::-1], None)
    if pr.size == 0 or not ok.any():
        return ious
    r0, c0, r1, c1 = pr.min(), pc.min(), pr.max(), pc.max()
    # A GT polygon's pixels lie in [floor(min), ceil(max)] of its corners: skip boxes that miss the prediction.
    lo, hi = np.floor(gts_rc.min(axis=1)), np.ceil(gts_rc.max(axis=1))
    ok &= (lo[:, 0] <= r1) & (hi[:, 0] >= r0) & (lo[:, 1] <= c1) & (hi[:, 1] >= c0)
    idx = np.nonzero(ok)[0]
    if idx.size == 0:
        return ious
    pmask = np.zeros((r1 - r0 + 1, c1 - c0 + 1), bool)
    pmask[pr - r0, pc - c0] = True
    gts_xy = gts_rc[idx][..., ::-1]
    inter = np.zeros(idx.size, np.int64)
    g_size = np.zeros(idx.size, np.int64)
    # Row spans (fast, pixel-exact, see rect_spans) for proper quads; the pixel rasteriser for degenerate ones.
    degenerate = is_degenerate(gts_xy)
    proper = np.nonzero(~degenerate)[0]
    # Chunks of similar row counts keep the (polygons x rows) span arrays small even beside a huge rect.
    ys = gts_xy[proper, :, 1]
    n_rows = np.maximum(np.ceil(ys.max(axis=1)) - np.maximum(0.0, ys.min(axis=1)) + 1, 1.0)
    order = proper[np.argsort(n_rows, kind="stable")]
    n_rows = np.sort(n_rows, kind="stable")
    start = 0
    while start < order.size:
        cells = np.arange(1, order.size - start + 1) * n_rows[start:]  # ascending: rows ascend
        stop = start + max(1, int(np.searchsorted(cells, max_cells, side="right")))
        sel = order[start:stop]
        spans = row_spans(gts_xy[sel])
        inter[sel] = mask_overlap(pmask, r0, c0, *spans)
        g_size[sel] = pixel_counts(spans[1], spans[2], spans[3][0])
        start = stop
    if degenerate.any():
        k, gr, gc = rasterize_polygons(gts_xy[degenerate], None)
        inside = (gr >= r0) & (gr <= r1) & (gc >= c0) & (gc <= c1)
        hit = np.zeros(k.shape, bool)
        hit[inside] = pmask[gr[inside] - r0, gc[inside] - c0]
        inter[degenerate] = np.bincount(k, weights=hit, minlength=int(degenerate.sum())).astype(np.int64)
        g_size[degenerate] = np.bincount(k, minlength=int(degenerate.sum()))
    union = pr.size + g_size - inter
    ious[idx] = inter / union  # union >= |P| > 0
    return ious


def grasp_iou(pred: np.ndarray, gts: np.ndarray, angle_threshold: float = ANGLE_THRESHOLD) -> np.ndarray:
    """IoU (M,) of a predicted rect row ``[cx, cy, ox, oy, height_px, ...]`` against GT rect rows (M, >=5).

    Agrees with GG-CNN's ``GraspRectangle.iou`` applied to the ``Grasp(...).as_gr`` rectangles of the rows
    (module docstring). Extra columns are ignored.
    """
    gts = np.asarray(gts, np.float64)
    if gts.size == 0:
        return np.zeros(0, np.float64)
    pred_rc = grasp_corners(rect_to_grasp(np.asarray(pred, np.float64).reshape(1, -1)))[0]
    return corners_iou(pred_rc, grasp_corners(rect_to_grasp(gts)), angle_threshold)


def predicted_grasp_iou(grasp, gts: np.ndarray, angle_threshold: float = ANGLE_THRESHOLD) -> np.ndarray:
    """IoU (M,) of a predicted grasp ``(x, y, theta, opening_px, jaw_px)`` against GT rect rows (M, >=5).

    The prediction's corners come straight from its parameters (``Grasp((y, x), theta, opening, jaw).as_gr``,
    what GG-CNN does with its own predictions), without the detour through a rect row. It equals
    :func:`grasp_iou` of ``pred_rect(*grasp)`` except, rarely, for a grid point lying exactly on an edge
    (the round trip through ``(ox, oy)`` moves the corners by a few ulps); the reference test vectors are
    reproduced exactly on this path.
    """
    x, y, theta, opening_px, jaw_px = (float(v) for v in grasp)
    gts = np.asarray(gts, np.float64)
    if gts.size == 0:
        return np.zeros(0, np.float64)
    pred_rc = grasp_corners(np.array([[y, x, theta, opening_px, jaw_px]]))[0]
    return corners_iou(pred_rc, grasp_corners(rect_to_grasp(gts)), angle_threshold)


# --------------------------------------------------------------------------------------------------------
# Episode outcomes and accuracies
# --------------------------------------------------------------------------------------------------------


def grasp_outcomes(
    pred: np.ndarray | None,
    gt_rects: np.ndarray,
    target_id: int,
    iou_threshold: float = GRASP_IOU_THRESHOLD,
    *,
    pred_grasp=None,
) -> dict:
    """One episode's outcomes: ``{'sem', 'loc', 'sem_gr', 'agn_gr', 'scorable'}`` booleans plus the two max
    IoUs (module docstring).

    ``pred``: the predicted rect row (see :func:`pred_rect`), or None when no grasp was predicted (fails
    all three). Alternatively pass ``pred=None, pred_grasp=(x, y, theta, opening_px, jaw_px)`` to score
    the grasp's own corners (:func:`predicted_grasp_iou`). ``gt_rects``: the frame's filtered GT rect rows (M, 7) with the object id in column 6 (module
    docstring). ``target_id``: the episode's target object id.
    """
    gt_rects = np.asarray(gt_rects, np.float64)
    if gt_rects.size == 0:
        gt_rects = gt_rects.reshape(0, 7)
    if gt_rects.ndim != 2 or gt_rects.shape[1] < 7:
        raise ValueError(f"gt_rects must be (M, 7) [cx, cy, ox, oy, h, score, object_id], got {gt_rects.shape}")
    if pred_grasp is not None and pred is not None:
        raise ValueError("grasp_outcomes: pass the prediction as a rect row or as pred_grasp, not both")
    if gt_rects.shape[0] == 0 or (pred is None and pred_grasp is None):
        ious = np.zeros(gt_rects.shape[0])
    elif pred_grasp is not None:
        ious = predicted_grasp_iou(pred_grasp, gt_rects)
    else:
        ious = grasp_iou(pred, gt_rects)
    is_target = np.rint(gt_rects[:, 6]).astype(np.int64) == int(target_id)
    max_target = float(ious[is_target].max(initial=0.0))
    max_any = float(ious.max(initial=0.0))
    located = max_target > 0.0
    if not located and is_target.any() and (pred is not None or pred_grasp is not None):  # the angle test off
        mine = gt_rects[is_target]
        loc = predicted_grasp_iou(pred_grasp, mine, NO_ANGLE_TEST) if pred_grasp is not None else grasp_iou(
            pred, mine, NO_ANGLE_TEST)
        located = bool(loc.max() > 0.0)
    return {
        "sem": max_target > 0.0,
        "loc": located,
        "scorable": bool(is_target.any()),
        "sem_gr": max_target > iou_threshold,
        "agn_gr": max_any > iou_threshold,
        "max_iou_target": max_target,
        "max_iou_any": max_any,
    }


def wilson_interval(correct: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (95 % by default); (nan, nan) when n = 0."""
    if n <= 0:
        return (math.nan, math.nan)
    if not 0 <= correct <= n:
        raise ValueError(f"wilson_interval: need 0 <= correct <= n, got correct={correct}, n={n}")
    p = correct / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z / denom * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n))
    lo = 0.0 if correct == 0 else max(0.0, centre - half)  # exact ends, not 1 - 1e-16
    hi = 1.0 if correct == n else min(1.0, centre + half)
    return (lo, hi)


def accuracy_cell(correct: int, n: int) -> dict:
    """``{'correct', 'n', 'accuracy', 'ci_low', 'ci_high'}`` (fractions in [0, 1]; nan when n = 0)."""
    lo, hi = wilson_interval(correct, n)
    return {"correct": int(correct), "n": int(n), "accuracy": correct / n if n else math.nan, "ci_low": lo, "ci_high": hi}


@dataclasses.dataclass
class AccuracyTable:
    """Counts of correct episodes per (model, split, metric); ``add`` one episode's outcomes at a time.

    ``unscorable``: 'fail' (an episode whose target has no GT rect in the view fails A_Sem / A_Loc /
    A_SemGR, the default) or 'exclude' (it leaves those three denominators; A_AgnGR keeps it). Either way
    the row counts them. ``results()`` gives the nested dict ``{model: {split: {metric: accuracy_cell,
    'episodes': n, 'unscorable': k, 'unscorable_rule': rule}}}`` that :mod:`fsg_jax.eval.tables` writes.
    """

    counts: dict = dataclasses.field(default_factory=dict)
    unscorable: str = "fail"
    episodes: dict = dataclasses.field(default_factory=dict)  # {(model, split): [episodes, unscorable]}

    def __post_init__(self):
        if self.unscorable not in UNSCORABLE_RULES:
            raise ValueError(f"AccuracyTable: unscorable must be one of {UNSCORABLE_RULES}, got {self.unscorable!r}")

    def add(self, model: str, split: str, outcomes: Mapping[str, bool]) -> None:
        cell = self.counts.setdefault(model, {}).setdefault(split, {m: [0, 0] for m in METRICS})
        seen = self.episodes.setdefault((model, split), [0, 0])
        scorable = bool(outcomes["scorable"])
        seen[0] += 1
        seen[1] += not scorable
        for metric in METRICS:
            if not scorable and self.unscorable == "exclude" and metric in SEMANTIC_METRICS:
                continue
            cell[metric][0] += bool(outcomes[_OUTCOME_KEY[metric]])
            cell[metric][1] += 1

    def add_many(self, model: str, split: str, outcomes: Iterable[Mapping[str, bool]]) -> None:
        for o in outcomes:
            self.add(model, split, o)

    def cell(self, model: str, split: str, metric: str) -> dict:
        correct, n = self.counts.get(model, {}).get(split, {}).get(metric, (0, 0))
        return accuracy_cell(correct, n)

    def results(self) -> dict:
        out: dict = {}
        for model, splits in self.counts.items():
            for split in splits:
                n, k = self.episodes[(model, split)]
                out.setdefault(model, {})[split] = {
                    **{metric: self.cell(model, split, metric) for metric in METRICS},
                    "episodes": n, "unscorable": k, "unscorable_rule": self.unscorable}
        return out


# --------------------------------------------------------------------------------------------------------
# Few-shot segmentation IoU (PASCAL-5i protocol)
# --------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class SegmentationIoU:
    """Few-shot segmentation IoU accumulated over episodes, PASCAL-5i style (PFENet / ASGNet ``test.py``).

    * class IoU: foreground intersection and union of each target class summed over **all** its episodes,
      then divided (not a mean of per-episode IoUs); the fold's mIoU is the mean over its classes;
    * FB-IoU: background and foreground IoU, each summed over all episodes of every class, then averaged.

    GT pixels equal to ``ignore_index`` (255) count for neither. Unlike PFENet (``/(union + 1e-10)``), a class
    whose union is empty gets nan, not 0.
    """

    ignore_index: int = 255
    class_inter: dict = dataclasses.field(default_factory=dict)
    class_union: dict = dataclasses.field(default_factory=dict)
    class_episodes: dict = dataclasses.field(default_factory=dict)
    fb_inter: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2, np.int64))
    fb_union: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2, np.int64))

    def add(self, pred_mask: np.ndarray, gt_mask: np.ndarray, class_id: int) -> None:
        """One episode: predicted binary mask and GT mask (0 / 1 / ignore) of the same shape."""
        pred = np.asarray(pred_mask)
        gt = np.asarray(gt_mask)
        if pred.shape != gt.shape:
            raise ValueError(f"SegmentationIoU.add: prediction {pred.shape} and GT {gt.shape} differ in shape")
        valid = gt != self.ignore_index
        bad = valid & (gt != 0) & (gt != 1)
        if bad.any():
            raise ValueError(f"SegmentationIoU.add: GT values must be 0, 1 or {self.ignore_index}, got {np.unique(gt[bad])}")
        p_fg = (pred != 0) & valid
        g_fg = (gt == 1) & valid
        p_bg = (pred == 0) & valid
        g_bg = (gt == 0) & valid
        inter = np.array([np.sum(p_bg & g_bg), np.sum(p_fg & g_fg)], np.int64)
        union = np.array([np.sum(p_bg | g_bg), np.sum(p_fg | g_fg)], np.int64)
        c = int(class_id)
        self.class_inter[c] = self.class_inter.get(c, 0) + int(inter[1])
        self.class_union[c] = self.class_union.get(c, 0) + int(union[1])
        self.class_episodes[c] = self.class_episodes.get(c, 0) + 1
        self.fb_inter += inter
        self.fb_union += union

    def class_iou(self) -> dict[int, float]:
        return {c: (self.class_inter[c] / u if u else math.nan) for c, u in sorted(self.class_union.items())}

    def mean_iou(self, classes: Iterable[int] | None = None) -> float:
        """Mean class IoU over ``classes`` (default: every class seen); a requested class never seen raises."""
        per_class = self.class_iou()
        classes = sorted(per_class) if classes is None else [int(c) for c in classes]
        missing = [c for c in classes if c not in per_class]
        if missing:
            raise ValueError(f"SegmentationIoU.mean_iou: no episodes of class(es) {missing}; seen: {sorted(per_class)}")
        if not classes:
            return math.nan
        return float(np.mean([per_class[c] for c in classes]))

    def fb_iou(self) -> float:
        with np.errstate(invalid="ignore", divide="ignore"):
            return float(np.mean(self.fb_inter / self.fb_union))

    @property
    def n_episodes(self) -> int:
        return int(sum(self.class_episodes.values()))
