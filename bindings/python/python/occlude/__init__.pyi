"""Type stubs for occlude (the native module is ``occlude._occlude``)."""

import os
from typing import Dict, List, Literal, Optional, Sequence, Tuple, TypedDict, Union, overload

import numpy as np
import numpy.typing as npt

__version__: str

SectorKey = Tuple[int, int, int]
Mesh = Tuple[
    npt.NDArray[np.float32],  # vertices, Nx3, metres (world frame)
    npt.NDArray[np.uint32],  # faces, Mx3, counter-clockwise seen from free space
    npt.NDArray[np.float32],  # normals, Nx3, unit, pointing into free space
]
# (fx, fy, cx, cy), (width, height, fx, fy, cx, cy), a 3x3 K, or an object with
# width, height and intrinsic_matrix (Open3D's PinholeCameraIntrinsic)
IntrinsicsLike = Union[Sequence[float], npt.ArrayLike, object]
PoseCheck = Literal["warn", "error", "off"]
BackendChoice = Literal["auto", "cpu", "gpu"]  # auto: the GPU if usable, else the CPU

class IntegrateStats(TypedDict):
    valid: int
    invalid: int
    bricks_allocated: int
    bricks_visited: int
    bricks_changed: int
    allocate_ms: float
    integrate_ms: float
    converted: bool  # True when the input had to be converted to another dtype first
    copied: bool  # False when fused straight from the array's memory (C-contiguous, native dtype)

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
    pose_check: PoseCheck
    backend: BackendChoice  # as asked for; Reconstruction.backend says what runs
    adapter: Optional[str]  # adapter name substring as asked for

class RaycastResult(TypedDict):
    hit: npt.NDArray[np.bool_]  # N
    positions: npt.NDArray[np.float32]  # Nx3, metres; NaN where no hit
    normals: npt.NDArray[np.float32]  # Nx3, unit, into free space; NaN where no hit
    distances: npt.NDArray[np.float32]  # N, metres along the unit direction; NaN where no hit
    sectors: npt.NDArray[np.int32]  # Nx3 sector keys of the hits; 0 where no hit

class DistanceResult(TypedDict):
    known: npt.NDArray[np.bool_]  # N
    distances: npt.NDArray[np.float32]  # N, metres, positive in free space; NaN where unknown
    gradients: npt.NDArray[np.float32]  # Nx3, unit, away from the surface; NaN where unknown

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

class InvalidQuery(OccludeError):
    index: int  # the bad ray or point (only for those)

class IoError(OccludeError):
    path: str

class FormatError(OccludeError):
    what: str  # the file or "sector (x, y, z)"

class BackendError(OccludeError):
    backend: str

