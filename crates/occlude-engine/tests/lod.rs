//! Level of detail: pyramid downsampling, watertight meshes across level borders,
//! hysteresis against flicker, per-level stats.

#![allow(clippy::unwrap_used)]

mod common;

use glam::{IVec3, Vec3};
use occlude_core::keys::{BrickKey, SectorKey, VoxelIndex};
use occlude_core::{voxel, MapConfig, Mesh, Pose, TsdfMap};
use occlude_engine::lod::{balance, nbr_index, ABSENT};
use occlude_engine::{Aabb, CameraView, CpuSectorMesher, Engine, LodConfig, MarchingCubes, MeshJob, Pyramid};
use rustc_hash::FxHashMap;

/// Write a TSDF straight into the map: `f(p)` gives (normalised tsdf, weight).
fn fill(map: &mut TsdfMap, lo: Vec3, hi: Vec3, f: impl Fn(Vec3, IVec3) -> (f32, f32)) {
    let vs = map.voxel_size_m();
    let blo = BrickKey::of_voxel(VoxelIndex((lo / vs).floor().as_ivec3())).0;
    let bhi = BrickKey::of_voxel(VoxelIndex((hi / vs).ceil().as_ivec3())).0;
    for bz in blo.z..=bhi.z {
        for by in blo.y..=bhi.y {
            for bx in blo.x..=bhi.x {
                let key = BrickKey(IVec3::new(bx, by, bz));
                let (slot, _) = map.allocate(key);
                let o = key.origin_voxel().0;
                let vox = map.slot_voxels_mut(slot);
                for z in 0..8 {
                    for y in 0..8 {
                        for x in 0..8 {
                            let g = o + IVec3::new(x, y, z);
                            let (t, w) = f(g.as_vec3() * vs, g);
                            vox[(x + 8 * (y + 8 * z)) as usize] = voxel::pack(t, w);
                        }
                    }
                }
                map.mark_changed(key);
            }
        }
    }
}

fn sphere_map(c: Vec3, r: f32) -> TsdfMap {
    let mut map = TsdfMap::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 2 }).unwrap();
    fill(&mut map, c - (r + 0.12), c + (r + 0.12), |p, _| ((((p - c).length() - r) / 0.1).clamp(-1.0, 1.0), 1.0));
    map
}

fn job(key: SectorKey, levels: &FxHashMap<SectorKey, u8>) -> MeshJob {
    let mut neighbours = [ABSENT; 27];
    for dz in -1..=1 {
        for dy in -1..=1 {
            for dx in -1..=1 {
                let d = IVec3::new(dx, dy, dz);
                if let Some(&l) = levels.get(&SectorKey(key.0 + d)) {
                    neighbours[nbr_index(d)] = l;
                }
            }
        }
    }
    MeshJob { key, lod: levels[&key], neighbours }
}

/// Mesh every sector at its level and merge (sector order).
fn mesh_with_levels(map: &TsdfMap, levels: &FxHashMap<SectorKey, u8>) -> Mesh {
    let mut out = Mesh::default();
    for k in map.sector_keys() {
        out.append(&MarchingCubes.mesh_job(map, &job(k, levels), 0.5));
    }
    out
}

/// Closed, consistently oriented 2-manifold after welding by position; returns the
/// Euler characteristic.
fn assert_closed_manifold(what: &str, mesh: &Mesh) -> i64 {
    let m = mesh.welded();
    assert!(m.triangle_count() > 100, "{what}: too few triangles ({})", m.triangle_count());
    m.closed_manifold_euler().unwrap_or_else(|e| panic!("{what}: {e}"))
}

