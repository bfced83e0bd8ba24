"""Arrays are read in place when their dtype allows, and outputs own the Rust buffers."""

import numpy as np

import occlude
from conftest import K


def test_native_dtypes_are_not_converted(wall):
    depth, pose = wall
    r = occlude.Reconstruction()
    assert r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)["converted"] is False
    mm = (depth * 1000).astype(np.uint16)
    assert r.integrate_depth(mm, intrinsics=K, world_from_camera=pose)["converted"] is False
    # Fortran order and strided views are read through their strides, still without conversion.
    big = np.zeros((depth.shape[0], depth.shape[1] * 2), np.float32)
    big[:, ::2] = depth
    view = big[:, ::2]
    assert not view.flags.c_contiguous
    assert r.integrate_depth(view, intrinsics=K, world_from_camera=pose)["converted"] is False
    assert r.integrate_depth(np.asfortranarray(mm), intrinsics=K, world_from_camera=pose)["converted"] is False
    pts = np.random.default_rng(0).uniform(-1, 1, (100, 3)).astype(np.float32) + [0, 0, 2]
    assert r.integrate_points(pts, origin=(0, 0, 0))["converted"] is False
    assert r.integrate_points(pts.astype(np.float64), origin=(0, 0, 0))["converted"] is False


def test_other_dtypes_are_converted(wall):
    depth, pose = wall
    r = occlude.Reconstruction()
    assert r.integrate_depth(depth.astype(np.float64), intrinsics=K, world_from_camera=pose)["converted"] is True
    mm = (depth * 1000).astype(np.int32)  # e.g. Pillow mode "I"
    assert r.integrate_depth(mm, intrinsics=K, world_from_camera=pose)["converted"] is True
    assert r.integrate_depth(depth.tolist(), intrinsics=K, world_from_camera=pose)["converted"] is True


def test_strided_input_equals_contiguous(wall):
    depth, pose = wall
    a, b = occlude.Reconstruction(), occlude.Reconstruction()
    a.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    big = np.zeros((depth.shape[0] * 3, depth.shape[1]), np.float32)
    big[1::3] = depth
    b.integrate_depth(big[1::3], intrinsics=K, world_from_camera=pose)
    assert a.content_digest() == b.content_digest()


def test_outputs_wrap_rust_buffers(wall):
    depth, pose = wall
    r = occlude.Reconstruction()
    r.integrate_depth(depth, intrinsics=K, world_from_camera=pose)
    r.update_mesh()
    for arr in r.mesh():
        # An Nx3 view of a 1-D array whose memory is the Rust Vec (no copy on the way out).
        assert arr.flags.c_contiguous and not arr.flags.owndata
        assert type(arr.base.base).__name__ == "PySliceContainer"


def test_contiguous_native_depth_is_fused_without_any_copy(wall):
    depth, pose = wall
    mm = (depth * 1000).astype(np.uint16)
    a, b, c = occlude.Reconstruction(), occlude.Reconstruction(), occlude.Reconstruction()
    assert a.integrate_depth(mm, intrinsics=K, world_from_camera=pose)["copied"] is False
    assert b.integrate_depth(np.asfortranarray(mm), intrinsics=K, world_from_camera=pose)["copied"] is True
    assert a.content_digest() == b.content_digest(), "in place and gathered input fuse the same"
    assert c.integrate_depth(depth, intrinsics=K, world_from_camera=pose)["copied"] is False
    # A scale on float metres needs a scaled copy.
    s = occlude.Reconstruction()
    assert s.integrate_depth(depth * 2, intrinsics=K, world_from_camera=pose, depth_scale=0.5)["copied"] is True
    assert s.content_digest() == c.content_digest()
    # The in-place path validates like the other: a bad pose is refused, map untouched.
    before = a.content_digest()
    bad = np.array(pose, dtype=np.float64)
    bad[0, 3] = np.nan
    try:
        a.integrate_depth(mm, intrinsics=K, world_from_camera=bad)
    except occlude.OccludeError:
        pass
    else:
        raise AssertionError("a NaN pose must be refused")
    assert a.content_digest() == before


def test_fortran_order_points_are_read_in_logical_order(wall):
    pts = np.random.default_rng(1).uniform(-1, 1, (200, 3)).astype(np.float32) + [0, 0, 2]
    a, b = occlude.Reconstruction(), occlude.Reconstruction()
    a.integrate_points(pts, origin=(0, 0, 0))
    b.integrate_points(np.asfortranarray(pts), origin=(0, 0, 0))
    assert a.content_digest() == b.content_digest()
