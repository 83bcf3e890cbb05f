"""The synthetic dataset's object classes: the class split, one convex model, size and texture per class.

pybullet_data ships 1000 procedurally generated meshes (``random_urdfs/NNN/NNN.obj``). Each class id gets
the convex hull of one of them (at most ``MAX_HULL_VERTICES`` vertices), a class-specific anisotropic size
(largest side 6-10 cm, the others >= 3 cm) and a class-specific two-colour texture (solid / stripes /
checker / dots), so classes differ in shape and in appearance. Models are convex so that contacts,
collisions and physics are exact (``fsg_jax.data.antipodal``).

Broken meshes. A few library meshes cannot be a model (pybullet_data's ``random_urdfs/168/168.obj`` has
only ``nan`` vertices). `mesh_problem` says why; `build_class_specs` skips such meshes in its seeded order,
so every seed still maps to exactly one library and seeds that never met a broken mesh keep theirs.

Class split (GraspNet's logic). With C classes, ids ``0 .. n_seen-1`` are "seen" (n_seen = round(67 C / 88),
so C = 88 gives 0..66, which holds all four few-shot folds of the paper's Table I), the rest are split in
half into "similar" and "novel". Similar classes reuse a seen class's mesh with a new size and texture;
novel classes get meshes no seen class has.
"""

from __future__ import annotations

import colorsys
import functools
import glob
import os
from dataclasses import dataclass

import numpy as np
from scipy.spatial import QhullError

from fsg_jax.data import antipodal

FEW_SHOT_FOLDS = (
    (0, 2, 5, 7, 8, 9, 11),
    (14, 17, 18, 20, 21, 22, 26),
    (27, 29, 30, 38, 41, 48, 51),
    (52, 58, 60, 61, 62, 63, 66),
)
MAX_HULL_VERTICES = 40
MIN_SIZE_M, MAX_SIZE_M = 0.06, 0.10  # largest bounding-box side of a class
PATTERNS = ("solid", "stripes", "checker", "dots")
MIN_UNIT_HULL_VOLUME = 1e-3  # hull volume inside its unit bounding box; below this the mesh is a sheet or a rod


@dataclass(frozen=True)
class ClassSpec:
    """How one object class looks: its mesh, size and texture."""

    obj_id: int
    group: str  # 'seen' | 'similar' | 'novel'
    mesh: str  # pybullet_data-relative path of the source mesh
    extents_m: tuple[float, float, float]  # bounding-box size of the model along its x, y, z
    colour: tuple[float, float, float]  # RGB in [0, 1]
    colour2: tuple[float, float, float]
    pattern: str
    period: int  # pattern repetitions across the texture


def class_groups(num_classes: int) -> dict[str, list[int]]:
    """Seen / similar / novel class ids (GraspNet-like: 67 seen, 10 similar, 11 novel for 88 classes)."""
    if num_classes < 3:
        raise ValueError(f"--classes must be >= 3 (seen, similar and novel need one each), got {num_classes}")
    n_seen = min(num_classes - 2, max(1, round(67 * num_classes / 88)))
    n_similar = (num_classes - n_seen) // 2
    return {
        "seen": list(range(n_seen)),
        "similar": list(range(n_seen, n_seen + n_similar)),
        "novel": list(range(n_seen + n_similar, num_classes)),
    }


def pybullet_data_root() -> str:
    import pybullet_data

    return pybullet_data.getDataPath()


@functools.lru_cache(maxsize=1)
def library_meshes() -> tuple[str, ...]:
    """pybullet_data's random meshes, as paths relative to pybullet_data, sorted (cached: the install is fixed)."""
    root = pybullet_data_root()
    paths = sorted(glob.glob(os.path.join(root, "random_urdfs", "*", "*.obj")))
    if not paths:
        raise FileNotFoundError(f"{root}/random_urdfs/*/*.obj (pybullet_data meshes) not found — is pybullet installed?")
    return tuple(os.path.relpath(p, root) for p in paths)


