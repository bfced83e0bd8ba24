//! The TSDF pyramid around one sector, kept sparse: the samples of each level are held
//! in blocks of one brick (level 1: 4³ samples, level 2: 2³), computed from the map the
//! first time a sample of the block is read. A coarse sector therefore costs work in
//! proportion to the bricks near its surface, as level 0 does, instead of a dense pass
//! over its whole box. Every sample is a pure function of its position and the map, so
//! two sectors reading the same point get the same bits.

use crate::keys::{BrickKey, SectorKey, BRICK_SIDE};
use crate::map::TsdfMap;
use crate::voxel;
use glam::IVec3;

/// Brick margins of the tables around the sector. Level-2 samples are read up to one
/// brick out (cell corners on the far faces, normals 4 voxels further); their level-1
/// inputs reach 2 voxels below that brick (so two bricks out), and level-1 blocks read
/// level 0 one voxel below their brick (three out). Blocks beyond a margin are computed
/// without being kept.
const SLOT_MARGIN: i32 = 3;
const MARGIN: [i32; 3] = [0, 2, 1];

const UNKNOWN: u32 = u32::MAX;
const NOT_ALLOCATED: u32 = u32::MAX - 1;

/// Samples per block at level 1 and 2 (values, then as many weights).
const LEN: [usize; 3] = [0, 64, 8];

/// The reused storage of a [`Pyramid`] (kept per thread by the mesher).
#[derive(Debug, Default)]
pub(super) struct Buffers {
    /// Slot of each brick in the slot region, [`UNKNOWN`] until looked up.
    slots: Vec<u32>,
    /// Offset of each brick's block in `pool[level]`, per level 1 and 2.
    table: [Vec<u32>; 3],
    pool: [Vec<f32>; 3],
}

/// The TSDF pyramid around one sector (see the module docs of [`crate::lod`] for the
/// definition), values in normalised TSDF units, NaN where invalid.
#[derive(Debug)]
pub struct Pyramid<'m> {
    map: &'m TsdfMap,
    /// The sector's first voxel and first brick (global).
    origin: IVec3,
    first_brick: IVec3,
    side: i32,
    /// Sector edge in bricks.
    nb: i32,
    min_raw: u32,
    buf: Buffers,
}

#[inline]
fn table_index(l: IVec3, n: i32) -> Option<usize> {
    (l.min_element() >= 0 && l.max_element() < n).then(|| (l.x + n * (l.y + n * l.z)) as usize)
}

/// Index of a block neighbour `b + d`, `d ∈ {−1, 0}³`.
#[inline]
fn low_index(d: IVec3) -> usize {
    ((d.x + 1) + 2 * (d.y + 1) + 4 * (d.z + 1)) as usize
}

const LOW: [IVec3; 8] = {
    let mut v = [IVec3::ZERO; 8];
    let mut i = 0;
    while i < 8 {
        v[i] = IVec3::new((i & 1) as i32 - 1, ((i >> 1) & 1) as i32 - 1, ((i >> 2) & 1) as i32 - 1);
        i += 1;
    }
    v
};

/// One tent pass (1, 2, 1) in the order the definition fixes: `(a + 2b) + c`.
#[inline(always)]
fn tent(a: f32, b: f32, c: f32) -> f32 {
    a + 2.0 * b + c
}

impl<'m> Pyramid<'m> {
    /// Build levels 0..=`levels` around sector `key` from the map: every block the
    /// sector's meshing can read is computed (tools and tests; the mesher computes only
    /// the blocks it reads).
    pub fn build(map: &'m TsdfMap, key: SectorKey, levels: u8, min_weight_for_mesh: f32) -> Self {
        let mut p = Pyramid::with_buffers(map, key, min_weight_for_mesh, Buffers::default());
        for level in 1..=levels.min(2) {
            let m = MARGIN[level as usize];
            for z in -m..p.nb + m {
                for y in -m..p.nb + m {
                    for x in -m..p.nb + m {
                        p.block(level, p.first_brick + IVec3::new(x, y, z));
                    }
                }
            }
        }
        p
    }

    pub(super) fn with_buffers(map: &'m TsdfMap, key: SectorKey, min_weight_for_mesh: f32, mut buf: Buffers) -> Self {
        let nb = map.config().sector_bricks;
        let first_brick = key.origin_brick(nb).0;
        let region = |m: i32| ((nb + 2 * m) * (nb + 2 * m) * (nb + 2 * m)) as usize;
        buf.slots.clear();
        buf.slots.resize(region(SLOT_MARGIN), UNKNOWN);
        for (level, &m) in MARGIN.iter().enumerate().skip(1) {
            buf.table[level].clear();
            buf.table[level].resize(region(m), UNKNOWN);
            buf.pool[level].clear();
        }
        Pyramid {
            map,
            origin: first_brick * BRICK_SIDE,
            first_brick,
            side: nb * BRICK_SIDE,
            nb,
            min_raw: ((min_weight_for_mesh * voxel::WEIGHT_SCALE).ceil() as u32).max(1),
            buf,
        }
    }

