"""Conversions of ``(vertices, faces, normals)`` mesh tuples to other libraries' meshes.

Both imports are optional: occlude itself needs only numpy.
"""

import numpy as np


def _parts(mesh):
    vertices, faces, normals = mesh
    return np.asarray(vertices), np.asarray(faces), np.asarray(normals)


def to_trimesh(mesh):
    """``trimesh.Trimesh`` with the vertex normals, unprocessed (no merging or reordering)."""
    try:
        import trimesh
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("to_trimesh() needs trimesh: pip install trimesh") from e
    v, f, n = _parts(mesh)
    return trimesh.Trimesh(vertices=v, faces=f, vertex_normals=n, process=False)


def to_open3d(mesh):
    """``open3d.geometry.TriangleMesh`` with the vertex normals."""
    try:
        import open3d as o3d
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("to_open3d() needs Open3D: pip install open3d (or open3d-cpu)") from e
    v, f, n = _parts(mesh)
    m = o3d.geometry.TriangleMesh()
    m.vertices = o3d.utility.Vector3dVector(v.astype(np.float64))
    m.triangles = o3d.utility.Vector3iVector(f.astype(np.int32))
    m.vertex_normals = o3d.utility.Vector3dVector(n.astype(np.float64))
    return m