def read_obj_vertices(path: str) -> np.ndarray:
    """(N, 3) vertices of a Wavefront .obj. ValueError when they are unreadable, not finite or fewer than 4;
    its message is a phrase that follows the mesh's name ("... has 35 of 35 vertices that are nan")."""
    try:
        with open(path) as f:
            verts = [[float(v) for v in line.split()[1:4]] for line in f if line.startswith("v ")]
        arr = np.asarray(verts, np.float64).reshape(-1, 3)
    except (OSError, ValueError) as err:
        raise ValueError(f"cannot be read ({err})") from None
    bad = int((~np.isfinite(arr)).any(axis=1).sum())
    if bad:
        raise ValueError(f"has {bad} of {len(arr)} vertices that are nan or inf")
    if len(arr) < 4:
        raise ValueError(f"has {len(arr)} vertices, a solid needs at least 4")
    return arr


def unit_box(verts: np.ndarray) -> np.ndarray:
    """Vertices centred in their bounding box and scaled to a unit box along each axis."""
    span = np.ptp(verts, axis=0)
    if (span <= 0).any():
        raise ValueError(f"is flat (bounding box {span.tolist()})")
    return (verts - (verts.min(0) + verts.max(0)) / 2) / span


def hull_of(verts: np.ndarray) -> antipodal.ConvexPolytope:
    try:
        return antipodal.ConvexPolytope.from_points(verts)
    except QhullError:
        raise ValueError("has no 3-D convex hull (its vertices are coplanar or collinear)") from None


@functools.lru_cache(maxsize=None)
def mesh_problem(mesh: str) -> str | None:
    """Why the pybullet_data mesh `mesh` cannot be a class model, or None when it can (cached per mesh)."""
    try:
        unit = unit_box(read_obj_vertices(os.path.join(pybullet_data_root(), mesh)))
        poly = hull_of(unit)
    except ValueError as err:
        return str(err)
    tri = poly.vertices[poly.faces]
    volume = abs(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum()) / 6.0
    if volume < MIN_UNIT_HULL_VOLUME:
        return f"is too thin (hull volume {volume:.2g} of its unit bounding box)"
    return None


def usable_meshes(meshes: tuple[str, ...], order: np.ndarray, count: int, what: str = "the library") -> list[str]:
    """The first `count` meshes in `order` that `mesh_problem` accepts (ValueError naming `what` needs them
    when there are fewer)."""
    chosen, skipped = [], []
    for i in order:
        if len(chosen) == count:
            break
        (skipped if mesh_problem(meshes[i]) else chosen).append(meshes[i])
    if len(chosen) < count:
        example = f" (skipped e.g. {skipped[0]}, which {mesh_problem(skipped[0])})" if skipped else ""
        raise ValueError(f"{what} needs {count} distinct usable meshes, pybullet_data has {len(chosen)}{example}")
    return chosen


