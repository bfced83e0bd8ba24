//! Adapter selection, capability tiers and device creation.

use crate::GpuError;

/// Environment variable that picks an adapter by (case-insensitive) substring of its name
/// or driver, e.g. `OCCLUDE_ADAPTER=llvmpipe`. Overrides [`DeviceConfig::adapter`].
pub const ADAPTER_ENV: &str = "OCCLUDE_ADAPTER";

/// How to choose the GPU.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct DeviceConfig {
    /// Substring of the adapter name or driver to pick; `None` picks the best adapter
    /// (discrete > integrated > virtual > other > CPU). [`ADAPTER_ENV`] overrides it.
    pub adapter: Option<String>,
    /// Refuse software (CPU) adapters such as lavapipe. Default false.
    pub forbid_cpu_adapter: bool,
    /// Ignore the environment variable (for callers that configure explicitly). Default false.
    pub ignore_env: bool,
}

/// What the device can do, decided once at open so the rest of the crate checks a tier,
/// not scattered feature bits.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Tier {
    /// Compute with 7+ storage buffers per stage: everything runs, wall times only.
    Baseline,
    /// Baseline plus GPU timestamp queries: per-stage GPU times are reported too.
    Timestamps,
}

/// Capabilities derived from the adapter at open.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct Capabilities {
    /// The tier.
    pub tier: Tier,
    /// Largest single buffer, bytes.
    pub max_buffer_bytes: u64,
    /// Largest storage-buffer binding, bytes (bounds the brick pool).
    pub max_storage_binding_bytes: u64,
}

impl Capabilities {
    /// Whether GPU timestamp queries are in use.
    pub fn timestamps(&self) -> bool {
        self.tier >= Tier::Timestamps
    }
}

/// Storage buffers the mesh kernels bind in one stage (the most of any kernel).
pub(crate) const REQUIRED_STORAGE_BUFFERS: u32 = 7;

/// An open device with its queue and what was chosen.
#[derive(Debug)]
pub struct GpuContext {
    /// The wgpu instance.
    pub instance: wgpu::Instance,
    /// The chosen adapter.
    pub adapter: wgpu::Adapter,
    /// The device.
    pub device: wgpu::Device,
    /// Its queue.
    pub queue: wgpu::Queue,
    /// Adapter description.
    pub info: wgpu::AdapterInfo,
    /// Capabilities and tier.
    pub caps: Capabilities,
    /// Counters of the work issued through the crate's helpers (`counters.rs`).
    pub(crate) tally: crate::counters::Tally,
}

fn rank(t: wgpu::DeviceType) -> u8 {
    match t {
        wgpu::DeviceType::DiscreteGpu => 0,
        wgpu::DeviceType::IntegratedGpu => 1,
        wgpu::DeviceType::VirtualGpu => 2,
        wgpu::DeviceType::Other => 3,
        wgpu::DeviceType::Cpu => 4,
    }
}

/// Open a device: enumerate adapters, filter by the configured / environment substring,
/// pick the best, derive the tier, request the device and print one line saying what was
/// chosen. Errors say why no adapter could be used (the caller then falls back to CPU).
pub fn open_device(cfg: &DeviceConfig) -> Result<GpuContext, GpuError> {
    // Vulkan / Metal / DX12 by default (GL lacks the compute limits and probing it prints
    // display-server noise on headless machines); WGPU_BACKEND=gl,vulkan,... overrides.
    let backends = wgpu::Backends::from_env().unwrap_or(wgpu::Backends::PRIMARY);
    let mut desc = wgpu::InstanceDescriptor::new_without_display_handle_from_env();
    desc.backends = backends;
    let instance = wgpu::Instance::new(desc);
    let adapters = pollster::block_on(instance.enumerate_adapters(backends));
    let wanted = if cfg.ignore_env { None } else { std::env::var(ADAPTER_ENV).ok().filter(|s| !s.is_empty()) }
        .or_else(|| cfg.adapter.clone());
    let names: Vec<String> = adapters
        .iter()
        .map(|a| {
            let i = a.get_info();
            format!("{} ({:?}, {:?})", i.name, i.backend, i.device_type)
        })
        .collect();
    if adapters.is_empty() {
        return Err(GpuError::NoAdapter(
            "no GPU adapter found (install a Vulkan driver, e.g. mesa-vulkan-drivers)".into(),
        ));
    }
    let mut candidates: Vec<(wgpu::Adapter, wgpu::AdapterInfo)> = adapters
        .into_iter()
        .map(|a| {
            let i = a.get_info();
            (a, i)
        })
        .filter(|(_, i)| {
            let ok_sub = wanted.as_ref().is_none_or(|w| {
                let w = w.to_lowercase();
                i.name.to_lowercase().contains(&w) || i.driver.to_lowercase().contains(&w)
            });
            ok_sub && !(cfg.forbid_cpu_adapter && i.device_type == wgpu::DeviceType::Cpu)
        })
        .filter(|(a, _)| a.limits().max_storage_buffers_per_shader_stage >= REQUIRED_STORAGE_BUFFERS)
        .collect();
    if candidates.is_empty() {
        let why = match &wanted {
            Some(w) => {
                format!("no usable adapter matches {ADAPTER_ENV}/adapter = {w:?}; found: [{}]", names.join("; "))
            }
            None => format!(
                "no usable adapter (compute with {REQUIRED_STORAGE_BUFFERS} storage buffers); found: [{}]",
                names.join("; ")
            ),
        };
        return Err(GpuError::NoAdapter(why));
    }
    candidates.sort_by_key(|(_, i)| (rank(i.device_type), i.backend != wgpu::Backend::Vulkan));
    let (adapter, info) = candidates.swap_remove(0);
    let features = adapter.features();
    let limits = adapter.limits();
    let tier = if features.contains(wgpu::Features::TIMESTAMP_QUERY) { Tier::Timestamps } else { Tier::Baseline };
    let required_features =
        if tier >= Tier::Timestamps { wgpu::Features::TIMESTAMP_QUERY } else { wgpu::Features::empty() };
    let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
        label: Some("occlude-gpu"),
        required_features,
        required_limits: limits.clone(),
        ..Default::default()
    }))
    .map_err(|e| GpuError::Device(e.to_string()))?;
    let caps = Capabilities {
        tier,
        max_buffer_bytes: limits.max_buffer_size,
        max_storage_binding_bytes: limits.max_storage_buffer_binding_size,
    };
    eprintln!(
        "occlude-gpu: using adapter \"{}\" ({:?}, {:?}, driver \"{} {}\"), tier {:?}, max storage binding {} MiB",
        info.name,
        info.backend,
        info.device_type,
        info.driver,
        info.driver_info,
        caps.tier,
        caps.max_storage_binding_bytes >> 20
    );
    Ok(GpuContext { instance, adapter, device, queue, info, caps, tally: Default::default() })
}
