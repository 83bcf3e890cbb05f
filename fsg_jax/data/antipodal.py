"""Antipodal force-closure grasp labels and gripper collisions on convex polytopes (numpy, host side).

The synthetic object models are convex polytopes (convex hulls of pybullet's bundled meshes), which makes
every geometric query exact and cheap: a line meets a polytope ``{x : n_f . x <= b_f}`` in one interval,
found by clipping the line against each face plane (Cyrus-Beck). Labels follow GraspNet's grid and
conventions (see ``fsg_jax.data.grasps``): 300 Fibonacci views (approach = -view), 12 in-plane angles
a*pi/12, 4 depths (d+1)*0.01 m; gripper frame x = approach, y = closing direction, z = jaw height.

Definition of one label entry (point p, view v, angle a, depth d), ours, written down because GraspNet's
own generator (dex-net) is not public in this form:

* the fingers reach ``d`` past the grasp point p along the approach; the **contact line** runs along the
  closing axis y through ``c = p + x * d/2`` (the middle of the finger pads' overlap with the object);
* the grasp is valid only if ``c`` lies inside the object (the jaws close around material) and the line's
  chord ``[s_lo, s_hi]`` (through c, along y) gives the two contacts;
* the symmetric gripper centred on the grasp axis opens ``width = 2 max(-s_lo, s_hi) + 2 * JAW_CLEARANCE_M``;
  widths above ``MAX_WIDTH_M`` (0.1 m) are invalid;
* two-contact force closure with Coulomb friction mu holds iff the contact line lies inside both friction
  cones, i.e. ``tan(angle(normal_i, y)) <= mu`` at both contacts (Nguyen's antipodal condition); the label
  is the smallest mu on the grid 0.1, 0.2, ..., 1.0 that satisfies it, -1 if none does.

Gripper geometry (GraspNet's): finger height 0.02 m (z), finger width 0.01 m (y), palm inner face 0.02 m
behind the grasp point (``DEPTH_BASE``), palm thickness = finger width. Fingers span x in
``[-DEPTH_BASE - FINGER_WIDTH, d]`` at ``|y|`` in ``[w/2, w/2 + FINGER_WIDTH]``; the palm spans x in
``[-DEPTH_BASE - FINGER_WIDTH, -DEPTH_BASE]``, ``|y| <= w/2 + FINGER_WIDTH``. A polytope collides with a
finger or the palm when, on any of a grid of probe lines along y through the box (1 cm spacing in x,
3 levels in z), its chord overlaps that box's y-range. Objects are >= 2 cm thick, so the grid cannot miss
one. The table (half-space z <= 0 of the table frame) is tested exactly on the boxes' corners.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import ConvexHull

from fsg_jax.data.grasps import DEPTH_BASE, NUM_ANGLES, NUM_DEPTHS, NUM_VIEWS, generate_views, viewpoint_params_to_matrix

FINGER_HEIGHT = 0.02  # m, jaw size along z
FINGER_WIDTH = 0.01  # m, jaw thickness along y (and palm thickness along x)
MAX_WIDTH_M = 0.1  # m, largest opening
JAW_CLEARANCE_M = 0.005  # m, opening margin on each side of the contacts
ANGLES = (np.arange(NUM_ANGLES) * np.pi / NUM_ANGLES).astype(np.float32)
DEPTHS = ((np.arange(NUM_DEPTHS) + 1) * 0.01).astype(np.float32)
MU_GRID = np.round(np.arange(1, 11) / 10.0, 1).astype(np.float32)
# probe lines of the collision test (gripper frame): x levels cover palm and fingers, z levels the jaw height
PROBE_X = np.round(np.arange(-DEPTH_BASE - FINGER_WIDTH, DEPTHS[-1] + 1e-9, 0.01), 4)
PROBE_Z = np.array([-FINGER_HEIGHT / 2, 0.0, FINGER_HEIGHT / 2])
# a box (gripper frame) holding the whole gripper at any width and depth: centre and half extents
_GRIPPER_BOX_CENTRE = np.array([(DEPTHS[-1] - DEPTH_BASE - FINGER_WIDTH) / 2, 0.0, 0.0])
_GRIPPER_BOX_HALF = np.array([(DEPTHS[-1] + DEPTH_BASE + FINGER_WIDTH) / 2, MAX_WIDTH_M / 2 + FINGER_WIDTH, FINGER_HEIGHT / 2])


@dataclass(frozen=True)
class ConvexPolytope:
    """A convex polytope in its own frame: outward unit face normals ``n`` and offsets ``b`` (n . x <= b)."""

    vertices: np.ndarray  # (V, 3) float64, the hull vertices
    faces: np.ndarray  # (T, 3) int64 triangles, counter-clockwise seen from outside
    normals: np.ndarray  # (T, 3) float64 outward unit normals of the triangles
    offsets: np.ndarray  # (T,) float64

    @staticmethod
    def from_points(points: np.ndarray) -> "ConvexPolytope":
        """Convex hull of a point set, re-indexed to its own vertices, triangles oriented outward."""
        hull = ConvexHull(np.asarray(points, np.float64))
        verts = hull.points[hull.vertices]
        remap = -np.ones(len(hull.points), np.int64)
        remap[hull.vertices] = np.arange(len(hull.vertices))
        faces = remap[hull.simplices]
        normals = hull.equations[:, :3]
        offsets = -hull.equations[:, 3]
        tri = verts[faces]
        flip = np.einsum("ij,ij->i", np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), normals) < 0
        faces[flip] = faces[flip][:, ::-1]
        return ConvexPolytope(verts, faces, normals, offsets)

    def transformed(self, pose: np.ndarray) -> "ConvexPolytope":
        """The same polytope expressed in another frame: x' = R x + t with pose = [R|t]."""
        r, t = pose[:3, :3], pose[:3, 3]
        normals = self.normals @ r.T
        return ConvexPolytope(self.vertices @ r.T + t, self.faces, normals, self.offsets + normals @ t)

    def signed_distance_bound(self, points: np.ndarray) -> np.ndarray:
        """max_f (n_f . x - b_f): exact signed distance inside (<= 0), a lower bound outside."""
        return (np.asarray(points) @ self.normals.T - self.offsets).max(axis=-1)

    def face_areas(self) -> np.ndarray:
        tri = self.vertices[self.faces]
        return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def sample_surface(self, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """n area-uniform surface points and their face normals."""
        areas = self.face_areas()
        face = rng.choice(len(areas), size=n, p=areas / areas.sum())
        r1, r2 = rng.random(n), rng.random(n)
        s = np.sqrt(r1)
        w0, w1, w2 = 1 - s, s * (1 - r2), s * r2
        tri = self.vertices[self.faces[face]]
        pts = w0[:, None] * tri[:, 0] + w1[:, None] * tri[:, 1] + w2[:, None] * tri[:, 2]
        return pts, self.normals[face]

    def radius_about(self, centre: np.ndarray) -> float:
        """Largest distance from `centre` to the polytope (a bounding sphere)."""
        return float(np.linalg.norm(self.vertices - centre, axis=1).max())


def farthest_point_subset(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of k points chosen by farthest-point sampling, starting from the first point (deterministic)."""
    k = min(k, len(points))
    chosen = np.zeros(k, np.int64)
    dist = np.linalg.norm(points - points[0], axis=1)
    for i in range(1, k):
        chosen[i] = int(np.argmax(dist))
        dist = np.minimum(dist, np.linalg.norm(points - points[chosen[i]], axis=1))
    return chosen


def grasp_frames() -> np.ndarray:
    """(300, 12, 3, 3) float32 gripper rotations of the label grid (object frame), graspnetAPI's formula."""
    views = generate_views(NUM_VIEWS)
    approach = np.repeat(-views, NUM_ANGLES, axis=0)
    angles = np.tile(ANGLES, NUM_VIEWS)
    return viewpoint_params_to_matrix(approach, angles).reshape(NUM_VIEWS, NUM_ANGLES, 3, 3)


def chord_bounds(n_dot_origin: np.ndarray, n_dot_dir: np.ndarray, faces: bool = True):
    """Interval [lo, hi] of line parameters s inside a polytope, lines ``o + s u``; arrays broadcast, last axis = faces.

    ``n_dot_origin`` = n_f . o - b_f, ``n_dot_dir`` = n_f . u. Returns lo, hi and, with `faces`, the faces
    that bound them (entry / exit); the line misses where lo >= hi. A line parallel to a face plane is
    handled by IEEE arithmetic: outside that plane its bound is -inf (upper) and the chord is empty.
    """
    nd = np.where(n_dot_dir == 0, np.asarray(1e-30, n_dot_dir.dtype), n_dot_dir)
    s = -n_dot_origin / nd
    positive = np.broadcast_to(nd > 0, s.shape)
    upper = np.where(positive, s, np.inf)
    lower = np.where(positive, -np.inf, s)
    if not faces:
        return lower.max(axis=-1), upper.min(axis=-1)
    f_lo = lower.argmax(axis=-1)
    f_hi = upper.argmin(axis=-1)
    lo = np.take_along_axis(lower, f_lo[..., None], -1)[..., 0]
    hi = np.take_along_axis(upper, f_hi[..., None], -1)[..., 0]
    return lo, hi, f_lo, f_hi


def quantize_mu(mu_required: np.ndarray) -> np.ndarray:
    """Smallest mu on the 0.1 grid >= the required one (>= 0.1); values above 1.0 come back as -1."""
    mu = np.maximum(np.ceil(np.round(mu_required * 10.0, 6)) / 10.0, 0.1)
    return np.where(mu <= 1.0 + 1e-9, mu, -1.0).astype(np.float32)


def point_labels(poly: ConvexPolytope, point: np.ndarray, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Force-closure labels of one grasp point for gripper rotations `frames` (V, A, 3, 3) (the label grid:
    `grasp_frames()`): (mu, width_m), each (V, A, 4) float32 over the 4 depths; mu = -1 invalid."""
    normals, offsets = poly.normals.astype(np.float32), poly.offsets.astype(np.float32)
    approach = frames[:, 0, :, 0]  # (V, 3): column x, the same for every angle
    closing = frames[:, :, :, 1]  # (V, A, 3)
    centres = point.astype(np.float32)[None, None, :] + approach[:, None, :] * (DEPTHS[None, :, None] / 2)  # (V, D, 3)
    no = centres @ normals.T - offsets  # (V, D, F)
    # only centres inside the object can be grasped; the rest stay invalid (and cost nothing)
    iv, idp = np.nonzero((no < 0).all(axis=-1))
    mu = np.full(frames.shape[:2] + (NUM_DEPTHS,), -1.0, np.float32)
    width = np.zeros_like(mu)
    if iv.size == 0:
        return mu, width
    nd = closing[iv] @ normals.T  # (K, A, F)
    lo, hi, f_lo, f_hi = chord_bounds(no[iv, idp][:, None, :], nd)  # (K, A)
    cos_lo = -np.take_along_axis(nd, f_lo[..., None], -1)[..., 0]  # entry face: outward normal against +y
    cos_hi = np.take_along_axis(nd, f_hi[..., None], -1)[..., 0]
    cos = np.clip(np.minimum(cos_lo, cos_hi), 1e-6, 1.0)
    mu_k = quantize_mu(np.sqrt(1.0 - cos**2) / cos)
    width_k = 2 * np.maximum(-lo, hi) + 2 * JAW_CLEARANCE_M
    valid = (lo < 0) & (hi > 0) & (width_k <= MAX_WIDTH_M) & (mu_k > 0)
    mu[iv, :, idp] = np.where(valid, mu_k, -1.0)
    width[iv, :, idp] = np.where(valid, width_k, 0.0)
    return mu, width


def _probe_lines(point: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Origins (G, X, Z, 3) of the probe lines through the gripper boxes and their direction (G, 3) = y."""
    ax, az = rot[:, :, 0], rot[:, :, 2]
    px, pz = PROBE_X.astype(rot.dtype), PROBE_Z.astype(rot.dtype)
    origins = (point[None, None, None, :] + ax[:, None, None, :] * px[None, :, None, None]
               + az[:, None, None, :] * pz[None, None, :, None])
    return origins, rot[:, :, 1]


def gripper_hits_polytope(poly: ConvexPolytope, point: np.ndarray, rot: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """Whether a polytope enters a finger or the palm, for G gripper poses at `point` with rotations
    `rot` (G, 3, 3) and widths (G, 4) (one per depth). Returns (G, 4) bool."""
    normals, offsets = poly.normals.astype(np.float32), poly.offsets.astype(np.float32)
    origins, direction = _probe_lines(point.astype(np.float32), rot.astype(np.float32))
    no = origins @ normals.T - offsets  # (G, X, Z, F)
    nd = (direction @ normals.T)[:, None, None, :]
    lo, hi = chord_bounds(no, nd, faces=False)  # (G, X, Z)
    hit_any = lo < hi
    half = widths[:, None, None, :].astype(np.float32) / 2  # (G, 1, 1, D)
    lo_, hi_, hit = lo[..., None], hi[..., None], hit_any[..., None]
    right = hit & (hi_ >= half) & (lo_ <= half + FINGER_WIDTH)
    left = hit & (lo_ <= -half) & (hi_ >= -half - FINGER_WIDTH)
    across = hit & (hi_ >= -half - FINGER_WIDTH) & (lo_ <= half + FINGER_WIDTH)
    in_finger_x = PROBE_X[None, :, None, None] <= DEPTHS[None, None, None, :] + 1e-9  # (1, X, 1, D)
    in_palm_x = (PROBE_X <= -DEPTH_BASE + 1e-9)[None, :, None, None]
    boxes = ((right | left) & in_finger_x) | (across & in_palm_x)
    return boxes.any(axis=(1, 2))


def gripper_below_plane(point: np.ndarray, rot: np.ndarray, widths: np.ndarray, plane_n: np.ndarray, plane_b: float) -> np.ndarray:
    """Whether a finger or the palm reaches into the half-space ``plane_n . x <= plane_b`` (the table), for
    G gripper poses at `point`, rotations (G, 3, 3), widths (G, 4). Exact: a linear function's minimum over a
    box is at a corner, and it separates over the box's axes. Returns (G, 4) bool."""
    pn = np.einsum("gji,j->gi", rot.astype(np.float64), plane_n)  # plane normal in gripper coordinates (G, 3)
    base = float(point @ plane_n - plane_b)
    nx, ny, nz = pn[:, 0:1], pn[:, 1:2], pn[:, 2:3]
    half = widths.astype(np.float64) / 2  # (G, D)
    back = -DEPTH_BASE - FINGER_WIDTH
    z_min = -np.abs(nz) * FINGER_HEIGHT / 2
    finger_x = np.minimum(nx * back, nx * DEPTHS[None, :])
    right_y = np.minimum(ny * half, ny * (half + FINGER_WIDTH))
    left_y = np.minimum(-ny * half, -ny * (half + FINGER_WIDTH))
    palm_x = np.minimum(nx * back, nx * -DEPTH_BASE)
    palm_y = -np.abs(ny) * (half + FINGER_WIDTH)
    fingers = base + finger_x + np.minimum(right_y, left_y) + z_min
    palm = base + palm_x + palm_y + z_min
    return (fingers <= 0) | (palm <= 0)


@dataclass(frozen=True)
class ObjectLabels:
    """GraspNet's grasp_label arrays for one object (object frame)."""

    points: np.ndarray  # (P, 3) float32
    offsets: np.ndarray  # (P, 300, 12, 4, 3) float32: angle, depth, width
    scores: np.ndarray  # (P, 300, 12, 4) float32: min mu, -1 invalid
    collision: np.ndarray  # (P, 300, 12, 4) bool: gripper vs the object's own model (valid entries only)


def sample_grasp_points(poly: ConvexPolytope, num_points: int, rng: np.random.Generator) -> np.ndarray:
    """Evenly spread surface points: farthest-point subset of a denser area-uniform sample."""
    dense, _ = poly.sample_surface(max(16 * num_points, 256), rng)
    return dense[farthest_point_subset(dense, num_points)]


def object_labels(poly: ConvexPolytope, num_points: int, rng: np.random.Generator, frames: np.ndarray | None = None) -> ObjectLabels:
    """Grasp points, force-closure scores, widths and self-collision of one convex object model.

    Self-collision is evaluated where the force-closure label is valid (mu > 0); elsewhere it is False,
    as those entries are masked by their score anyway."""
    frames = grasp_frames() if frames is None else frames
    points = sample_grasp_points(poly, num_points, rng)
    p = len(points)
    scores = np.full((p, NUM_VIEWS, NUM_ANGLES, NUM_DEPTHS), -1.0, np.float32)
    widths = np.zeros_like(scores)
    collision = np.zeros(scores.shape, bool)
    flat_frames = frames.reshape(-1, 3, 3)
    for i, pt in enumerate(points):
        mu, w = point_labels(poly, pt, frames)
        scores[i], widths[i] = mu, w
        sel = np.flatnonzero((mu > 0).any(axis=-1).reshape(-1))
        if sel.size:
            hits = gripper_hits_polytope(poly, pt, flat_frames[sel], w.reshape(-1, NUM_DEPTHS)[sel])
            collision[i].reshape(-1, NUM_DEPTHS)[sel] = hits & (mu.reshape(-1, NUM_DEPTHS)[sel] > 0)
    offsets = np.empty(scores.shape + (3,), np.float32)
    offsets[..., 0] = ANGLES[None, None, :, None]
    offsets[..., 1] = DEPTHS[None, None, None, :]
    offsets[..., 2] = widths
    return ObjectLabels(points.astype(np.float32), offsets, scores, collision)


def scene_collisions(
    labels: ObjectLabels,
    pose_table: np.ndarray,
    others: list[tuple[ConvexPolytope, np.ndarray]],
    frames: np.ndarray | None = None,
) -> np.ndarray:
    """Scene collision mask (P, 300, 12, 4) of one object: gripper vs its own model, the other objects and
    the table. Computed where the label is valid (mu > 0); invalid entries are False (they are masked by
    their score anyway). `pose_table` = T_table<-obj; `others` = [(polytope, T_table<-other)]."""
    frames = grasp_frames() if frames is None else frames
    flat_frames = frames.reshape(-1, 3, 3)
    inv = np.linalg.inv(pose_table)
    # the table half-space z_table <= 0 in this object's frame: n . x <= b with n = R^T e_z
    plane_n = pose_table[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    plane_b = -pose_table[2, 3]
    neighbours = [poly.transformed(inv @ pose) for poly, pose in others]
    centres = [inv[:3, :3] @ pose[:3, 3] + inv[:3, 3] for _, pose in others]
    reach = np.sqrt((DEPTHS[-1] + DEPTH_BASE + FINGER_WIDTH) ** 2 + (MAX_WIDTH_M / 2 + FINGER_WIDTH) ** 2 + (FINGER_HEIGHT / 2) ** 2)
    out = labels.collision.copy()
    for i, pt in enumerate(labels.points.astype(np.float64)):
        valid = labels.scores[i].reshape(-1, NUM_DEPTHS) > 0
        sel = np.flatnonzero(valid.any(axis=-1))
        if not sel.size:
            continue
        rot = flat_frames[sel]
        w = labels.offsets[i, ..., 2].reshape(-1, NUM_DEPTHS)[sel]
        hits = gripper_below_plane(pt, rot, w, plane_n, plane_b)
        for poly, c in zip(neighbours, centres):
            # a neighbour out of the gripper's reach cannot touch it
            if np.linalg.norm(c - pt) - poly.radius_about(c) > reach:
                continue
            # per grasp: skip the neighbour where its bounding sphere misses the gripper's bounding box
            q = np.einsum("gji,j->gi", rot, c - pt)
            gap = np.maximum(np.abs(q - _GRIPPER_BOX_CENTRE) - _GRIPPER_BOX_HALF, 0.0)
            near = np.flatnonzero(np.linalg.norm(gap, axis=1) <= poly.radius_about(c))
            if near.size:
                hits[near] |= gripper_hits_polytope(poly, pt, rot[near], w[near])
        block = out[i].reshape(-1, NUM_DEPTHS)
        block[sel] |= hits & valid[sel]
    return out
