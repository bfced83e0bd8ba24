"""Synthetic depth images and poses shared by the tests (all numpy, no data files)."""

import numpy as np
import pytest

W, H = 160, 120
K = (120.0, 120.0, (W - 1) / 2.0, (H - 1) / 2.0)  # fx, fy, cx, cy


def rays(k=K, w=W, h=H):
    """Camera-frame ray directions with z = 1 for every pixel, shape HxWx3."""
    fx, fy, cx, cy = k
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    return np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], axis=-1)


def look_at(eye, target, up=(0.0, 1.0, 0.0)):
    """world_from_camera for an OpenCV camera (x right, y down, z forward)."""
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = x, y, z, eye
    return m


def plane_depth(pose, normal, offset):
    """z-depth of the world plane normal . p = offset seen from `pose`."""
    r = rays() @ pose[:3, :3].T  # world-frame ray directions (camera z = 1)
    o = pose[:3, 3]
    t = (offset - normal @ o) / (r @ normal)
    return np.where(t > 0, t, 0.0).astype(np.float32)


def sphere_depth(pose, centre, radius):
    """z-depth of a world sphere seen from `pose` (0 where the ray misses)."""
    r = rays() @ pose[:3, :3].T
    oc = pose[:3, 3] - np.asarray(centre)
    a = np.einsum("ijk,ijk->ij", r, r)
    b = 2.0 * (r @ oc)
    c = oc @ oc - radius * radius
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    return np.where((disc > 0) & (t > 0), t, 0.0).astype(np.float32)


@pytest.fixture
def wall():
    """(depth, pose): a camera 1.2 m from the wall z = 0.3, looking at it obliquely."""
    pose = look_at((0.2, -0.1, -0.9), (0.0, 0.0, 0.3))
    n = np.array([0.0, 0.0, 1.0])
    return plane_depth(pose, n, 0.3), pose
