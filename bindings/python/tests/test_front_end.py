"""What Open3D and ARFoundation users type: positional arguments, Open3D's intrinsics and
scale conventions, context managers, conversions, and the checks that catch their traps."""

import pathlib
import warnings

import numpy as np
import pytest

import occlude
from conftest import H, K, W, look_at, plane_depth

DATA = pathlib.Path(__file__).resolve().parents[3].parent / "shared" / "data" / "7scenes-redkitchen"
NZ = np.array([0.0, 0.0, 1.0])


def wall_frame():
    pose = look_at((0.2, -0.1, -0.9), (0.0, 0.0, 0.3))
    return plane_depth(pose, NZ, 0.3), pose


def mm(depth_m):
    return np.round(depth_m * 1000.0).astype(np.uint16)


# --- positional arguments -----------------------------------------------------------


def test_positional_arguments_equal_keywords():
    depth, pose = wall_frame()
    a, b = occlude.Reconstruction(voxel_size=0.02), occlude.Reconstruction(voxel_size=0.02)
    a.integrate_depth(mm(depth), K, pose, 0.001)
    b.integrate_depth(mm(depth), intrinsics=K, world_from_camera=pose, depth_scale=0.001)
    assert a.content_digest() == b.content_digest() != occlude.Reconstruction().content_digest()
    pts = np.array([[0.0, 0.0, 0.3], [0.05, 0.0, 0.3]])
    a.integrate_points(pts, (0.0, 0.0, -0.5))
    b.integrate_points(pts, origin=(0.0, 0.0, -0.5))
    assert a.content_digest() == b.content_digest()
    with occlude.Engine(voxel_size=0.02) as e:
        e.submit_depth(mm(depth), K, pose, 0.001)
        e.submit_points(pts, (0.0, 0.0, -0.5))
        assert e.queued == 2


# --- Open3D's conventions -----------------------------------------------------------


def test_open3d_depth_scale_gets_a_hint():
    depth, pose = wall_frame()
    r = occlude.Reconstruction()
    with pytest.raises(occlude.NoValidDepth, match=r"depth_scale=0\.001"):
        r.integrate_depth(mm(depth), K, pose, 1000.0)  # Open3D's units per metre
    assert r.frames == 0
    # Our own scale convention passes and says nothing.
    assert r.integrate_depth(mm(depth), K, pose, 0.001)["valid"] > 0


class PinholeLike:
    """What Open3D's PinholeCameraIntrinsic offers (width, height, intrinsic_matrix)."""

    def __init__(self, w, h, fx, fy, cx, cy):
        self.width, self.height = w, h
        self.intrinsic_matrix = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def test_intrinsics_with_a_size_check_the_array_shape():
    depth, pose = wall_frame()
    fx, fy, cx, cy = K
    sized = [(W, H, fx, fy, cx, cy), PinholeLike(W, H, fx, fy, cx, cy)]
    for k in sized:
        r = occlude.Reconstruction()
        assert r.integrate_depth(depth, k, pose)["valid"] > 0
        with pytest.raises(occlude.BufferSizeError, match="transposed"):
            r.integrate_depth(np.ascontiguousarray(depth.T), k, pose)
        with pytest.raises(occlude.BufferSizeError, match=r"\(H, W\) = \(119, 160\)"):
            r.integrate_depth(depth[:-1], k, pose)  # one row short
        assert r.frames == 1
    r = occlude.Reconstruction()
    with pytest.raises(occlude.BufferSizeError):
        r.integrate_depth(depth[:-1], K, pose, image_size=(W, H))
    with pytest.raises(occlude.InvalidIntrinsics, match="disagrees"):
        r.integrate_depth(depth, sized[0], pose, image_size=(W + 1, H))
    with occlude.Engine() as e:
        with pytest.raises(occlude.BufferSizeError, match="transposed"):
            e.submit_depth(np.ascontiguousarray(depth.T), sized[1], pose)
        assert e.queued == 0


