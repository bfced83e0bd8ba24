"""Saved meshes open in trimesh and Open3D (each skipped when not installed), and the
7-Scenes example runs (skipped without the data or Pillow)."""

import pathlib
import subprocess
import sys

import numpy as np
import pytest

import occlude
from conftest import K

ROOT = pathlib.Path(__file__).resolve().parents[3]
DATA = ROOT.parent / "shared" / "data" / "7scenes-redkitchen"
EXAMPLE = ROOT / "bindings" / "python" / "examples" / "fuse_7scenes.py"


@pytest.fixture
def saved(wall, tmp_path):
    depth, pose = wall
    r = occlude.Reconstruction()
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    path = tmp_path / "wall.ply"
    r.save_mesh(path)
    return r.mesh(), path


def test_ply_opens_in_trimesh(saved):
    trimesh = pytest.importorskip("trimesh")
    (v, f, _), path = saved
    m = trimesh.load(path, process=False)
    assert m.vertices.shape == v.shape and m.faces.shape == f.shape
    assert np.allclose(m.vertices, v) and np.array_equal(m.faces, f)


def test_ply_opens_in_open3d(saved):
    o3d = pytest.importorskip("open3d")
    (v, f, n), path = saved
    m = o3d.io.read_triangle_mesh(str(path))
    assert np.allclose(np.asarray(m.vertices), v) and np.array_equal(np.asarray(m.triangles), f)
    assert np.allclose(np.asarray(m.vertex_normals), n, atol=1e-6)


def test_obj_and_glb_open_in_trimesh(wall, tmp_path):
    trimesh = pytest.importorskip("trimesh")
    depth, pose = wall
    r = occlude.Reconstruction()
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    v, f, _ = r.mesh()
    for ext in ("obj", "glb"):
        path = tmp_path / f"wall.{ext}"
        r.save_mesh(str(path))  # str and os.PathLike both work
        m = trimesh.load(path, force="mesh", process=False)
        assert len(m.faces) == len(f), ext
        assert np.allclose(np.sort(m.vertices, axis=0), np.sort(v, axis=0), atol=1e-6), ext


def test_example_fuses_7scenes(tmp_path):
    if not DATA.is_dir():
        pytest.skip(f"skipping: {DATA} missing")
    pytest.importorskip("PIL")
    out = tmp_path / "kitchen.ply"
    subprocess.run([sys.executable, str(EXAMPLE), str(DATA), "5", str(out)], check=True, timeout=120)
    data = out.read_bytes()
    assert data.startswith(b"ply\nformat binary_little_endian 1.0")
    trimesh = pytest.importorskip("trimesh")
    m = trimesh.load(out, process=False)
    assert len(m.faces) > 10000
    lo, hi = m.bounds
    assert np.all(hi - lo < 10.0)  # a kitchen, not a blow-up
