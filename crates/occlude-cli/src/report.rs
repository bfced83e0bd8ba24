//! The run summary shared by `demo` and `reconstruct`: a JSON report and a table.

use occlude_core::stats::Percentiles;
use occlude_core::{MemoryReport, Mesh, Reconstruction};
use occlude_gpu::BackendPreference;
use occlude_sim::eval::SurfaceMetrics;
use serde::Serialize;
use std::collections::BTreeMap;

/// Everything a run reports.
#[derive(Debug, Serialize)]
pub struct RunReport {
    pub command: String,
    pub backend: String,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub adapter: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub gpu_bytes: Option<u64>,
    pub frames: usize,
    pub voxel_size_m: f32,
    pub truncation_m: f32,
    pub threads: usize,
    pub timings_ms: BTreeMap<String, Percentiles>,
    /// Every sample, per stage, in order (for plots).
    pub samples_ms: BTreeMap<String, Vec<f64>>,
    pub memory_bytes: MemoryReport,
    pub bricks: usize,
    pub sectors: usize,
    pub vertices: usize,
    pub triangles: usize,
    pub surface_area_m2: f64,
    pub voxel_bytes_per_m2: f64,
    pub invalid_samples: usize,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy_mean_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub accuracy_p90_m: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub completeness: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub precision: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub fscore: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub threshold_m: Option<f64>,
    /// Mesh area farther than 2 voxels from every ground-truth surface (the ghost metric),
    /// at the end; needs a ground-truth mesh.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ghost_area_m2: Option<f64>,
    /// The same after every mesh update (`--mesh-every`): (frames fused, m²).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub ghost_area_per_update_m2: Vec<(usize, f64)>,
    pub mesh_file: Option<String>,
}

impl RunReport {
    pub fn new(command: &str, recon: &Reconstruction, mesh: &Mesh, metrics: Option<SurfaceMetrics>) -> Self {
        let area = mesh.area_m2();
        let mem = recon.memory();
        let backend = recon.backend();
        let gpu_bytes = backend.device_resident().then(|| backend.memory().device_bytes as u64);
        let mut timings_ms = BTreeMap::new();
        let mut samples_ms = BTreeMap::new();
        let times = recon.all_times();
        for (stage, p) in times.summary() {
            samples_ms.insert(stage.clone(), times.samples(&stage).to_vec());
            timings_ms.insert(stage, p);
        }
        let map = recon.map_config();
        RunReport {
            command: command.to_string(),
            backend: backend.name().to_string(),
            adapter: backend.adapter(),
            gpu_bytes,
            frames: recon.frames(),
            voxel_size_m: map.voxel_size_m,
            truncation_m: recon.fusion_config().truncation_m(&map),
            threads: rayon::current_num_threads(),
            timings_ms,
            samples_ms,
            memory_bytes: mem,
            bricks: recon.brick_count(),
            sectors: recon.sector_keys().len(),
            vertices: mesh.positions.len(),
            triangles: mesh.triangle_count(),
            surface_area_m2: area,
            voxel_bytes_per_m2: if area > 0.0 { mem.live_voxels_bytes as f64 / area } else { 0.0 },
            invalid_samples: recon.invalid_samples(),
            accuracy_mean_m: metrics.map(|m| m.accuracy_mean_m),
            accuracy_p90_m: metrics.map(|m| m.accuracy_p90_m),
            completeness: metrics.map(|m| m.completeness),
            precision: metrics.map(|m| m.precision),
            fscore: metrics.map(|m| m.fscore),
            threshold_m: metrics.map(|m| m.threshold_m),
            ghost_area_m2: None,
            ghost_area_per_update_m2: Vec::new(),
            mesh_file: None,
        }
    }

