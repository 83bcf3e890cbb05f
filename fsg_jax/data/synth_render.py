"""Scenes of the synthetic dataset: cameras, pybullet physics (objects dropped on a table) and rendering.

Cameras. F views per scene on a hemisphere around the clutter, 0.32-0.40 m away, tilted 5-35 deg from the
table normal, azimuth stepping 360/F deg (like GraspNet's arcs); Azure Kinect intrinsics at 1280 x 720
(`fsg_jax.data.graspnet.kinect_camk` scales them to other sizes). The pybullet (TinyRenderer, CPU) projection matrix is built from
camK so that a camera-frame point (x, y, z) lands on pixel (fx x/z + cx, fy y/z + cy), pixel centres at
integers.
"""

from __future__ import annotations

import functools

import cv2
import numpy as np

from fsg_jax.data import antipodal
from fsg_jax.data.synth_library import face_uvs

CAMERA_DISTANCE_M = (0.32, 0.40)
NEAR, FAR = 0.05, 3.0


def look_at_cameras(rng: np.random.Generator, frames: int, target: np.ndarray) -> np.ndarray:
    """(F, 4, 4) T_table<-camk (OpenCV camera axes) on a hemisphere arc around `target`."""
    poses = np.zeros((frames, 4, 4))
    az0, u0 = rng.uniform(0, 2 * np.pi), rng.random()
    for k in range(frames):
        tilt = np.deg2rad(5 + 30 * ((u0 + 0.6180339887 * k) % 1.0))
        az = az0 + 2 * np.pi * k / frames
        dist = rng.uniform(*CAMERA_DISTANCE_M)
        pos = target + dist * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        z = (target - pos) / np.linalg.norm(target - pos)
        x = np.array([-np.sin(az), np.cos(az), 0.0])
        x -= z * (x @ z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        poses[k, :3, :3] = np.stack([x, y, z], axis=1)
        poses[k, :3, 3] = pos
        poses[k, 3, 3] = 1
    return poses


def gl_projection(camk: np.ndarray, width: int, height: int, near: float = NEAR, far: float = FAR) -> list[float]:
    """Column-major OpenGL projection reproducing the pinhole camK (pixel centres at integers).

    TinyRenderer samples a pixel at integer window coordinates and flips rows (row = H - 1 - y_window), so
    OpenCV pixel (u, v) is sampled at window (u, H - 1 - v): hence cx as is and cy + 1 (checked to
    +-0.05 px by rendering a box edge-on, see tests/data/test_synthetic.py)."""
    fx, fy, cx, cy = camk[0, 0], camk[1, 1], camk[0, 2], camk[1, 2] + 1.0
    proj = np.array([
        [2 * fx / width, 0, 1 - 2 * cx / width, 0],
        [0, 2 * fy / height, 2 * cy / height - 1, 0],
        [0, 0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0, 0, -1, 0],
    ])
    return proj.T.reshape(-1).tolist()


def gl_view(table_from_cam: np.ndarray) -> list[float]:
    """Column-major OpenGL view matrix of an OpenCV-axes camera pose T_table<-cam."""
    gl_from_cv = np.diag([1.0, -1.0, -1.0, 1.0])
    return np.linalg.inv(table_from_cam @ gl_from_cv).T.reshape(-1).tolist()


def zbuffer_to_metres(zbuf: np.ndarray, near: float = NEAR, far: float = FAR) -> np.ndarray:
    return far * near / (far - (far - near) * zbuf)


def kinect_noise(depth_m: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Azure-Kinect-like corruption: depth-dependent Gaussian noise, dropout at depth edges and at random."""
    sigma = 0.0012 + 0.0019 * (depth_m - 0.4) ** 2
    noisy = depth_m + rng.standard_normal(depth_m.shape) * sigma
    edges = np.abs(cv2.Laplacian(depth_m.astype(np.float32), cv2.CV_32F, ksize=3)) > 0.01
    drop = (edges & (rng.random(depth_m.shape) < 0.6)) | (rng.random(depth_m.shape) < 0.002)
    return np.where(drop, 0.0, noisy)



def create_object_body(pb, client: int, poly: antipodal.ConvexPolytope, texture: str, position, orientation,
                       mass_kg: float = 0.1, lateral_friction: float = 0.7) -> int:
    """One textured convex object as a pybullet body (collision = the exact hull, visual = its triangles)."""
    tri = poly.vertices[poly.faces].reshape(-1, 3)
    uvs = face_uvs(poly).reshape(-1, 2)
    normals = np.repeat(poly.normals, 3, axis=0)
    vis = pb.createVisualShape(pb.GEOM_MESH, vertices=tri.tolist(), indices=list(range(len(tri))), normals=normals.tolist(),
                               uvs=uvs.tolist(), rgbaColor=[1, 1, 1, 1], physicsClientId=client)
    col = pb.createCollisionShape(pb.GEOM_MESH, vertices=poly.vertices.tolist(), physicsClientId=client)
    body = pb.createMultiBody(mass_kg, col, vis, basePosition=list(position), baseOrientation=list(orientation),
                              physicsClientId=client)
    pb.changeDynamics(body, -1, lateralFriction=lateral_friction, rollingFriction=0.001, spinningFriction=0.001,
                      physicsClientId=client)
    pb.changeVisualShape(body, -1, textureUniqueId=pb.loadTexture(texture, physicsClientId=client), physicsClientId=client)
    return body


def body_poses(pb, client: int, bodies: list[int]) -> np.ndarray:
    """(K, 4, 4) world poses of pybullet bodies."""
    poses = np.zeros((len(bodies), 4, 4))
    for k, b in enumerate(bodies):
        pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=client)
        poses[k, :3, :3] = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        poses[k, :3, 3] = pos
        poses[k, 3, 3] = 1
    return poses


def settle_objects(pb, client: int, polys: list[antipodal.ConvexPolytope], textures: list[str], rng: np.random.Generator,
                   spread_m: float = 0.08, keep_table: bool = False, mass_kg: float = 0.1,
                   lateral_friction: float = 0.7, table_friction: float = 0.8,
                   solver_iterations: int = 50) -> tuple[np.ndarray, list[int]]:
    """Drop the objects on a table (top face z = 0) and let them come to rest. Returns (K, 4, 4) T_table<-obj
    and the pybullet body ids.

    Objects fall from staggered heights onto a disc of radius `spread_m` around the origin. With
    `keep_table` the table body stays (for later physics, e.g. `fsg_jax.sim`); it is the first body created."""
    pb.resetSimulation(physicsClientId=client)
    pb.setGravity(0, 0, -9.81, physicsClientId=client)
    pb.setPhysicsEngineParameter(fixedTimeStep=1 / 240, numSolverIterations=solver_iterations, deterministicOverlappingPairs=1,
                                 physicsClientId=client)
    half = [1.0, 1.0, 0.025]
    table_col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=client)
    table = pb.createMultiBody(0, table_col, -1, basePosition=[0, 0, -0.025], physicsClientId=client)
    pb.changeDynamics(table, -1, lateralFriction=table_friction, physicsClientId=client)
    bodies = []
    for i, (poly, tex) in enumerate(zip(polys, textures)):
        radius = np.sqrt(rng.random()) * spread_m
        phi = rng.uniform(0, 2 * np.pi)
        quat = rng.standard_normal(4)
        quat /= np.linalg.norm(quat)
        bodies.append(create_object_body(pb, client, poly, tex, [radius * np.cos(phi), radius * np.sin(phi), 0.06 + 0.07 * i],
                                         quat, mass_kg, lateral_friction))
    for step in range(2400):
        pb.stepSimulation(physicsClientId=client)
        if step >= 240 and step % 60 == 0:
            speed = max(np.linalg.norm(pb.getBaseVelocity(b, physicsClientId=client)[0]) for b in bodies)
            if speed < 2e-3:
                break
    if not keep_table:
        # the table leaves once the objects rest (nothing is simulated afterwards): `render` paints it
        # analytically, TinyRenderer would spend ~3/4 of each frame shading this one screen-filling box
        pb.removeBody(table, physicsClientId=client)
    return body_poses(pb, client, bodies), bodies


LIGHT_DIRECTION = np.array([0.4, -0.3, 1.0])
AMBIENT, DIFFUSE = 0.55, 0.45
TABLE_HALF_SIZE_M = 1.0


def table_colour(rng: np.random.Generator) -> np.ndarray:
    """A scene's table colour (RGB in [0, 1]): light wood / grey tones."""
    shade = rng.uniform(0.55, 0.8)
    return np.array([shade, shade * rng.uniform(0.85, 0.95), shade * rng.uniform(0.7, 0.85)])


@functools.lru_cache(maxsize=4)
def _pixel_rays(width: int, height: int, camk_key: tuple) -> np.ndarray:
    """(H, W, 3) float32 camera rays with unit z through every pixel centre."""
    fx, fy, cx, cy = camk_key
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


def paint_table(rgb: np.ndarray, depth: np.ndarray, background: np.ndarray, table_from_cam: np.ndarray,
                camk: np.ndarray, colour: np.ndarray) -> None:
    """Fill `background` pixels with the table top (z = 0 of the table frame, |x|, |y| <= 1 m): exact metric
    depth by ray-plane intersection, flat Lambert shading under the renderer's light. In place; pixels off
    the table stay depth 0 (missing)."""
    h, w = background.shape
    rays = _pixel_rays(w, h, (float(camk[0, 0]), float(camk[1, 1]), float(camk[0, 2]), float(camk[1, 2])))
    rot, origin = table_from_cam[:3, :3].astype(np.float32), table_from_cam[:3, 3].astype(np.float32)
    dirs = rays @ rot.T  # (H, W, 3) in the table frame
    with np.errstate(divide="ignore", invalid="ignore"):
        z = -origin[2] / dirs[..., 2]  # camera z of the hit (the rays have unit camera z)
    hx = origin[0] + z * dirs[..., 0]
    hy = origin[1] + z * dirs[..., 1]
    paint = background & (dirs[..., 2] < 0) & (np.abs(hx) <= TABLE_HALF_SIZE_M) & (np.abs(hy) <= TABLE_HALF_SIZE_M)
    light = LIGHT_DIRECTION / np.linalg.norm(LIGHT_DIRECTION)
    shade = AMBIENT + DIFFUSE * max(float(light[2]), 0.0)  # a flat top under a directional light
    table = np.clip(colour * shade * 255, 0, 255).round().astype(np.uint8)
    rgb[paint] = table
    np.copyto(depth, z.astype(depth.dtype), where=paint)


def render(pb, client: int, table_from_cam: np.ndarray, camk: np.ndarray, size: tuple[int, int],
           table_rgb: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """RGB (H, W, 3) uint8, metric depth (H, W) float64 (0 where nothing), segmentation body ids (-1 = none)
    of a pinhole camera `camk` with image size `size` = (W, H) at pose T_table<-cam.

    With `table_rgb` the table top is painted where no object is (see `paint_table`)."""
    width, height = size
    _, _, rgba, zbuf, seg = pb.getCameraImage(
        width, height, gl_view(table_from_cam), gl_projection(camk, width, height),
        renderer=pb.ER_TINY_RENDERER, lightDirection=LIGHT_DIRECTION.tolist(), lightColor=[1, 1, 1], lightDistance=2.0,
        shadow=0, lightAmbientCoeff=AMBIENT, lightDiffuseCoeff=DIFFUSE, lightSpecularCoeff=0.05, physicsClientId=client,
    )
    rgb = np.array(np.asarray(rgba, np.uint8).reshape(height, width, 4)[..., :3])
    seg = np.asarray(seg).reshape(height, width)
    depth = zbuffer_to_metres(np.asarray(zbuf, np.float64).reshape(height, width))
    background = seg < 0
    depth[background] = 0.0
    if table_rgb is not None:
        paint_table(rgb, depth, background, table_from_cam, camk, table_rgb)
    return rgb, depth, seg