    pub(super) fn into_buffers(self) -> Buffers {
        self.buf
    }

    /// Raw weight threshold of a valid voxel.
    pub(super) fn min_raw(&self) -> u32 {
        self.min_raw
    }

    /// The sector's first voxel (global voxel coordinates).
    pub fn origin(&self) -> IVec3 {
        self.origin
    }
    /// Voxels per sector edge.
    pub fn side(&self) -> i32 {
        self.side
    }

    /// Value at level `level` at local voxel coordinate `q` (relative to the sector's
    /// first voxel); NaN where invalid or off the level's lattice.
    pub fn value(&self, level: u8, q: IVec3) -> f32 {
        self.read(level, q).0
    }
    /// Weight (in 1/256 observation units, as stored) at level `level`, 0 where invalid.
    pub fn weight(&self, level: u8, q: IVec3) -> f32 {
        self.read(level, q).1
    }

    /// Value at level `level`, local `q`, computing (and keeping) its block if needed.
    #[inline]
    pub(super) fn sample(&mut self, level: u8, q: IVec3) -> f32 {
        let g = self.origin + q;
        if level == 0 {
            let b = g >> 3;
            self.cache_slot(b);
            return self.voxel(g).map_or(f32::NAN, |(v, _)| v);
        }
        let m = (1 << level) - 1;
        if (g.x | g.y | g.z) & m != 0 {
            return f32::NAN;
        }
        match self.block(level, g >> 3) {
            Some(NOT_ALLOCATED) => f32::NAN,
            Some(off) => self.buf.pool[level as usize][off as usize + Self::in_block(level, g)],
            None => self.read(level, q).0,
        }
    }

    /// Index of global voxel `g` (on the level's lattice) inside its brick's block.
    #[inline]
    fn in_block(level: u8, g: IVec3) -> usize {
        let r = (g & 7) >> level as i32;
        let n = 8 >> level;
        (r.x + n * (r.y + n * r.z)) as usize
    }

    /// (value, weight) without keeping anything: cached blocks where present, else the
    /// block computed on the spot.
    fn read(&self, level: u8, q: IVec3) -> (f32, f32) {
        let g = self.origin + q;
        if level == 0 {
            return self.voxel(g).unwrap_or((f32::NAN, 0.0));
        }
        let m = (1 << level) - 1;
        if (g.x | g.y | g.z) & m != 0 || level > 2 {
            return (f32::NAN, 0.0);
        }
        let b = g >> 3;
        let i = Self::in_block(level, g);
        let len = LEN[level as usize];
        if let Some(off) = self.cached(level, b) {
            if off == NOT_ALLOCATED {
                return (f32::NAN, 0.0);
            }
            let p = &self.buf.pool[level as usize][off as usize..];
            return (p[i], p[len + i]);
        }
        let mut out = [0.0f32; 128];
        let ok = if level == 1 {
            self.l1_block(b, &mut out)
        } else {
            let mut l1 = [[0.0f32; 128]; 8];
            let mut have = [false; 8];
            for (k, d) in LOW.iter().enumerate() {
                have[k] = match self.cached(1, b + *d) {
                    Some(NOT_ALLOCATED) => false,
                    Some(off) => {
                        l1[k].copy_from_slice(&self.buf.pool[1][off as usize..off as usize + 128]);
                        true
                    }
                    None => self.l1_block(b + *d, &mut l1[k]),
                };
            }
            let refs: [Option<&[f32]>; 8] = std::array::from_fn(|k| have[k].then_some(&l1[k][..]));
            Self::l2_block(&refs, &mut out)
        };
        if ok {
            (out[i], out[len + i])
        } else {
            (f32::NAN, 0.0)
        }
    }

    /// The kept block of brick `b` at `level`: its offset, [`NOT_ALLOCATED`], or `None`
    /// when not computed yet or outside the table.
    #[inline]
    fn cached(&self, level: u8, b: IVec3) -> Option<u32> {
        let m = MARGIN[level as usize];
        let i = table_index(b - (self.first_brick - m), self.nb + 2 * m)?;
        let off = self.buf.table[level as usize][i];
        (off != UNKNOWN).then_some(off)
    }