class PoseWarning(UserWarning): ...  # the depth agrees better with the poses inverted
class IntrinsicsWarning(UserWarning): ...  # principal point far from the array's centre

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
        pose_check: PoseCheck = "warn",
        backend: BackendChoice = "cpu",  # "gpu": BackendError when no adapter can be used
        adapter: Optional[str] = None,  # adapter name substring (GPU)
    ) -> None: ...
    def integrate_depth(
        self,
        depth: npt.ArrayLike,
        intrinsics: IntrinsicsLike,
        world_from_camera: npt.ArrayLike,
        depth_scale: Optional[float] = None,  # metres per unit (0.001 for mm): 1 / Open3D's
        *,
        timestamp: float = 0.0,
        camera_id: int = 0,
        image_size: Optional[Tuple[int, int]] = None,  # (width, height): checks the array
        colour: Optional[npt.NDArray[np.uint8]] = None,  # HxWx3 RGB registered to the depth
    ) -> IntegrateStats: ...
    def integrate_points(
        self, points: npt.ArrayLike, origin: npt.ArrayLike, *, timestamp: float = 0.0
    ) -> IntegrateStats: ...
    def update_mesh(self) -> MeshUpdate: ...
    def raycast(
        self,
        origins: npt.ArrayLike,  # Nx3, or one 3-vector shared by all rays
        directions: npt.ArrayLike,  # Nx3, any non-zero length
        *,
        max_distance: float = 10.0,  # metres
        min_weight: Optional[float] = None,  # default: min_weight_for_mesh
    ) -> RaycastResult: ...
    def distance(self, points: npt.ArrayLike, *, min_weight: Optional[float] = None) -> DistanceResult: ...
    @overload
    def mesh(
        self,
        *,
        lod_viewpoint: Optional[npt.ArrayLike] = None,
        lod_distances: Tuple[float, float] = (3.0, 6.0),
        colours: Literal[False] = False,
    ) -> Mesh: ...
    @overload
    def mesh(
        self,
        *,
        lod_viewpoint: Optional[npt.ArrayLike] = None,
        lod_distances: Tuple[float, float] = (3.0, 6.0),
        colours: Literal[True],
    ) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32], npt.NDArray[np.float32], npt.NDArray[np.uint8]]: ...
    def to_trimesh(self) -> "trimesh.Trimesh": ...  # type: ignore[name-defined]  # noqa: F821
    def to_open3d(self) -> "open3d.geometry.TriangleMesh": ...  # type: ignore[name-defined]  # noqa: F821
    def sector_mesh(self, key: SectorKey) -> Optional[Mesh]: ...
    def sector_keys(self) -> List[SectorKey]: ...
    def save_mesh(self, path: Union[str, os.PathLike[str]]) -> None: ...
    def save(self, path: Union[str, os.PathLike[str]]) -> "SaveReport": ...  # same format as Engine.save
    @staticmethod
    def load(
        path: Union[str, os.PathLike[str]],
        *,
        pose_check: PoseCheck = "warn",
        backend: BackendChoice = "cpu",
        adapter: Optional[str] = None,
    ) -> "Reconstruction": ...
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
    @property
    def backend(self) -> Literal["cpu", "gpu"]: ...  # what runs (after an "auto" fallback: "cpu")
    @property
    def fallback_reason(self) -> Optional[str]: ...  # why "auto" runs on the CPU

PathLike = Union[str, os.PathLike[str]]
Bounds = Tuple[Tuple[float, float, float], Tuple[float, float, float]]  # (min, max) corners, metres

class EngineConfig(TypedDict):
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
    dynamic: bool
    back_pressure: Literal["coalesce_per_camera", "drop_oldest"]
    queue_limit: int
    active_range: float
    range_hysteresis: float
    near_range: float
    ram_budget_mb: float
    gpu_budget_mb: float
    ram_cache_mb: float
    store_path: Optional[str]
    max_residency_moves_per_tick: int
    cost_ewma_alpha: float
    initial_mesh_ms_per_brick: float
    cost_model_learning: bool
    budget_margin: float
    slice_fusion: bool
    fusion_share: float
    fail_over_to_cpu: bool
    gpu_mirror_every_ticks: int  # host mirror of GPU sectors every N ticks (0 = off)
    lod: bool
    lod_distances: Tuple[float, float]
    lod_leave_factor: float
    backend: Literal["cpu", "gpu"]
    adapter: Optional[str]
    forbid_cpu_adapter: bool
    pose_check: PoseCheck

class EngineMemory(TypedDict):
    backend_host_bytes: int
    live_voxel_bytes: int  # host voxels (0 on the GPU backend)
    device_bytes: int
    device_voxel_bytes: int  # GPU voxels, not counted against the RAM budget
    mesh_bytes: int
    cold_ram_bytes: int
    disk_bytes: int
    store_pending_bytes: int
    queue_bytes: int
    mirror_bytes: int  # host mirror of GPU-resident sectors (compressed)
    accounted_ram_bytes: int  # what ram_budget_mb is enforced on
    resident_sectors: int
    ram_tier_sectors: int
    disk_tier_sectors: int

class LodStats(TypedDict):
    sectors: int
    triangles: int
    mesh_ms: float
    meshed: int
    triangles_meshed: int