def test_a_principal_point_off_the_array_is_caught_without_a_size():
    depth, pose = wall_frame()
    r = occlude.Reconstruction()
    with pytest.raises(occlude.InvalidIntrinsics, match="outside the depth array"):
        r.integrate_depth(depth, (120.0, 120.0, 400.0, 59.5), pose)
    # A transposed array with plain (fx, fy, cx, cy) puts the principal point off-centre.
    with pytest.warns(occlude.IntrinsicsWarning, match="transposed"):
        r.integrate_depth(np.ascontiguousarray(depth.T), K, pose)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r.integrate_depth(depth, K, pose)  # the right shape: silent


# --- pose convention ----------------------------------------------------------------


def kitchen(frames):
    Image = pytest.importorskip("PIL.Image")
    if not DATA.is_dir():
        pytest.skip("skipping: ../shared/data missing")
    K7 = np.loadtxt(DATA / "camera-intrinsics.txt")
    for i in frames:
        depth = np.array(Image.open(DATA / f"frame-{i:06d}.depth.png"))
        yield depth, K7, np.loadtxt(DATA / f"frame-{i:06d}.pose.txt")


FRAMES = range(0, 300, 20)


def test_real_poses_pass_the_pose_check():
    r = occlude.Reconstruction(voxel_size=0.04)
    with warnings.catch_warnings():
        warnings.simplefilter("error", occlude.PoseWarning)
        for depth, k, pose in kitchen(FRAMES):
            r.integrate_depth(depth, k, pose, 0.001)
    assert r.frames == len(FRAMES)


def test_camera_from_world_poses_are_caught_on_real_data():
    r = occlude.Reconstruction(voxel_size=0.04)
    with pytest.warns(occlude.PoseWarning, match="camera_from_world") as caught:
        for depth, k, pose in kitchen(FRAMES):
            r.integrate_depth(depth, k, np.linalg.inv(pose), 0.001)  # Open3D's extrinsic
    assert len([w for w in caught if w.category is occlude.PoseWarning]) == 1  # warned once
    assert r.frames == len(FRAMES)  # "warn" still fuses

    strict = occlude.Reconstruction(voxel_size=0.04, pose_check="error")
    fused = 0
    with pytest.raises(occlude.InvalidPose, match="numpy.linalg.inv"):
        for depth, k, pose in kitchen(FRAMES):
            strict.integrate_depth(depth, k, np.linalg.inv(pose), 0.001)
            fused += 1
    assert strict.frames == fused < len(FRAMES)  # the flagged frame was not fused

    off = occlude.Reconstruction(voxel_size=0.04, pose_check="off")
    with warnings.catch_warnings():
        warnings.simplefilter("error", occlude.PoseWarning)
        for depth, k, pose in kitchen(FRAMES):
            off.integrate_depth(depth, k, np.linalg.inv(pose), 0.001)


def test_the_engine_checks_poses_too():
    with occlude.Engine(voxel_size=0.04) as e:
        with pytest.warns(occlude.PoseWarning):
            for depth, k, pose in kitchen(FRAMES):
                e.submit_depth(depth, k, np.linalg.inv(pose), 0.001)
                e.tick()
        assert e.config()["pose_check"] == "warn"
    with pytest.raises(occlude.InvalidConfig, match="pose_check"):
        occlude.Reconstruction(pose_check="maybe")


# --- lifetime and conversions -------------------------------------------------------


