//! Buffer helpers: growable buffers (×2), readback, dispatch grids.

use crate::device::GpuContext;
use crate::GpuError;

/// Round up to a multiple of 256 bytes (keeps copies and bindings aligned everywhere).
pub(crate) fn align256(x: u64) -> u64 {
    x.div_ceil(256).max(1) * 256
}

/// Create a buffer (counted), its size rounded up to 256 bytes.
pub(crate) fn make(ctx: &GpuContext, label: &str, size: u64, usage: wgpu::BufferUsages) -> wgpu::Buffer {
    ctx.tally.buffer_created();
    ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size: align256(size),
        usage,
        mapped_at_creation: false,
    })
}

/// A buffer that is recreated at twice its size (or more) when too small; contents are
/// not preserved (upload / scratch buffers). Steady state never recreates it.
#[derive(Debug)]
pub(crate) struct Growable {
    pub buf: wgpu::Buffer,
    label: &'static str,
    usage: wgpu::BufferUsages,
}

impl Growable {
    pub fn new(ctx: &GpuContext, label: &'static str, size: u64, usage: wgpu::BufferUsages) -> Self {
        Growable { buf: make(ctx, label, size, usage), label, usage }
    }
    /// Make room for `bytes`; true when the buffer was recreated (bind groups must follow).
    pub fn ensure(&mut self, ctx: &GpuContext, bytes: u64) -> bool {
        if bytes <= self.buf.size() {
            return false;
        }
        let size = bytes.max(self.buf.size() * 2);
        self.buf = make(ctx, self.label, size, self.usage);
        true
    }
    pub fn size(&self) -> u64 {
        self.buf.size()
    }
}

/// Workgroup grid for `n` groups, split into 2D past the 65535 per-dimension limit.
pub(crate) fn grid(n: u32) -> (u32, u32) {
    const MAX: u32 = 65535;
    if n <= MAX {
        (n.max(1), 1)
    } else {
        (MAX, n.div_ceil(MAX))
    }
}

/// Map a MAP_READ buffer, wait for the device, copy out `bytes` bytes (counted: one
/// blocking wait, the bytes read back).
pub(crate) fn read_mapped(ctx: &GpuContext, buf: &wgpu::Buffer, bytes: u64, out: &mut Vec<u8>) -> Result<(), GpuError> {
    out.clear();
    if bytes == 0 {
        return Ok(());
    }
    let slice = buf.slice(0..bytes);
    let (tx, rx) = std::sync::mpsc::channel();
    slice.map_async(wgpu::MapMode::Read, move |r| {
        let _ = tx.send(r);
    });
    ctx.tally.waited();
    ctx.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| GpuError::Readback(e.to_string()))?;
    rx.recv().map_err(|e| GpuError::Readback(e.to_string()))?.map_err(|e| GpuError::Readback(e.to_string()))?;
    {
        let view = slice.get_mapped_range().map_err(|e| GpuError::Readback(e.to_string()))?;
        out.extend_from_slice(&view);
        ctx.tally.read_back(bytes);
    }
    buf.unmap();
    Ok(())
}

/// Wait until all submitted work is done (counted).
pub(crate) fn wait(ctx: &GpuContext) -> Result<(), GpuError> {
    ctx.tally.waited();
    ctx.device.poll(wgpu::PollType::wait_indefinitely()).map(|_| ()).map_err(|e| GpuError::Readback(e.to_string()))
}