class TickReport(TypedDict):
    tick: int
    budget_ms: float
    total_ms: float
    fuse_ms: float
    mesh_ms: float
    residency_ms: float
    mirror_ms: float  # host mirror point (readback + compression of changed GPU sectors)
    frames_fused: int  # frames completed (a time-sliced frame counts when its last slice is fused)
    frames_dropped: int  # by back-pressure since the previous tick (coalesced frames included)
    frames_queued: int
    frames_failed: int
    bricks_fused: int  # bricks integrated in slices of a time-sliced frame
    frame_in_progress: bool  # a frame is partly fused and continues next tick
    failed_over: bool  # the backend faulted and the engine moved to the CPU backend
    sectors_lost: int  # sectors lost in that move (only copy was on a lost device, not mirrored)
    sectors_recovered: int  # sectors restored from the host mirror in that move
    frames_lost: int  # bound on the frames the move lost (fused since the last mirror point)
    mirrored: int  # sectors copied to the host mirror this tick
    sectors_meshed: int
    bricks_meshed: int
    triangles_meshed: int
    sectors_deferred: int
    sectors_skipped: int
    predicted_mesh_ms: float
    mesh_ms_per_brick: float
    evicted: int
    evicted_for_budget: int
    restored: int
    spilled: int
    over_ram_budget: bool
    over_gpu_budget: bool
    events: int
    memory: EngineMemory
    lod: List[LodStats]  # levels 0, 1, 2
    errors: List[str]  # non-fatal problems (a frame the backend rejected, a store error...)

class EngineTotals(TypedDict):
    frames_fused: int
    frames_dropped: int
    frames_rejected: int
    evicted: int
    restored: int
    restored_verified: int
    spilled: int
    sectors_meshed: int
    fail_overs: int
    sectors_lost: int
    sectors_recovered: int
    frames_lost: int

class SaveReport(TypedDict):
    sectors: int
    bytes: int

class MeshEvent:
    kind: Literal["added", "updated", "removed"]
    key: SectorKey
    version: int  # strictly increasing per sector over the engine's life
    map_version: int
    lod: int
    bounds: Bounds
    triangles: int
    evicted: bool  # removed because the sector moved to the RAM / disk tier
    vertices: Optional[npt.NDArray[np.float32]]  # None for "removed"
    faces: Optional[npt.NDArray[np.uint32]]
    normals: Optional[npt.NDArray[np.float32]]
    @property
    def mesh(self) -> Optional[Mesh]: ...
    def to_trimesh(self) -> "trimesh.Trimesh": ...  # type: ignore[name-defined]  # noqa: F821  # ValueError if removed
    def to_open3d(self) -> "open3d.geometry.TriangleMesh": ...  # type: ignore[name-defined]  # noqa: F821

