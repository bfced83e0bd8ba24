//! `Engine(...)` keyword arguments: parsed and checked into an `EngineConfig`, and the
//! config given back as a dict keyed by the same names.

use super::*;

pub(super) fn mib_to_bytes(mb: f64, what: &str) -> PyResult<usize> {
    if !(mb.is_finite() && mb >= 0.0 && mb * MIB < usize::MAX as f64) {
        return Err(InvalidConfig::new_err(format!("invalid engine config: {what} must be finite and >= 0, got {mb}")));
    }
    Ok((mb * MIB).round() as usize)
}

/// Keyword arguments of `Engine(...)` / `Engine.load(...)`. Map and fusion fields are
/// `None` where `load` takes them from the map file.
pub(super) struct Kw {
    pub(super) voxel_size: Option<f32>,
    pub(super) sector_bricks: Option<i32>,
    pub(super) truncation_voxels: Option<f32>,
    pub(super) max_weight: Option<f32>,
    pub(super) min_weight_for_mesh: Option<f32>,
    pub(super) max_depth: Option<f32>,
    pub(super) min_depth: Option<f32>,
    pub(super) depth_weighting: Option<bool>,
    pub(super) allocation_stride: Option<u32>,
    pub(super) carve_weight: Option<f32>,
    pub(super) dynamic: Option<bool>,
    pub(super) back_pressure: String,
    pub(super) queue_limit: usize,
    pub(super) active_range: f32,
    pub(super) range_hysteresis: f32,
    pub(super) near_range: f32,
    pub(super) ram_budget_mb: f64,
    pub(super) gpu_budget_mb: f64,
    pub(super) ram_cache_mb: f64,
    pub(super) store_path: Option<PathBuf>,
    pub(super) max_residency_moves_per_tick: usize,
    pub(super) cost_ewma_alpha: f64,
    pub(super) initial_mesh_ms_per_brick: f64,
    pub(super) cost_model_learning: bool,
    pub(super) budget_margin: f64,
    pub(super) slice_fusion: bool,
    pub(super) fusion_share: f64,
    pub(super) fail_over_to_cpu: bool,
    pub(super) gpu_mirror_every_ticks: u32,
    pub(super) lod: bool,
    pub(super) lod_distances: (f32, f32),
    pub(super) lod_leave_factor: f32,
    pub(super) backend: String,
    pub(super) adapter: Option<String>,
    pub(super) forbid_cpu_adapter: bool,
    pub(super) pose_check: PoseCheckMode,
}

impl Kw {
    /// The engine config: `base` map and fusion configs overridden by the given fields.
    #[allow(clippy::needless_update)]
    pub(super) fn config(&self, map: MapConfig, fusion: FusionConfig) -> PyResult<EngineConfig> {
        let map = MapConfig {
            voxel_size_m: self.voxel_size.unwrap_or(map.voxel_size_m),
            sector_bricks: self.sector_bricks.unwrap_or(map.sector_bricks),
        };
        let fusion = FusionConfig {
            truncation_voxels: self.truncation_voxels.unwrap_or(fusion.truncation_voxels),
            max_weight: self.max_weight.unwrap_or(fusion.max_weight),
            min_weight_for_mesh: self.min_weight_for_mesh.unwrap_or(fusion.min_weight_for_mesh),
            max_depth_m: self.max_depth.unwrap_or(fusion.max_depth_m),
            min_depth_m: self.min_depth.unwrap_or(fusion.min_depth_m),
            weighting: match self.depth_weighting {
                Some(true) => Weighting::InverseDepthSquared,
                Some(false) => Weighting::Constant,
                None => fusion.weighting,
            },
            allocation_stride_px: self.allocation_stride.unwrap_or(fusion.allocation_stride_px),
            carve_weight: self.carve_weight.unwrap_or(fusion.carve_weight),
            normal_band_min_cos: fusion.normal_band_min_cos,
            dynamic: match self.dynamic {
                Some(true) => DynamicConfig::on(),
                Some(false) => DynamicConfig::default(),
                None => fusion.dynamic,
            },
        };
        let back_pressure = match self.back_pressure.as_str() {
            "coalesce_per_camera" => BackPressure::CoalescePerCamera { per_camera: self.queue_limit },
            "drop_oldest" => BackPressure::DropOldest { capacity: self.queue_limit },
            other => {
                return Err(InvalidConfig::new_err(format!(
                    "invalid engine config: back_pressure must be \"coalesce_per_camera\" or \"drop_oldest\", got {other:?}"
                )))
            }
        };
        let lod = self.lod.then_some(LodConfig {
            distances_m: [self.lod_distances.0, self.lod_distances.1],
            leave_factor: self.lod_leave_factor,
        });
        Ok(EngineConfig {
            map,
            fusion,
            back_pressure,
            active_range_m: self.active_range,
            range_hysteresis_m: self.range_hysteresis,
            near_range_m: self.near_range,
            ram_budget_bytes: mib_to_bytes(self.ram_budget_mb, "ram_budget_mb")?,
            gpu_budget_bytes: mib_to_bytes(self.gpu_budget_mb, "gpu_budget_mb")?,
            lod,
            ram_cache_bytes: mib_to_bytes(self.ram_cache_mb, "ram_cache_mb")?,
            store_path: self.store_path.clone(),
            max_residency_moves_per_tick: self.max_residency_moves_per_tick,
            cost_ewma_alpha: self.cost_ewma_alpha,
            initial_mesh_ms_per_brick: self.initial_mesh_ms_per_brick,
            cost_model_learning: self.cost_model_learning,
            budget_margin: self.budget_margin,
            slice_fusion: self.slice_fusion,
            fusion_share: self.fusion_share,
            fail_over_to_cpu: self.fail_over_to_cpu,
            gpu_mirror_every_ticks: self.gpu_mirror_every_ticks,
            // Fields added to the Rust config later take their Rust defaults until they get a
            // keyword (tests/test_engine.py lists every Rust field and fails on new ones).
            ..EngineConfig::default()
        })
    }

