#!/usr/bin/env python3
"""Open3D TSDF baseline for Occlude benchmark comparisons.

Fuses depth frames with Open3D's tensor ``o3d.t.geometry.VoxelBlockGrid`` on
the CPU (device "CPU:0"), times fusion per frame, measures memory and the
extracted mesh, and writes a JSON report (and optionally a binary PLY mesh).

Subcommands
-----------
fuse-7scenes
    7-Scenes layout (e.g. the shared RedKitchen copy): ``frame-NNNNNN.depth.png``
    (uint16 mm, 0 = invalid), ``frame-NNNNNN.pose.txt`` (4x4 row-major
    camera-to-world) and ``camera-intrinsics.txt`` (3x3 K).
fuse-replica
    Replica / NICE-SLAM layout: ``DIR/cam_params.json`` with
    ``{"camera": {w, h, fx, fy, cx, cy, scale}}`` and one scene sub-folder
    containing ``traj.txt`` (one 4x4 row-major camera-to-world pose per line)
    and ``results/depthNNNNNN.png`` (uint16, metres = value / scale). Every
    frame whose depth PNG exists is fused (frame index = line of traj.txt).

Pixel centres
-------------
Open3D's ``VoxelBlockGrid.integrate`` projects a voxel to ``u = fx*x/z + cx`` and
reads pixel ``int(u)`` (truncation; kernel ``VoxelBlockGridImpl.h``), so pixel i is
centred at i + 0.5. (Its legacy ``UniformTSDFVolume`` rounds instead: integer
centres.) Each layout's intrinsics are restated in that convention before Open3D
sees them: 7-Scenes publishes integer-centre values (cx + 0.5 for Open3D), the
Replica renders use i + 0.5 already (as given). These are the conventions Occlude's
dataset readers apply (``crates/occlude-sim/src/datasets.rs``); the report records
the intrinsics Open3D was given.

Grid settings (both subcommands)
--------------------------------
attributes ('tsdf', 'weight'), float32, 1 channel each; block_resolution 16;
voxel size as given; ``trunc_voxel_multiplier = trunc_m / voxel_size`` (Open3D
uses it both for the truncation distance and for the block-allocation
radius). Mesh extraction uses ``extract_triangle_mesh(weight_threshold)``
(Open3D default 3.0, configurable), which keeps voxels with weight *above* the
threshold: 0.5 keeps every voxel observed once.

Timing
------
Per frame, ``compute_unique_block_coordinates`` + ``integrate`` are timed
together with ``time.perf_counter`` (image loading and pose parsing are not
timed). Unless ``--no-warmup`` is given, the first frame is first integrated
once into a separate throw-away grid so that one-time library initialisation
is not counted; the report then gives statistics over all frames and over all
frames except the first (the first frame into the real grid also pays for
first-touch page faults on the pre-allocated block buffer).

Memory
------
``memory_bytes_active`` = active blocks x 16^3 x (4 + 4) bytes (tsdf + weight
float32 voxel payload only). ``memory_bytes_capacity`` = hashmap capacity x
16^3 x 8 (what Open3D actually pre-allocates for values), and
``memory_bytes_capacity_with_keys`` adds the int32 x3 key buffer. Peak
process RSS is reported too.

Only numpy, open3d and the standard library are used.

Examples
--------
  python3 bench/open3d_baseline.py fuse-7scenes \\
      --input /work/shared/data/7scenes-redkitchen --voxel-size 0.01 \\
      --trunc-m 0.04 --frames 50 --out-json /tmp/o3d_7scenes_1cm.json

  python3 bench/open3d_baseline.py fuse-replica \\
      --input /work/shared/data/replica-office0 --voxel-size 0.02 \\
      --trunc-m 0.08 --out-mesh /tmp/o3d_replica.ply --out-json /tmp/o3d_replica.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

import numpy as np

try:
    import open3d as o3d
    import open3d.core as o3c
except (ImportError, OSError) as exc:  # pragma: no cover - environment-dependent
    sys.stderr.write(
        "error: could not import open3d ({}).\n"
        "Install the CPU build with:\n"
        "    apt-get install -y libusb-1.0-0   # needed by the open3d wheel on Debian\n"
        "    pip install 'open3d-cpu==0.20.*'\n"
        "(or: pip install -r bench/requirements.txt)\n".format(exc)
    )
    sys.exit(2)

BLOCK_RESOLUTION = 16
BYTES_PER_VOXEL = 4 + 4  # tsdf float32 + weight float32
KEY_BYTES_PER_BLOCK = 3 * 4  # int32 x3 block coordinate


# Where each layout's published intrinsics put pixel i's centre ("integer": at i, OpenCV;
# "half": at i + 0.5), and where Open3D's VoxelBlockGrid integration puts it.
LAYOUT_PIXEL_CENTRE = {"7scenes": "integer", "replica": "half"}
OPEN3D_PIXEL_CENTRE = "half"


def for_open3d(K: np.ndarray, layout: str) -> np.ndarray:
    """K (3x3) published by `layout`, with the principal point restated for Open3D."""
    shift = {"integer": 0.0, "half": 0.5}
    d = shift[OPEN3D_PIXEL_CENTRE] - shift[LAYOUT_PIXEL_CENTRE[layout]]
    K = K.copy()
    K[0, 2] += d
    K[1, 2] += d
    return K


class InputError(Exception):
    """Raised for missing or malformed inputs; printed without a traceback."""


# --------------------------------------------------------------------------- IO


def _require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise InputError(f"{what} not found: {path}")
    return path


def _read_matrix(path: Path, shape: tuple[int, int], what: str) -> np.ndarray:
    _require_file(path, what)
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except ValueError as exc:
        raise InputError(f"cannot parse {what} {path}: {exc}") from exc
    if m.size != shape[0] * shape[1]:
        raise InputError(f"{what} {path}: expected {shape[0]}x{shape[1]} numbers, got {m.size}")
    return m.reshape(shape)


def _read_depth(path: Path) -> "o3d.t.geometry.Image":
    _require_file(path, "depth image")
    img = o3d.t.io.read_image(str(path))
    if img.is_empty():
        raise InputError(f"failed to read depth image: {path}")
    if img.dtype != o3c.uint16:
        raise InputError(f"depth image {path} has dtype {img.dtype}, expected UInt16")
    return img


def write_binary_ply(path: Path, vertices: np.ndarray, triangles: np.ndarray) -> None:
    """Binary little-endian PLY: float32 x,y,z vertices; uchar/int32 faces."""
    vertices = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    triangles = np.ascontiguousarray(triangles, dtype="<i4").reshape(-1, 3)
    faces = np.empty(len(triangles), dtype=[("n", "u1"), ("v", "<i4", (3,))])
    faces["n"] = 3
    faces["v"] = triangles
    header = (
        "ply\n"
        "format binary_little_endian 1.0\n"
        "comment written by Occlude bench/open3d_baseline.py (Open3D {})\n"
        "element vertex {}\n"
        "property float x\nproperty float y\nproperty float z\n"
        "element face {}\n"
        "property list uchar int vertex_indices\n"
        "end_header\n"
    ).format(o3d.__version__, len(vertices), len(triangles))
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertices.tobytes())
        f.write(faces.tobytes())


# ----------------------------------------------------------------- frame lists


def frames_7scenes(input_dir: Path, max_frames: int | None):
    """Yield (index, depth_path, camera_to_world) and return intrinsics K."""
    if not input_dir.is_dir():
        raise InputError(f"input directory not found: {input_dir}")
    K = _read_matrix(input_dir / "camera-intrinsics.txt", (3, 3), "camera intrinsics")
    frames = []
    i = 0
    while max_frames is None or len(frames) < max_frames:
        depth = input_dir / f"frame-{i:06d}.depth.png"
        pose = input_dir / f"frame-{i:06d}.pose.txt"
        if not depth.is_file():
            break
        frames.append((i, depth, _read_matrix(pose, (4, 4), "pose")))
        i += 1
    if not frames:
        raise InputError(f"no frame-000000.depth.png found in {input_dir}")
    if max_frames is not None and len(frames) < max_frames:
        raise InputError(
            f"--frames {max_frames} requested but only {len(frames)} consecutive frames exist in {input_dir}"
        )
    return K, frames


def frames_replica(input_dir: Path, max_frames: int | None):
    if not input_dir.is_dir():
        raise InputError(f"input directory not found: {input_dir}")
    cam_path = _require_file(input_dir / "cam_params.json", "cam_params.json")
    try:
        cam = json.loads(cam_path.read_text())["camera"]
        K = np.array(
            [[cam["fx"], 0.0, cam["cx"]], [0.0, cam["fy"], cam["cy"]], [0.0, 0.0, 1.0]],
            dtype=np.float64,
        )
    except (KeyError, TypeError, json.JSONDecodeError) as exc:
        raise InputError(f"bad cam_params.json {cam_path}: {exc}") from exc
    scenes = sorted(p.parent for p in input_dir.glob("*/traj.txt"))
    if (input_dir / "traj.txt").is_file():
        scenes.insert(0, input_dir)
    if not scenes:
        raise InputError(f"no scene folder with traj.txt under {input_dir}")
    if len(scenes) > 1:
        sys.stderr.write(f"warning: several scenes with traj.txt, using {scenes[0]}\n")
    scene = scenes[0]
    try:
        traj = np.loadtxt(scene / "traj.txt", dtype=np.float64, ndmin=2)
    except ValueError as exc:
        raise InputError(f"cannot parse {scene / 'traj.txt'}: {exc}") from exc
    if traj.shape[1] != 16:
        raise InputError(f"{scene / 'traj.txt'}: expected 16 numbers per line, got {traj.shape[1]}")
    frames = []
    for i, row in enumerate(traj):
        depth = scene / "results" / f"depth{i:06d}.png"
        if depth.is_file():
            frames.append((i, depth, row.reshape(4, 4)))
            if max_frames is not None and len(frames) >= max_frames:
                break
    if not frames:
        raise InputError(f"no results/depthNNNNNN.png matching traj.txt lines in {scene}")
    return K, cam, scene, frames


# ---------------------------------------------------------------------- fusion


def _percentiles(ms: list[float]) -> dict:
    if not ms:
        return {}
    a = np.asarray(ms, dtype=np.float64)
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "p50": float(np.percentile(a, 50)),
        "p95": float(np.percentile(a, 95)),
        "p99": float(np.percentile(a, 99)),
        "max": float(a.max()),
        "min": float(a.min()),
        "total": float(a.sum()),
    }


def _make_grid(voxel_size: float, block_count: int, device):
    return o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=voxel_size,
        block_resolution=BLOCK_RESOLUTION,
        block_count=block_count,
        device=device,
    )


def fuse(K: np.ndarray, frames, args, depth_scale: float) -> dict:
    """Fuse `frames` [(index, depth_path, camera_to_world)] and build the report.

    `K` is in Open3D's pixel-centre convention (see `for_open3d`)."""
    if args.voxel_size <= 0 or args.trunc_m <= 0:
        raise InputError("--voxel-size and --trunc-m must be positive")
    if args.threads:
        o3d.utility.set_max_threads(args.threads)
    device = o3c.Device("CPU:0")
    trunc_mult = args.trunc_m / args.voxel_size
    intrinsic = o3c.Tensor(K, dtype=o3c.float64)

    def integrate_once(grid, depth, extrinsic):
        coords = grid.compute_unique_block_coordinates(
            depth, intrinsic, extrinsic, depth_scale, args.depth_max, trunc_mult
        )
        grid.integrate(coords, depth, intrinsic, extrinsic, depth_scale, args.depth_max, trunc_mult)
        return coords

    # Load everything up front so that timing excludes disk IO.
    loaded = []
    skipped = []
    for idx, depth_path, c2w in frames:
        if not np.all(np.isfinite(c2w)):
            skipped.append(idx)
            continue
        extrinsic = o3c.Tensor(np.linalg.inv(c2w), dtype=o3c.float64)  # world -> camera
        loaded.append((idx, _read_depth(depth_path), extrinsic))
    if not loaded:
        raise InputError("no frame with a finite pose")

    warmup_ms = None
    if not args.no_warmup:
        scratch = _make_grid(args.voxel_size, 4096, device)
        t0 = time.perf_counter()
        integrate_once(scratch, loaded[0][1], loaded[0][2])
        warmup_ms = (time.perf_counter() - t0) * 1e3
        del scratch

    vbg = _make_grid(args.voxel_size, args.block_count, device)
    fuse_ms, blocks_per_frame = [], []
    t_all = time.perf_counter()
    for _, depth, extrinsic in loaded:
        t0 = time.perf_counter()
        coords = integrate_once(vbg, depth, extrinsic)
        fuse_ms.append((time.perf_counter() - t0) * 1e3)
        blocks_per_frame.append(int(coords.shape[0]))
    fuse_total_s = time.perf_counter() - t_all

    hashmap = vbg.hashmap()
    active_blocks = int(hashmap.size())
    capacity = int(hashmap.capacity())
    block_bytes = BLOCK_RESOLUTION**3 * BYTES_PER_VOXEL

    t0 = time.perf_counter()
    mesh_t = vbg.extract_triangle_mesh(weight_threshold=args.weight_threshold)
    extract_ms = (time.perf_counter() - t0) * 1e3
    n_vertices = int(mesh_t.vertex.positions.shape[0]) if "positions" in mesh_t.vertex else 0
    has_tris = "indices" in mesh_t.triangle
    n_triangles = int(mesh_t.triangle.indices.shape[0]) if has_tris else 0
    area = float(mesh_t.to_legacy().get_surface_area()) if n_triangles else 0.0
    mem_active = active_blocks * block_bytes

    mesh_path = getattr(args, "mesh_out", None) or getattr(args, "out_mesh", None)
    if mesh_path:
        verts = mesh_t.vertex.positions.numpy() if n_vertices else np.zeros((0, 3), np.float32)
        tris = mesh_t.triangle.indices.numpy() if has_tris else np.zeros((0, 3), np.int32)
        write_binary_ply(Path(mesh_path), verts, tris)

    rss_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # KiB on Linux
    try:
        affinity = len(os.sched_getaffinity(0))
    except AttributeError:
        affinity = None

    return {
        "tool": "open3d VoxelBlockGrid (tensor API)",
        "params": {
            "voxel_size_m": args.voxel_size,
            "trunc_m": args.trunc_m,
            "trunc_voxel_multiplier": trunc_mult,
            "block_resolution": BLOCK_RESOLUTION,
            "block_count_initial": args.block_count,
            "depth_scale": depth_scale,
            "depth_max_m": args.depth_max,
            "weight_threshold": args.weight_threshold,
            "intrinsics_open3d": {"fx": K[0, 0], "fy": K[1, 1], "cx": K[0, 2], "cy": K[1, 2]},
            "pixel_centre_open3d": OPEN3D_PIXEL_CENTRE,
            "attributes": {"tsdf": "float32", "weight": "float32"},
            "device": "CPU:0",
            "warmup": not args.no_warmup,
        },
        "frames": {
            "requested": len(frames),
            "fused": len(loaded),
            "skipped_nonfinite_pose": skipped,
            "first_index": loaded[0][0],
            "last_index": loaded[-1][0],
        },
        "timing_ms": {
            "warmup_frame_scratch_grid": warmup_ms,
            "first_frame": fuse_ms[0],
            "per_frame_all": _percentiles(fuse_ms),
            "per_frame_excl_first": _percentiles(fuse_ms[1:]),
            "fuse_total_wall_s": fuse_total_s,
            "extract_mesh": extract_ms,
            "per_frame": fuse_ms,
        },
        "blocks": {
            "active": active_blocks,
            "hashmap_capacity": capacity,
            "touched_per_frame_p50": float(np.percentile(blocks_per_frame, 50)),
            "touched_per_frame_max": int(max(blocks_per_frame)),
        },
        "memory": {
            "bytes_per_block": block_bytes,
            "memory_bytes_active": mem_active,
            "memory_bytes_capacity": capacity * block_bytes,
            "memory_bytes_capacity_with_keys": capacity * (block_bytes + KEY_BYTES_PER_BLOCK),
            "peak_rss_bytes": int(rss_kb) * 1024,
            "bytes_per_m2_active": (mem_active / area) if area > 0 else None,
        },
        "mesh": {
            "vertices": n_vertices,
            "triangles": n_triangles,
            "surface_area_m2": area,
            "path": str(mesh_path) if mesh_path else None,
        },
        "environment": {
            "open3d": o3d.__version__,
            "numpy": np.__version__,
            "python": platform.python_version(),
            "platform": platform.platform(),
            "o3d_max_threads": int(o3d.utility.get_max_threads()),
            "os_cpu_count": os.cpu_count(),
            "sched_affinity_cpus": affinity,
            "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS"),
        },
    }


