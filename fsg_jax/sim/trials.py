"""The paper's real-robot protocol (§VI-C) in simulation, its report, and `fsg-jax sim-trials`.

    fsg-jax sim-trials --checkpoint W[,W2,...] [--model fsgnet|backbone_fss|ggcnn_fss|grconvnet_fss]
        [--synthetic-root ROOT] [--trials 10] [--objects 10] [--seed S] --out DIR
    fsg-jax sim-trials --model oracle --out DIR          # ground-truth mask + antipodal rule (upper bound)
    fsg-jax sim-trials --model random --out DIR          # a random object of the scene (lower bound)

Models. `--checkpoint` = the work dirs of the model's Table II row (experiments/table2.py: fsgnet and
backbone_fss = quality,angle,width; ggcnn_fss = fss_fold3,ggcnn; grconvnet_fss = fss_fold3,grconvnet),
loaded and run exactly as `fsg-jax tables` does (`fsg_jax.sim.policies.RunnerPolicy`).

Matching the training data. The trials are only meaningful when they look like the frames the model was
trained on: the same class library (else the "novel" objects are other shapes and textures), resolution
and camera. `--synthetic-root ROOT` takes them from the `fsg-jax synth` root (`synthetic_settings`);
otherwise `--classes` / `--library-seed` / `--resolution` must be given to match (defaults 88 / 0 like
`fsg-jax synth`, 640 x 360 for speed).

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

Report (per model): A_Sem = fingers closed on the target, A_SemGR = target lifted and held, A_AgnGR = any
object lifted and held, each with counts and 95 % Wilson intervals; outcome counts; table.md, table.csv,
results.json (config, physics, timings, every attempt), attempts.csv and strip.png (query with the grasp,
then before / at closure / after lift from an oblique camera, for the first `strip_attempts` attempts).

Measured (benchmarks/sim_trials.py, 2 shared cores at load ~5-7, 640x360 query): the 10 x 10 protocol
takes 72 s wall / 31 CPU-s for the oracle and 71 s / 30 CPU-s for the random-object policy (physics ~0.6 s
wall per attempt, layouts and query renders ~1 s per trial); a model policy adds the 11 classes' support
sets (4.8 s) and its own inference. Oracle: A_Sem 95 %, A_SemGR 79 %, A_AgnGR 79 %; random object: 11 %,
9 %, 79 % (seed 0).

On the demo data (`make demo` phase 4: 32 classes, 4 novel, 320 x 180, camera 0.36 m / 20 deg, 25 trials x
4 objects) a model takes ~35-50 s wall for 100 attempts on 2 loaded cores, of which ~10-15 s load + compile.

Determinism: every random draw comes from SeedSequence([seed, ...]); pybullet runs in DIRECT mode with
deterministic overlapping pairs, so the same seed gives the same outcomes.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field

import numpy as np

from fsg_jax.sim import geometry
from fsg_jax.sim.gripper import OUTCOMES, AttemptResult, PhysicsConfig, create_gripper, execute_grasp, place_gripper, down_rotation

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
        from fsg_jax.data.synth_render import KINECT_K, KINECT_SIZE

        return geometry.scaled_camk(KINECT_K, KINECT_SIZE, self.resolution)


# ---------------------------------------------------------------------------------------------------------
# object library and rendering


class Library:
    """The synthetic generator's classes (specs, convex models, textures written under `texture_dir`)."""

    def __init__(self, num_classes: int, library_seed: int, texture_dir: str):
        from fsg_jax.data import synth_library

        self.specs = synth_library.build_class_specs(num_classes, library_seed)
        self.novel = synth_library.class_groups(num_classes)["novel"]
        self.texture_dir = texture_dir
        self._polys: dict = {}

    def poly(self, c: int):
        from fsg_jax.data import synth_library

        if c not in self._polys:
            self._polys[c] = synth_library.class_polytope(self.specs[c])
        return self._polys[c]

    def texture(self, c: int) -> str:
        import cv2

        from fsg_jax.data.synth_library import texture_image
        from fsg_jax.data.synth_writers import write_png

        path = os.path.join(self.texture_dir, f"{c:03d}.png")
        if not os.path.isfile(path):
            os.makedirs(self.texture_dir, exist_ok=True)
            write_png(path, cv2.cvtColor(texture_image(self.specs[c]), cv2.COLOR_RGB2BGR))
        return path


