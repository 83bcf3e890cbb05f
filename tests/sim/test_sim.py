"""Simulated trials: scripted grasps with known outcomes, pixel <-> 3-D projection, determinism, policies."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from fsg_jax.sim import geometry
from fsg_jax.sim.geometry import GraspPose, PixelGrasp

pb = pytest.importorskip("pybullet")

from fsg_jax.sim import gripper as G  # noqa: E402
from fsg_jax.sim import protocol, report, trials  # noqa: E402

CFG = G.PhysicsConfig()


def box_world(half_extents, mass=CFG.object_mass_kg):
    """A DIRECT client with the table and one box resting on it at the origin; returns (client, box, gripper)."""
    client = pb.connect(pb.DIRECT)
    pb.setGravity(0, 0, -9.81, physicsClientId=client)
    pb.setPhysicsEngineParameter(fixedTimeStep=CFG.timestep_s, numSolverIterations=CFG.solver_iterations,
                                 deterministicOverlappingPairs=1, physicsClientId=client)
    table = pb.createMultiBody(0, pb.createCollisionShape(pb.GEOM_BOX, halfExtents=[1, 1, 0.025], physicsClientId=client), -1,
                               [0, 0, -0.025], physicsClientId=client)
    pb.changeDynamics(table, -1, lateralFriction=CFG.table_friction, physicsClientId=client)
    box = pb.createMultiBody(mass, pb.createCollisionShape(pb.GEOM_BOX, halfExtents=list(half_extents), physicsClientId=client), -1,
                             [0, 0, half_extents[2]], physicsClientId=client)
    pb.changeDynamics(box, -1, lateralFriction=CFG.object_friction, physicsClientId=client)
    for _ in range(60):
        pb.stepSimulation(physicsClientId=client)
    return client, box, G.create_gripper(pb, client, CFG, protocol.PARK_POSITION)


def top_grasp(x: float, y: float, z: float, closing_xy, width_m: float) -> GraspPose:
    closing = np.array([*closing_xy, 0.0]) / np.linalg.norm(closing_xy)
    approach = np.array([0.0, 0.0, -1.0])
    return GraspPose(np.stack([approach, closing, np.cross(approach, closing)], axis=1), np.array([x, y, z]), width_m)


def test_box_grasped_across_narrow_faces_is_lifted():
    client, box, grip = box_world([0.02, 0.04, 0.03])  # 4 cm across x, 8 cm along y, 6 cm tall
    try:
        r = G.execute_grasp(pb, client, grip, top_grasp(0, 0, 0.06, (1, 0), 0.04), box, [box], CFG)
        z = pb.getBasePositionAndOrientation(box, physicsClientId=client)[0][2]
    finally:
        pb.disconnect(client)
    assert r.outcome == "semantic" and r.closed_on_target and r.target_lifted and not r.approach_blocked
    assert 0.038 < r.opening_after_close_m < 0.042  # the jaws stop on the 4 cm box
    assert z > 0.03 + 0.9 * CFG.lift_height_m


def test_grasp_14cm_off_the_object_misses():
    client, box, grip = box_world([0.02, 0.04, 0.03])
    try:
        r = G.execute_grasp(pb, client, grip, top_grasp(0.14, 0, 0.06, (1, 0), 0.04), box, [box], CFG)
        pos = pb.getBasePositionAndOrientation(box, physicsClientId=client)[0]
    finally:
        pb.disconnect(client)
    assert r.outcome == "miss" and not r.closed_on_target and not r.lifted_bodies
    assert r.opening_after_close_m < 0.0  # the fingers closed on air (past zero: the squeeze target)
    assert abs(pos[2] - 0.03) < 1e-3


def test_object_wider_than_the_opening_cannot_be_grasped():
    client, box, grip = box_world([0.06, 0.06, 0.03])  # 12 cm across every horizontal direction
    try:
        r = G.execute_grasp(pb, client, grip, top_grasp(0, 0, 0.06, (1, 0), 0.12), box, [box], CFG)
    finally:
        pb.disconnect(client)
    assert r.opening_commanded_m == pytest.approx(0.1)  # capped at the gripper's maximum
    assert r.approach_blocked and box in r.blocked_by  # the fingers land on the box's top
    assert r.outcome == "miss" and not r.closed_on_target


@pytest.mark.parametrize("theta", [-np.pi / 2, -0.7, 0.0, 0.3, 1.2])
def test_pixel_grasp_to_pose_and_back(theta):
    camk = protocol.TrialConfig(resolution=(640, 360)).camk
    g = PixelGrasp(u=401.0, v=133.0, theta=theta, width_px=37.0)
    pose = geometry.grasp_pose_from_pixel(g, 0.43, camk)
    np.testing.assert_allclose(pose.rotation.T @ pose.rotation, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(pose.rotation[:, 0], [0, 0, 1])
    assert np.linalg.det(pose.rotation) == pytest.approx(1.0)
    assert pose.point[2] == pytest.approx(0.43)
    assert pose.width_m == pytest.approx(37.0 * 0.43 / camk[0, 0], rel=2e-3)  # fx ~ fy
    back = geometry.pixel_from_grasp_pose(pose, camk)
    assert (back.u, back.v, back.width_px) == pytest.approx((401.0, 133.0, 37.0), abs=1e-9)
    assert back.theta == pytest.approx(geometry.wrap_angle(theta), abs=1e-9)
    # the same grasp given in metres round-trips to the same pixel width
    again = geometry.grasp_pose_from_pixel(PixelGrasp(401.0, 133.0, theta, width_m=pose.width_m), 0.43, camk)
    assert again.width_m == pytest.approx(pose.width_m) and np.allclose(again.rotation, pose.rotation)


def test_image_angle_convention_in_the_world():
    """θ > 0 is counter-clockwise in the image; the overhead camera's image right is world +x, up is +y."""
    camk = protocol.TrialConfig(resolution=(640, 360)).camk
    world_from_cam = geometry.overhead_camera(0.4)
    pose = geometry.transform_pose(world_from_cam, geometry.grasp_pose_from_pixel(PixelGrasp(320, 180, np.pi / 4, 30.0), 0.4, camk))
    c = pose.rotation[:, 1]
    assert c[0] * c[1] > 0 and abs(c[2]) < 1e-12  # along +x+y (or its opposite): 45 deg counter-clockwise
    np.testing.assert_allclose(pose.rotation[:, 0], [0, 0, -1], atol=1e-12)  # approach straight down