# ------------------------------------------------------------------- commands


def _write_report(report: dict, out_json: str) -> None:
    p = Path(out_json)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_text(json.dumps(report, indent=2) + "\n")
    t = report["timing_ms"]
    m = report["mesh"]
    mem = report["memory"]
    bpm2 = mem["bytes_per_m2_active"]
    print(
        "frames={} p50={:.2f}ms p95={:.2f}ms max={:.2f}ms first={:.2f}ms | blocks={} "
        "bytes={} | area={:.3f}m2 bytes/m2={} | V={} T={} -> {}".format(
            report["frames"]["fused"],
            t["per_frame_all"]["p50"],
            t["per_frame_all"]["p95"],
            t["per_frame_all"]["max"],
            t["first_frame"],
            report["blocks"]["active"],
            mem["memory_bytes_active"],
            m["surface_area_m2"],
            f"{bpm2:.0f}" if bpm2 is not None else "n/a",
            m["vertices"],
            m["triangles"],
            p,
        )
    )


def cmd_fuse_7scenes(args) -> None:
    K, frames = frames_7scenes(Path(args.input), args.frames)
    report = fuse(for_open3d(K, "7scenes"), frames, args, depth_scale=1000.0)
    report["dataset"] = {
        "layout": "7scenes",
        "input": str(Path(args.input).resolve()),
        "pixel_centre": LAYOUT_PIXEL_CENTRE["7scenes"],
    }
    _write_report(report, args.out_json)