def render_view(pb, client: int, world_from_cam: np.ndarray, size: tuple[int, int], camk: np.ndarray, table_rgb: np.ndarray,
                table: int | None = None):
    """RGB, metric depth, segmentation (-1 = none) of a camera; the table body (if any) counts as background
    and is painted analytically like the synthetic dataset's (`fsg_jax.data.synth_render.paint_table`)."""
    from fsg_jax.data import synth_render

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
    from fsg_jax.data import synth_render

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
    from fsg_jax.data import synth_render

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
    import tempfile

    with _sigterm_as_exit(), tempfile.TemporaryDirectory(prefix="fsg_sim_textures_") as texture_dir:
        return _run_protocol(policy, cfg, texture_dir, progress)


@contextlib.contextmanager
def _sigterm_as_exit():
    """SIGTERM -> SystemExit inside the block (so `finally` / `with` clean-up runs, e.g. on `timeout`)."""
    import signal
    import threading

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
    from tqdm import tqdm

    from fsg_jax.data import synth_render
    from fsg_jax.sim.policies import QueryTruth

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
# summary and report

METRIC_KEYS = (("A_Sem", "closed_on_target"), ("A_SemGR", "target_lifted"), ("A_AgnGR", None))


def summarize(attempts: list[dict]) -> dict:
    """The three physical accuracies (counts, fraction, 95 % Wilson interval) and the outcome counts."""
    from fsg_jax.eval.metrics import accuracy_cell

    n = len(attempts)
    out = {}
    for name, key in METRIC_KEYS:
        ok = sum(bool(a["lifted_bodies"]) if key is None else bool(a[key]) for a in attempts)
        out[name] = accuracy_cell(ok, n)
    out["outcomes"] = {o: sum(a["outcome"] == o for a in attempts) for o in OUTCOMES}
    return out


def config_dict(cfg: TrialConfig) -> dict:
    d = asdict(cfg)
    d["resolution"] = list(cfg.resolution)
    d["strip_resolution"] = list(cfg.strip_resolution)
    d["camk"] = cfg.camk.round(6).tolist()
    return d


def table_rows(results_by_model: dict) -> list[dict]:
    rows = []
    for model, res in results_by_model.items():
        s = res["summary"]
        row = {"model": model, "attempts": s["A_Sem"]["n"]}
        for name, _ in METRIC_KEYS:
            cell = s[name]
            row[name] = cell["correct"]
            row[f"{name}_pct"] = round(100 * cell["accuracy"], 2) if cell["n"] else math.nan
            row[f"{name}_ci95"] = [round(100 * cell["ci_low"], 1), round(100 * cell["ci_high"], 1)]
        row.update(s["outcomes"])
        row["wall_s"] = res["timing_s"]["total"]
        rows.append(row)
    return rows


def table_markdown(results_by_model: dict) -> str:
    lines = ["| model | attempts | A_Sem | A_SemGR | A_AgnGR | semantic / agnostic / dropped / miss | wall s |",
             "|---|---|---|---|---|---|---|"]
    for r in table_rows(results_by_model):
        cells = [f"{r[f'{m}_pct']:.1f} % ({r[m]}/{r['attempts']}) [{r[f'{m}_ci95'][0]:.1f}, {r[f'{m}_ci95'][1]:.1f}]"
                 for m, _ in METRIC_KEYS]
        lines.append(f"| {r['model']} | {r['attempts']} | " + " | ".join(cells)
                     + f" | {r['semantic']} / {r['agnostic']} / {r['dropped']} / {r['miss']} | {r['wall_s']:.0f} |")
    lines.append("")
    lines.append("A_Sem: fingers closed on the target; A_SemGR: target lifted 0.2 m and held; A_AgnGR: any object "
                 "lifted and held. Percent (count/attempts) [95 % Wilson interval]. Paper, real robot (FSG-Net): "
                 "38.38 / 32.32 / 69.70 %.")
    return "\n".join(lines) + "\n"