TINY = dict(trials=1, objects=4, resolution=(320, 180), strip_attempts=0, progress=False)


def test_same_seed_same_outcomes():
    a = trials.run_trials("oracle", "oracle", seed=3, **TINY)
    b = trials.run_trials("oracle", "oracle", seed=3, **TINY)
    key = lambda r: [(x["target_class"], x["outcome"], x["opening_after_close_m"], x["pixel_grasp"]) for x in r["attempts"]]  # noqa
    assert key(a) == key(b)


def test_oracle_beats_random_object_policy(tmp_path):
    cfg = dict(TINY, trials=2, objects=5)
    oracle = trials.run_trials("oracle", "oracle", seed=1, out_dir=str(tmp_path / "oracle"), **cfg)
    rand = trials.run_trials("random", "random", seed=1, **cfg)
    so, sr = oracle["summary"], rand["summary"]
    assert so["A_SemGR"]["correct"] > sr["A_SemGR"]["correct"]
    assert so["A_Sem"]["correct"] >= so["A_SemGR"]["correct"] >= 5  # closing on the target comes first
    files = oracle["paths"]
    assert set(files) >= {"markdown", "csv", "json", "attempts"}
    data = json.loads(open(files["json"]).read())
    assert data["summary"]["A_SemGR"]["n"] == 10 and len(data["attempts"]) == 10
    lo, hi = data["summary"]["A_SemGR"]["ci_low"], data["summary"]["A_SemGR"]["ci_high"]
    assert 0 <= lo <= data["summary"]["A_SemGR"]["accuracy"] <= hi <= 1


def test_cli_sim_trials_writes_report_and_strip(tmp_path):
    out = tmp_path / "rep"
    code = (
        "import sys, fsg_jax.cli as c; sys.exit(c.main(['sim-trials', '--model', 'oracle', '--trials', '1', '--objects', '2', "
        f"'--resolution', '320x180', '--strip-attempts', '1', '--no-progress', '--out', {str(out)!r}]))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "| oracle | 2 |" in res.stdout
    for name in ("table.md", "table.csv", "results.json", "attempts.csv", "strip.png"):
        assert (out / name).is_file(), name
    assert "jax" not in subprocess.run([sys.executable, "-c", "import sys, fsg_jax.sim.trials, fsg_jax.sim.policies; "
                                        "print(' '.join(m for m in sys.modules if m.split('.')[0] == 'jax'))"],
                                       capture_output=True, text=True).stdout


def test_model_policy_needs_a_checkpoint():
    with pytest.raises(ValueError, match="needs --checkpoint"):
        trials.make_policy(None, "fsgnet")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        trials.make_policy("/nonexistent/ckpt", "fsgnet")
    with pytest.raises(ValueError, match="runs/fss_fold3,runs/ggcnn"):
        trials.make_policy("", "ggcnn_fss")


def _texture_dirs(root):
    return sorted(p.name for p in root.iterdir() if p.name.startswith("fsg_sim_textures_"))


def test_texture_dir_removed_on_errors_and_interrupts(tmp_path, monkeypatch):
    import tempfile

    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    with pytest.raises(ValueError, match="novel classes"):  # raised after the texture dir exists
        trials.run_trials("oracle", "oracle", trials=1, objects=5, num_classes=32, progress=False)

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    interrupted.needs_supports = False
    with pytest.raises(KeyboardInterrupt):  # in the middle of a trial: textures written, scene built
        trials.run_trials(interrupted, "stub", trials=1, objects=2, num_classes=32, resolution=(160, 90), progress=False)
    assert _texture_dirs(tmp_path) == []


def test_texture_dir_removed_on_sigterm(tmp_path):
    """`timeout` / kill sends SIGTERM: the run exits (status 143) and still removes its texture dir."""
    code = ("import os, signal, sys\n"
            "from fsg_jax.sim import trials\n"
            "def policy(*a, **k):\n"
            "    assert any(n.startswith('fsg_sim_textures_') for n in os.listdir(sys.argv[1]))\n"
            "    os.kill(os.getpid(), signal.SIGTERM)\n"
            "policy.needs_supports = False\n"
            "trials.run_trials(policy, 'stub', trials=1, objects=1, num_classes=32, resolution=(160, 90), progress=False)\n")
    env = {**os.environ, "TMPDIR": str(tmp_path)}
    res = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True, timeout=120, env=env)
    assert res.returncode == 143, res.stderr
    assert _texture_dirs(tmp_path) == []