def cmd_fuse_replica(args) -> None:
    K, cam, scene, frames = frames_replica(Path(args.input), args.frames)
    scale = args.depth_scale if args.depth_scale is not None else float(cam.get("scale", 6553.5))
    report = fuse(for_open3d(K, "replica"), frames, args, depth_scale=scale)
    report["dataset"] = {
        "layout": "replica",
        "input": str(Path(args.input).resolve()),
        "scene": str(scene.resolve()),
        "camera": cam,
        "pixel_centre": LAYOUT_PIXEL_CENTRE["replica"],
        "frame_indices": [f[0] for f in frames],
    }
    _write_report(report, args.out_json)


def _common(p: argparse.ArgumentParser, depth_max: float) -> None:
    p.add_argument("--input", required=True, help="dataset directory")
    p.add_argument("--voxel-size", type=float, required=True, help="voxel edge in metres")
    p.add_argument("--trunc-m", type=float, required=True, help="truncation distance in metres")
    p.add_argument("--out-json", required=True, help="where to write the JSON report")
    p.add_argument("--depth-max", type=float, default=depth_max,
                   help=f"ignore depth beyond this many metres (default {depth_max})")
    p.add_argument("--block-count", type=int, default=100000,
                   help="initial hashmap capacity in blocks (Open3D grows it if exceeded; default 100000)")
    p.add_argument("--weight-threshold", type=float, default=3.0,
                   help="min weight for mesh extraction (Open3D default 3.0)")
    p.add_argument("--threads", type=int, default=0,
                   help="o3d.utility.set_max_threads(N); 0 = leave Open3D's default (all cores)")
    p.add_argument("--no-warmup", action="store_true",
                   help="skip the throw-away warm-up integration of the first frame")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        description="Open3D VoxelBlockGrid TSDF baseline for Occlude benchmarks.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__.split("Examples\n--------\n", 1)[-1],
    )
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("fuse-7scenes", help="fuse a 7-Scenes sequence (depth in mm)")
    _common(p, depth_max=5.0)
    p.add_argument("--frames", type=int, required=True, help="fuse frames 0..N-1")
    p.add_argument("--mesh-out", help="optional binary PLY output for the mesh")
    p.set_defaults(func=cmd_fuse_7scenes)

    p = sub.add_parser("fuse-replica", help="fuse a Replica/NICE-SLAM folder")
    _common(p, depth_max=10.0)
    p.add_argument("--out-mesh", required=True, help="binary PLY output for the mesh")
    p.add_argument("--depth-scale", type=float, default=None,
                   help="depth PNG units per metre (default: cam_params.json scale, else 6553.5)")
    p.add_argument("--frames", type=int, default=None,
                   help="fuse at most N frames (default: every frame with a depth PNG)")
    p.set_defaults(func=cmd_fuse_replica)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if getattr(args, "frames", None) is not None and args.frames <= 0:
        sys.stderr.write("error: --frames must be positive\n")
        return 2
    try:
        args.func(args)
    except InputError as exc:
        sys.stderr.write(f"error: {exc}\n")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
