"""The paper's real-robot protocol (§VI-C) in simulation: scenes, support sets, attempts (pybullet).

Protocol. Each trial drops `objects` objects of distinct NOVEL classes (the synthetic library's novel group,
never in training scenes) on a disc of radius `spread_m` and lets them settle; like
an operator arranging the table, a layout is drawn again (up to `layout_tries` times) while some object shows
fewer than `min_visible_fraction` of the query's pixels. An overhead camera `camera_height_m` above the
table (optionally tilted by `camera_tilt_deg`; Azure Kinect intrinsics scaled to `--resolution`, as
`fsg-jax synth --resolution` does) renders the query RGB-D once per trial: every attempt starts from the
same scene, because the objects are put back where they were (all of them, exactly) after each attempt.
Targets are visited in a random order; each target's support set is `shots` rendered views of its class
(the object with `support_distractors` other novel objects, in a separate settled mini-scene, from a
random tilted camera as in the dataset) with its ground-truth mask, made once per class and reused, as the
paper collected 5 support images per object once. The policy returns a pixel grasp, it is re-projected
with the depth of its centre pixel (`fsg_jax.sim.geometry`) and executed (`fsg_jax.sim.gripper`).

Determinism: every random draw comes from SeedSequence([seed, ...]); pybullet runs in DIRECT mode with
deterministic overlapping pairs, so the same seed gives the same outcomes.


Measured (benchmarks/sim_trials.py, 2 shared cores at load ~5-7, 640x360 query): the 10 x 10 protocol
takes 72 s wall / 31 CPU-s for the oracle and 71 s / 30 CPU-s for the random-object policy (physics ~0.6 s
wall per attempt, layouts and query renders ~1 s per trial); a model policy adds the 11 classes' support
sets (4.8 s) and its own inference. Oracle: A_Sem 95 %, A_SemGR 79 %, A_AgnGR 79 %; random object: 11 %,
9 %, 79 % (seed 0).

On the demo data (`make demo` phase 4: 32 classes, 4 novel, 320 x 180, camera 0.36 m / 20 deg, 25 trials x
4 objects) a model takes ~35-50 s wall for 100 attempts on 2 loaded cores, of which ~10-15 s load + compile.

The report of a run is `fsg_jax.sim.report`; `fsg-jax sim-trials` is `fsg_jax.sim.trials`.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from fsg_jax.data import synth_library, synth_render
from fsg_jax.data.graspnet import kinect_camk
from fsg_jax.data.synth_library import texture_image
from fsg_jax.data.synth_writers import write_png
from fsg_jax.sim import geometry
from fsg_jax.sim.gripper import (OUTCOMES, AttemptResult, PhysicsConfig, create_gripper, down_rotation, execute_grasp,
                                 place_gripper)
from fsg_jax.sim.policies import QueryTruth
from fsg_jax.sim.report import config_dict, summarize

PARK_POSITION = (1.5, 1.5, 1.0)  # out of every camera's view


@dataclass(frozen=True)
class TrialConfig:
    """The protocol's knobs (see the module doc); `physics` holds the simulation parameters."""

    trials: int = 10
    objects: int = 10
    seed: int = 0
    num_classes: int = 88
    library_seed: int = 0
    resolution: tuple[int, int] = (640, 360)
    camera_height_m: float = 0.40  # distance from the table centre along the optical axis
    camera_tilt_deg: float = 0.0  # optical axis from the vertical (the dataset's views: 5-35 deg)
    spread_m: float = 0.15
    shots: int = 5
    support_distractors: int = 2
    depth_noise: bool = False
    min_visible_fraction: float = 0.001
    layout_tries: int = 8
    strip_attempts: int = 4
    strip_resolution: tuple[int, int] = (256, 144)  # 16:9 like the Kinect, so the scaled camK stays isotropic
    frame_width: int = 1280  # the training frames' width (a work dir's data.crop_size is in those pixels)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)

    @property
    def camk(self) -> np.ndarray:
        return kinect_camk(self.resolution)


# ---------------------------------------------------------------------------------------------------------
# object library and rendering


class Library:
    """The synthetic generator's classes (specs, convex models, textures written under `texture_dir`)."""

    def __init__(self, num_classes: int, library_seed: int, texture_dir: str):
        self.specs = synth_library.build_class_specs(num_classes, library_seed)
        self.novel = synth_library.class_groups(num_classes)["novel"]
        self.texture_dir = texture_dir
        self._polys: dict = {}

    def poly(self, c: int):
        if c not in self._polys:
            self._polys[c] = synth_library.class_polytope(self.specs[c])
        return self._polys[c]

    def texture(self, c: int) -> str:
        import cv2

        path = os.path.join(self.texture_dir, f"{c:03d}.png")
        if not os.path.isfile(path):
            os.makedirs(self.texture_dir, exist_ok=True)
            write_png(path, cv2.cvtColor(texture_image(self.specs[c]), cv2.COLOR_RGB2BGR))
        return path


