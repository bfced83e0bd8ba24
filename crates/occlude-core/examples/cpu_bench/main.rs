//! Old versus new CPU paths on real frames, in one process, alternating, several
//! repetitions (the machine is shared: compare ratios, read medians).
//!
//! ```text
//! cargo run --release -p occlude-core --example cpu_bench -- [voxel_m] [frames] [reps] [dir]
//! ```
//! defaults: 0.01 m, 100 frames, 5 repetitions, ../shared/data/7scenes-redkitchen.
//! Per frame it fuses the frame, then meshes the sectors it dirtied with the old mesher
//! (frozen copy in `old_mesh.rs`) and the new one, checks the meshes are identical and
//! prints the medians over frames of each path's per-frame median.
//!
//! Besides wall time it reports CPU time (all threads, from `/proc/self/task/*/schedstat`),
//! which a loaded machine distorts less. `CPU_BENCH_MESH=0` skips meshing;
//! `CPU_BENCH_MIN_COS=C` sets `FusionConfig::normal_band_min_cos` (1 = projective band);
//! `CPU_BENCH_RAYS=N` also fuses, per frame, a cloud of N rays through random valid
//! pixels into a second map (the ray-sensor path) and reports rays per second.

mod old_mesh;

use occlude_core::mesh::{mesh_sector, mesh_sectors_in_runs};
use occlude_core::types::{DepthData, DepthFrame, Intrinsics, PointCloud, Pose};
use occlude_core::{Consumer, FusionConfig, Integrator, MapConfig, Mesh, SectorKey, TsdfMap};
use rayon::prelude::*;
use std::path::{Path, PathBuf};
use std::time::Instant;

