//! Cost of each level of detail per m² of surface: the room scan fused at 2 cm, then
//! every sector meshed at level 0, 1 and 2 (uniform levels, so no transition cells), one
//! sector at a time on one thread, levels interleaved per repetition. The area is that
//! of the level-0 mesh, the same surface for every level. A second pass meshes the room
//! from a viewpoint at balanced mixed levels (transition cells included) and checks the
//! welded mesh has no more open edges than the level-0 one.
//!
//! `cargo run --release -p occlude-sim --example lod_bench -- [SECONDS] [REPS] [VOXEL_M]`
//! (defaults: 4 s of the room scan, 5 repetitions, 0.02 m). `LOD_BENCH_LEVELS=2` times
//! only the levels listed (for a profile), `LOD_BENCH_MIXED=0` skips the mixed pass.

use glam::Vec3;
use occlude_core::lod::{self, LodConfig, MeshJob};
use occlude_core::{FusionConfig, Integrator, MapConfig, Mesh, SectorKey, TsdfMap};
use occlude_sim::scenario;
use std::time::Instant;

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Per-thread CPU time of this thread, seconds (wall time on a shared machine counts the
/// time others hold the core; this does not).
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    Some(s.split_whitespace().next()?.parse::<f64>().ok()? * 1e-9)
}

fn mesh_level(map: &TsdfMap, keys: &[SectorKey], level: u8, min_w: f32) -> (f64, f64, usize) {
    let c0 = thread_cpu_s().unwrap_or(0.0);
    let t0 = Instant::now();
    let mut tris = 0;
    for &k in keys {
        let job = MeshJob { key: k, lod: level, neighbours: [level; 27] };
        tris += lod::mesh_sector_lod(map, &job, min_w).triangle_count();
    }
    let wall = t0.elapsed().as_secs_f64() * 1e3;
    let cpu = (thread_cpu_s().unwrap_or(0.0) - c0) * 1e3;
    (wall, cpu, tris)
}

/// Half-edges without a twin after welding (holes, cracks and the map's open borders).
fn open_edges(mesh: &Mesh) -> usize {
    let m = mesh.welded();
    let mut half = rustc_hash::FxHashSet::default();
    for t in m.indices.chunks_exact(3) {
        for k in 0..3 {
            half.insert((t[k], t[(k + 1) % 3]));
        }
    }
    half.iter().filter(|&&(a, b)| !half.contains(&(b, a))).count()
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let seconds: f32 = args.get(1).map_or(Ok(4.0), |s| s.parse())?;
    let reps: usize = args.get(2).map_or(Ok(5), |s| s.parse())?;
    let voxel: f32 = args.get(3).map_or(Ok(0.02), |s| s.parse())?;
    let fusion = FusionConfig::default();
    let min_w = fusion.min_weight_for_mesh;
    let mut map = TsdfMap::new(MapConfig::with_voxel_size(voxel))?;
    let mut integ = Integrator::new(fusion)?;
    let walk = scenario::room_scan(seconds, 1, true);
    let mut frames = 0;
    for step in walk.steps() {
        for f in step.into_frames() {
            integ.integrate_depth(&mut map, &f)?;
            frames += 1;
        }
    }
    let keys = map.sector_keys();
    let area: f64 = keys.iter().map(|&k| occlude_core::mesh::mesh_sector(&map, k, min_w).area_m2()).sum();
    println!(
        "room scan {seconds} s: {frames} frames, {voxel} m voxels, {} sectors, {} bricks, {area:.2} m² of surface",
        keys.len(),
        map.brick_count()
    );
    let mut wall = [Vec::new(), Vec::new(), Vec::new()];
    let mut cpu = [Vec::new(), Vec::new(), Vec::new()];
    let mut tris = [0usize; 3];
    let only = std::env::var("LOD_BENCH_LEVELS").unwrap_or_else(|_| "012".into());
    let timed: Vec<u8> = (0..=2u8).filter(|l| only.contains(&l.to_string())).collect();
    for _ in 0..reps {
        for &level in &timed {
            let (w, c, t) = mesh_level(&map, &keys, level, min_w);
            wall[level as usize].push(w);
            cpu[level as usize].push(c);
            tris[level as usize] = t;
        }
    }
    let (w0, c0) = if wall[0].is_empty() {
        (f64::NAN, f64::NAN)
    } else {
        (median(&mut wall[0].clone()), median(&mut cpu[0].clone()))
    };
    for level in timed.iter().map(|&l| l as usize) {
        let (w, c) = (median(&mut wall[level]), median(&mut cpu[level]));
        println!(
            "level {level}: {:>8.2} ms wall, {:>8.2} ms CPU ({:.3} ms/m² CPU), {:>8} triangles; vs level 0: {:.3}× wall, {:.3}× CPU",
            w,
            c,
            c / area,
            tris[level],
            w / w0,
            c / c0
        );
    }
    if std::env::var("LOD_BENCH_MIXED").is_ok_and(|v| v == "0") {
        return Ok(());
    }
    // Mixed levels from a corner of the room: transition cells, closed borders.
    let cfg = LodConfig { distances_m: [1.5, 3.0], leave_factor: 0.9 };
    let levels = lod::levels_from(&map, &cfg, Vec3::new(-2.5, 1.5, -2.0));
    let mut per = [0usize; 3];
    for &l in levels.values() {
        per[l.min(2) as usize] += 1;
    }
    let t0 = Instant::now();
    let mixed = lod::mesh_map_lod(&map, &levels, min_w);
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    let full = occlude_core::mesh::extract_mesh(&map, min_w);
    println!(
        "mixed levels {per:?} sectors: {:.1} ms (all threads), {} triangles; open half-edges {} (level 0 alone: {})",
        ms,
        mixed.triangle_count(),
        open_edges(&mixed),
        open_edges(&full)
    );
    Ok(())
}