    /// The block of brick `b` at `level` (1 or 2), computed and kept on first use: its
    /// offset in the pool or [`NOT_ALLOCATED`]; `None` outside the table.
    fn block(&mut self, level: u8, b: IVec3) -> Option<u32> {
        let m = MARGIN[level as usize];
        let i = table_index(b - (self.first_brick - m), self.nb + 2 * m)?;
        let off = self.buf.table[level as usize][i];
        if off != UNKNOWN {
            return Some(off);
        }
        let mut out = [0.0f32; 128];
        let ok = if level == 1 {
            for d in LOW {
                self.cache_slot(b + d);
            }
            self.l1_block(b, &mut out)
        } else {
            // A level-2 block of an unallocated brick is empty: skip its inputs.
            self.cache_slot(b);
            if self.slot(b).is_none() {
                false
            } else {
                // (The level-1 table covers every input of the level-2 table.)
                let mut offs = [None; 8];
                for (k, d) in LOW.iter().enumerate() {
                    offs[k] = self.block(1, b + *d).filter(|&o| o != NOT_ALLOCATED);
                }
                let pool = &self.buf.pool[1];
                let refs: [Option<&[f32]>; 8] = std::array::from_fn(|k| offs[k].map(|o| &pool[o as usize..]));
                Self::l2_block(&refs, &mut out)
            }
        };
        let off = if ok {
            let len = 2 * LEN[level as usize];
            let pool = &mut self.buf.pool[level as usize];
            let off = pool.len() as u32;
            pool.extend_from_slice(&out[..len]);
            off
        } else {
            NOT_ALLOCATED
        };
        self.buf.table[level as usize][i] = off;
        Some(off)
    }

    /// Remember the slot of brick `b` (inside the slot region).
    #[inline]
    fn cache_slot(&mut self, b: IVec3) {
        if let Some(i) = table_index(b - (self.first_brick - SLOT_MARGIN), self.nb + 2 * SLOT_MARGIN) {
            if self.buf.slots[i] == UNKNOWN {
                self.buf.slots[i] = self.map.slot(BrickKey(b)).unwrap_or(NOT_ALLOCATED);
            }
        }
    }

    /// Slot of brick `b`, from the region's cache where looked up, else from the map.
    #[inline]
    fn slot(&self, b: IVec3) -> Option<u32> {
        let s = table_index(b - (self.first_brick - SLOT_MARGIN), self.nb + 2 * SLOT_MARGIN)
            .map_or(UNKNOWN, |i| self.buf.slots[i]);
        let s = if s == UNKNOWN { self.map.slot(BrickKey(b)).unwrap_or(NOT_ALLOCATED) } else { s };
        (s != NOT_ALLOCATED).then_some(s)
    }

    /// Level 0 at global voxel `g`: (TSDF, raw weight) where valid.
    #[inline]
    fn voxel(&self, g: IVec3) -> Option<(f32, f32)> {
        let s = self.slot(g >> 3)?;
        let r = g & 7;
        let v = self.map.slot_voxels(s)[(r.x + 8 * (r.y + 8 * r.z)) as usize];
        ((v >> 16) >= self.min_raw).then(|| (voxel::tsdf(v), (v >> 16) as f32))
    }

    /// Level-1 samples of brick `b` (4³ values, then 4³ weights) from the level-0 voxels
    /// `8b − 1 ..= 8b + 7`; false when the brick is not allocated (every sample invalid).
    fn l1_block(&self, b: IVec3, out: &mut [f32; 128]) -> bool {
        const N: usize = 9;
        if self.slot(b).is_none() {
            return false;
        }
        // Weight·value and weight, zero where invalid; gathered index = local + 1 + 8d.
        let mut wv = [0.0f32; N * N * N];
        let mut w = [0.0f32; N * N * N];
        for d in LOW {
            let Some(s) = self.slot(b + d) else { continue };
            let vox = self.map.slot_voxels(s);
            let lo = |a: i32| if a < 0 { 7 } else { 0 };
            for z in lo(d.z)..8 {
                let gz = (z + 1 + 8 * d.z) as usize;
                for y in lo(d.y)..8 {
                    let gy = (y + 1 + 8 * d.y) as usize;
                    let src = (8 * (y + 8 * z)) as usize;
                    for x in lo(d.x)..8 {
                        let v = vox[src + x as usize];
                        if (v >> 16) >= self.min_raw {
                            let i = (x + 1 + 8 * d.x) as usize + N * (gy + N * gz);
                            let wt = (v >> 16) as f32;
                            w[i] = wt;
                            wv[i] = wt * voxel::tsdf(v);
                        }
                    }
                }
            }
        }
        // Along x (outputs at gathered x = 1 + 2i), then y, then z.
        let mut ax = [0.0f32; 4 * N * N];
        let mut bx = [0.0f32; 4 * N * N];
        for r in 0..N * N {
            for i in 0..4 {
                let x = r * N + 1 + 2 * i;
                ax[r * 4 + i] = tent(wv[x - 1], wv[x], wv[x + 1]);
                bx[r * 4 + i] = tent(w[x - 1], w[x], w[x + 1]);
            }
        }
        let mut ay = [0.0f32; 4 * 4 * N];
        let mut by = [0.0f32; 4 * 4 * N];
        for z in 0..N {
            for j in 0..4 {
                let y = 1 + 2 * j;
                for i in 0..4 {
                    let at = |yy: usize| i + 4 * (yy + N * z);
                    let o = i + 4 * (j + 4 * z);
                    ay[o] = tent(ax[at(y - 1)], ax[at(y)], ax[at(y + 1)]);
                    by[o] = tent(bx[at(y - 1)], bx[at(y)], bx[at(y + 1)]);
                }
            }
        }
        for k in 0..4 {
            let z = 1 + 2 * k;
            for j in 0..4 {
                for i in 0..4 {
                    let o = i + 4 * (j + 4 * k);
                    if w[(1 + 2 * i) + N * ((1 + 2 * j) + N * z)] == 0.0 {
                        out[o] = f32::NAN;
                        out[64 + o] = 0.0;
                        continue;
                    }
                    let at = |zz: usize| i + 4 * (j + 4 * zz);
                    let num = tent(ay[at(z - 1)], ay[at(z)], ay[at(z + 1)]);
                    let den = tent(by[at(z - 1)], by[at(z)], by[at(z + 1)]);
                    out[o] = num / den;
                    out[64 + o] = den / 64.0;
                }
            }
        }
        true
    }