def build_class_specs(num_classes: int, seed: int) -> list[ClassSpec]:
    """One ClassSpec per object id; depends only on (num_classes, seed) and the installed pybullet_data."""
    groups = class_groups(num_classes)
    meshes = library_meshes()
    distinct = len(groups["seen"]) + len(groups["novel"])
    if distinct > len(meshes):
        raise ValueError(f"--classes {num_classes} needs {distinct} distinct meshes, pybullet_data has {len(meshes)}")
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    order = rng.permutation(len(meshes))
    hue0 = rng.random()
    mesh_of = dict(zip(groups["seen"] + groups["novel"], usable_meshes(meshes, order, distinct, f"--classes {num_classes}")))
    for k, c in enumerate(groups["similar"]):
        mesh_of[c] = mesh_of[groups["seen"][k % len(groups["seen"])]]  # a seen shape, resized and repainted
    specs = []
    group_of = {c: g for g, ids in groups.items() for c in ids}
    for c in range(num_classes):
        aspect = rng.uniform(0.55, 1.0, 3)
        extents = aspect / aspect.max() * rng.uniform(MIN_SIZE_M, MAX_SIZE_M)
        extents = np.maximum(extents, 0.03)
        hue = (hue0 + 0.6180339887 * c) % 1.0
        colour = colorsys.hsv_to_rgb(hue, rng.uniform(0.45, 0.9), rng.uniform(0.55, 0.95))
        colour2 = colorsys.hsv_to_rgb((hue + rng.uniform(0.25, 0.75)) % 1.0, rng.uniform(0.2, 0.9), rng.uniform(0.25, 0.95))
        specs.append(ClassSpec(
            obj_id=c, group=group_of[c], mesh=mesh_of[c],
            extents_m=tuple(round(float(e), 5) for e in extents),
            colour=tuple(round(float(v), 4) for v in colour), colour2=tuple(round(float(v), 4) for v in colour2),
            pattern=PATTERNS[int(rng.integers(len(PATTERNS)))], period=int(rng.integers(2, 6)),
        ))
    return specs


def polytope_volume_centroid(poly: antipodal.ConvexPolytope) -> np.ndarray:
    apex = poly.vertices.mean(axis=0)
    tri = poly.vertices[poly.faces]
    vol = np.einsum("ij,ij->i", tri[:, 0] - apex, np.cross(tri[:, 1] - apex, tri[:, 2] - apex)) / 6.0
    centres = (tri.sum(axis=1) + apex) / 4.0
    return (vol[:, None] * centres).sum(axis=0) / vol.sum()


def class_polytope(spec: ClassSpec) -> antipodal.ConvexPolytope:
    """The class's convex model in metres, origin at its centre of mass; ValueError naming the class and
    its mesh when the mesh cannot be one."""
    path = os.path.join(pybullet_data_root(), spec.mesh)
    problem = mesh_problem(spec.mesh)
    if problem:
        raise ValueError(f"class {spec.obj_id}: its library mesh {path} {problem}")
    verts = unit_box(read_obj_vertices(path)) * np.asarray(spec.extents_m)
    poly = antipodal.ConvexPolytope.from_points(verts)
    if len(poly.vertices) > MAX_HULL_VERTICES:
        poly = antipodal.ConvexPolytope.from_points(poly.vertices[antipodal.farthest_point_subset(poly.vertices, MAX_HULL_VERTICES)])
    return antipodal.ConvexPolytope.from_points(poly.vertices - polytope_volume_centroid(poly))


def texture_image(spec: ClassSpec, size: int = 64) -> np.ndarray:
    """(size, size, 3) uint8 RGB texture of a class."""
    a = np.array(spec.colour) * 255
    b = np.array(spec.colour2) * 255
    u, v = np.meshgrid(np.arange(size) / size, np.arange(size) / size)
    k = spec.period
    if spec.pattern == "stripes":
        mask = (np.floor(u * 2 * k) % 2) == 1
    elif spec.pattern == "checker":
        mask = ((np.floor(u * k) + np.floor(v * k)) % 2) == 1
    elif spec.pattern == "dots":
        mask = ((u * k % 1 - 0.5) ** 2 + (v * k % 1 - 0.5) ** 2) < 0.09
    else:
        mask = np.zeros_like(u, bool)
    return np.where(mask[..., None], b, a).round().astype(np.uint8)


def face_uvs(poly: antipodal.ConvexPolytope) -> np.ndarray:
    """(T, 3, 2) texture coordinates: box projection along each face's dominant normal axis, in [0, 1]."""
    tri = poly.vertices[poly.faces]
    lo, span = poly.vertices.min(0), np.ptp(poly.vertices, axis=0)
    norm = (tri - lo) / span
    axis = np.abs(poly.normals).argmax(axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[axis]  # (T, 2) coordinates kept per face
    return np.take_along_axis(norm, keep[:, None, :], axis=2)