def render_view(pb, client: int, world_from_cam: np.ndarray, size: tuple[int, int], camk: np.ndarray, table_rgb: np.ndarray,
                table: int | None = None):
    """RGB, metric depth, segmentation (-1 = none) of a camera; the table body (if any) counts as background
    and is painted analytically like the synthetic dataset's (`fsg_jax.data.synth_render.paint_table`)."""
    rgb, depth, seg = synth_render.render(pb, client, world_from_cam, np.asarray(camk, np.float64), size)
    if table is not None:
        seg = np.where(seg == table, -1, seg)
    background = seg < 0
    depth[background] = 0.0
    synth_render.paint_table(rgb, depth, background, world_from_cam, camk, table_rgb)
    return rgb, depth, seg


def look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_world<-cam (OpenCV axes) of a camera at `eye` looking at `target`, image rows pointing down-slope."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x = x / np.linalg.norm(x) if np.linalg.norm(x) > 1e-9 else np.array([1.0, 0, 0])
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = eye
    return pose


# ---------------------------------------------------------------------------------------------------------
# scenes


@dataclass
class Scene:
    client: int
    table: int
    bodies: list[int]
    classes: list[int]
    poses: np.ndarray  # (K, 4, 4) settled world poses
    gripper: tuple[int, int]
    table_rgb: np.ndarray


def build_scene(pb, client: int, library: Library, classes: list[int], rng: np.random.Generator, cfg: TrialConfig) -> Scene:
    ph = cfg.physics
    polys = [library.poly(c) for c in classes]
    textures = [library.texture(c) for c in classes]
    table_rgb = synth_render.table_colour(rng)
    poses, bodies = synth_render.settle_objects(pb, client, polys, textures, rng, spread_m=cfg.spread_m, keep_table=True,
                                                mass_kg=ph.object_mass_kg, lateral_friction=ph.object_friction,
                                                table_friction=ph.table_friction, solver_iterations=ph.solver_iterations)
    pb.setPhysicsEngineParameter(fixedTimeStep=ph.timestep_s, numSolverIterations=ph.solver_iterations, physicsClientId=client)
    table = pb.getBodyUniqueId(0, physicsClientId=client)  # settle_objects creates the table first
    gripper = create_gripper(pb, client, ph, PARK_POSITION)
    return Scene(client, table, bodies, list(classes), poses, gripper, table_rgb)


def reset_scene(pb, scene: Scene, cfg: TrialConfig) -> None:
    """Put every object back at its settled pose (at rest) and park the gripper."""
    from scipy.spatial.transform import Rotation

    for b, pose in zip(scene.bodies, scene.poses):
        pb.resetBasePositionAndOrientation(b, pose[:3, 3].tolist(), Rotation.from_matrix(pose[:3, :3]).as_quat().tolist(),
                                           physicsClientId=scene.client)
        pb.resetBaseVelocity(b, [0, 0, 0], [0, 0, 0], physicsClientId=scene.client)
    place_gripper(pb, scene.client, *scene.gripper, PARK_POSITION, down_rotation(), 0.1, cfg.physics)


def support_set(pb, library: Library, c: int, cfg: TrialConfig) -> tuple[np.ndarray, np.ndarray]:
    """`shots` views (K,H,W,3) uint8 of class `c` with its masks (K,H,W) uint8, from other scenes."""
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 21, c]))
    others = [k for k in library.novel if k != c]
    w, h = cfg.resolution
    images, masks = [], []
    client = pb.connect(pb.DIRECT)
    tries = 0
    try:
        while len(images) < cfg.shots:
            tries += 1
            n_other = min(cfg.support_distractors, len(others))
            classes = [c] + [int(k) for k in rng.choice(others, n_other, replace=False)] if n_other else [c]
            polys = [library.poly(k) for k in classes]
            poses, bodies = synth_render.settle_objects(pb, client, polys, [library.texture(k) for k in classes], rng, spread_m=0.06)
            cam = synth_render.look_at_cameras(rng, 1, poses[0, :3, 3] * [1, 1, 0])[0]
            rgb, _, seg = render_view(pb, client, cam, (w, h), cfg.camk, synth_render.table_colour(rng))
            mask = (seg == bodies[0]).astype(np.uint8)
            if mask.sum() >= 30 or tries > 4 * cfg.shots:  # (nearly) hidden target: draw another view
                images.append(rgb)
                masks.append(mask)
    finally:
        pb.disconnect(client)
    return np.stack(images), np.stack(masks)


