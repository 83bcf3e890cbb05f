"""A GraspNet-sized parallel-jaw gripper in pybullet and one grasp attempt with its outcome.

Gripper (GraspNet's geometry, fsg_jax.data.antipodal): two finger boxes 0.01 m thick along the closing
axis and 0.02 m high, `FINGER_LENGTH_M` = 0.06 m long along the approach (the palm's inner face 0.02 m
behind the grasp point plus GraspNet's deepest 0.04 m), a palm 0.01 m thick spanning the full 0.1 m
opening plus both fingers. The body frame is GraspNet's gripper frame (x = approach, y = closing,
z = height) with its origin at the fingertips' centre; the fingers are prismatic joints along ±y whose
value is the finger's centre offset, so the opening is q_a + q_b - FINGER_WIDTH.

The arm is not simulated: the gripper base follows a fixed constraint to a moving target with a bounded
force (`PhysicsConfig.arm_force_n`), like a position-controlled arm, and the approach stops when the
gripper touches something hard (`approach_stop_force_n`, a force-guarded move). The fingers close under
position control saturated at `grip_force_n` per finger (bounded force), at `closing_speed_mps`.

Attempt: teleport the open gripper `approach_distance_m` above the grasp, move along the approach until
the fingertips are `grasp_depth_m` past the grasp point (never lower than `fingertip_clearance_m` above the
table), close, lift `lift_height_m` straight up, hold `hold_s`. Outcome (`classify`):

* ``closed_on_target``: at the end of the closure both fingers press on the target across the closing axis
  (the paper's A_Sem: the target is between the jaws);
* ``lifted``: objects at least `lifted_threshold_m` above their start and touching a finger after the hold;
* outcome = 'semantic' (target lifted and held), 'agnostic' (another object lifted, not the target),
  'dropped' (closed on the target, not held), 'miss' (anything else).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from fsg_jax.data.antipodal import DEPTH_BASE, FINGER_HEIGHT, FINGER_WIDTH, MAX_WIDTH_M
from fsg_jax.sim.geometry import GraspPose

FINGER_LENGTH_M = DEPTH_BASE + 0.04  # palm inner face to fingertip: GraspNet's deepest grasp reaches 0.04 m
PALM_MASS_KG, FINGER_MASS_KG = 0.5, 0.05
OUTCOMES = ("semantic", "agnostic", "dropped", "miss")


@dataclass(frozen=True)
class PhysicsConfig:
    """Physics and controller parameters of the trials (SI units). Defaults and why:

    timestep_s, solver_iterations: pybullet's default 1/240 s step; 50 solver iterations (as the synthetic
        generator's settling) keep 10-object clutter and the 40 N grip stable without visible jitter.
    object_mass_kg: 0.1 kg for every object, as the synthetic dataset (6-10 cm objects; 0.1 kg is a full
        soda-can-sized plastic item), so a 40 N grip with mu 0.7 holds it with a large margin: failures
        come from *where* the fingers go, which is what the trials measure.
    object_friction, table_friction: 0.7 / 0.8, the synthetic generator's values.
    finger_friction: 1.0, rubber-padded fingers (the product object/finger friction is what pybullet uses).
    finger_spinning_friction: 0.005 N·m, stops a held object from pivoting about the line between the two
        point contacts (real pads have an area; pybullet's point contacts do not).
    grip_force_n: 40 N per finger (OnRobot RG6, the paper's gripper, grips with 25-120 N).
    closing_speed_mps: 0.1 m/s per finger.
    arm_force_n: 300 N, the most the virtual arm pushes/pulls the gripper base with.
    approach_distance_m: 0.12 m pre-grasp stand-off above the grasp along the approach.
    approach_speed_mps: 0.25 m/s; approach_stop_force_n: 10 N contact force ends the approach early
        (the gripper landed on something: fingers on top of an object, or the table).
    grasp_depth_m: 0.03 m fingertip depth past the grasp point (the visible top surface). graspnetAPI's
        rect -> 6-D conversion fixes 0.02 m; in a 3 x 10 oracle sweep 0.02 m dropped 7/30 targets after
        closing on them (the pads only overlap the top 2 cm, where the convex hulls slope) against 3/30 at
        0.03 m (25/30 vs 21/30 lifted); 0.03 m is on GraspNet's depth grid (0.01-0.04 m).
    fingertip_clearance_m: 3 mm, the lowest the fingertips may go above the table.
    opening_margin_m: 0.01 m added to the policy's width before closing (5 mm each side; GraspNet's
        labels already include 5 mm clearance per side, a real controller adds a little more);
        the opening is then capped at the gripper's 0.1 m.
    lift_height_m, lift_speed_mps, hold_s: lift 0.2 m at 0.2 m/s, then hold 0.3 s.
    settle_s: pause after the closure before lifting.
    lifted_threshold_m: an object counts as lifted at >= 0.1 m above its start (half the lift).
    """

    timestep_s: float = 1 / 240
    solver_iterations: int = 50
    object_mass_kg: float = 0.1
    object_friction: float = 0.7
    table_friction: float = 0.8
    finger_friction: float = 1.0
    finger_spinning_friction: float = 0.005
    grip_force_n: float = 40.0
    closing_speed_mps: float = 0.1
    arm_force_n: float = 300.0
    approach_distance_m: float = 0.12
    approach_speed_mps: float = 0.25
    approach_stop_force_n: float = 10.0
    grasp_depth_m: float = 0.03
    fingertip_clearance_m: float = 0.003
    opening_margin_m: float = 0.01
    lift_height_m: float = 0.2
    lift_speed_mps: float = 0.2
    hold_s: float = 0.3
    settle_s: float = 0.1
    lifted_threshold_m: float = 0.1

    def steps(self, seconds: float) -> int:
        return max(1, int(round(seconds / self.timestep_s)))


@dataclass
class AttemptResult:
    """What happened in one grasp attempt (see the module doc for the outcome rule)."""

    outcome: str
    closed_on_target: bool
    target_lifted: bool
    lifted_bodies: list[int]
    approach_blocked: bool
    blocked_by: list[int]  # bodies the gripper touched when the approach stopped (the table included)
    opening_commanded_m: float
    opening_after_close_m: float
    sim_steps: int
    grasp_world: dict = field(default_factory=dict)

    def as_dict(self) -> dict:
        return asdict(self)


def quat_from_matrix(rot: np.ndarray) -> list[float]:
    """pybullet (x, y, z, w) quaternion of a rotation matrix."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rot).as_quat().tolist()


def create_gripper(pb, client: int, cfg: PhysicsConfig, park_position=(0.0, 0.0, 1.0)) -> tuple[int, int]:
    """The gripper body and its arm constraint, parked at `park_position`, pointing down (approach -z)."""
    palm_half = [FINGER_WIDTH / 2, MAX_WIDTH_M / 2 + FINGER_WIDTH, FINGER_HEIGHT / 2]
    finger_half = [FINGER_LENGTH_M / 2, FINGER_WIDTH / 2, FINGER_HEIGHT / 2]
    palm_at = [-FINGER_LENGTH_M - FINGER_WIDTH / 2, 0, 0]
    palm_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=palm_half, collisionFramePosition=palm_at, physicsClientId=client)
    palm_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=palm_half, visualFramePosition=palm_at, rgbaColor=[0.25, 0.25, 0.3, 1],
                                    physicsClientId=client)
    finger_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=finger_half, physicsClientId=client)
    finger_vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=finger_half, rgbaColor=[0.85, 0.3, 0.2, 1], physicsClientId=client)
    orn = quat_from_matrix(down_rotation())
    body = pb.createMultiBody(
        PALM_MASS_KG, palm_col, palm_vis, basePosition=list(park_position), baseOrientation=orn,
        linkMasses=[FINGER_MASS_KG] * 2, linkCollisionShapeIndices=[finger_col] * 2, linkVisualShapeIndices=[finger_vis] * 2,
        linkPositions=[[-FINGER_LENGTH_M / 2, 0, 0]] * 2, linkOrientations=[[0, 0, 0, 1]] * 2,
        linkInertialFramePositions=[[0, 0, 0]] * 2, linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
        linkParentIndices=[0, 0], linkJointTypes=[pb.JOINT_PRISMATIC] * 2, linkJointAxis=[[0, 1, 0], [0, -1, 0]],
        physicsClientId=client,
    )
    for link in (0, 1):
        pb.changeDynamics(body, link, lateralFriction=cfg.finger_friction, spinningFriction=cfg.finger_spinning_friction,
                          jointDamping=0.0, physicsClientId=client)
    pb.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, physicsClientId=client)
    cid = pb.createConstraint(body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], list(park_position), childFrameOrientation=orn,
                              physicsClientId=client)
    pb.changeConstraint(cid, list(park_position), jointChildFrameOrientation=orn, maxForce=cfg.arm_force_n, physicsClientId=client)
    return body, cid


