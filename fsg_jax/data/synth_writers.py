"""Writers of the synthetic dataset's GraspNet-format files, each giving the same bytes for the same input:
meta .mat files with a constant header, PNGs, object models (.ply / .obj + .mtl + texture / .sdf)."""

from __future__ import annotations

import io
import os

import cv2
import numpy as np
import scipy.io

from fsg_jax.data import antipodal
from fsg_jax.data.synth_library import ClassSpec, face_uvs, texture_image


def write_meta_mat(path: str, objects: list[tuple[int, np.ndarray]], camk: np.ndarray) -> None:
    """meta/%04d.mat as graspnet-baseline reads it, with scipy's creation-time header text made constant."""
    buf = io.BytesIO()
    scipy.io.savemat(buf, {
        "poses": np.stack([pose[:3, :] for _, pose in objects], axis=2).astype(np.float32),
        "cls_indexes": np.array([[oid + 1 for oid, _ in objects]], np.int64),
        "intrinsic_matrix": camk.astype(np.float64),
        "factor_depth": np.array([[1000.0]]),
    })
    data = bytearray(buf.getvalue())
    header = b"MATLAB 5.0 MAT-file, written by fsg_jax.data.synthetic"
    data[:116] = header.ljust(116, b" ")
    with open(path, "wb") as f:
        f.write(bytes(data))


def write_png(path: str, img: np.ndarray) -> None:
    if not cv2.imwrite(path, img, [cv2.IMWRITE_PNG_COMPRESSION, 3]):
        raise OSError(f"could not write {path}")


def write_model(model_dir: str, spec: ClassSpec, poly: antipodal.ConvexPolytope, surface: np.ndarray) -> None:
    """models/%03d: nontextured.ply, textured.obj/.mtl + texture_map.png, textured.sdf."""
    os.makedirs(model_dir, exist_ok=True)
    verts = np.concatenate([poly.vertices, surface]).astype(np.float32)
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment fsg_jax synthetic model %03d (metres, object frame)\n"
        f"element vertex {len(verts)}\nproperty float x\nproperty float y\nproperty float z\n"
        f"element face {len(poly.faces)}\nproperty list uchar int vertex_indices\nend_header\n"
    ) % spec.obj_id
    faces = np.zeros(len(poly.faces), dtype=[("n", "u1"), ("idx", "<i4", (3,))])
    faces["n"], faces["idx"] = 3, poly.faces
    with open(os.path.join(model_dir, "nontextured.ply"), "wb") as f:
        f.write(header.encode("ascii"))
        f.write(verts.astype("<f4").tobytes())
        f.write(faces.tobytes())
    write_png(os.path.join(model_dir, "texture_map.png"), cv2.cvtColor(texture_image(spec), cv2.COLOR_RGB2BGR))
    with open(os.path.join(model_dir, "textured.mtl"), "w") as f:
        f.write("newmtl material_0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nmap_Kd texture_map.png\n")
    uvs = face_uvs(poly).reshape(-1, 2)
    lines = ["mtllib textured.mtl"]
    lines += ["v %.6f %.6f %.6f" % tuple(v) for v in poly.vertices]
    lines += ["vt %.6f %.6f" % tuple(t) for t in uvs]
    lines += ["vn %.6f %.6f %.6f" % tuple(n) for n in poly.normals]
    lines.append("usemtl material_0")
    for t, face in enumerate(poly.faces):
        lines.append("f " + " ".join(f"{face[j] + 1}/{3 * t + j + 1}/{t + 1}" for j in range(3)))
    with open(os.path.join(model_dir, "textured.obj"), "w") as f:
        f.write("\n".join(lines) + "\n")
    write_sdf(os.path.join(model_dir, "textured.sdf"), poly)


def write_sdf(path: str, poly: antipodal.ConvexPolytope, dims: int = 20) -> None:
    """A dex-net-style .sdf text grid: 'nx ny nz', 'ox oy oz', spacing, then values, x fastest."""
    lo = poly.vertices.min(0) - 0.01
    spacing = float(np.ptp(poly.vertices, axis=0).max() + 0.02) / (dims - 1)
    idx = np.arange(dims)
    zz, yy, xx = np.meshgrid(idx, idx, idx, indexing="ij")
    pts = lo + spacing * np.stack([xx, yy, zz], -1).reshape(-1, 3)
    sdf = poly.signed_distance_bound(pts)
    with open(path, "w") as f:
        f.write(f"{dims} {dims} {dims}\n{lo[0]:.6f} {lo[1]:.6f} {lo[2]:.6f}\n{spacing:.6f}\n")
        f.write("\n".join(["%.6f"] * len(sdf)) % tuple(sdf.tolist()) + "\n")  # one format call, not one per value