# ---------------------------------------------------------------------------------------------------------
# the protocol


def call_policy(policy, rgb, depth_mm, camk, supports, masks, truth):
    if getattr(policy, "uses_truth", False):
        return policy(rgb, depth_mm, camk, supports, masks, truth=truth)
    return policy(rgb, depth_mm, camk, supports, masks)


def run_protocol(policy, cfg: TrialConfig, out_dir: str | None = None, progress: bool = True) -> dict:
    """All trials of one policy: {'config', 'attempts', 'summary', 'timing_s', 'strip'} (strip = frames).

    The class textures go to a temporary directory (pybullet reads them when a body is created) that is
    removed however the run ends: normally, on an exception, on Ctrl-C, and on SIGTERM (turned into
    SystemExit while the protocol runs, when this is the main thread and nobody else handles SIGTERM)."""
    with _sigterm_as_exit(), tempfile.TemporaryDirectory(prefix="fsg_sim_textures_") as texture_dir:
        return _run_protocol(policy, cfg, texture_dir, progress)


@contextlib.contextmanager
def _sigterm_as_exit():
    """SIGTERM -> SystemExit inside the block (so `finally` / `with` clean-up runs, e.g. on `timeout`)."""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGTERM) is not signal.SIG_DFL:
        yield
        return

    def handler(signum, frame):
        raise SystemExit(128 + signum)

    signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _run_protocol(policy, cfg: TrialConfig, texture_dir: str, progress: bool) -> dict:
    import pybullet as pb

    t_start = time.perf_counter()
    timing = {"settle": 0.0, "supports": 0.0, "policy": 0.0, "physics": 0.0}
    library = Library(cfg.num_classes, cfg.library_seed, texture_dir)
    if cfg.objects > len(library.novel):
        raise ValueError(f"--objects {cfg.objects} > the {len(library.novel)} novel classes of a {cfg.num_classes}-class "
                         "library (each object of a trial has its own class)")
    needs_supports = getattr(policy, "needs_supports", True)
    supports_of: dict = {}
    attempts, strip = [], []
    camk = cfg.camk
    query_cam = geometry.tilted_camera(cfg.camera_height_m, cfg.camera_tilt_deg)
    bar = tqdm(total=cfg.trials * cfg.objects, desc=f"sim {getattr(policy, 'name', 'policy')}", unit="grasp", mininterval=1.0,
               disable=not progress, dynamic_ncols=True, file=sys.stderr)
    client = pb.connect(pb.DIRECT)
    try:
        for trial in range(cfg.trials):
            rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, 7, trial]))
            classes = [int(c) for c in rng.choice(library.novel, cfg.objects, replace=False)]
            t0 = time.perf_counter()
            for _ in range(cfg.layout_tries):  # like an operator, re-place the objects until each one shows
                scene = build_scene(pb, client, library, classes, rng, cfg)
                rgb, depth_m, seg = render_view(pb, client, query_cam, cfg.resolution, camk, scene.table_rgb, scene.table)
                labels = np.zeros(seg.shape, np.int32)
                for i, b in enumerate(scene.bodies):
                    labels[seg == b] = i + 1
                visible = np.bincount(labels.ravel(), minlength=cfg.objects + 1)[1:]
                if visible.min() >= cfg.min_visible_fraction * labels.size:
                    break
            t1 = time.perf_counter()
            if cfg.depth_noise:
                depth_m = synth_render.kinect_noise(depth_m, rng)
            depth_mm = (depth_m * 1000.0).astype(np.float32)
            timing["settle"] += t1 - t0  # scene layout, including the query renders of re-placed layouts
            for target in (int(i) for i in rng.permutation(cfg.objects)):
                c = classes[target]
                t0 = time.perf_counter()
                if needs_supports and c not in supports_of:
                    supports_of[c] = support_set(pb, library, c, cfg)
                supports, masks = supports_of.get(c, (None, None))
                t1 = time.perf_counter()
                grasp = call_policy(policy, rgb, depth_mm, camk, supports, masks, QueryTruth(labels, target))
                t2 = time.perf_counter()
                record = {"trial": trial, "target_index": target, "target_class": c, "classes": classes,
                          "visible_px": int((labels == target + 1).sum())}
                want_strip = len(strip) < cfg.strip_attempts
                frames = {}
                snapshot = (lambda name: frames.__setitem__(name, strip_frame(pb, scene, target, cfg))) if want_strip else None
                result, pixel = attempt(pb, scene, grasp, depth_m, camk, query_cam, target, cfg, snapshot)
                record.update(result.as_dict())
                record["pixel_grasp"] = pixel
                record["lifted_classes"] = [classes[scene.bodies.index(b)] for b in result.lifted_bodies]
                attempts.append(record)
                reset_scene(pb, scene, cfg)
                t3 = time.perf_counter()
                timing["supports"] += t1 - t0
                timing["policy"] += t2 - t1
                timing["physics"] += t3 - t2
                if want_strip:
                    strip.append({"query": draw_grasp(rgb, grasp, camk, depth_m), **frames,
                                  "title": f"trial {trial} target {c}: {result.outcome}"})
                counts = {o: sum(a["outcome"] == o for a in attempts) for o in OUTCOMES}
                bar.set_postfix_str(f"trial {trial + 1}/{cfg.trials} " + " ".join(f"{o[0]}{n}" for o, n in counts.items()))
                bar.update(1)
    finally:
        bar.close()
        pb.disconnect(client)
    timing["total"] = time.perf_counter() - t_start
    return {"config": config_dict(cfg), "attempts": attempts, "summary": summarize(attempts),
            "timing_s": {k: round(v, 2) for k, v in timing.items()}, "strip": strip}