class Engine:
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
        dynamic: bool = False,
        back_pressure: Literal["coalesce_per_camera", "drop_oldest"] = "coalesce_per_camera",
        queue_limit: int = 2,
        active_range: float = 8.0,
        range_hysteresis: float = 1.0,
        near_range: float = 3.0,
        ram_budget_mb: float = 1024.0,
        gpu_budget_mb: float = 1024.0,
        ram_cache_mb: float = 64.0,
        store_path: Optional[PathLike] = None,
        max_residency_moves_per_tick: int = 16,
        cost_ewma_alpha: float = 0.25,
        initial_mesh_ms_per_brick: float = 0.02,
        cost_model_learning: bool = True,
        budget_margin: float = 0.1,
        slice_fusion: bool = True,
        fusion_share: float = 0.7,
        fail_over_to_cpu: bool = True,
        gpu_mirror_every_ticks: int = 8,
        lod: bool = False,
        lod_distances: Tuple[float, float] = (3.0, 6.0),
        lod_leave_factor: float = 0.9,
        backend: Literal["cpu", "gpu"] = "cpu",
        adapter: Optional[str] = None,
        forbid_cpu_adapter: bool = False,
        pose_check: PoseCheck = "warn",
    ) -> None: ...
    @staticmethod
    def load(
        path: PathLike,
        *,
        voxel_size: Optional[float] = None,  # None: from the file (map and fusion settings)
        sector_bricks: Optional[int] = None,
        truncation_voxels: Optional[float] = None,
        max_weight: Optional[float] = None,
        min_weight_for_mesh: Optional[float] = None,
        max_depth: Optional[float] = None,
        min_depth: Optional[float] = None,
        depth_weighting: Optional[bool] = None,
        allocation_stride: Optional[int] = None,
        carve_weight: Optional[float] = None,
        dynamic: Optional[bool] = None,
        back_pressure: Literal["coalesce_per_camera", "drop_oldest"] = "coalesce_per_camera",
        queue_limit: int = 2,
        active_range: float = 8.0,
        range_hysteresis: float = 1.0,
        near_range: float = 3.0,
        ram_budget_mb: float = 1024.0,
        gpu_budget_mb: float = 1024.0,
        ram_cache_mb: float = 64.0,
        store_path: Optional[PathLike] = None,
        max_residency_moves_per_tick: int = 16,
        cost_ewma_alpha: float = 0.25,
        initial_mesh_ms_per_brick: float = 0.02,
        cost_model_learning: bool = True,
        budget_margin: float = 0.1,
        slice_fusion: bool = True,
        fusion_share: float = 0.7,
        fail_over_to_cpu: bool = True,
        gpu_mirror_every_ticks: int = 8,
        lod: bool = False,
        lod_distances: Tuple[float, float] = (3.0, 6.0),
        lod_leave_factor: float = 0.9,
        backend: Literal["cpu", "gpu"] = "cpu",
        adapter: Optional[str] = None,
        forbid_cpu_adapter: bool = False,
        pose_check: PoseCheck = "warn",
    ) -> "Engine": ...
    @staticmethod
    def defaults() -> EngineConfig: ...
    def config(self) -> EngineConfig: ...
    def submit_depth(
        self,
        depth: npt.ArrayLike,
        intrinsics: IntrinsicsLike,
        world_from_camera: npt.ArrayLike,
        depth_scale: Optional[float] = None,
        *,
        camera_id: int = 0,
        timestamp: float = 0.0,
        image_size: Optional[Tuple[int, int]] = None,
    ) -> None: ...
    def submit_points(
        self, points: npt.ArrayLike, origin: npt.ArrayLike, *, camera_id: int = 0, timestamp: float = 0.0
    ) -> None: ...
    def close(self) -> None: ...  # finishes the store's writes; later calls raise OccludeError
    @property
    def closed(self) -> bool: ...
    def __enter__(self) -> "Engine": ...
    def __exit__(self, *exc: object) -> bool: ...
    def to_trimesh(self) -> "trimesh.Trimesh": ...  # type: ignore[name-defined]  # noqa: F821
    def to_open3d(self) -> "open3d.geometry.TriangleMesh": ...  # type: ignore[name-defined]  # noqa: F821
    def set_camera(
        self,
        camera_id: int,
        *,
        intrinsics: IntrinsicsLike,
        image_size: Tuple[int, int],  # (width, height)
        world_from_camera: npt.ArrayLike,
        far: Optional[float] = None,
    ) -> None: ...
    def remove_camera(self, camera_id: int) -> None: ...
    def tick(self, budget_ms: float = ...) -> TickReport: ...  # default math.inf: all queued work
    def drain_events(self) -> List[MeshEvent]: ...
    def merged_mesh(self) -> Mesh: ...
    def sector_mesh(self, key: SectorKey) -> Optional[Mesh]: ...
    def meshed_sectors(self) -> List[SectorKey]: ...
    def cold_sectors(self) -> List[SectorKey]: ...
    def export(self, path: PathLike) -> None: ...
    def save(self, path: PathLike) -> SaveReport: ...
    def memory(self) -> EngineMemory: ...
    def totals(self) -> EngineTotals: ...
    def tick_timings(self) -> StageTiming: ...
    def content_digest(self) -> int: ...
    @property
    def backend(self) -> Literal["cpu", "gpu"]: ...
    @property
    def fallback_reason(self) -> Optional[str]: ...
    @property
    def ticks(self) -> int: ...
    @property
    def queued(self) -> int: ...
    @property
    def voxel_size(self) -> float: ...

from .client import Client as Client, ClientError as ClientError

__all__: List[str]
