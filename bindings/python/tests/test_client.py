"""occlude.Client against a real `occlude serve --ingest` child process (the binary named
by OCCLUDE_BIN, as CI sets it; skipped without it), on a port the server picks."""

import os
import re
import subprocess
import time

import numpy as np
import pytest

from conftest import K, W, H, look_at, plane_depth

TOKEN = "python-device-0123456789abcdefgh"


@pytest.fixture
def server():
    binary = os.environ.get("OCCLUDE_BIN")
    if not binary:
        pytest.skip("OCCLUDE_BIN is not set (the occlude binary to start)")
    p = subprocess.Popen(
        [binary, "serve", "--ingest", "--bind", "127.0.0.1:0", "--device-token", f"py={TOKEN}",
         "--voxel-size", "0.04", "--exit-after", "300"],
        stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )
    try:
        port = None
        for line in p.stdout:
            m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
            if m:
                port = int(m.group(1))
                break
        assert port, "the server printed no address"
        yield f"ws://127.0.0.1:{port}"
    finally:
        p.terminate()
        p.wait(timeout=60)


def test_client_streams_depth_and_receives_the_mesh(server):
    from occlude.client import Client, FrameAck, SectorMesh

    with Client(server, TOKEN) as c:
        assert c.camera_id == 0
        c.send_intrinsics(W, H, *K)
        pose = look_at((0.2, -0.1, -0.9), (0.0, 0.0, 0.3))
        depth = plane_depth(pose, np.array([0.0, 0.0, 1.0]), 0.3)
        mm = np.round(depth * 1000).astype(np.uint16)
        ids = [c.send_depth(mm, pose, depth_scale=0.001), c.send_depth(depth, pose)]
        acks, meshes = {}, 0
        deadline = time.monotonic() + 120
        while (len(acks) < 2 or meshes == 0) and time.monotonic() < deadline:
            for ev in c.events(timeout=0.5):
                if isinstance(ev, FrameAck):
                    acks[ev.frame_id] = ev.status
                elif isinstance(ev, SectorMesh) and len(ev.indices):
                    meshes += 1
                    assert np.isfinite(ev.positions).all()
                    assert ev.indices.max() < len(ev.positions)
        assert sorted(acks) == ids and set(acks.values()) <= {"fused", "dropped"}, acks
        assert meshes > 0 and c.sectors
        # The wall is at z = 0.3 m: the mesh lies on it (within a voxel).
        z = np.concatenate([s.positions[:, 2] for s in c.sectors.values()])
        assert abs(float(np.median(z)) - 0.3) < 0.04


def test_bad_token_and_bad_frames_are_refused(server):
    from occlude.client import Client, ClientError

    with pytest.raises(ClientError) as e:
        Client(server, "wrong-token-0123456789abcdefghij")
    assert e.value.code == 1008
    with Client(server, TOKEN) as c:
        with pytest.raises(ValueError):
            c.send_depth(np.zeros((H, W), np.uint16), np.eye(4), depth_scale=0.001)  # no intrinsics yet
        c.send_intrinsics(W, H, *K)
        with pytest.raises(ValueError):
            c.send_depth(np.zeros((H + 1, W), np.float32), np.eye(4))
        # A pose that is not rigid reaches the server, which closes with 1007.
        skew = np.eye(4)
        skew[0, 0] = 2.0
        c.send_depth(np.ones((H, W), np.float32), skew)
        with pytest.raises(ClientError) as e:
            for _ in range(200):
                list(c.events(timeout=0.5))
        assert e.value.code == 1007


def test_realsense_example_streams_without_the_camera(server):
    """The example's streaming loop, fed frames shaped like the camera's (no camera here)."""
    import importlib.util
    import pathlib

    from occlude.client import Client

    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "stream_realsense.py"
    spec = importlib.util.spec_from_file_location("stream_realsense", path)
    example = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(example)
    pose = look_at((0.2, -0.1, -0.9), (0.0, 0.0, 0.3))
    depth = np.round(plane_depth(pose, np.array([0.0, 0.0, 1.0]), 0.3) * 1000).astype(np.uint16)
    frames = ((depth, 0.001, (W, H, *K), 0.1 * i) for i in range(3))
    with Client(server, TOKEN) as c:
        acks = example.stream(c, frames, poses=[pose] * 3)
    assert acks["rejected"] == 0 and acks["fused"] + acks["dropped"] == 3, acks
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        assert example.main([server, TOKEN]) == 2  # says what to install