def write_report(results: dict, model: str, out_dir: str) -> dict:
    """table.md / table.csv / results.json / attempts.csv / strip.png under `out_dir`; returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {k: os.path.join(out_dir, f) for k, f in (("markdown", "table.md"), ("csv", "table.csv"),
                                                        ("json", "results.json"), ("attempts", "attempts.csv"),
                                                        ("strip", "strip.png"))}
    by_model = {model: results}
    with open(paths["markdown"], "w") as f:
        f.write(table_markdown(by_model))
    rows = table_rows(by_model)
    with open(paths["csv"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(paths["json"], "w") as f:
        json.dump({"model": model, **{k: v for k, v in results.items() if k != "strip"}}, f, indent=1, default=_json_default)
    fields = ["trial", "target_index", "target_class", "visible_px", "outcome", "closed_on_target", "target_lifted",
              "lifted_classes", "approach_blocked", "opening_commanded_m", "opening_after_close_m", "sim_steps"]
    with open(paths["attempts"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(results["attempts"])
    if results.get("strip"):
        write_strip(results["strip"], paths["strip"])
    else:
        paths.pop("strip")
    return paths


def write_tables(results_by_model: dict, out_dir: str) -> dict:
    """One physical table over several models ({name: run_trials results}): sim_table.md / .csv / .json."""
    os.makedirs(out_dir, exist_ok=True)
    rows = table_rows(results_by_model)
    paths = {"markdown": os.path.join(out_dir, "sim_table.md"), "csv": os.path.join(out_dir, "sim_table.csv"),
             "json": os.path.join(out_dir, "sim_table.json")}
    with open(paths["markdown"], "w") as f:
        f.write(table_markdown(results_by_model))
    with open(paths["csv"], "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    with open(paths["json"], "w") as f:
        json.dump({name: {"summary": r["summary"], "timing_s": r["timing_s"], "config": r["config"]}
                   for name, r in results_by_model.items()}, f, indent=1, default=_json_default)
    return paths


def _json_default(obj):
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.integer, np.floating)):
        return obj.item()
    raise TypeError(f"not JSON serialisable: {type(obj)}")


# ---------------------------------------------------------------------------------------------------------
# frames


def strip_frame(pb, scene: Scene, target: int, cfg: TrialConfig) -> np.ndarray:
    """An oblique view (0.4 m away, 55 deg from vertical) of the target's surroundings, gripper included."""
    from fsg_jax.data.synth_render import KINECT_K, KINECT_SIZE

    centre = scene.poses[target, :3, 3] * [1, 1, 0] + [0, 0, 0.1]
    eye = centre + 0.4 * np.array([0.0, -np.sin(np.deg2rad(55)), np.cos(np.deg2rad(55))])
    k = geometry.scaled_camk(KINECT_K, KINECT_SIZE, cfg.strip_resolution)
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


def write_strip(strip: list[dict], path: str) -> None:
    """One row per attempt: query + grasp | before | at closure | after lift, with a title line."""
    import cv2

    from fsg_jax.data.synth_writers import write_png

    rows = []
    for item in strip:
        panels = [item.get(k) for k in ("before", "closure", "lift")]
        h = next((p.shape[0] for p in panels if p is not None), 160)
        query = cv2.resize(item["query"], (int(round(item["query"].shape[1] * h / item["query"].shape[0])), h))
        panels = [query] + [p if p is not None else np.zeros((h, h, 3), np.uint8) for p in panels]
        row = np.concatenate(panels, axis=1)
        title = np.full((18, row.shape[1], 3), 255, np.uint8)
        cv2.putText(title, item["title"] + "   (query+grasp | before | closure | lift)", (4, 13), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)
        rows.append(np.concatenate([title, row], axis=0))
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    write_png(path, cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))


# ---------------------------------------------------------------------------------------------------------
# entry points

BUILTIN_POLICIES = ("oracle", "random")
MODELS = ("fsgnet", "ggcnn_fss", "grconvnet_fss", "backbone_fss")


def make_policy(policy_or_checkpoint, model_name: str, seed: int = 0, frame_width: int = 1280):
    """A policy from a callable (returned as is), a built-in name ('oracle' / 'random') or a checkpoint: work
    dirs for every model kind, or an orbax FSG-Net variables dir (`fsg_jax.sim.policies.model_policy`)."""
    from fsg_jax.sim import policies

    if callable(policy_or_checkpoint):
        return policy_or_checkpoint
    if model_name == "oracle" or policy_or_checkpoint == "oracle":
        return policies.OraclePolicy()
    if model_name == "random" or policy_or_checkpoint == "random":
        return policies.RandomObjectPolicy(seed)
    if model_name not in MODELS:
        raise ValueError(f"--model {model_name!r}: expected one of {', '.join(MODELS + BUILTIN_POLICIES)}")
    if not policy_or_checkpoint:
        raise ValueError(f"--model {model_name} needs --checkpoint: the work dir(s) of its Table II row, e.g. "
                         f"{ROW_CHECKPOINTS[model_name]}")
    return policies.model_policy(policy_or_checkpoint, model_name, frame_width)


