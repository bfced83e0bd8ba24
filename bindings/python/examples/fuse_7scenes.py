"""Fuse 7-Scenes RedKitchen and save a PLY: python fuse_7scenes.py [DATA_DIR] [FRAMES] [OUT]."""
import sys, glob, numpy as np, occlude
from PIL import Image
data, n, out = (sys.argv[1:] + ["../shared/data/7scenes-redkitchen", "300", "redkitchen.ply"][len(sys.argv) - 1:])[:3]
K, recon = np.loadtxt(f"{data}/camera-intrinsics.txt"), occlude.Reconstruction(voxel_size=0.02)
for png in sorted(glob.glob(f"{data}/frame-*.depth.png"))[: int(n)]:
    pose = np.loadtxt(png.replace("depth.png", "pose.txt"))
    recon.integrate_depth(np.array(Image.open(png)), intrinsics=K, world_from_camera=pose, depth_scale=0.001)
recon.update_mesh()
recon.save_mesh(out)
print(out, recon.memory()["bricks"], "bricks,", recon.triangle_count, "triangles,", recon.timings()["fusion"])
