"""Geometry export: a field's density level set as a coloured triangle mesh (PLY).

The density is evaluated on a grid of res^3 vertices spanning the box (in chunks, so
memory stays at one [res, res, res] float32 volume plus one chunk), scikit-image's
marching cubes extracts the iso-surface sigma = threshold, and every vertex is coloured
by the field's rgb there, seen along its normal: the view direction is the inward normal,
as a camera outside the surface looking straight at it would see it. The mesh is written
with plyfile (binary little-endian: x, y, z, nx, ny, nz, red, green, blue; faces as
vertex_indices).

Works through the field contract, so a trained NeRFField and the analytic scene's field
give meshes the same way.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Optional

import numpy as np
import tensorflow as tf

from cheaper_nerf_tf.errors import ConfigError, UserError
from cheaper_nerf_tf.fields.base import Field
from cheaper_nerf_tf.progress import Eta
from cheaper_nerf_tf.rendering import pipeline


@dataclasses.dataclass
class Mesh:
    """vertices [V, 3] (world units), faces [F, 3] int, normals [V, 3] (outward, unit),
    colors [V, 3] uint8."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colors: np.ndarray


def field_density(field: Field) -> Callable[[tf.Tensor], tf.Tensor]:
    """sigma [N] at points [N, 3] (a Field's density; fields/base.py)."""
    return field.density


def density_volume(density_fn: Callable, aabb: np.ndarray, resolution: int,
                   chunk: int = 65536, log: Optional[Callable[[str], None]] = None
                   ) -> np.ndarray:
    """sigma on a [res, res, res] grid of vertices spanning aabb [2, 3] (ends included),
    indexed [ix, iy, iz], evaluated chunk points at a time (log: a line per tenth, with
    an ETA)."""
    lo, hi = np.asarray(aabb, np.float64)
    axes = [np.linspace(lo[i], hi[i], resolution, dtype=np.float32) for i in range(3)]
    volume = np.empty((resolution,) * 3, np.float32)
    fn = tf.function(lambda p: tf.cast(density_fn(p), tf.float32),
                     input_signature=[tf.TensorSpec([None, 3], tf.float32)])
    rows = max(1, chunk // resolution)  # (ix, iy) rows of resolution points per call
    starts = range(0, resolution * resolution, rows)
    eta = Eta(len(starts), f"density at {resolution}^3 vertices, chunk",
              log or (lambda line: None), every=max(len(starts) // 10, 1))
    for start in starts:
        ixy = np.arange(start, min(start + rows, resolution * resolution))
        ix, iy = np.divmod(ixy, resolution)
        pts = np.empty((len(ixy), resolution, 3), np.float32)
        pts[..., 0] = axes[0][ix][:, None]
        pts[..., 1] = axes[1][iy][:, None]
        pts[..., 2] = axes[2][None, :]
        sigma = fn(tf.constant(pts.reshape(-1, 3))).numpy().reshape(len(ixy), resolution)
        volume[ix, iy] = sigma
        eta.advance()
    return volume


def parse_threshold(text: str) -> Optional[float]:
    """--mesh_threshold: a positive number, or None for 'auto'."""
    if text.strip().lower() == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 0 < value < float("inf"):
        raise ConfigError(f"--mesh_threshold={text} must be a positive number or 'auto'")
    return value


def auto_threshold(field, aabb: np.ndarray) -> float:
    """Half the 99th percentile of the density on a 64^3 grid over the box."""
    return 0.5 * float(np.percentile(density_volume(field_density(field), aabb, 64), 99))


def extract_mesh(field, aabb: np.ndarray, resolution: int = 256, threshold: float = 25.0,
                 chunk: int = 65536, with_colors: bool = True,
                 log: Optional[Callable[[str], None]] = None) -> Mesh:
    """The level set sigma = threshold of field over the box aabb [2, 3].

    Raises UserError when the density never crosses the threshold in the box (an
    untrained run, or a threshold above every density).
    """
    from skimage import measure

    aabb = np.asarray(aabb, np.float64).reshape(2, 3)
    volume = density_volume(field_density(field), aabb, resolution, chunk, log)
    lo_v, hi_v = float(volume.min()), float(volume.max())
    if not lo_v < threshold < hi_v:
        raise UserError(f"the density in the box lies in [{lo_v:.3g}, {hi_v:.3g}] and never "
                        f"crosses --mesh_threshold={threshold:g}: choose a threshold inside "
                        "that range (or train longer)")
    spacing = (aabb[1] - aabb[0]) / (resolution - 1)
    verts, faces, normals, _ = measure.marching_cubes(volume, level=threshold,
                                                      spacing=tuple(spacing))
    verts = (verts + aabb[0]).astype(np.float32)
    normals = face_normals(verts, faces, normals)
    # colour one cell inside the surface: a vertex may lie up to a cell off a sharp
    # density edge, and outside it a field's colour is the colour of nothing
    inside = verts - float(spacing.max()) * normals
    colors = (vertex_colors(field, inside, normals, chunk) if with_colors
              else np.full_like(verts, 0.5))
    return Mesh(vertices=verts, faces=faces.astype(np.int32), normals=normals.astype(np.float32),
                colors=(np.clip(colors, 0, 1) * 255 + 0.5).astype(np.uint8))


def face_normals(verts: np.ndarray, faces: np.ndarray, grad_normals: np.ndarray) -> np.ndarray:
    """Unit vertex normals [V, 3]: area-weighted means of the adjacent faces' normals,
    oriented like marching cubes' gradient normals (towards lower density: outward).

    The gradient normals alone are coarse where the density jumps (a step function's
    finite differences); the faces follow the interpolated surface.
    """
    tri = verts[faces].astype(np.float64)
    n_face = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # |n| = 2 area
    acc = np.zeros_like(verts, np.float64)
    for i in range(3):
        np.add.at(acc, faces[:, i], n_face)
    flip = np.sum(acc * grad_normals, -1) < 0
    acc[flip] *= -1
    norm = np.linalg.norm(acc, axis=-1, keepdims=True)
    fallback = grad_normals / np.maximum(np.linalg.norm(grad_normals, axis=-1, keepdims=True),
                                         1e-12)
    return np.where(norm > 1e-12, acc / np.maximum(norm, 1e-12), fallback).astype(np.float32)


def vertex_colors(field, verts: np.ndarray, normals: np.ndarray, chunk: int) -> np.ndarray:
    """rgb [V, 3] in [0, 1] of the field at each vertex, viewed along -normal."""
    out = []
    for i in range(0, len(verts), chunk):
        rgb, _ = pipeline.query_points(field, tf.constant(verts[i:i + chunk]),
                                       tf.constant(-normals[i:i + chunk]))
        out.append(tf.cast(rgb, tf.float32).numpy())
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def write_ply(mesh: Mesh, path: str, comment: Optional[str] = None) -> None:
    """Binary PLY with per-vertex normals and colours (plyfile)."""
    from plyfile import PlyData, PlyElement

    vertex = np.empty(len(mesh.vertices), dtype=[
        ("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"), ("nz", "f4"),
        ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for i, k in enumerate("xyz"):
        vertex[k] = mesh.vertices[:, i]
        vertex["n" + k] = mesh.normals[:, i]
    for i, k in enumerate(("red", "green", "blue")):
        vertex[k] = mesh.colors[:, i]
    face = np.empty(len(mesh.faces), dtype=[("vertex_indices", "i4", (3,))])
    face["vertex_indices"] = mesh.faces
    data = PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")],
                   comments=[comment] if comment else [])
    data.write(path)