def test_engine_close_and_context_manager(tmp_path):
    depth, pose = wall_frame()
    store = tmp_path / "cold.redb"
    with occlude.Engine(voxel_size=0.02, store_path=store) as e:
        e.submit_depth(depth, K, pose)
        e.tick()
        assert not e.closed
    assert e.closed
    with pytest.raises(occlude.OccludeError, match="closed"):
        e.tick()
    with pytest.raises(occlude.OccludeError, match="closed"):
        e.submit_depth(depth, K, pose)
    e.close()  # twice is harmless
    # The store's file is closed: another engine can open the same path at once.
    with occlude.Engine(voxel_size=0.02, store_path=store) as again:
        again.submit_depth(depth, K, pose)
        again.tick()
        assert again.meshed_sectors()

    # An exception inside the block still closes the engine, and propagates.
    with pytest.raises(RuntimeError):
        with occlude.Engine() as inner:
            raise RuntimeError("boom")
    assert inner.closed


def test_to_trimesh_and_removed_events():
    trimesh = pytest.importorskip("trimesh")
    depth, pose = wall_frame()
    r = occlude.Reconstruction(voxel_size=0.02)
    r.integrate_depth(depth, K, pose)
    r.update_mesh()
    v, f, _ = r.mesh()
    t = r.to_trimesh()
    assert isinstance(t, trimesh.Trimesh)
    assert len(t.vertices) == len(v) and len(t.faces) == len(f) > 0
    np.testing.assert_array_equal(np.asarray(t.faces), f)

    # Carving with small sectors: moving the wall away empties the old wall's sectors.
    with occlude.Engine(voxel_size=0.02, sector_bricks=2, carve_weight=1.0) as e:
        e.submit_depth(depth, K, pose)
        e.tick()
        events = e.drain_events()
        assert events and all(ev.kind == "added" for ev in events)
        assert sum(len(ev.to_trimesh().faces) for ev in events) == len(e.to_trimesh().faces)
        e.submit_depth(plane_depth(pose, NZ, 1.1), K, pose)
        e.tick()
        removed = [ev for ev in e.drain_events() if ev.kind == "removed"]
        assert removed
        for ev in removed:
            assert ev.vertices is None and ev.mesh is None
            with pytest.raises(ValueError, match="removed"):
                ev.to_trimesh()


def test_to_open3d_says_how_to_install_when_missing():
    depth, pose = wall_frame()
    r = occlude.Reconstruction(voxel_size=0.02)
    r.integrate_depth(depth, K, pose)
    r.update_mesh()
    try:
        import open3d  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pip install open3d"):
            r.to_open3d()
    else:
        m = r.to_open3d()
        assert len(m.triangles) == r.triangle_count


# --- map files shared by Reconstruction and Engine -------------------------------------


def test_reconstruction_saves_and_loads_the_engines_map_format(tmp_path):
    depth, pose = wall_frame()
    r = occlude.Reconstruction(voxel_size=0.02, sector_bricks=4)
    r.integrate_depth(depth, K, pose)
    r.update_mesh()
    rep = r.save(tmp_path / "r.occl")
    assert rep["sectors"] == r.memory()["sectors"] and rep["bytes"] == (tmp_path / "r.occl").stat().st_size
    back = occlude.Reconstruction.load(tmp_path / "r.occl")
    assert back.content_digest() == r.content_digest()
    assert back.config() == r.config() and back.frames == 1
    back.update_mesh()
    assert back.triangle_count == r.triangle_count
    # The engine reads it, and a Reconstruction reads what the engine saved.
    with occlude.Engine.load(tmp_path / "r.occl") as e:
        assert e.voxel_size == pytest.approx(0.02)
        e.save(tmp_path / "e.occl")
    again = occlude.Reconstruction.load(tmp_path / "e.occl")
    assert again.content_digest() == r.content_digest()

    bytes_ = bytearray((tmp_path / "r.occl").read_bytes())
    bytes_[len(bytes_) // 2] ^= 0x20
    (tmp_path / "bad.occl").write_bytes(bytes(bytes_))
    with pytest.raises(occlude.FormatError, match="checksum|corrupt"):
        occlude.Reconstruction.load(tmp_path / "bad.occl")
    with pytest.raises(occlude.IoError) as e:
        occlude.Reconstruction.load(tmp_path / "missing.occl")
    assert e.value.path.endswith("missing.occl")