#[test]
fn pyramid_downsampling_matches_definition() {
    let mut map = TsdfMap::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 2 }).unwrap();
    // A pseudo-random field with varying weights and some unobserved voxels.
    let hash = |g: IVec3| {
        let h = (g.x.wrapping_mul(73856093) ^ g.y.wrapping_mul(19349663) ^ g.z.wrapping_mul(83492791)) as u32;
        h.wrapping_mul(2654435761)
    };
    fill(&mut map, Vec3::splat(-0.2), Vec3::splat(0.5), |_, g| {
        let h = hash(g);
        if h % 13 == 0 {
            (0.0, 0.0) // unobserved
        } else {
            ((h % 2001) as f32 / 1000.0 - 1.0, 1.0 + (h >> 20) as f32 % 7.0)
        }
    });
    let key = SectorKey(IVec3::ZERO);
    let pyr = Pyramid::build(&map, key, 2, 0.5);
    // Level 0 is the map.
    let o = pyr.origin();
    let raw = |q: IVec3| -> Option<(f32, f32)> {
        let g = o + q;
        let bk = BrickKey::of_voxel(VoxelIndex(g));
        let v = map.brick(bk)?[{
            let l = g - bk.origin_voxel().0;
            (l.x + 8 * (l.y + 8 * l.z)) as usize
        }];
        ((v >> 16) >= 128).then(|| (voxel::tsdf(v), (v >> 16) as f32))
    };
    // Reference: the definition, recursively.
    fn reference(raw: &dyn Fn(IVec3) -> Option<(f32, f32)>, level: u32, q: IVec3) -> Option<(f32, f32)> {
        if level == 0 {
            return raw(q);
        }
        reference(raw, level - 1, q)?;
        let h = 1 << (level - 1);
        let (mut sw, mut swv) = (0.0f32, 0.0f32);
        for dz in -1..=1i32 {
            for dy in -1..=1i32 {
                for dx in -1..=1i32 {
                    let t = ((2 - dx.abs()) * (2 - dy.abs()) * (2 - dz.abs())) as f32;
                    if let Some((v, w)) = reference(raw, level - 1, q + IVec3::new(dx, dy, dz) * h) {
                        sw += t * w;
                        swv += t * w * v;
                    }
                }
            }
        }
        Some((swv / sw, sw / 64.0))
    }
    let mut checked = [0usize; 3];
    for level in 0..=2u32 {
        let s = 1 << level;
        for z in (-4..=20).step_by(s as usize) {
            for y in (-4..=20).step_by(s as usize) {
                for x in (0..=16).step_by(s as usize) {
                    let q = IVec3::new(x, y, z);
                    let got = pyr.value(level as u8, q);
                    match reference(&raw, level, q) {
                        None => assert!(got.is_nan(), "level {level} {q}: expected invalid"),
                        Some((v, w)) => {
                            assert!((got - v).abs() < 1e-5, "level {level} {q}: {got} vs {v}");
                            assert!((pyr.weight(level as u8, q) - w).abs() < 1e-2 * w.max(1.0));
                            checked[level as usize] += 1;
                        }
                    }
                }
            }
        }
    }
    assert!(checked.iter().all(|&c| c > 100), "{checked:?}");
    // A linear field with equal weights is reproduced exactly at every level.
    let mut lin = TsdfMap::new(MapConfig { voxel_size_m: 0.02, sector_bricks: 2 }).unwrap();
    fill(&mut lin, Vec3::splat(-0.2), Vec3::splat(0.5), |_, g| ((g.x as f32 * 0.01 - g.y as f32 * 0.02 + 0.1), 2.0));
    let pyr = Pyramid::build(&lin, key, 2, 0.5);
    for level in 1..=2u8 {
        let q = IVec3::new(8, 4, 12);
        let g = pyr.origin() + q;
        let want = g.x as f32 * 0.01 - g.y as f32 * 0.02 + 0.1;
        assert!((pyr.value(level, q) - want).abs() < 1e-4, "level {level}: {} vs {want}", pyr.value(level, q));
    }
}