# the work dirs of each Table II row (experiments/table2.py), for the --checkpoint help and errors
ROW_CHECKPOINTS = {"fsgnet": "runs/quality,runs/angle,runs/width (or an exported runs/fsgnet)",
                   "backbone_fss": "runs/quality,runs/angle,runs/width",
                   "ggcnn_fss": "runs/fss_fold3,runs/ggcnn", "grconvnet_fss": "runs/fss_fold3,runs/grconvnet"}


def run_trials(policy_or_checkpoint, model_name: str = "fsgnet", trials: int = 10, objects: int = 10, seed: int = 0,
               out_dir: str | None = None, progress: bool = True, **config) -> dict:
    """The demo's entry point: run the protocol for one policy / checkpoint and write its report to `out_dir`.

    `policy_or_checkpoint`: a policy callable, 'oracle' / 'random', or checkpoint work dir(s) (see
    `make_policy`). Extra keywords override `TrialConfig` fields (`physics=PhysicsConfig(...)`,
    `resolution=(W, H)`, `**synthetic_settings(root)`, ...). Returns the results dict (summary, attempts,
    timings, config) with 'paths' of the written files when `out_dir` is given."""
    cfg = TrialConfig(trials=trials, objects=objects, seed=seed, **config)
    policy = make_policy(policy_or_checkpoint, model_name, seed, cfg.frame_width)
    results = run_protocol(policy, cfg, out_dir, progress)
    if out_dir:
        results["paths"] = write_report(results, model_name, out_dir)
    return results


def synthetic_settings(root: str) -> dict:
    """`TrialConfig` fields that make the trials look like a `fsg-jax synth` dataset (ROOT/synthetic.json):
    its class library (classes, seed), resolution (hence camK) and frame width, and its scenes' geometry —
    the camera at the middle of the generator's 0.32-0.40 m / 5-35 deg views, objects dropped on its
    0.08 m disc (`synth_render.settle_objects`' default)."""
    from fsg_jax.data import synth_library, synth_render

    path = os.path.join(root, "synthetic.json")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path} (--synthetic-root) is missing — give the root `fsg-jax synth --out` wrote")
    with open(path) as f:
        meta = json.load(f)
    try:
        w, h = (int(v) for v in meta["resolution"])
        out = {"num_classes": int(meta["classes"]), "library_seed": int(meta["seed"]), "resolution": (w, h),
               "frame_width": w}
    except (KeyError, TypeError, ValueError) as err:
        raise ValueError(f"{path}: no usable classes / seed / resolution ({err!r}) — not written by `fsg-jax synth`?") from None
    written = [c.get("mesh") for c in meta.get("class_specs", [])]
    rebuilt = [c.mesh for c in synth_library.build_class_specs(out["num_classes"], out["library_seed"])]
    if written and written != rebuilt:
        raise ValueError(f"{path}: its class library differs from the one this checkout builds for --classes "
                         f"{out['num_classes']} --seed {out['library_seed']} (generator changed since?); the trials' "
                         "objects would not be the classes the model saw")
    out["camera_height_m"] = round(float(np.mean(synth_render.CAMERA_DISTANCE_M)), 3)
    out["camera_tilt_deg"] = 20.0
    out["spread_m"] = 0.08
    return out