def test_model_policy_runs_a_tiny_fsgnet(tmp_path):
    """The model path end to end with a tiny random FSG-Net saved like `import-weights` (no model view recorded:
    the rendered frame's centred square at its own resolution)."""
    from fsg_jax import models
    from fsg_jax.models import torch_import
    from fsg_jax.models.import_cli import save_variables
    from fsg_jax.sim.policies import ModelPolicy
    from fsg_jax.testing.random_variables import random_like

    small = dict(fss_name="prototype_fss", fss={"filters": 8}, internal_size=27, backbone={"filters": (2, 4, 8, 16, 32)},
                 angle={"filters": (2, 4, 8, 16, 32)}, width={"filters": (2, 4, 8, 16, 32)})
    template, _ = torch_import.template("fsgnet", models.build("fsgnet", **small))
    ckpt_dir = save_variables(str(tmp_path / "tiny"), random_like(template, seed=0))
    policy = ModelPolicy.from_variables(ckpt_dir, model_config=small)
    r = trials.run_trials(policy, "fsgnet", trials=1, objects=2, seed=0, resolution=(160, 96), strip_attempts=0, progress=False)
    assert len(r["attempts"]) == 2 and all(a["pixel_grasp"] is not None for a in r["attempts"])
    g = r["attempts"][0]["pixel_grasp"]
    assert 32 <= g["u"] < 128 and 0 <= g["v"] < 96 and -np.pi / 2 <= g["theta"] < np.pi / 2 and g["width_px"] > 0


def test_combined_table(tmp_path):
    fake = {"summary": report.summarize([
        {"closed_on_target": True, "target_lifted": True, "lifted_bodies": [3], "outcome": "semantic"},
        {"closed_on_target": True, "target_lifted": False, "lifted_bodies": [], "outcome": "dropped"},
        {"closed_on_target": False, "target_lifted": False, "lifted_bodies": [4], "outcome": "agnostic"},
        {"closed_on_target": False, "target_lifted": False, "lifted_bodies": [], "outcome": "miss"}]),
        "timing_s": {"total": 1.0}, "config": {}}
    s = fake["summary"]
    assert (s["A_Sem"]["correct"], s["A_SemGR"]["correct"], s["A_AgnGR"]["correct"]) == (2, 1, 2)
    paths = report.write_tables({"fsgnet": fake, "ggcnn_fss": fake}, str(tmp_path))
    md = open(paths["markdown"]).read()
    assert "| fsgnet | 4 | 50.0 % (2/4)" in md and "| ggcnn_fss |" in md
    assert open(paths["csv"]).read().count("\n") == 3


def test_physics_overrides():
    cfg = trials.physics_config(["grip_force_n=20", "solver_iterations=30"])
    assert cfg.grip_force_n == 20.0 and cfg.solver_iterations == 30 and isinstance(cfg.solver_iterations, int)
    with pytest.raises(ValueError, match="KEY one of"):
        trials.physics_config(["gripforce=1"])


def test_tilted_camera_is_a_rotation_looking_at_the_table_centre():
    pose = geometry.tilted_camera(0.4, 30.0)
    np.testing.assert_allclose(pose[:3, :3].T @ pose[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(pose[:3, :3]) == pytest.approx(1.0)
    hit = pose[:3, 3] + 0.4 * pose[:3, 2]  # 0.4 m along the optical axis
    np.testing.assert_allclose(hit, [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(geometry.tilted_camera(0.4, 0.0), geometry.overhead_camera(0.4))
    np.testing.assert_allclose(geometry.tilted_camera(0.4, 1e-9)[:3, :3], geometry.overhead_camera(0.4)[:3, :3], atol=1e-9)
