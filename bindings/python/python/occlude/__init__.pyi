"""Type stubs for occlude (the native module is ``occlude._occlude``)."""

import os
from typing import Dict, List, Optional, Sequence, Tuple, TypedDict, Union

import numpy as np
import numpy.typing as npt

__version__: str

SectorKey = Tuple[int, int, int]
Mesh = Tuple[
    npt.NDArray[np.float32],  # vertices, Nx3, metres (world frame)
    npt.NDArray[np.uint32],  # faces, Mx3, counter-clockwise seen from free space
    npt.NDArray[np.float32],  # normals, Nx3, unit, pointing into free space
]
IntrinsicsLike = Union[Sequence[float], npt.ArrayLike]  # (fx, fy, cx, cy) or 3x3 K

class IntegrateStats(TypedDict):
    valid: int
    invalid: int
    bricks_allocated: int
    bricks_visited: int
    bricks_changed: int
    allocate_ms: float
    integrate_ms: float
    converted: bool  # True when the input had to be converted to another dtype first

class MeshUpdate(TypedDict):
    updated: List[SectorKey]
    removed: List[SectorKey]
    ms: float

class Memory(TypedDict):
    voxels_bytes: int
    live_voxels_bytes: int
    mesh_bytes: int
    overhead_bytes: int
    total_bytes: int
    bricks: int
    sectors: int

class StageTiming(TypedDict):
    p50: float
    p95: float
    p99: float
    max: float
    count: int

class Config(TypedDict):
    voxel_size: float
    sector_bricks: int
    truncation_voxels: float
    max_weight: float
    min_weight_for_mesh: float
    max_depth: float
    min_depth: float
    depth_weighting: bool
    allocation_stride: int
    carve_weight: float

class OccludeError(Exception): ...
class InvalidPose(OccludeError): ...
class InvalidIntrinsics(OccludeError): ...

class BufferSizeError(OccludeError):
    what: str
    got: int
    expected: int

class NoValidDepth(OccludeError):
    pixels: int

class InvalidConfig(OccludeError): ...
class InvalidPointCloud(OccludeError): ...

class IoError(OccludeError):
    path: str

class Reconstruction:
    def __init__(
        self,
        *,
        voxel_size: float = 0.02,
        sector_bricks: int = 8,
        truncation_voxels: float = 4.0,
        max_weight: float = 64.0,
        min_weight_for_mesh: float = 1.0,
        max_depth: float = 5.0,
        min_depth: float = 0.1,
        depth_weighting: bool = False,
        allocation_stride: int = 4,
        carve_weight: float = 0.0,
    ) -> None: ...
    def integrate_depth(
        self,
        depth: npt.ArrayLike,
        *,
        intrinsics: IntrinsicsLike,
        world_from_camera: npt.ArrayLike,
        depth_scale: Optional[float] = None,
        timestamp: float = 0.0,
        camera_id: int = 0,
    ) -> IntegrateStats: ...
    def integrate_points(
        self, points: npt.ArrayLike, *, origin: npt.ArrayLike, timestamp: float = 0.0
    ) -> IntegrateStats: ...
    def update_mesh(self) -> MeshUpdate: ...
    def mesh(self) -> Mesh: ...
    def sector_mesh(self, key: SectorKey) -> Optional[Mesh]: ...
    def sector_keys(self) -> List[SectorKey]: ...
    def save_mesh(self, path: Union[str, os.PathLike[str]]) -> None: ...
    def memory(self) -> Memory: ...
    def timings(self) -> Dict[str, StageTiming]: ...
    def content_digest(self) -> int: ...
    def config(self) -> Config: ...
    @property
    def brick_count(self) -> int: ...
    @property
    def frames(self) -> int: ...
    @property
    def triangle_count(self) -> int: ...
    @property
    def voxel_size(self) -> float: ...

__all__: List[str]