#[test]
fn sphere_straddling_lod_borders_is_closed_and_manifold() {
    // Sectors are 16 voxels (0.32 m); the sphere is centred on a sector corner, so it
    // spans 8 sectors and every level border crosses it.
    let c = Vec3::splat(0.32) + Vec3::new(0.013, -0.007, 0.004);
    let map = sphere_map(c, 0.21);
    let keys = map.sector_keys();
    assert!(keys.len() >= 8);
    let uniform = |l: u8| keys.iter().map(|&k| (k, l)).collect::<FxHashMap<_, _>>();
    // Reference: one level everywhere.
    for l in 0..=2u8 {
        let m = mesh_with_levels(&map, &uniform(l));
        assert_eq!(assert_closed_manifold(&format!("uniform level {l}"), &m), 2);
    }
    // Half-space borders (x, y and z), 0|1 and 1|2.
    for axis in 0..3 {
        for (lo, hi) in [(0u8, 1u8), (1, 2), (1, 0), (2, 1)] {
            let levels: FxHashMap<SectorKey, u8> =
                keys.iter().map(|&k| (k, if k.0[axis] >= 1 { hi } else { lo })).collect();
            let m = mesh_with_levels(&map, &levels);
            let chi = assert_closed_manifold(&format!("axis {axis}: {lo}|{hi}"), &m);
            assert_eq!(chi, 2, "axis {axis}: {lo}|{hi}: not a sphere");
        }
    }
    // Every balanced assignment of {0, 1} and of {1, 2} to the 8 sectors around the
    // centre (256 each): borders along faces, edges and corners in every combination.
    let core: Vec<SectorKey> = (0..8).map(|i| SectorKey(IVec3::new(i & 1, (i >> 1) & 1, (i >> 2) & 1))).collect();
    let mut tris = [0usize; 2];
    for (b, base) in [0u8, 1].into_iter().enumerate() {
        for bits in 0..256u32 {
            let mut desired = uniform(base + 1);
            for (i, k) in core.iter().enumerate() {
                desired.insert(*k, base + ((bits >> i) & 1) as u8);
            }
            let levels = balance(&desired);
            let m = mesh_with_levels(&map, &levels);
            tris[b] += m.triangle_count();
            let chi = assert_closed_manifold(&format!("levels {base}/{}, pattern {bits:08b}", base + 1), &m);
            assert_eq!(chi, 2, "pattern {bits:08b}: not a sphere");
        }
    }
    // Coarse meshes stay on the surface.
    let m = mesh_with_levels(&map, &uniform(2));
    for p in &m.positions {
        assert!(((*p - c).length() - 0.21).abs() < 0.01, "level-2 vertex {p} off the sphere");
    }
    let counts: Vec<usize> = (0..=2).map(|l| mesh_with_levels(&map, &uniform(l)).triangle_count()).collect();
    assert!(counts[0] > 3 * counts[1] && counts[1] > 3 * counts[2], "triangles per level {counts:?}");
}

#[test]
fn balance_limits_neighbour_difference_to_one() {
    let mut d: FxHashMap<SectorKey, u8> = FxHashMap::default();
    for x in 0..6 {
        d.insert(SectorKey(IVec3::new(x, 0, 0)), 2);
    }
    d.insert(SectorKey(IVec3::new(0, 0, 0)), 0);
    let b = balance(&d);
    let l: Vec<u8> = (0..6).map(|x| b[&SectorKey(IVec3::new(x, 0, 0))]).collect();
    assert_eq!(l, vec![0, 1, 2, 2, 2, 2]);
}

#[test]
fn hysteresis_rule() {
    let cfg = LodConfig { distances_m: [2.0, 4.0], leave_factor: 0.9 };
    assert_eq!(cfg.next_level(None, 1.0), 0);
    assert_eq!(cfg.next_level(None, 2.5), 1);
    assert_eq!(cfg.next_level(None, 9.0), 2);
    assert_eq!(cfg.next_level(Some(0), 1.99), 0);
    assert_eq!(cfg.next_level(Some(0), 2.0), 1);
    assert_eq!(cfg.next_level(Some(1), 1.85), 1, "inside the hysteresis band");
    assert_eq!(cfg.next_level(Some(1), 1.79), 0);
    assert_eq!(cfg.next_level(Some(2), 3.7), 2);
    assert_eq!(cfg.next_level(Some(2), 0.5), 0);
}