    pub fn print_table(&self) {
        let mb = |b: usize| b as f64 / (1024.0 * 1024.0);
        println!();
        println!("  {:<28} {:>10} {:>10} {:>10} {:>10}", "stage (ms)", "p50", "p95", "p99", "max");
        for (stage, p) in &self.timings_ms {
            println!("  {:<28} {:>10.2} {:>10.2} {:>10.2} {:>10.2}", stage, p.p50, p.p95, p.p99, p.max);
        }
        println!();
        let row = |k: &str, v: String| println!("  {k:<28} {v}");
        row(
            "backend",
            format!("{}{}", self.backend, self.adapter.as_ref().map(|a| format!(" — {a}")).unwrap_or_default()),
        );
        row("frames", self.frames.to_string());
        row("voxel / truncation", format!("{:.3} m / {:.3} m", self.voxel_size_m, self.truncation_m));
        row("threads", self.threads.to_string());
        row("bricks / sectors", format!("{} / {}", self.bricks, self.sectors));
        row("vertices / triangles", format!("{} / {}", self.vertices, self.triangles));
        row("surface area", format!("{:.2} m²", self.surface_area_m2));
        row(
            "memory voxels (live)",
            format!(
                "{:.1} MiB ({:.1} MiB live, {:.0} B/m²)",
                mb(self.memory_bytes.voxels_bytes),
                mb(self.memory_bytes.live_voxels_bytes),
                self.voxel_bytes_per_m2
            ),
        );
        row(
            "memory mesh / overhead",
            format!("{:.1} MiB / {:.1} MiB", mb(self.memory_bytes.mesh_bytes), mb(self.memory_bytes.overhead_bytes)),
        );
        if let Some(g) = self.gpu_bytes {
            row("GPU memory (all buffers)", format!("{:.1} MiB", mb(g as usize)));
        }
        row("invalid samples skipped", self.invalid_samples.to_string());
        if let (Some(a), Some(p90), Some(c), Some(f), Some(t)) =
            (self.accuracy_mean_m, self.accuracy_p90_m, self.completeness, self.fscore, self.threshold_m)
        {
            row("accuracy mean / p90", format!("{:.2} mm / {:.2} mm", a * 1e3, p90 * 1e3));
            if let Some(g) = self.ghost_area_m2 {
                row("ghost area (> 2 voxels)", format!("{g:.4} m²"));
            }
            row(
                "completeness / F-score",
                format!("{:.1} % / {:.1} % (threshold {:.0} mm)", c * 100.0, f * 100.0, t * 1e3),
            );
        }
        if let Some(f) = &self.mesh_file {
            row("mesh written", f.clone());
        }
        println!();
    }

    pub fn write_json(&self, path: &std::path::Path) -> anyhow::Result<()> {
        use anyhow::Context;
        let s = serde_json::to_string_pretty(self)?;
        std::fs::write(path, s).with_context(|| format!("writing report {}", path.display()))
    }
}

pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    pb.set_style(
        indicatif::ProgressStyle::with_template(
            "  {msg:<12} [{bar:40}] {pos}/{len} frames  {elapsed_precise} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_message(what.to_string());
    pb
}

/// `--backend` choice shared by the commands.
#[derive(Copy, Clone, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendArg {
    /// rayon on the CPU (also the oracle).
    Cpu,
    /// wgpu compute (Vulkan, Metal, DX12); falls back to the CPU with the reason when no adapter exists.
    Gpu,
}

impl BackendArg {
    /// What `occlude_gpu::open_backend` is asked for: `gpu` falls back to the CPU.
    pub fn preference(self) -> BackendPreference {
        match self {
            BackendArg::Cpu => BackendPreference::Cpu,
            BackendArg::Gpu => BackendPreference::Auto,
        }
    }
}

/// A reconstruction on the chosen backend (through `occlude_gpu::open_backend`; GPU falls
/// back to the CPU with a printed reason).
pub fn open_backend(
    choice: BackendArg,
    map: occlude_core::MapConfig,
    fusion: occlude_core::FusionConfig,
) -> anyhow::Result<Reconstruction> {
    let (b, fallback) =
        occlude_gpu::open_backend(map, fusion, choice.preference(), &occlude_gpu::DeviceConfig::default())?;
    if let Some(reason) = fallback {
        eprintln!("occlude: falling back to the CPU backend: {reason}");
    }
    Ok(Reconstruction::with_backend(b)?)
}
