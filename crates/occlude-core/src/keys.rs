//! Newtype keys for bricks, sectors and voxels. Never pass bare tuples around.

use glam::IVec3;

/// Voxels per brick edge (bricks are 8³ voxels, the unit of allocation).
pub const BRICK_SIDE: i32 = 8;
/// Voxels per brick.
pub const BRICK_VOXELS: usize = 512;

/// Integer coordinate of a brick: it covers global voxels `8*key .. 8*key + 7`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub struct BrickKey(pub IVec3);

/// Integer coordinate of a sector: it covers bricks `n*key .. n*key + n - 1`
/// for a sector of n³ bricks.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub struct SectorKey(pub IVec3);

/// Global integer voxel coordinate; the voxel centre sits at `index * voxel_size_m`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub struct VoxelIndex(pub IVec3);

macro_rules! ordered_by_xyz {
    ($($t:ty),*) => {$(
        impl Ord for $t {
            fn cmp(&self, o: &Self) -> std::cmp::Ordering {
                self.0.to_array().cmp(&o.0.to_array())
            }
        }
        impl PartialOrd for $t {
            fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
                Some(self.cmp(o))
            }
        }
    )*};
}
ordered_by_xyz!(BrickKey, SectorKey, VoxelIndex);

impl BrickKey {
    /// Brick containing a global voxel.
    #[inline]
    pub fn of_voxel(v: VoxelIndex) -> Self {
        BrickKey(v.0.div_euclid(IVec3::splat(BRICK_SIDE)))
    }
    /// The first (minimum) voxel of this brick.
    #[inline]
    pub fn origin_voxel(self) -> VoxelIndex {
        VoxelIndex(self.0 * BRICK_SIDE)
    }
    /// Sector containing this brick, for sectors of `sector_bricks`³ bricks.
    #[inline]
    pub fn sector(self, sector_bricks: i32) -> SectorKey {
        SectorKey(self.0.div_euclid(IVec3::splat(sector_bricks)))
    }
    /// Pack into 64 bits (21 bits per axis, two's complement) for fast hashing.
    #[inline]
    pub fn packed(self) -> u64 {
        const M: u64 = (1 << 21) - 1;
        ((self.0.x as u64) & M) | (((self.0.y as u64) & M) << 21) | (((self.0.z as u64) & M) << 42)
    }
}

impl SectorKey {
    /// First brick of the sector.
    #[inline]
    pub fn origin_brick(self, sector_bricks: i32) -> BrickKey {
        BrickKey(self.0 * sector_bricks)
    }
}

impl VoxelIndex {
    /// Voxel whose centre is nearest to a world point.
    #[inline]
    pub fn nearest(p: glam::Vec3, voxel_size_m: f32) -> Self {
        VoxelIndex((p / voxel_size_m).round().as_ivec3())
    }
}

/// Linear index of a voxel inside its brick (x fastest).
#[inline]
pub fn brick_local_index(x: usize, y: usize, z: usize) -> usize {
    x + 8 * (y + 8 * z)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn negative_coordinates_floor() {
        assert_eq!(BrickKey::of_voxel(VoxelIndex(IVec3::new(-1, 0, 8))).0, IVec3::new(-1, 0, 1));
        assert_eq!(BrickKey(IVec3::new(-1, -8, 7)).sector(8).0, IVec3::new(-1, -1, 0));
    }

    #[test]
    fn packing_is_injective_nearby() {
        let mut seen = std::collections::HashSet::new();
        for x in -3..3 {
            for y in -3..3 {
                for z in -3..3 {
                    assert!(seen.insert(BrickKey(IVec3::new(x, y, z)).packed()));
                }
            }
        }
    }
}