    /// Level-2 samples of a brick (2³ values, then 2³ weights) from the level-1 samples
    /// `8b − 2 ..= 8b + 6` in the blocks of `b + d`, `d ∈ {−1, 0}³` (see [`low_index`];
    /// `None` for a brick without a block). The caller checks that `b` is allocated.
    fn l2_block(l1: &[Option<&[f32]>; 8], out: &mut [f32; 128]) -> bool {
        const N: usize = 5;
        // Level-1 weight·value and weight at positions −2, 0, 2, 4, 6 per axis.
        let mut wv = [0.0f32; N * N * N];
        let mut w = [0.0f32; N * N * N];
        let src = |i: usize| if i == 0 { (-1, 3) } else { (0, i as i32 - 1) };
        for z in 0..N {
            let (dz, lz) = src(z);
            for y in 0..N {
                let (dy, ly) = src(y);
                for x in 0..N {
                    let (dx, lx) = src(x);
                    let Some(blk) = l1[low_index(IVec3::new(dx, dy, dz))] else { continue };
                    let k = (lx + 4 * (ly + 4 * lz)) as usize;
                    let (v, pw) = (blk[k], blk[64 + k]);
                    if !v.is_nan() {
                        let i = x + N * (y + N * z);
                        w[i] = pw;
                        wv[i] = pw * v;
                    }
                }
            }
        }
        let mut ax = [0.0f32; 2 * N * N];
        let mut bx = [0.0f32; 2 * N * N];
        for r in 0..N * N {
            for i in 0..2 {
                let x = r * N + 1 + 2 * i;
                ax[r * 2 + i] = tent(wv[x - 1], wv[x], wv[x + 1]);
                bx[r * 2 + i] = tent(w[x - 1], w[x], w[x + 1]);
            }
        }
        let mut ay = [0.0f32; 2 * 2 * N];
        let mut by = [0.0f32; 2 * 2 * N];
        for z in 0..N {
            for j in 0..2 {
                let y = 1 + 2 * j;
                for i in 0..2 {
                    let at = |yy: usize| i + 2 * (yy + N * z);
                    let o = i + 2 * (j + 2 * z);
                    ay[o] = tent(ax[at(y - 1)], ax[at(y)], ax[at(y + 1)]);
                    by[o] = tent(bx[at(y - 1)], bx[at(y)], bx[at(y + 1)]);
                }
            }
        }
        for k in 0..2 {
            let z = 1 + 2 * k;
            for j in 0..2 {
                for i in 0..2 {
                    let o = i + 2 * (j + 2 * k);
                    if w[(1 + 2 * i) + N * ((1 + 2 * j) + N * z)] == 0.0 {
                        out[o] = f32::NAN;
                        out[8 + o] = 0.0;
                        continue;
                    }
                    let at = |zz: usize| i + 2 * (j + 2 * zz);
                    let num = tent(ay[at(z - 1)], ay[at(z)], ay[at(z + 1)]);
                    let den = tent(by[at(z - 1)], by[at(z)], by[at(z + 1)]);
                    out[o] = num / den;
                    out[8 + o] = den / 64.0;
                }
            }
        }
        true
    }
}