def down_rotation() -> np.ndarray:
    """Gripper frame pointing straight down: approach -z, closing +x, height = approach × closing."""
    x, y = np.array([0.0, 0, -1]), np.array([1.0, 0, 0])
    return np.stack([x, y, np.cross(x, y)], axis=1)


def finger_offset(opening_m: float) -> float:
    """Joint value (finger centre offset from the axis) of a given opening."""
    return opening_m / 2 + FINGER_WIDTH / 2


def set_fingers(pb, client: int, body: int, opening_m: float, force_n: float, speed_mps: float) -> None:
    q = finger_offset(opening_m)
    for link in (0, 1):
        pb.setJointMotorControl2(body, link, pb.POSITION_CONTROL, targetPosition=q, force=force_n, maxVelocity=speed_mps,
                                 positionGain=1.0, physicsClientId=client)


def place_gripper(pb, client: int, body: int, cid: int, position, rot: np.ndarray, opening_m: float, cfg: PhysicsConfig) -> None:
    """Teleport the gripper (open at `opening_m`) to a pose and make the arm hold it there."""
    orn = quat_from_matrix(rot)
    pb.resetBasePositionAndOrientation(body, list(position), orn, physicsClientId=client)
    pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=client)
    for link in (0, 1):
        pb.resetJointState(body, link, finger_offset(opening_m), 0.0, physicsClientId=client)
    set_fingers(pb, client, body, opening_m, cfg.grip_force_n, cfg.closing_speed_mps)
    pb.changeConstraint(cid, list(position), jointChildFrameOrientation=orn, maxForce=cfg.arm_force_n, physicsClientId=client)


