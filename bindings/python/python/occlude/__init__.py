"""Occlude: real-time TSDF reconstruction for AR occlusion.

Depth frames (numpy HxW ``uint16`` + ``depth_scale`` or ``float32`` metres) and point
clouds (Nx3) in; a crack-free triangle mesh (numpy arrays, or a PLY/OBJ/GLB file) out.
``Reconstruction`` fuses and meshes on request; ``Engine`` is the real-time front end
(queued input, ``tick(budget_ms)``, mesh events, memory budgets, save/load).
Poses are ``world_from_camera`` 4x4 rigid transforms; the camera frame is OpenCV's
(x right, y down, z forward) and depth is z-depth.
"""

from ._occlude import (
    BackendError,
    BufferSizeError,
    IntrinsicsWarning,
    PoseWarning,
    Engine,
    FormatError,
    InvalidConfig,
    InvalidIntrinsics,
    InvalidPointCloud,
    InvalidPose,
    InvalidQuery,
    IoError,
    MeshEvent,
    NoValidDepth,
    OccludeError,
    Reconstruction,
    __version__,
)
# The pure-Python device client of `occlude serve --ingest` (see client.py).
from .client import Client, ClientError

__all__ = [
    "Reconstruction",
    "Engine",
    "MeshEvent",
    "OccludeError",
    "InvalidPose",
    "InvalidIntrinsics",
    "BufferSizeError",
    "NoValidDepth",
    "InvalidConfig",
    "InvalidPointCloud",
    "InvalidQuery",
    "IoError",
    "FormatError",
    "BackendError",
    "PoseWarning",
    "IntrinsicsWarning",
    "__version__",
]