fn read_depth(path: &Path) -> (u32, u32, Vec<u16>) {
    let file = std::fs::File::open(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let mut dec = png::Decoder::new(std::io::BufReader::new(file));
    dec.set_transformations(png::Transformations::IDENTITY);
    let mut reader = dec.read_info().expect("png header");
    let mut buf = vec![0u8; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("png frame");
    let data = buf[..info.buffer_size()].chunks_exact(2).map(|b| u16::from_be_bytes([b[0], b[1]])).collect();
    (info.width, info.height, data)
}

fn read_pose(path: &Path) -> Pose {
    let text = std::fs::read_to_string(path).expect("pose file");
    let v: Vec<f64> = text.split_whitespace().map(|t| t.parse().expect("pose number")).collect();
    let m: [f64; 16] = v[..16].try_into().expect("16 numbers");
    Pose::from_row_major(&m).expect("valid pose")
}

fn load(dir: &Path, n: usize) -> Vec<DepthFrame> {
    let k = Intrinsics { width: 640, height: 480, fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0 };
    (0..n)
        .map(|i| {
            let (w, h, mut data) = read_depth(&dir.join(format!("frame-{i:06}.depth.png")));
            assert_eq!((w, h), (640, 480));
            // 65535 marks a missing depth in 7-Scenes.
            data.iter_mut().filter(|d| **d == 65535).for_each(|d| *d = 0);
            DepthFrame {
                intrinsics: k,
                depth: DepthData::U16 { data, scale_m: 0.001 },
                world_from_camera: read_pose(&dir.join(format!("frame-{i:06}.pose.txt"))),
                timestamp_s: i as f64 / 30.0,
                camera_id: 0,
            }
        })
        .collect()
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() {
        0.0
    } else {
        v[v.len() / 2]
    }
}

fn time<T>(f: impl FnOnce() -> T) -> (f64, T) {
    let t = Instant::now();
    let r = f();
    (t.elapsed().as_secs_f64() * 1e3, r)
}

/// CPU time of all this process's threads so far, ns (0 where /proc is missing).
fn cpu_ns() -> u64 {
    let Ok(dir) = std::fs::read_dir("/proc/self/task") else { return 0 };
    dir.flatten()
        .filter_map(|t| std::fs::read_to_string(t.path().join("schedstat")).ok())
        .filter_map(|s| s.split_whitespace().next().and_then(|v| v.parse::<u64>().ok()))
        .sum()
}

/// CPU milliseconds spent in `f`.
fn cpu_time<T>(f: impl FnOnce() -> T) -> (f64, T) {
    let c = cpu_ns();
    let r = f();
    ((cpu_ns() - c) as f64 * 1e-6, r)
}

/// A ray-sensor cloud from a depth frame: `n` random valid pixels, unprojected.
fn cloud_of(f: &DepthFrame, n: usize, seed: u64) -> PointCloud {
    let DepthData::U16 { data, scale_m } = &f.depth else { panic!("u16 depth") };
    let k = f.intrinsics;
    let mut state = seed | 1;
    let mut points = Vec::with_capacity(n);
    while points.len() < n {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        let i = (state % data.len() as u64) as usize;
        let d = data[i] as f32 * scale_m;
        if d > 0.3 && d < 4.0 {
            let (u, v) = ((i % k.width as usize) as f32, (i / k.width as usize) as f32);
            points.push(f.world_from_camera.transform_point(k.unproject(u, v) * d));
        }
    }
    PointCloud { points, origin: f.world_from_camera.translation, timestamp_s: f.timestamp_s }
}

type Path3 = fn(&TsdfMap, &[SectorKey], f32) -> Vec<Mesh>;

/// The one sector of `dirty` with the most bricks (the case of a frame that dirtied few).
fn largest(map: &TsdfMap, dirty: &[SectorKey]) -> Vec<SectorKey> {
    dirty.iter().copied().max_by_key(|&k| map.sector(k).map_or(0, |s| s.bricks.len())).into_iter().collect()
}

fn old_path(map: &TsdfMap, keys: &[SectorKey], w: f32) -> Vec<Mesh> {
    keys.par_iter().map(|&k| old_mesh::mesh_sector(map, k, w)).collect()
}
fn new_per_sector(map: &TsdfMap, keys: &[SectorKey], w: f32) -> Vec<Mesh> {
    keys.par_iter().map(|&k| mesh_sector(map, k, w)).collect()
}
fn new_runs(map: &TsdfMap, keys: &[SectorKey], w: f32) -> Vec<Mesh> {
    mesh_sectors_in_runs(map, keys, w)
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let vs: f32 = args.get(1).map_or(0.01, |s| s.parse().expect("voxel size"));
    let n: usize = args.get(2).map_or(100, |s| s.parse().expect("frames"));
    let reps: usize = args.get(3).map_or(5, |s| s.parse().expect("reps"));
    let dir = args.get(4).map_or_else(
        || PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/data/7scenes-redkitchen")),
        PathBuf::from,
    );
    let frames = load(&dir, n);
    // `CPU_BENCH_MIN_COS=1` fuses with the plain projective band.
    let min_cos = std::env::var("CPU_BENCH_MIN_COS").ok().map(|v| v.parse().expect("cosine"));
    let fcfg = FusionConfig {
        normal_band_min_cos: min_cos.unwrap_or(FusionConfig::default().normal_band_min_cos),
        ..Default::default()
    };
    let min_w = fcfg.min_weight_for_mesh;
    let mut map = TsdfMap::new(MapConfig::with_voxel_size(vs)).expect("map");
    let mut integ = Integrator::new(fcfg).expect("integrator");
    let paths: [(&str, Path3); 3] =
        [("old per-sector", old_path), ("new per-sector", new_per_sector), ("new in runs", new_runs)];
    let mesh_on = std::env::var("CPU_BENCH_MESH").map_or(true, |v| v != "0");
    let rays: usize = std::env::var("CPU_BENCH_RAYS").ok().map_or(0, |v| v.parse().expect("ray count"));
    let mut ray_map = TsdfMap::new(MapConfig::with_voxel_size(vs)).expect("map");
    let (mut ray_rate, mut ray_cpu) = (Vec::new(), Vec::new());
    let mut per_frame: Vec<Vec<f64>> = vec![Vec::new(); 2 * paths.len()];
    let mut per_frame_cpu: Vec<Vec<f64>> = vec![Vec::new(); 2 * paths.len()];
    let (mut alloc, mut integ_ms, mut fuse_cpu, mut dirty_n) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let (mut visited, mut alloc_cpu) = (Vec::new(), Vec::new());
    for (fi, f) in frames.iter().enumerate() {
        // Allocation and integration apart, CPU time of each.
        let (cpu_a, ()) = cpu_time(|| integ.begin_depth(&mut map, f).expect("fuse"));
        let (cpu_i, st) = cpu_time(|| integ.fuse_pending(&mut map, usize::MAX).expect("one slice"));
        alloc.push(st.allocate_ms);
        integ_ms.push(st.integrate_ms);
        fuse_cpu.push(cpu_a + cpu_i);
        alloc_cpu.push(cpu_a);
        visited.push(st.bricks_visited as f64);
        if rays > 0 {
            let cloud = cloud_of(f, rays, fi as u64 + 1);
            let (cpu, (ms, st)) = cpu_time(|| time(|| integ.integrate_points(&mut ray_map, &cloud).expect("rays")));
            ray_rate.push(st.valid as f64 / (ms * 1e-3));
            ray_cpu.push(cpu * 1e6 / st.valid as f64);
        }
        let dirty = map.take_dirty(Consumer::Mesh);
        dirty_n.push(dirty.len() as f64);
        if !mesh_on {
            continue;
        }
        for (set, dirty) in [(0, dirty.clone()), (1, largest(&map, &dirty))] {
            let mut times = vec![Vec::new(); paths.len()];
            let mut cpus = vec![Vec::new(); paths.len()];
            let reference = old_path(&map, &dirty, min_w);
            for r in 0..reps {
                for j in 0..paths.len() {
                    // Alternate the order so neither path always runs on a warm cache.
                    let j = if r % 2 == 0 { j } else { paths.len() - 1 - j };
                    let (cpu, (ms, out)) = cpu_time(|| time(|| (paths[j].1)(&map, &dirty, min_w)));
                    assert!(out == reference, "{} differs from the old mesher", paths[j].0);
                    times[j].push(ms);
                    cpus[j].push(cpu);
                }
            }
            for (j, t) in times.iter_mut().enumerate() {
                per_frame[set * paths.len() + j].push(median(t));
                per_frame_cpu[set * paths.len() + j].push(median(&mut cpus[j]));
            }
        }
    }
    println!(
        "{} frames at {} m, {} threads, {} reps; median dirty sectors {}, bricks {}",
        n,
        vs,
        rayon::current_num_threads(),
        reps,
        median(&mut dirty_n),
        map.brick_count()
    );
    println!(
        "fusion: {} bricks visited, allocate {:.3} ms, integrate {:.3} ms; CPU {:.3} ms, of which allocate {:.3} (median per frame)",
        median(&mut visited),
        median(&mut alloc),
        median(&mut integ_ms),
        median(&mut fuse_cpu),
        median(&mut alloc_cpu)
    );
    // Compare these across builds: a faster path must leave the same bits.
    println!("map digest {:016x}, ray map digest {:016x}", map.content_digest(), ray_map.content_digest());
    if rays > 0 {
        println!(
            "rays: {rays} per cloud, median {:.3} M rays/s, CPU {:.1} ns per ray",
            median(&mut ray_rate) * 1e-6,
            median(&mut ray_cpu)
        );
    }
    if !mesh_on {
        return;
    }
    for (set, what) in [(0, "all dirty sectors"), (1, "largest dirty sector")] {
        let base = median(&mut per_frame[set * paths.len()].clone());
        let base_cpu = median(&mut per_frame_cpu[set * paths.len()].clone());
        for (j, (name, _)) in paths.iter().enumerate() {
            let v = &mut per_frame[set * paths.len() + j];
            let mean = v.iter().sum::<f64>() / n as f64;
            let m = median(v);
            let c = median(&mut per_frame_cpu[set * paths.len() + j]);
            println!(
                "mesh {what}, {name:18}: median {m:.3} ms/frame, mean {mean:.3}, ratio to old {:.2}; CPU {c:.3} ms, ratio {:.2}",
                m / base,
                c / base_cpu
            );
        }
    }
}
