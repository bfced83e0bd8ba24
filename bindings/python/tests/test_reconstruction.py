"""Fusion accuracy, mesh output, events, memory and timings through the Python API."""

import numpy as np
import pytest

import occlude
from conftest import K, look_at, plane_depth, sphere_depth

VOXEL = 0.02
TOL = 0.1 * VOXEL  # vertices within 0.1 voxel of the analytic surface
# Projective TSDF measures distance along the view ray, which overestimates it at oblique
# incidence; the error is largest near silhouettes and image borders. Seen head-on every
# vertex is within TOL; oblique and curved surfaces are held to TOL on average and to
# looser bounds at the tail (measured: tilted plane p90 0.08, max 0.2 voxel; sphere mean
# 0.09, p99 0.37, max 0.56 voxel).
OBLIQUE_MAX = 0.3 * VOXEL
SPHERE_P99 = 0.5 * VOXEL


def test_frontal_plane_every_vertex_within_tolerance():
    r = occlude.Reconstruction(voxel_size=VOXEL)
    pose = look_at((0.05, 0.02, -1.0), (0.05, 0.02, 0.3))
    r.integrate_depth(plane_depth(pose, np.array([0.0, 0.0, 1.0]), 0.3), intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    v, f, _ = r.mesh()
    assert len(f) > 1000
    assert np.abs(v[:, 2] - 0.3).max() < TOL


def test_defaults_mirror_rust():
    cfg = occlude.Reconstruction().config()
    expected = dict(
        voxel_size=0.02, sector_bricks=8, truncation_voxels=4.0, max_weight=64.0, min_weight_for_mesh=1.0,
        max_depth=5.0, min_depth=0.1, depth_weighting=False, allocation_stride=4, carve_weight=0.0,
    )
    assert cfg.pop("pose_check") == "warn"  # Python-only: no Rust counterpart
    assert cfg.pop("backend") == "cpu"
    assert cfg.pop("adapter") is None
    assert cfg.keys() == expected.keys()
    for k, v in expected.items():
        assert cfg[k] == pytest.approx(v), k


def test_config_is_keyword_only():
    with pytest.raises(TypeError):
        occlude.Reconstruction(0.02)  # type: ignore[misc]
    r = occlude.Reconstruction(voxel_size=0.01, carve_weight=0.5, depth_weighting=True)
    assert r.config()["voxel_size"] == pytest.approx(0.01)
    assert r.config()["depth_weighting"] is True


def test_tilted_plane_vertices_on_surface():
    r = occlude.Reconstruction(voxel_size=VOXEL)
    n = np.array([0.3, -0.2, 1.0])
    n /= np.linalg.norm(n)
    for eye in [(0.0, 0.0, -1.0), (0.15, 0.05, -1.1), (-0.1, -0.1, -0.9)]:
        pose = look_at(eye, (0.0, 0.0, 0.2))
        stats = r.integrate_depth(plane_depth(pose, n, 0.2), intrinsics=K, world_from_camera=pose)
        assert stats["valid"] > 0 and stats["bricks_changed"] > 0
    ev = r.update_mesh()
    assert ev["updated"] and not ev["removed"]
    v, f, normals = r.mesh()
    assert v.dtype == np.float32 and v.shape[1] == 3 and f.dtype == np.uint32 and f.shape[1] == 3
    assert normals.shape == v.shape and len(f) > 1000
    dist = np.abs(v.astype(np.float64) @ n - 0.2)
    assert dist.mean() < TOL and np.percentile(dist, 90) < TOL, f"mean {dist.mean() / VOXEL:.3f} voxel"
    assert dist.max() < OBLIQUE_MAX, f"max distance {dist.max() / VOXEL:.3f} voxel"
    assert f.max() < len(v)
    # Normals point to free space (towards the cameras, i.e. against n here).
    assert np.mean(normals @ n) < -0.9


def test_sphere_vertices_on_surface():
    r = occlude.Reconstruction(voxel_size=VOXEL)
    centre, radius = np.array([0.0, 0.0, 0.0]), 0.4
    for a in np.linspace(0.0, 2 * np.pi, 6, endpoint=False):
        pose = look_at((1.3 * np.sin(a), 0.3, -1.3 * np.cos(a)), centre)
        r.integrate_depth(sphere_depth(pose, centre, radius), intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    v, f, _ = r.mesh()
    err = np.abs(np.linalg.norm(v - centre, axis=1) - radius)
    assert len(f) > 1000
    assert err.mean() < TOL, f"mean radial error {err.mean() / VOXEL:.3f} voxel"
    assert np.median(err) < TOL and np.percentile(err, 99) < SPHERE_P99


def test_uint16_depth_with_scale_and_3x3_k(wall):
    depth, pose = wall
    mm = np.round(depth * 1000.0).astype(np.uint16)
    r = occlude.Reconstruction()
    kmat = np.array([[K[0], 0, K[2]], [0, K[1], K[3]], [0, 0, 1]])
    r.integrate_depth(mm, intrinsics=kmat, world_from_camera=pose, depth_scale=0.001, timestamp=1.5, camera_id=1)
    r.update_mesh()
    v, _, _ = r.mesh()
    # Millimetre quantisation: allow 0.5 mm on top of the tolerance.
    assert np.abs(v[:, 2] - 0.3).max() < TOL + 5e-4


def test_points_on_sphere():
    r = occlude.Reconstruction(voxel_size=VOXEL)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(40000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    origin = np.array([0.0, 0.0, -1.2])
    pts = 0.4 * d
    seen = (pts - origin) @ (-origin) < 1.2 * 1.2 - 0.16  # the cap visible from the origin
    stats = r.integrate_points(pts[seen].astype(np.float32), origin=origin)
    assert stats["valid"] == seen.sum()
    r.integrate_points(pts[seen], origin=origin)  # float64 works too
    r.update_mesh()
    v, _, _ = r.mesh()
    err = np.abs(np.linalg.norm(v, axis=1) - 0.4)
    assert len(v) > 100 and err.mean() < 0.2 * VOXEL


def test_sector_meshes_and_events(wall):
    depth, pose = wall
    r = occlude.Reconstruction(sector_bricks=2)
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    ev = r.update_mesh()
    keys = r.sector_keys()
    assert ev["updated"] == keys and len(keys) > 1
    assert all(isinstance(k, tuple) and len(k) == 3 for k in keys)
    total = 0
    for k in keys:
        sv, sf, sn = r.sector_mesh(k)
        assert sv.shape == sn.shape and sf.max() < len(sv)
        total += len(sf)
    assert total == r.triangle_count == len(r.mesh()[1])
    assert r.sector_mesh((999, 999, 999)) is None
    assert r.update_mesh()["updated"] == []  # nothing dirty any more


def test_mesh_with_level_of_detail(wall):
    depth, pose = wall
    r = occlude.Reconstruction(sector_bricks=2)
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    v, f, n = r.mesh()
    # Every sector within the first distance: exactly the full-resolution mesh.
    lv, lf, ln = r.mesh(lod_viewpoint=pose[:3, 3], lod_distances=(100.0, 200.0))
    assert np.array_equal(lv, v) and np.array_equal(lf, f) and np.array_equal(ln, n)
    # Coarser away from the viewpoint (the wall is about 1.2 m away): a mix of levels has
    # fewer triangles, every sector at the coarsest level far fewer; all on the wall.
    eye = pose[:3, 3]
    mv, mf, mn = r.mesh(lod_viewpoint=eye, lod_distances=(1.1, 1.3))
    cv, cf, cn = r.mesh(lod_viewpoint=eye, lod_distances=(0.2, 0.4))
    assert 0 < len(cf) < len(f) / 4 and 0 < len(mf) < len(f) and len(cf) < len(mf)
    for lv, lf, ln in ((mv, mf, mn), (cv, cf, cn)):
        assert lf.max() < len(lv) and ln.shape == lv.shape
        assert np.abs(lv[:, 2] - 0.3).max() < VOXEL
    with pytest.raises(occlude.InvalidConfig):
        r.mesh(lod_viewpoint=(0.0, 0.0, 0.0), lod_distances=(2.0, 1.0))
    with pytest.raises(occlude.InvalidConfig):
        r.mesh(lod_viewpoint=(float("nan"), 0.0, 0.0))
    with pytest.raises(occlude.BufferSizeError):
        r.mesh(lod_viewpoint=(0.0, 0.0))


def test_memory_and_timings(wall):
    depth, pose = wall
    r = occlude.Reconstruction()
    m0 = r.memory()
    assert m0["bricks"] == 0
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    m = r.memory()
    assert m["bricks"] == r.brick_count > 0 and m["live_voxels_bytes"] == m["bricks"] * 8**3 * 4
    assert m["total_bytes"] == m["voxels_bytes"] + m["mesh_bytes"] + m["overhead_bytes"]
    t = r.timings()
    assert {"fusion", "fusion.allocate", "fusion.integrate", "meshing"} <= t.keys()
    assert t["fusion"]["count"] == 2 and t["meshing"]["count"] == 1
    for s in t.values():
        assert 0.0 <= s["p50"] <= s["p95"] <= s["p99"] <= s["max"]
    assert r.frames == 2


def test_backend_choice_goes_through_the_one_rule(tmp_path, monkeypatch):
    monkeypatch.delenv("OCCLUDE_ADAPTER", raising=False)
    pose = look_at((0.05, 0.02, -1.0), (0.05, 0.02, 0.3))
    depth = plane_depth(pose, np.array([0.0, 0.0, 1.0]), 0.3)
    cpu = occlude.Reconstruction(voxel_size=VOXEL)
    assert (cpu.backend, cpu.fallback_reason) == ("cpu", None)
    with pytest.raises(occlude.InvalidConfig):
        occlude.Reconstruction(backend="tpu")
    # No such adapter: "auto" runs on the CPU and says why, "gpu" raises the reason.
    auto = occlude.Reconstruction(voxel_size=VOXEL, backend="auto", adapter="no-such-adapter-4711")
    assert auto.backend == "cpu" and "no-such-adapter-4711" in auto.fallback_reason
    assert auto.config()["backend"] == "auto"
    with pytest.raises(occlude.BackendError, match="no-such-adapter-4711"):
        occlude.Reconstruction(backend="gpu", adapter="no-such-adapter-4711")
    # Wherever it runs, "auto" fuses what the CPU fuses (bit for bit on the CPU).
    auto = occlude.Reconstruction(voxel_size=VOXEL, backend="auto")
    for r in (cpu, auto):
        r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
        r.update_mesh()
    if auto.backend == "cpu":
        assert auto.content_digest() == cpu.content_digest()
    hits = auto.raycast((0.05, 0.02, -1.0), [(0.0, 0.0, 1.0)])
    assert hits["hit"][0] and abs(hits["positions"][0][2] - 0.3) < TOL
    auto.save(tmp_path / "m.occl")
    back = occlude.Reconstruction.load(tmp_path / "m.occl", backend="cpu")
    assert back.content_digest() == auto.content_digest()


def test_colour_frames_give_vertex_colours_in_rgb_order():
    r = occlude.Reconstruction(voxel_size=VOXEL)
    pose = look_at((0.05, 0.02, -1.0), (0.05, 0.02, 0.3))
    depth = plane_depth(pose, np.array([0.0, 0.0, 1.0]), 0.3)
    h, w = depth.shape
    colour = np.zeros((h, w, 3), np.uint8)
    colour[..., 0], colour[..., 1], colour[..., 2] = 200, 40, 10
    with pytest.raises(occlude.InvalidConfig):
        r.mesh(colours=True)  # nothing fused in colour yet
    with pytest.raises(occlude.BufferSizeError):
        r.integrate_depth(depth, intrinsics=K, world_from_camera=pose, colour=colour[:, :, :2])
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose, colour=colour)
    # A strided (non-contiguous) view of the same colour is read through its strides.
    wide = np.zeros((h, w, 6), np.uint8)
    wide[..., ::2] = colour
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose, colour=wide[..., ::2])
    r.update_mesh()
    v, f, n, c = r.mesh(colours=True)
    assert c.dtype == np.uint8 and c.shape == v.shape and len(f) > 1000
    # Every vertex with an observed colour has exactly it (a few at the image border may
    # have none and get the unseen grey).
    exact = (c == [200, 40, 10]).all(axis=1)
    assert exact.mean() > 0.99 and ((c[~exact] == 128).all())
    v2, f2, _ = r.mesh()
    assert np.array_equal(v, v2) and np.array_equal(f, f2)
    # The colour layer is keyed by host brick slots: a GPU backend refuses colour, typed.
    g = occlude.Reconstruction(voxel_size=VOXEL, backend="auto")
    if g.backend == "gpu":
        with pytest.raises(occlude.BackendError, match="colour"):
            g.integrate_depth(depth, intrinsics=K, world_from_camera=pose, colour=colour)
        assert g.frames == 0