    /// Whether every map and fusion field is given (no map file header needed).
    pub(super) fn map_fusion_complete(&self) -> bool {
        self.voxel_size.is_some()
            && self.sector_bricks.is_some()
            && self.truncation_voxels.is_some()
            && self.max_weight.is_some()
            && self.min_weight_for_mesh.is_some()
            && self.max_depth.is_some()
            && self.min_depth.is_some()
            && self.depth_weighting.is_some()
            && self.allocation_stride.is_some()
            && self.carve_weight.is_some()
            && self.dynamic.is_some()
    }

    pub(super) fn gpu(&self) -> PyResult<Option<DeviceConfig>> {
        match self.backend.as_str() {
            "cpu" => Ok(None),
            "gpu" => Ok(Some(DeviceConfig {
                adapter: self.adapter.clone(),
                forbid_cpu_adapter: self.forbid_cpu_adapter,
                ..Default::default()
            })),
            other => Err(InvalidConfig::new_err(format!(
                "invalid engine config: backend must be \"cpu\" or \"gpu\", got {other:?}"
            ))),
        }
    }
}

/// The config as a dict keyed by the constructor's keyword names.
pub(super) fn config_dict<'py>(
    py: Python<'py>,
    c: &EngineConfig,
    backend: &str,
    device: &DeviceConfig,
    pose_check: PoseCheckMode,
) -> PyResult<Bound<'py, PyDict>> {
    let d = PyDict::new(py);
    d.set_item("pose_check", pose_check.name())?;
    let (m, f) = (&c.map, &c.fusion);
    map_fusion_items(&d, m, f)?;
    d.set_item("dynamic", f.dynamic.enabled())?;
    let (bp, limit) = match c.back_pressure {
        BackPressure::CoalescePerCamera { per_camera } => ("coalesce_per_camera", per_camera),
        BackPressure::DropOldest { capacity } => ("drop_oldest", capacity),
    };
    d.set_item("back_pressure", bp)?;
    d.set_item("queue_limit", limit)?;
    d.set_item("active_range", c.active_range_m)?;
    d.set_item("range_hysteresis", c.range_hysteresis_m)?;
    d.set_item("near_range", c.near_range_m)?;
    d.set_item("ram_budget_mb", c.ram_budget_bytes as f64 / MIB)?;
    d.set_item("gpu_budget_mb", c.gpu_budget_bytes as f64 / MIB)?;
    d.set_item("ram_cache_mb", c.ram_cache_bytes as f64 / MIB)?;
    d.set_item("store_path", c.store_path.as_ref().map(|p| p.display().to_string()))?;
    d.set_item("max_residency_moves_per_tick", c.max_residency_moves_per_tick)?;
    d.set_item("cost_ewma_alpha", c.cost_ewma_alpha)?;
    d.set_item("initial_mesh_ms_per_brick", c.initial_mesh_ms_per_brick)?;
    d.set_item("cost_model_learning", c.cost_model_learning)?;
    d.set_item("budget_margin", c.budget_margin)?;
    d.set_item("slice_fusion", c.slice_fusion)?;
    d.set_item("fusion_share", c.fusion_share)?;
    d.set_item("fail_over_to_cpu", c.fail_over_to_cpu)?;
    d.set_item("gpu_mirror_every_ticks", c.gpu_mirror_every_ticks)?;
    let lod = c.lod.unwrap_or_default();
    d.set_item("lod", c.lod.is_some())?;
    d.set_item("lod_distances", (lod.distances_m[0], lod.distances_m[1]))?;
    d.set_item("lod_leave_factor", lod.leave_factor)?;
    d.set_item("backend", backend)?;
    d.set_item("adapter", device.adapter.clone())?;
    d.set_item("forbid_cpu_adapter", device.forbid_cpu_adapter)?;
    Ok(d)
}
