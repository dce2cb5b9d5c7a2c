"""Mesh export: the analytic scene's level sets against its exact geometry, the PLY file,
and `make mesh` on a trained run."""

import os
import subprocess
import sys

import numpy as np
import pytest
from plyfile import PlyData

from cheaper_nerf_tf.data.procedural import AABB, DEFAULT_PRIMITIVES, AnalyticScene
from cheaper_nerf_tf.errors import UserError
from cheaper_nerf_tf.export import mesh as mesh_lib
from cheaper_nerf_tf.fields.base import PooledField
from conftest import ROOT

SPHERE = DEFAULT_PRIMITIVES[0]  # dense: sigma 300, radius 0.55
SLAB = DEFAULT_PRIMITIVES[1]  # the table top: sigma 6, 0.08 thick


def test_the_dense_spheres_mesh_lies_on_the_analytic_sphere():
    scene = AnalyticScene()
    res = 64
    cell = float((AABB[1] - AABB[0])[0]) / (res - 1)
    # between the sphere's density (300) and every other primitive's (at most 40)
    m = mesh_lib.extract_mesh(PooledField(scene.field), AABB, resolution=res, threshold=150.0)
    assert len(m.vertices) > 1000 and len(m.faces) > 1000
    dist = np.abs(np.linalg.norm(m.vertices - np.array(SPHERE.center), axis=-1)
                  - SPHERE.size[0])
    assert dist.max() <= cell, dist.max() / cell
    assert dist.mean() < 0.25 * cell, dist.mean() / cell
    # outward normals, and the sphere's colour seen from outside
    radial = (m.vertices - np.array(SPHERE.center)) / np.linalg.norm(
        m.vertices - np.array(SPHERE.center), axis=-1, keepdims=True)
    cos = np.sum(radial * m.normals, -1)  # a step density gives a terraced surface
    assert cos.min() > 0.5 and cos.mean() > 0.95
    red = m.colors.astype(float)
    assert np.mean(red[:, 0] > red[:, 2]) > 0.99  # albedo (0.85, 0.25, 0.2), shaded


def test_the_slabs_mesh_spans_its_analytic_thickness():
    scene = AnalyticScene()
    # a box that holds a piece of the table top and nothing else
    box = np.array([[-0.9, -0.9, -0.7], [-0.3, 0.2, -0.4]], np.float32)
    res = 64
    cell_z = float(box[1, 2] - box[0, 2]) / (res - 1)
    m = mesh_lib.extract_mesh(PooledField(scene.field), box, resolution=res, threshold=3.0)
    z = m.vertices[:, 2]
    top = SLAB.center[2] + SLAB.size[2]
    bottom = SLAB.center[2] - SLAB.size[2]
    upper, lower = z[z > SLAB.center[2]], z[z < SLAB.center[2]]
    assert len(upper) > 100 and len(lower) > 100
    assert np.abs(upper - top).max() <= cell_z and np.abs(lower - bottom).max() <= cell_z
    assert abs((z.max() - z.min()) - 2 * SLAB.size[2]) <= cell_z


def test_the_ply_file_holds_vertices_normals_colours_and_faces(tmp_path):
    m = mesh_lib.extract_mesh(PooledField(AnalyticScene().field), AABB, resolution=24,
                              threshold=150.0)
    path = tmp_path / "mesh.ply"
    mesh_lib.write_ply(m, str(path), comment="test")
    ply = PlyData.read(str(path))
    v, f = ply["vertex"], ply["face"]
    assert len(v) == len(m.vertices) and len(f) == len(m.faces)
    np.testing.assert_allclose(np.stack([v["x"], v["y"], v["z"]], -1), m.vertices)
    np.testing.assert_array_equal(np.stack([v["red"], v["green"], v["blue"]], -1), m.colors)
    np.testing.assert_array_equal(np.stack(f["vertex_indices"]), m.faces)


def test_a_threshold_the_density_never_crosses_is_one_line():
    with pytest.raises(UserError, match=r"never crosses --mesh_threshold=1000"):
        mesh_lib.extract_mesh(PooledField(AnalyticScene().field), AABB, resolution=8,
                              threshold=1000.0)


def test_chunked_density_equals_one_pass():
    scene = AnalyticScene()
    density = mesh_lib.field_density(PooledField(scene.field))
    a = mesh_lib.density_volume(density, AABB, 20, chunk=7)
    b = mesh_lib.density_volume(density, AABB, 20, chunk=20 ** 3)
    np.testing.assert_array_equal(a, b)
    lin = np.linspace(-1.5, 1.5, 20, dtype=np.float32)
    pts = np.stack(np.meshgrid(lin, lin, lin, indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(a.reshape(-1), scene.density(pts).numpy(), rtol=1e-6)


@pytest.mark.slow
def test_make_mesh_entry_point_writes_the_runs_mesh(tiny_embedded, tmp_path):
    from cheaper_nerf_tf.training.trainer import Trainer
    from conftest import tiny_config

    run = tmp_path / "run"
    Trainer(tiny_config(tiny_embedded, run, max_steps=2, image_every=0),
            log=lambda s: None).train()
    cmd = [sys.executable, "-m", "cheaper_nerf_tf.cli.mesh",
           "--flagfile=experiments/configs/embedded.flags", f"--data_dir={tiny_embedded}",
           "--procedural_size=16", "--netwidth=16", "--netdepth=2", "--skips=",
           "--multires=4", "--multires_views=2", "--n_samples=16", "--n_importance=8",
           f"--run_dir={run}", "--mesh_resolution=24", "--mesh_threshold=auto"]
    out = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "mesh.ply" in out.stdout
    ply = PlyData.read(str(run / "mesh.ply"))
    assert len(ply["vertex"]) > 0 and len(ply["face"]) > 0
    assert os.path.getsize(run / "mesh.ply") > 100
