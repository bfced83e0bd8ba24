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

mod old_mesh;

use occlude_core::mesh::{mesh_sector, mesh_sectors_in_runs};
use occlude_core::types::{DepthData, DepthFrame, Intrinsics, Pose};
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
    let fcfg = FusionConfig::default();
    let min_w = fcfg.min_weight_for_mesh;
    let mut map = TsdfMap::new(MapConfig::with_voxel_size(vs)).expect("map");
    let mut integ = Integrator::new(fcfg).expect("integrator");
    let paths: [(&str, Path3); 3] =
        [("old per-sector", old_path), ("new per-sector", new_per_sector), ("new in runs", new_runs)];
    let mut per_frame: Vec<Vec<f64>> = vec![Vec::new(); 2 * paths.len()];
    let (mut alloc, mut integ_ms, mut dirty_n) = (Vec::new(), Vec::new(), Vec::new());
    for f in &frames {
        let st = integ.integrate_depth(&mut map, f).expect("fuse");
        alloc.push(st.allocate_ms);
        integ_ms.push(st.integrate_ms);
        let dirty = map.take_dirty(Consumer::Mesh);
        dirty_n.push(dirty.len() as f64);
        for (set, dirty) in [(0, dirty.clone()), (1, largest(&map, &dirty))] {
            let mut times = vec![Vec::new(); paths.len()];
            let reference = old_path(&map, &dirty, min_w);
            for r in 0..reps {
                for j in 0..paths.len() {
                    // Alternate the order so neither path always runs on a warm cache.
                    let j = if r % 2 == 0 { j } else { paths.len() - 1 - j };
                    let (ms, out) = time(|| (paths[j].1)(&map, &dirty, min_w));
                    assert!(out == reference, "{} differs from the old mesher", paths[j].0);
                    times[j].push(ms);
                }
            }
            for (j, t) in times.iter_mut().enumerate() {
                per_frame[set * paths.len() + j].push(median(t));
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
        "fusion: allocate {:.3} ms, integrate {:.3} ms (median per frame)",
        median(&mut alloc),
        median(&mut integ_ms)
    );
    for (set, what) in [(0, "all dirty sectors"), (1, "largest dirty sector")] {
        let base = median(&mut per_frame[set * paths.len()].clone());
        for (j, (name, _)) in paths.iter().enumerate() {
            let v = &mut per_frame[set * paths.len() + j];
            let mean = v.iter().sum::<f64>() / n as f64;
            let m = median(v);
            println!("mesh {what}, {name:18}: median {m:.3} ms/frame, mean {mean:.3}, ratio to old {:.2}", m / base);
        }
    }
}
