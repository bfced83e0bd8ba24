"""Stream an Intel RealSense depth camera to `occlude serve --ingest` with occlude.Client.

    occlude serve --ingest --device-token realsense=$TOKEN
    python3 bindings/python/examples/stream_realsense.py ws://127.0.0.1:8765 $TOKEN [--poses poses.txt]

Needs `pyrealsense2` (`pip install pyrealsense2`). The camera's own depth scale and
intrinsics are used. A depth camera alone does not know where it is: without --poses the
camera is taken to stand still at the origin (fine for a fixed camera watching a room);
--poses gives one row-major 4x4 world_from_camera per line (16 numbers), one per frame,
e.g. from a tracking camera.
"""

import argparse
import sys
import time

import numpy as np

import occlude


def realsense_frames(width=640, height=480, fps=30):
    """(depth uint16 HxW, metres per unit, (w, h, fx, fy, cx, cy), timestamp s), forever."""
    import pyrealsense2 as rs

    pipe = rs.pipeline()
    cfg = rs.config()
    cfg.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
    profile = pipe.start(cfg)
    try:
        scale = profile.get_device().first_depth_sensor().get_depth_scale()
        k = profile.get_stream(rs.stream.depth).as_video_stream_profile().get_intrinsics()
        intrinsics = (k.width, k.height, k.fx, k.fy, k.ppx, k.ppy)
        while True:
            d = pipe.wait_for_frames().get_depth_frame()
            if d:
                yield np.asanyarray(d.get_data()).copy(), scale, intrinsics, d.get_timestamp() / 1000.0
    finally:
        pipe.stop()


def read_poses(path):
    rows = [np.array(line.split(), dtype=np.float64) for line in open(path) if line.strip()]
    for i, r in enumerate(rows):
        if r.size != 16:
            raise ValueError(f"{path} line {i + 1}: expected 16 numbers, got {r.size}")
    return [r.reshape(4, 4) for r in rows]


def stream(client, frames, poses=None, limit=None):
    """Send `frames` (as realsense_frames yields them) with `poses` (or identity); returns
    the acks counted by status."""
    acks = {"fused": 0, "dropped": 0, "rejected": 0}
    sent_intrinsics, sent = None, 0
    for n, (depth, scale, intrinsics, ts) in enumerate(frames):
        if limit is not None and n >= limit:
            break
        if poses is not None and n >= len(poses):
            break
        if intrinsics != sent_intrinsics:
            client.send_intrinsics(*intrinsics)
            sent_intrinsics = intrinsics
        pose = np.eye(4) if poses is None else poses[n]
        client.send_depth(depth, pose, depth_scale=scale, timestamp=ts)
        sent += 1
        for ev in client.events():
            if isinstance(ev, occlude.client.FrameAck):
                acks[ev.status] += 1
    deadline = time.monotonic() + 10
    while sum(acks.values()) < sent and time.monotonic() < deadline:
        for ev in client.events(timeout=0.2):
            if isinstance(ev, occlude.client.FrameAck):
                acks[ev.status] += 1
    return acks


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("url", help="ws://HOST:PORT of occlude serve --ingest")
    ap.add_argument("token", help="this device's token (--device-token NAME=TOKEN)")
    ap.add_argument("--poses", help="row-major world_from_camera per line, one per frame")
    ap.add_argument("--frames", type=int, help="stop after this many frames")
    a = ap.parse_args(argv)
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        print("pyrealsense2 is not installed (pip install pyrealsense2)", file=sys.stderr)
        return 2
    poses = read_poses(a.poses) if a.poses else None
    with occlude.Client(a.url, a.token) as c:
        print(f"streaming as camera {c.camera_id}")
        acks = stream(c, realsense_frames(), poses, a.frames)
        print(f"acknowledged: {acks['fused']} fused, {acks['dropped']} dropped, {acks['rejected']} rejected; "
              f"{len(c.sectors)} sectors received")
    return 0


if __name__ == "__main__":
    sys.exit(main())