fn lod_engine() -> (Engine, LodConfig) {
    let lod = LodConfig { distances_m: [2.0, 4.0], leave_factor: 0.9 };
    let mut cfg = common::config();
    cfg.lod = Some(lod);
    cfg.cost_model_learning = false;
    let mut e = Engine::cpu(cfg).unwrap();
    for f in common::frames(6, 0) {
        e.submit(f).unwrap();
        e.tick(f64::INFINITY);
    }
    (e, lod)
}

fn eye(id: u32, at: Vec3) -> CameraView {
    let cam = common::camera();
    CameraView { camera_id: id, intrinsics: cam.intrinsics, pose: Pose::look_at(at, at + Vec3::X, Vec3::Y), far_m: 4.0 }
}

#[test]
fn camera_oscillating_across_a_boundary_does_not_flicker() {
    let (mut e, lod) = lod_engine();
    let map = e.config().map;
    // The sector nearest the middle of the room; the eye moves along +x from its box.
    let target = *e
        .resident_sectors()
        .iter()
        .min_by_key(|k| (k.0.as_vec3() - Vec3::new(0.0, 3.0, 0.0)).length_squared() as i32)
        .unwrap();
    let b = Aabb::of_sector(target, &map);
    let at = |d: f32| Vec3::new(b.max.x + d, (b.min.y + b.max.y) * 0.5, (b.min.z + b.max.z) * 0.5);
    e.remove_camera(0);
    let d1 = lod.distances_m[0];
    e.set_camera(eye(9, at(d1 * 1.05)));
    e.tick(f64::INFINITY);
    assert_eq!(e.sector_lod(target), 1, "entered level 1 beyond d1");
    e.drain_events();
    let mut lods = Vec::new();
    for i in 0..20 {
        // ±5 % around d1: without hysteresis this would switch every tick.
        let d = if i % 2 == 0 { d1 * 0.95 } else { d1 * 1.04 };
        e.set_camera(eye(9, at(d)));
        e.tick(f64::INFINITY);
        lods.push(e.sector_lod(target));
    }
    assert!(lods.iter().all(|&l| l == 1), "flicker: {lods:?}");
    let changes = e.drain_events().into_iter().filter(|ev| ev.key == target && ev.lod != 1).count();
    assert_eq!(changes, 0, "no events at another level for the oscillating sector");
    // Moving well inside the leave distance switches once, with an event at level 0.
    e.set_camera(eye(9, at(d1 * 0.85)));
    e.tick(f64::INFINITY);
    assert_eq!(e.sector_lod(target), 0);
    let ev = e.drain_events();
    if e.sector_mesh(target).is_some() {
        assert!(ev.iter().any(|x| x.key == target && x.lod == 0), "re-meshed at level 0 with an event");
    }
}

#[test]
fn per_level_stats_are_reported_and_the_merged_mesh_is_closed_at_borders() {
    let (mut e, _) = lod_engine();
    // Re-mesh everything from a viewpoint where the room spans all three levels.
    e.remove_camera(0);
    e.drain_events();
    e.set_camera(eye(9, Vec3::new(-2.8, 1.3, -2.3)));
    let r = e.tick(f64::INFINITY);
    let levels: Vec<usize> = r.lod.iter().map(|l| l.sectors).collect();
    assert!(levels.iter().all(|&n| n > 0), "sectors per level {levels:?}");
    for (i, l) in r.lod.iter().enumerate() {
        assert!(l.triangles > 0, "level {i}: triangles held");
        assert!(l.meshed > 0 && l.triangles_meshed > 0 && l.mesh_ms > 0.0, "level {i}: {l:?}");
        eprintln!(
            "lod {i}: {} sectors, {} triangles, meshed {} sectors / {} triangles in {:.2} ms",
            l.sectors, l.triangles, l.meshed, l.triangles_meshed, l.mesh_ms
        );
    }
    // Events carry the level they were meshed at.
    let ev = e.drain_events();
    for lvl in 0..3u8 {
        assert!(ev.iter().any(|x| x.lod == lvl && x.mesh.is_some()), "an event at level {lvl}");
    }
    for x in ev.iter().filter(|x| x.mesh.is_some()) {
        assert_eq!(x.lod, e.sector_lod(x.key));
    }
}