def attempt(pb, scene: Scene, grasp, depth_m, camk, query_cam, target: int, cfg: TrialConfig, snapshot):
    """Re-project a pixel grasp and execute it; a missing grasp or a centre without depth is a miss."""
    h, w = depth_m.shape
    if grasp is None:
        return _no_attempt("no grasp"), None
    u, v = int(round(grasp.u)), int(round(grasp.v))
    pixel = {"u": float(grasp.u), "v": float(grasp.v), "theta": float(grasp.theta),
             "width_px": None if grasp.width_px is None else float(grasp.width_px),
             "width_m": None if grasp.width_m is None else float(grasp.width_m)}
    if not (0 <= u < w and 0 <= v < h) or not depth_m[v, u] > 0:
        return _no_attempt("no depth at the grasp centre"), pixel
    if (grasp.width_px is not None and not grasp.width_px >= 0) or (grasp.width_m is not None and not grasp.width_m >= 0):
        grasp = geometry.PixelGrasp(grasp.u, grasp.v, grasp.theta, width_px=0.0)  # a negative / NaN width: closed jaws
    pose_cam = geometry.grasp_pose_from_pixel(grasp, float(depth_m[v, u]), camk)
    pose_world = geometry.transform_pose(query_cam, pose_cam)
    result = execute_grasp(pb, scene.client, scene.gripper, pose_world, scene.bodies[target], scene.bodies, cfg.physics,
                           snapshot=snapshot)
    return result, pixel


def _no_attempt(reason: str) -> AttemptResult:
    return AttemptResult("miss", False, False, [], False, [], 0.0, 0.0, 0, {"skipped": reason})


# ---------------------------------------------------------------------------------------------------------
# frames


def strip_frame(pb, scene: Scene, target: int, cfg: TrialConfig) -> np.ndarray:
    """An oblique view (0.4 m away, 55 deg from vertical) of the target's surroundings, gripper included."""
    centre = scene.poses[target, :3, 3] * [1, 1, 0] + [0, 0, 0.1]
    eye = centre + 0.4 * np.array([0.0, -np.sin(np.deg2rad(55)), np.cos(np.deg2rad(55))])
    k = kinect_camk(cfg.strip_resolution)
    rgb, _, _ = render_view(pb, scene.client, look_at(eye, centre), cfg.strip_resolution, k, scene.table_rgb, scene.table)
    return rgb


def draw_grasp(rgb: np.ndarray, grasp, camk: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
    """The query with the grasp drawn: closing line (red) and the two jaws (blue), GraspNet-rect style."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    if grasp is None:
        return img
    d = np.array([np.cos(grasp.theta), -np.sin(grasp.theta)])
    n = np.array([d[1], -d[0]])
    if grasp.width_px is not None:
        half = grasp.width_px / 2
    else:
        v, u = int(np.clip(round(grasp.v), 0, depth_m.shape[0] - 1)), int(np.clip(round(grasp.u), 0, depth_m.shape[1] - 1))
        half = (grasp.width_m or 0.0) / 2 * camk[0, 0] / max(float(depth_m[v, u]), 1e-3)
    c = np.array([grasp.u, grasp.v])
    jaw = 0.01 * camk[0, 0] / max(float(depth_m.max()), 1e-3)
    p = lambda x: tuple(int(round(t)) for t in x)  # noqa: E731
    cv2.line(img, p(c - half * d), p(c + half * d), (255, 0, 0), 1)
    for s in (-1, 1):
        cv2.line(img, p(c + s * half * d - jaw * n), p(c + s * half * d + jaw * n), (0, 0, 255), 2)
    return img