def gripper_contact_force(pb, client: int, body: int) -> float:
    return float(sum(c[9] for c in pb.getContactPoints(bodyA=body, physicsClientId=client)))


def touches_finger(pb, client: int, gripper: int, obj: int, link: int) -> bool:
    return len(pb.getContactPoints(bodyA=gripper, bodyB=obj, linkIndexA=link, physicsClientId=client)) > 0


def pinches(pb, client: int, gripper: int, obj: int, link: int, closing: np.ndarray) -> bool:
    """The finger presses on `obj` across the closing axis (contact normal within 60 deg of it), i.e. the
    object is between the jaws — not a fingertip resting on its top."""
    contacts = pb.getContactPoints(bodyA=gripper, bodyB=obj, linkIndexA=link, physicsClientId=client)
    return any(abs(float(np.dot(c[7], closing))) > 0.5 and c[9] > 0 for c in contacts)


def classify(closed_on_target: bool, target_lifted: bool, any_lifted: bool) -> str:
    if target_lifted:
        return "semantic"
    if any_lifted:
        return "agnostic"
    if closed_on_target:
        return "dropped"
    return "miss"


def execute_grasp(pb, client: int, gripper: tuple[int, int], grasp: GraspPose, target: int, objects: list[int],
                  cfg: PhysicsConfig, table_z: float = 0.0, snapshot: Callable[[str], None] | None = None) -> AttemptResult:
    """Run one attempt of a world-frame grasp on body `target` among `objects`; the scene is left as it ends
    (the caller puts the objects back)."""
    body, cid = gripper
    approach = grasp.rotation[:, 0] / np.linalg.norm(grasp.rotation[:, 0])
    opening = float(np.clip(grasp.width_m + cfg.opening_margin_m, 0.0, MAX_WIDTH_M))
    goal = grasp.point + approach * cfg.grasp_depth_m
    lowest = table_z + cfg.fingertip_clearance_m
    if goal[2] < lowest and approach[2] < -1e-6:  # slide back along the approach until above the table
        goal = goal + approach * (lowest - goal[2]) / approach[2]
    start = goal - approach * cfg.approach_distance_m
    rot = grasp.rotation
    place_gripper(pb, client, body, cid, start, rot, opening, cfg)
    orn = quat_from_matrix(rot)
    z0 = {b: pb.getBasePositionAndOrientation(b, physicsClientId=client)[0][2] for b in objects}
    steps = 0
    if snapshot:
        snapshot("before")

    # ---- force-guarded approach ----
    n = cfg.steps(cfg.approach_distance_m / cfg.approach_speed_mps)
    blocked, blocked_by = False, []
    for i in range(1, n + 1):
        pb.changeConstraint(cid, (start + (goal - start) * i / n).tolist(), jointChildFrameOrientation=orn, maxForce=cfg.arm_force_n,
                            physicsClientId=client)
        pb.stepSimulation(physicsClientId=client)
        steps += 1
        if gripper_contact_force(pb, client, body) > cfg.approach_stop_force_n:
            here = pb.getBasePositionAndOrientation(body, physicsClientId=client)[0]
            pb.changeConstraint(cid, list(here), jointChildFrameOrientation=orn, maxForce=cfg.arm_force_n, physicsClientId=client)
            blocked = True
            blocked_by = sorted({int(c[2]) for c in pb.getContactPoints(bodyA=body, physicsClientId=client)})
            break
    for _ in range(cfg.steps(0.05)):  # let the arm reach the last target
        pb.stepSimulation(physicsClientId=client)
        steps += 1

    # ---- close with bounded force ----
    set_fingers(pb, client, body, -0.004, cfg.grip_force_n, cfg.closing_speed_mps)  # squeeze past closed
    for _ in range(cfg.steps(opening / 2 / cfg.closing_speed_mps + cfg.settle_s)):
        pb.stepSimulation(physicsClientId=client)
        steps += 1
    closing = grasp.rotation[:, 1] / np.linalg.norm(grasp.rotation[:, 1])
    closed_on_target = pinches(pb, client, body, target, 0, closing) and pinches(pb, client, body, target, 1, closing)
    q = [pb.getJointState(body, link, physicsClientId=client)[0] for link in (0, 1)]
    opening_after = float(q[0] + q[1] - FINGER_WIDTH)
    if snapshot:
        snapshot("closure")

    # ---- lift and hold ----
    here = np.array(pb.getBasePositionAndOrientation(body, physicsClientId=client)[0])
    up = np.array([0.0, 0.0, 1.0])
    n = cfg.steps(cfg.lift_height_m / cfg.lift_speed_mps)
    for i in range(1, n + 1):
        pb.changeConstraint(cid, (here + up * cfg.lift_height_m * i / n).tolist(), jointChildFrameOrientation=orn,
                            maxForce=cfg.arm_force_n, physicsClientId=client)
        pb.stepSimulation(physicsClientId=client)
        steps += 1
    for _ in range(cfg.steps(cfg.hold_s)):
        pb.stepSimulation(physicsClientId=client)
        steps += 1
    lifted = [b for b in objects
              if pb.getBasePositionAndOrientation(b, physicsClientId=client)[0][2] - z0[b] >= cfg.lifted_threshold_m
              and (touches_finger(pb, client, body, b, 0) or touches_finger(pb, client, body, b, 1))]
    if snapshot:
        snapshot("lift")
    target_lifted = target in lifted
    return AttemptResult(
        outcome=classify(closed_on_target, target_lifted, bool(lifted)), closed_on_target=bool(closed_on_target),
        target_lifted=bool(target_lifted), lifted_bodies=[int(b) for b in lifted], approach_blocked=blocked, blocked_by=blocked_by,
        opening_commanded_m=opening, opening_after_close_m=opening_after, sim_steps=steps,
        grasp_world={"point_m": [round(float(v), 5) for v in grasp.point], "closing": [round(float(v), 5) for v in grasp.rotation[:, 1]],
                     "width_m": round(float(grasp.width_m), 5)},
    )
