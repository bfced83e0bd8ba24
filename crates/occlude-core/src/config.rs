//! Configuration with units in the names and documented defaults. Validated once, when
//! a map or integrator is built from it.

use crate::error::{Error, Result};

/// Geometry of the sparse map.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MapConfig {
    /// Edge length of one voxel, metres. Default 0.02 (2 cm); 0.01 and 0.005 are supported.
    pub voxel_size_m: f32,
    /// Sector edge in bricks (a sector is `sector_bricks`³ bricks of 8³ voxels). Default 8.
    pub sector_bricks: i32,
}

impl Default for MapConfig {
    fn default() -> Self {
        MapConfig { voxel_size_m: 0.02, sector_bricks: 8 }
    }
}

impl MapConfig {
    /// With a given voxel size, other fields default.
    pub fn with_voxel_size(voxel_size_m: f32) -> Self {
        MapConfig { voxel_size_m, ..Default::default() }
    }
    /// Brick edge length in metres (8 voxels).
    pub fn brick_size_m(&self) -> f32 {
        self.voxel_size_m * crate::keys::BRICK_SIDE as f32
    }
    /// Check ranges.
    pub fn validate(&self) -> Result<()> {
        if !(self.voxel_size_m.is_finite() && self.voxel_size_m >= 0.001 && self.voxel_size_m <= 1.0) {
            return Err(Error::InvalidConfig(format!(
                "voxel_size_m must be in [0.001, 1.0] m, got {}",
                self.voxel_size_m
            )));
        }
        if !(1..=32).contains(&self.sector_bricks) {
            return Err(Error::InvalidConfig(format!("sector_bricks must be in 1..=32, got {}", self.sector_bricks)));
        }
        Ok(())
    }
}

/// How much one observation counts.
#[derive(Copy, Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Weighting {
    /// Every observation has weight 1.
    Constant,
    /// Weight 1/z² relative to 1 m (clamped to [0.05, 4]): near measurements, which are
    /// less noisy on structured-light and ToF sensors, count more.
    InverseDepthSquared,
}

/// TSDF fusion parameters.
#[derive(Copy, Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FusionConfig {
    /// Truncation distance in voxels (the band is ±truncation around the surface). Default 4.
    pub truncation_voxels: f32,
    /// Weight cap; older data then acts as a running window. Default 64.
    pub max_weight: f32,
    /// Voxels with less accumulated weight give no triangles. Default 1.0 (one observation).
    pub min_weight_for_mesh: f32,
    /// Depths beyond this are treated as invalid, metres. Default 5.0.
    pub max_depth_m: f32,
    /// Depths below this are treated as invalid, metres. Default 0.1.
    pub min_depth_m: f32,
    /// Observation weighting. Default [`Weighting::Constant`].
    pub weighting: Weighting,
    /// Brick allocation casts the truncation band of every n-th pixel in x and y.
    /// Bricks are 8 voxels wide, so 2–4 finds them all at normal ranges. Default 4.
    pub allocation_stride_px: u32,
    /// Space carving: voxels observed in free space (in front of the band) lose this much
    /// weight per observation, so surfaces that are no longer there fade. Existing bricks
    /// along the free-space part of each ray are visited too. 0 disables. Default 0.
    pub carve_weight: f32,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            truncation_voxels: 4.0,
            max_weight: 64.0,
            min_weight_for_mesh: 1.0,
            max_depth_m: 5.0,
            min_depth_m: 0.1,
            weighting: Weighting::Constant,
            allocation_stride_px: 4,
            carve_weight: 0.0,
        }
    }
}

/// Largest weight representable in the packed voxel (u16 in 8.8 fixed point).
pub const MAX_REPRESENTABLE_WEIGHT: f32 = 255.0;

impl FusionConfig {
    /// Truncation distance in metres for a map.
    pub fn truncation_m(&self, map: &MapConfig) -> f32 {
        self.truncation_voxels * map.voxel_size_m
    }
    /// Check ranges.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::InvalidConfig(m));
        if !(self.truncation_voxels.is_finite() && self.truncation_voxels >= 1.0 && self.truncation_voxels <= 32.0) {
            return bad(format!("truncation_voxels must be in [1, 32], got {}", self.truncation_voxels));
        }
        if !(self.max_weight.is_finite() && self.max_weight >= 1.0 && self.max_weight <= MAX_REPRESENTABLE_WEIGHT) {
            return bad(format!("max_weight must be in [1, 255], got {}", self.max_weight));
        }
        if !(self.min_weight_for_mesh.is_finite() && self.min_weight_for_mesh >= 0.0) {
            return bad(format!("min_weight_for_mesh must be >= 0, got {}", self.min_weight_for_mesh));
        }
        if !(self.min_depth_m.is_finite() && self.min_depth_m >= 0.0 && self.max_depth_m > self.min_depth_m) {
            return bad(format!(
                "need 0 <= min_depth_m < max_depth_m, got {} and {}",
                self.min_depth_m, self.max_depth_m
            ));
        }
        if !(1..=64).contains(&self.allocation_stride_px) {
            return bad(format!("allocation_stride_px must be in 1..=64, got {}", self.allocation_stride_px));
        }
        if !(self.carve_weight.is_finite() && self.carve_weight >= 0.0) {
            return bad(format!("carve_weight must be >= 0, got {}", self.carve_weight));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_validate() {
        MapConfig::default().validate().unwrap();
        FusionConfig::default().validate().unwrap();
        assert!((FusionConfig::default().truncation_m(&MapConfig::default()) - 0.08).abs() < 1e-6);
    }

    #[test]
    fn out_of_range_rejected() {
        assert!(MapConfig::with_voxel_size(0.0).validate().is_err());
        assert!(FusionConfig { max_weight: 1000.0, ..Default::default() }.validate().is_err());
        assert!(FusionConfig { allocation_stride_px: 0, ..Default::default() }.validate().is_err());
    }
}
