"""Fuse 7-Scenes RedKitchen and save a PLY.

    python fuse_7scenes.py [DATA_DIR] [FRAMES] [OUT]

DATA_DIR defaults to $OCCLUDE_DATA/7scenes-redkitchen, else the repository's
../shared/data/7scenes-redkitchen (found from this file, so any working directory works).
"""
import glob
import os
import pathlib
import sys

import numpy as np
import occlude
from PIL import Image


def default_data():
    root = os.environ.get("OCCLUDE_DATA") or pathlib.Path(__file__).resolve().parents[3].parent / "shared" / "data"
    return pathlib.Path(root) / "7scenes-redkitchen"


def progress(items, what):
    """tqdm's bar when it is installed, else a one-line counter on stderr."""
    try:
        from tqdm import tqdm

        yield from tqdm(items, desc=what, unit="frame")
        return
    except ImportError:
        pass
    n = len(items)
    for i, item in enumerate(items, 1):
        yield item
        if i == n or i % 10 == 0:
            sys.stderr.write(f"\r{what}: {i}/{n} frames")
            sys.stderr.flush()
    sys.stderr.write("\n")


def main():
    args = sys.argv[1:]
    data = pathlib.Path(args[0]) if args else default_data()
    n = int(args[1]) if len(args) > 1 else 300
    out = args[2] if len(args) > 2 else "redkitchen.ply"
    frames = sorted(glob.glob(str(data / "frame-*.depth.png")))[:n]
    if not frames:
        sys.exit(f"no 7-Scenes frames (frame-*.depth.png) in {data}: pass DATA_DIR or set OCCLUDE_DATA")
    K = np.loadtxt(data / "camera-intrinsics.txt")
    recon = occlude.Reconstruction(voxel_size=0.02)
    for png in progress(frames, "fusing"):
        pose = np.loadtxt(png.replace("depth.png", "pose.txt"))
        recon.integrate_depth(np.array(Image.open(png)), K, pose, 0.001)
    recon.update_mesh()
    recon.save_mesh(out)
    print(out, recon.memory()["bricks"], "bricks,", recon.triangle_count, "triangles,", recon.timings()["fusion"])


if __name__ == "__main__":
    main()