def _parse_resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution expects WxH such as 640x360, got {text!r}") from None
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", default=None, help="model checkpoint: the `fsg-jax train` work dir(s) of the "
                        "model's Table II row, comma-separated, later ones overriding earlier ones module by module: "
                        + "; ".join(f"{m}: {p}" for m, p in ROW_CHECKPOINTS.items())
                        + "; fsgnet also takes an orbax FSG-Net variables dir. Not needed for --model oracle/random")
    parser.add_argument("--model", default="fsgnet", choices=MODELS + BUILTIN_POLICIES,
                        help="policy: a model, run through the same runners as `fsg-jax tables` "
                        "(fsg_jax.eval.evaluate.make_runner), or oracle / random (default fsgnet)")
    parser.add_argument("--synthetic-root", default=None, help="the `fsg-jax synth` root the model was trained on: "
                        "take its class library, resolution and scene geometry (camera 0.36 m / 20 deg, 0.08 m "
                        "spread) from ROOT/synthetic.json; the flags below override it")
    parser.add_argument("--trials", type=int, default=10, help="trials (scenes), default 10")
    parser.add_argument("--objects", type=int, default=10, help="novel objects per trial, each grasped once (default 10)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; same seed, same outcomes (default 0)")
    parser.add_argument("--classes", type=int, default=None, help="class library size, as `fsg-jax synth --classes` (default 88)")
    parser.add_argument("--library-seed", type=int, default=None, help="the synthetic dataset's --seed (its class library; default 0)")
    parser.add_argument("--resolution", type=_parse_resolution, default=None,
                        help="query / support image size WxH, Kinect camK scaled to it (default 640x360)")
    parser.add_argument("--camera-height", type=float, default=None,
                        help="query camera distance from the table centre along its axis, m (default 0.40)")
    parser.add_argument("--camera-tilt", type=float, default=None,
                        help="query camera tilt from the vertical in degrees (default 0 = overhead; the grasp still "
                        "approaches along the camera axis)")
    parser.add_argument("--spread", type=float, default=None, help="radius of the disc the objects are dropped on, m (default 0.15)")
    parser.add_argument("--depth-noise", action="store_true", help="Azure-Kinect-like depth noise on the query")
    parser.add_argument("--strip-attempts", type=int, default=4, help="attempts drawn in strip.png (default 4)")
    parser.add_argument("--physics", action="append", default=[], metavar="KEY=VALUE",
                        help="a PhysicsConfig override, e.g. grip_force_n=20 or object_mass_kg=0.3; repeatable")
    parser.add_argument("--out", required=True, help="report directory (table.md/.csv, results.json, attempts.csv, strip.png)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_overrides(args: argparse.Namespace) -> dict:
    """`TrialConfig` keywords from the CLI: --synthetic-root's settings, then the explicit flags."""
    out = synthetic_settings(args.synthetic_root) if args.synthetic_root else {}
    for key, value in (("num_classes", args.classes), ("library_seed", args.library_seed),
                       ("resolution", args.resolution), ("camera_height_m", args.camera_height),
                       ("camera_tilt_deg", args.camera_tilt), ("spread_m", args.spread)):
        if value is not None:
            out[key] = tuple(value) if key == "resolution" else value
    return out


def physics_config(overrides: list[str]) -> PhysicsConfig:
    """PhysicsConfig with 'key=value' overrides (values as Python literals)."""
    import ast
    import dataclasses

    known = {f.name: f.type for f in dataclasses.fields(PhysicsConfig)}
    values = {}
    for item in overrides:
        key, sep, value = item.partition("=")
        if not sep or key not in known:
            raise ValueError(f"--physics {item!r}: expected KEY=VALUE with KEY one of {', '.join(known)}")
        try:
            values[key] = type(getattr(PhysicsConfig(), key))(ast.literal_eval(value))
        except (ValueError, SyntaxError):
            raise ValueError(f"--physics {item!r}: {value!r} is not a number") from None
    return dataclasses.replace(PhysicsConfig(), **values)


def run(args: argparse.Namespace) -> int:
    if args.trials < 1 or args.objects < 1:
        raise ValueError(f"--trials and --objects must be >= 1, got {args.trials}, {args.objects}")
    results = run_trials(args.checkpoint, args.model, args.trials, args.objects, args.seed, args.out,
                         progress=not args.no_progress, physics=physics_config(args.physics),
                         depth_noise=args.depth_noise, strip_attempts=args.strip_attempts, **config_overrides(args))
    print(table_markdown({args.model: results}), end="")
    t = results["timing_s"]
    print(f"wall {t['total']:.1f} s (scene layout + query render {t['settle']:.1f}, supports {t['supports']:.1f}, "
          f"policy {t['policy']:.1f}, physics {t['physics']:.1f}); wrote {args.out}")
    return 0
