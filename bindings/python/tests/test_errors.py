"""Bad input raises the matching exception with the Rust message and leaves the map unchanged."""

import numpy as np
import pytest

import occlude
from conftest import K


def snapshot(r):
    return r.memory(), r.brick_count, r.content_digest(), r.frames


@pytest.fixture
def recon(wall):
    depth, pose = wall
    r = occlude.Reconstruction()
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    return r


def test_hierarchy():
    for cls in (occlude.InvalidPose, occlude.InvalidIntrinsics, occlude.BufferSizeError, occlude.NoValidDepth,
                occlude.InvalidConfig, occlude.InvalidPointCloud, occlude.IoError):
        assert issubclass(cls, occlude.OccludeError) and cls.__module__ == "occlude"
    assert issubclass(occlude.OccludeError, Exception)


def bad_pose(kind):
    m = np.eye(4)
    if kind == "nan":
        m[0, 3] = np.nan
    elif kind == "scaled":
        m[0, 0] = 1.5
    elif kind == "reflection":
        m[0, 0] = -1.0
    elif kind == "bottom":
        m[3, 0] = 0.5
    elif kind == "shape":
        m = np.eye(3)
    return m


@pytest.mark.parametrize(
    "kind,message",
    [("nan", "NaN"), ("scaled", "orthonormal"), ("reflection", "reflection"), ("bottom", "bottom row"),
     ("shape", "4x4")],
)
def test_bad_pose(recon, wall, kind, message):
    depth, _ = wall
    before = snapshot(recon)
    with pytest.raises(occlude.InvalidPose, match=message) as e:
        recon.integrate_depth(depth, intrinsics=K, world_from_camera=bad_pose(kind))
    assert str(e.value).startswith("invalid pose") or kind == "shape"
    assert snapshot(recon) == before


@pytest.mark.parametrize(
    "k", [(0.0, 120.0, 80.0, 60.0), (120.0, -1.0, 80.0, 60.0), (np.nan, 1, 1, 1), (1.0, 2.0, 3.0),
          [[120, 0.5, 80], [0, 120, 60], [0, 0, 1]], [[120, 0, 80], [0, 120, 60], [0, 0, 2]]],
)
def test_bad_intrinsics(recon, wall, k):
    depth, pose = wall
    before = snapshot(recon)
    with pytest.raises(occlude.InvalidIntrinsics):
        recon.integrate_depth(depth, intrinsics=k, world_from_camera=pose)
    assert snapshot(recon) == before


def test_rust_message_is_carried(recon, wall):
    depth, pose = wall
    with pytest.raises(occlude.InvalidIntrinsics) as e:
        recon.integrate_depth(depth, intrinsics=(0.0, 120.0, 80.0, 60.0), world_from_camera=pose)
    assert str(e.value) == "invalid intrinsics: focal lengths must be finite and > 0 (fx=0, fy=120, cx=80, cy=60)"


def test_no_valid_depth(recon, wall):
    depth, pose = wall
    before = snapshot(recon)
    for bad in (np.zeros_like(depth), np.full_like(depth, np.nan), np.full_like(depth, 50.0)):
        with pytest.raises(occlude.NoValidDepth, match="no valid depth") as e:
            recon.integrate_depth(bad, intrinsics=K, world_from_camera=pose)
        assert e.value.pixels == depth.size
    assert snapshot(recon) == before


def test_bad_shapes_and_dtypes(recon, wall):
    depth, pose = wall
    before = snapshot(recon)
    with pytest.raises(occlude.BufferSizeError, match="2-D"):
        recon.integrate_depth(depth[None], intrinsics=K, world_from_camera=pose)
    with pytest.raises(occlude.BufferSizeError, match=r"\[0, 65535\]"):
        recon.integrate_depth((depth * 1e5).astype(np.int64), intrinsics=K, world_from_camera=pose)
    with pytest.raises(TypeError):
        recon.integrate_depth(depth.astype(np.complex64), intrinsics=K, world_from_camera=pose)
    with pytest.raises(occlude.InvalidConfig, match="scale"):
        recon.integrate_depth((depth * 1000).astype(np.uint16), intrinsics=K, world_from_camera=pose, depth_scale=0.0)
    with pytest.raises(occlude.BufferSizeError, match="Nx3"):
        recon.integrate_points(np.zeros((10, 2)), origin=(0, 0, 0))
    with pytest.raises(occlude.BufferSizeError, match="3 elements"):
        recon.integrate_points(np.zeros((10, 3)), origin=(0, 0))
    assert snapshot(recon) == before


def test_bad_points(recon):
    before = snapshot(recon)
    pts = np.ones((5, 3), np.float32)
    pts[3, 1] = np.inf
    with pytest.raises(occlude.InvalidPointCloud, match="point 3"):
        recon.integrate_points(pts, origin=(0, 0, 0))
    with pytest.raises(occlude.InvalidPointCloud, match="origin"):
        recon.integrate_points(np.ones((5, 3)), origin=(np.nan, 0, 0))
    with pytest.raises(occlude.NoValidDepth):
        recon.integrate_points(np.full((5, 3), 100.0), origin=(0, 0, 0))
    assert snapshot(recon) == before


@pytest.mark.parametrize(
    "kwargs", [dict(voxel_size=0.0), dict(sector_bricks=0), dict(truncation_voxels=0.5), dict(max_weight=1000.0),
               dict(min_depth=2.0, max_depth=1.0), dict(allocation_stride=0), dict(carve_weight=-1.0)],
)
def test_invalid_config(kwargs):
    with pytest.raises(occlude.InvalidConfig, match="invalid config"):
        occlude.Reconstruction(**kwargs)


def test_save_errors(recon, tmp_path):
    with pytest.raises(occlude.InvalidConfig, match="unknown mesh format"):
        recon.save_mesh(tmp_path / "mesh.xyz")
    with pytest.raises(occlude.IoError) as e:
        recon.save_mesh(tmp_path / "missing-dir" / "mesh.ply")
    assert "missing-dir" in e.value.path


def test_empty_integer_depth_is_a_clear_error(recon):
    pose = np.eye(4)
    before = snapshot(recon)
    for empty in (np.zeros((0, 0), dtype=np.int32), np.zeros((0, 4), dtype=np.int64)):
        with pytest.raises(occlude.BufferSizeError, match="empty"):
            recon.integrate_depth(empty, intrinsics=K, world_from_camera=pose)
    assert snapshot(recon) == before
