"""Pixel grasps <-> 3-D grasp poses, and the overhead camera of the simulated trials (numpy only).

A pixel grasp is (u, v, θ, width) on an image with intrinsics camK: (u, v) = (column, row) of the grasp
centre, θ the closing direction in the image with the repository's convention (fsg_jax/data/rects.py)
θ = atan2(-(oy - cy), ox - cx) for the open point (ox, oy), wrapped to [-π/2, π/2) (positive =
counter-clockwise as seen in the image), and the opening either in pixels or in metres.

Re-projection (as graspnetAPI's `RectGraspGroup.to_grasp_group`): the centre and the open point are
back-projected at the depth z of the centre pixel, so the grasp lies in the plane z = const of the camera;
its frame is GraspNet's gripper frame, columns x = approach = camera +z, y = closing direction =
unit(open3d - c3d), z = x × y; width_m = 2 |open3d - c3d| (= width_px · z / fx when fx = fy).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PixelGrasp:
    """A planar grasp on an image. Give `width_px` or `width_m` (the policy's choice); z is read from depth."""

    u: float
    v: float
    theta: float  # rad, image convention above
    width_px: float | None = None
    width_m: float | None = None


@dataclass(frozen=True)
class GraspPose:
    """A 3-D grasp: `rotation` columns (approach, closing, height), `point` the grasp centre, both in one frame."""

    rotation: np.ndarray  # (3, 3)
    point: np.ndarray  # (3,)
    width_m: float


def wrap_angle(theta: float) -> float:
    """θ wrapped to [-π/2, π/2) (a parallel-jaw grasp is symmetric under θ + π)."""
    return float((theta + np.pi / 2) % np.pi - np.pi / 2)


def backproject(u: float, v: float, z: float, camk: np.ndarray) -> np.ndarray:
    """Camera-frame point of pixel (u, v) at depth z (metres)."""
    return np.array([(u - camk[0, 2]) * z / camk[0, 0], (v - camk[1, 2]) * z / camk[1, 1], z])


def project(point: np.ndarray, camk: np.ndarray) -> tuple[float, float]:
    """Pixel (u, v) of a camera-frame point."""
    x, y, z = point
    return float(camk[0, 0] * x / z + camk[0, 2]), float(camk[1, 1] * y / z + camk[1, 2])


def grasp_pose_from_pixel(grasp: PixelGrasp, depth_m: float, camk: np.ndarray) -> GraspPose:
    """The camera-frame 3-D grasp of a pixel grasp whose centre pixel has depth `depth_m` (> 0)."""
    if not depth_m > 0:
        raise ValueError(f"grasp centre ({grasp.u:.1f}, {grasp.v:.1f}) has no depth (got {depth_m}); "
                         "a policy must pick a pixel with valid depth")
    centre = backproject(grasp.u, grasp.v, depth_m, camk)
    d = np.array([np.cos(grasp.theta), -np.sin(grasp.theta)])  # image direction towards the open point
    if grasp.width_px is not None:
        half_px = grasp.width_px / 2
    elif grasp.width_m is not None:
        # the pixel length of a width_m segment in direction d at depth z (exact for fx != fy)
        half_px = grasp.width_m / 2 / depth_m / np.hypot(d[0] / camk[0, 0], d[1] / camk[1, 1])
    else:
        raise ValueError("PixelGrasp needs width_px or width_m")
    open_point = backproject(grasp.u + half_px * d[0], grasp.v + half_px * d[1], depth_m, camk)
    closing = open_point - centre
    width_m = 2 * float(np.linalg.norm(closing))
    closing = closing / np.linalg.norm(closing) if width_m > 0 else np.array([d[0], d[1], 0.0])
    approach = np.array([0.0, 0.0, 1.0])
    rotation = np.stack([approach, closing, np.cross(approach, closing)], axis=1)
    return GraspPose(rotation, centre, width_m)


def pixel_from_grasp_pose(pose: GraspPose, camk: np.ndarray) -> PixelGrasp:
    """The inverse of `grasp_pose_from_pixel` for a camera-frame grasp (any approach: its projection)."""
    u, v = project(pose.point, camk)
    ou, ov = project(pose.point + pose.rotation[:, 1] * pose.width_m / 2, camk)
    theta = wrap_angle(np.arctan2(-(ov - v), ou - u))
    return PixelGrasp(u, v, theta, width_px=2 * float(np.hypot(ou - u, ov - v)), width_m=pose.width_m)


def transform_pose(world_from_cam: np.ndarray, pose: GraspPose) -> GraspPose:
    """A grasp pose expressed in another frame: T @ pose."""
    return GraspPose(world_from_cam[:3, :3] @ pose.rotation, world_from_cam[:3, :3] @ pose.point + world_from_cam[:3, 3],
                     pose.width_m)


def overhead_camera(height_m: float, centre_xy=(0.0, 0.0)) -> np.ndarray:
    """T_world<-cam (OpenCV axes) of a camera `height_m` above the table looking straight down:
    image right = world +x, image down = world -y, optical axis = world -z."""
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    pose[:3, 3] = [centre_xy[0], centre_xy[1], height_m]
    return pose


def tilted_camera(distance_m: float, tilt_deg: float, centre_xy=(0.0, 0.0)) -> np.ndarray:
    """T_world<-cam of a camera `distance_m` from the table point `centre_xy`, its optical axis `tilt_deg` from
    the vertical (leaning back along -y, as a wrist camera looking forward-down); 0 = `overhead_camera`."""
    if tilt_deg == 0:
        return overhead_camera(distance_m, centre_xy)
    t = np.deg2rad(tilt_deg)
    z = np.array([0.0, np.sin(t), -np.cos(t)])  # optical axis: down and towards +y
    x = np.array([1.0, 0.0, 0.0])  # image right = world +x, as overhead
    pose = np.eye(4)
    pose[:3, :3] = np.stack([x, np.cross(z, x), z], axis=1)
    pose[:3, 3] = np.array([centre_xy[0], centre_xy[1], 0.0]) - distance_m * z
    return pose
