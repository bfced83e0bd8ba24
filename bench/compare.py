#!/usr/bin/env python3
"""Occlude vs Open3D 0.20 on the same frames, in one run, with ratios.

Runs, in order:
  1. 7-Scenes RedKitchen (first N frames) at 1 cm and 2 cm (truncation 4 voxels):
     `occlude reconstruct` and `open3d_baseline.py fuse-7scenes`, per-frame fusion ms,
     voxel bytes per m^2 of reconstructed surface.
  2. Replica office0: `occlude simulate` renders noise-free depth from the shared mesh at
     every 20th traj.txt pose (100 views, full 1200x680), then both libraries fuse the
     same PNGs at 1 cm and 2 cm and `occlude eval` measures both meshes with the same
     evaluator (accuracy, completeness at threshold = voxel size).
Both mesh voxels observed at least once (Open3D --weight-threshold 1.0, Occlude's
min_weight_for_mesh default 1.0); truncation is 4 voxels for both.

Usage (from the repository root, after `cargo build --release`):
    python3 bench/compare.py [--frames 50] [--views 100] [--out bench/results]
Writes bench/results/compare.json and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT.parent / "shared" / "data"
OCC = ROOT / "target" / "release" / "occlude"
O3D = [sys.executable, str(ROOT / "bench" / "open3d_baseline.py")]


def run(cmd: list[str]) -> None:
    print("+", " ".join(str(c) for c in cmd), flush=True)
    subprocess.run([str(c) for c in cmd], check=True)


def load(p: Path) -> dict:
    return json.loads(p.read_text())


def seven_scenes(out: Path, frames: int, voxel: float) -> dict:
    tag = f"7s_{int(voxel * 1000)}mm"
    occ_json, o3d_json = out / f"occlude_{tag}.json", out / f"open3d_{tag}.json"
    run([OCC, "reconstruct", "--format", "7scenes", "--input", DATA / "7scenes-redkitchen",
         "--voxel-size", voxel, "--frames", frames, "--out", out / f"occlude_{tag}.ply", "--report", occ_json])
    run(O3D + ["fuse-7scenes", "--input", DATA / "7scenes-redkitchen", "--voxel-size", voxel,
               "--trunc-m", 4 * voxel, "--frames", frames, "--weight-threshold", 1.0, "--out-json", o3d_json])
    occ, o3d = load(occ_json), load(o3d_json)
    return {
        "scenario": f"7-Scenes RedKitchen, {frames} frames, {voxel * 100:.0f} cm",
        "occlude_fusion_p50_ms": occ["timings_ms"]["fusion"]["p50"],
        "open3d_fusion_p50_ms": o3d["timing_ms"]["per_frame_all"]["p50"],
        "occlude_bytes_per_m2": occ["voxel_bytes_per_m2"],
        "open3d_bytes_per_m2": o3d["memory"]["bytes_per_m2_active"],
        "occlude_voxel_bytes": occ["memory_bytes"]["live_voxels_bytes"],
        "open3d_voxel_bytes": o3d["memory"]["memory_bytes_active"],
        "occlude_area_m2": occ["surface_area_m2"],
        "open3d_area_m2": o3d["mesh"]["surface_area_m2"],
    }


def replica(out: Path, views: int, voxel: float, renders: Path) -> dict:
    tag = f"replica_{int(voxel * 1000)}mm"
    gt = DATA / "replica-office0" / "office0_mesh.ply"
    occ_json, o3d_json, o3d_eval = out / f"occlude_{tag}.json", out / f"open3d_{tag}.json", out / f"open3d_{tag}_eval.json"
    run([OCC, "reconstruct", "--format", "replica", "--input", renders, "--gt-mesh", gt, "--voxel-size", voxel,
         "--out", out / f"occlude_{tag}.ply", "--report", occ_json, "--mesh-every", 10])
    run(O3D + ["fuse-replica", "--input", renders, "--voxel-size", voxel, "--trunc-m", 4 * voxel,
               "--weight-threshold", 1.0, "--out-mesh", out / f"open3d_{tag}.ply", "--out-json", o3d_json])
    run([OCC, "eval", "--mesh", out / f"open3d_{tag}.ply", "--gt-mesh", gt, "--views", renders,
         "--threshold", voxel, "--report", o3d_eval])
    occ, o3d, ev = load(occ_json), load(o3d_json), load(o3d_eval)
    return {
        "scenario": f"Replica office0, {views} noise-free views 1200x680, {voxel * 100:.0f} cm",
        "occlude_accuracy_mean_mm": occ["accuracy_mean_m"] * 1e3,
        "open3d_accuracy_mean_mm": ev["accuracy_mean_m"] * 1e3,
        "occlude_completeness": occ["completeness"],
        "open3d_completeness": ev["completeness"],
        "occlude_fusion_p50_ms": occ["timings_ms"]["fusion"]["p50"],
        "open3d_fusion_p50_ms": o3d["timing_ms"]["per_frame_all"]["p50"],
        "occlude_bytes_per_m2": occ["voxel_bytes_per_m2"],
        "open3d_bytes_per_m2": o3d["memory"]["bytes_per_m2_active"],
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=50, help="7-Scenes frames (default 50)")
    ap.add_argument("--views", type=int, default=100, help="Replica rendered views (default 100)")
    ap.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    ap.add_argument("--skip-replica", action="store_true")
    a = ap.parse_args()
    if not OCC.exists():
        print(f"{OCC} missing: run `cargo build --release` first", file=sys.stderr)
        return 1
    if not DATA.is_dir():
        print(f"{DATA} missing: the shared data folder must sit beside the repository", file=sys.stderr)
        return 1
    a.out.mkdir(parents=True, exist_ok=True)
    rows = [seven_scenes(a.out, a.frames, v) for v in (0.01, 0.02)]
    if not a.skip_replica:
        renders = a.out / "replica_renders"
        run([OCC, "simulate", "--gt-mesh", DATA / "replica-office0" / "office0_mesh.ply",
             "--poses-from", DATA / "replica-office0", "--frames", a.views, "--stride", 20, "--out", renders])
        rows += [replica(a.out, a.views, v, renders) for v in (0.01, 0.02)]
    result = {"date": time.strftime("%Y-%m-%d"), "machine": f"{platform.node()} {platform.machine()}, "
              f"{subprocess.run(['nproc'], capture_output=True, text=True).stdout.strip()} cores", "rows": rows}
    (a.out / "compare.json").write_text(json.dumps(result, indent=2))
    print("\n| scenario | metric | Occlude | Open3D 0.20 | Open3D ÷ Occlude |\n|---|---|---|---|---|")
    for r in rows:
        for key in sorted({k[len("occlude_"):] for k in r if k.startswith("occlude_")}):
            o, p = r[f"occlude_{key}"], r.get(f"open3d_{key}")
            if p is None:
                continue
            ratio = p / o if o else float("nan")
            print(f"| {r['scenario']} | {key} | {o:.4g} | {p:.4g} | {ratio:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
