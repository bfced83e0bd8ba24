//! The wgpu renderer: depth-only occluder pre-pass (one indexed draw per sector, straight
//! from the vertex/index buffers, `GpuVertex` layout), hologram pass, per-pixel composite
//! and optional debug views; one batched readback per view. Runs headless on lavapipe.

use crate::camera::Camera;
use crate::hologram::Hologram;
use crate::view::{DebugView, Occluder, RenderSettings, SeeThrough, ViewInput, ViewOutput};
use crate::{RenderError, Result};
use bytemuck::{Pod, Zeroable};
use glam::{Mat4, Vec3};
use occlude_core::SectorKey;
use occlude_gpu::{DeviceConfig, GpuContext, GpuReconstruction, GpuVertex};
use std::time::Instant;
use wgpu::util::DeviceExt;

/// The WGSL source of all passes.
pub const SHADER: &str = include_str!("shaders/render.wgsl");

const DEPTH: wgpu::TextureFormat = wgpu::TextureFormat::Depth32Float;
const RGBA: wgpu::TextureFormat = wgpu::TextureFormat::Rgba8Unorm;
const R32: wgpu::TextureFormat = wgpu::TextureFormat::R32Float;
const R8: wgpu::TextureFormat = wgpu::TextureFormat::R8Unorm;
const NONE_Z: f32 = 3.0e38;
const DRAW_STRIDE: u64 = 256;

#[repr(C)]
#[derive(Copy, Clone, Debug, Pod, Zeroable)]
struct ViewUniform {
    clip_from_world: [[f32; 4]; 4],
    camera_from_world: [[f32; 4]; 4],
    params: [f32; 4],
    flags: [u32; 4],
}
const _: () = assert!(std::mem::size_of::<ViewUniform>() == 160);

#[repr(C)]
#[derive(Copy, Clone, Debug, Pod, Zeroable)]
struct DrawUniform {
    colour: [f32; 4],
    mode: [u32; 4],
}

#[repr(C)]
#[derive(Copy, Clone, Debug, Pod, Zeroable)]
struct HoloVertex {
    position: [f32; 3],
    normal: [f32; 3],
    colour: [f32; 4],
}
const _: () = assert!(std::mem::size_of::<HoloVertex>() == 40);

/// An occluder that already lives on the GPU (e.g. from
/// [`GpuReconstruction::sector_buffers`]): `GpuVertex` vertices, `u32` indices.
#[derive(Clone, Debug)]
pub struct ExternalOccluder {
    /// Vertex buffer (`GpuVertex` layout, usage VERTEX).
    pub vertices: wgpu::Buffer,
    /// Index buffer (`u32`, usage INDEX).
    pub indices: wgpu::Buffer,
    /// First index to draw (a GPU reconstruction's mesh arena holds many sectors).
    pub first_index: u32,
    /// Indices to draw.
    pub index_count: u32,
    /// Sector tag for the debug view.
    pub sector: Option<SectorKey>,
    /// LoD tag for the debug view.
    pub lod: u8,
    /// World bounds for frustum culling, if known.
    pub bounds: Option<(Vec3, Vec3)>,
}

impl ExternalOccluder {
    /// Every published sector mesh of a GPU reconstruction (sorted by sector). The
    /// renderer must share its device ([`GpuRenderer::with_context`]).
    pub fn from_reconstruction(recon: &GpuReconstruction) -> Vec<ExternalOccluder> {
        recon
            .sector_keys()
            .into_iter()
            .filter_map(|k| {
                recon.sector_buffers(k).filter(|b| b.2 > 0).map(|(v, i, n)| ExternalOccluder {
                    vertices: v.clone(),
                    indices: i.clone(),
                    first_index: recon.sector_first_index(k).unwrap_or(0),
                    index_count: n,
                    sector: Some(k),
                    lod: 0,
                    bounds: None,
                })
            })
            .collect()
    }
}

#[derive(Debug)]
struct Targets {
    size: (u32, u32),
    occ_depth: wgpu::TextureView,
    holo_depth: wgpu::TextureView,
    holo_colour: wgpu::TextureView,
    holo_z: wgpu::Texture,
    holo_z_view: wgpu::TextureView,
    live: wgpu::Texture,
    camera: wgpu::Texture,
    composite: wgpu::Texture,
    mask: wgpu::Texture,
    occ_z: wgpu::Texture,
    debug_colour: wgpu::Texture,
    debug_depth: wgpu::TextureView,
    composite_bg: wgpu::BindGroup,
    views: [wgpu::TextureView; 4], // composite, mask, occ_z, debug colour
}

/// GPU occlusion renderer.
#[derive(Debug)]
pub struct GpuRenderer {
    device: wgpu::Device,
    queue: wgpu::Queue,
    adapter: String,
    view_buf: wgpu::Buffer,
    view_bg: wgpu::BindGroup,
    draw_bgl: wgpu::BindGroupLayout,
    tex_bgl: wgpu::BindGroupLayout,
    occluder_pipe: wgpu::RenderPipeline,
    hologram_pipe: wgpu::RenderPipeline,
    debug_pipe: wgpu::RenderPipeline,
    composite_pipe: wgpu::RenderPipeline,
    occluders: Vec<ExternalOccluder>,
    holo: Option<(wgpu::Buffer, wgpu::Buffer, u32)>,
    draw_buf: Option<(wgpu::Buffer, wgpu::BindGroup, usize)>,
    targets: Option<Targets>,
}

fn tex(
    device: &wgpu::Device,
    label: &str,
    w: u32,
    h: u32,
    format: wgpu::TextureFormat,
    usage: wgpu::TextureUsages,
) -> wgpu::Texture {
    device.create_texture(&wgpu::TextureDescriptor {
        label: Some(label),
        size: wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 },
        mip_level_count: 1,
        sample_count: 1,
        dimension: wgpu::TextureDimension::D2,
        format,
        usage,
        view_formats: &[],
    })
}

fn padded_row(bytes: u32) -> u32 {
    bytes.div_ceil(wgpu::COPY_BYTES_PER_ROW_ALIGNMENT) * wgpu::COPY_BYTES_PER_ROW_ALIGNMENT
}

fn depth_att(v: &wgpu::TextureView) -> Option<wgpu::RenderPassDepthStencilAttachment<'_>> {
    Some(wgpu::RenderPassDepthStencilAttachment {
        view: v,
        depth_ops: Some(wgpu::Operations { load: wgpu::LoadOp::Clear(1.0), store: wgpu::StoreOp::Store }),
        stencil_ops: None,
    })
}

fn colour_att(v: &wgpu::TextureView, clear: f64) -> Option<wgpu::RenderPassColorAttachment<'_>> {
    Some(wgpu::RenderPassColorAttachment {
        view: v,
        depth_slice: None,
        resolve_target: None,
        ops: wgpu::Operations {
            load: wgpu::LoadOp::Clear(wgpu::Color { r: clear, g: 0.0, b: 0.0, a: 1.0 }),
            store: wgpu::StoreOp::Store,
        },
    })
}

fn mat(m: Mat4) -> [[f32; 4]; 4] {
    m.to_cols_array_2d()
}

impl GpuRenderer {
    /// Open an adapter (see [`occlude_gpu::open_device`]) and build the pipelines.
    pub fn open(cfg: &DeviceConfig) -> Result<Self> {
        let ctx = occlude_gpu::open_device(cfg)?;
        Ok(Self::with_context(&ctx))
    }

    /// Build on an existing device (share it with a [`GpuReconstruction`] to draw its
    /// sector buffers directly).
    pub fn with_context(ctx: &GpuContext) -> Self {
        Self::with_device(ctx.device.clone(), ctx.queue.clone(), ctx.info.name.clone())
    }

    /// Build on a device and queue.
    pub fn with_device(device: wgpu::Device, queue: wgpu::Queue, adapter: String) -> Self {
        let module = device.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("occlude-render"),
            source: wgpu::ShaderSource::Wgsl(SHADER.into()),
        });
        let uniform_entry = |binding: u32, dynamic: bool, vis: wgpu::ShaderStages| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: vis,
            ty: wgpu::BindingType::Buffer {
                ty: wgpu::BufferBindingType::Uniform,
                has_dynamic_offset: dynamic,
                min_binding_size: None,
            },
            count: None,
        };
        let vf = wgpu::ShaderStages::VERTEX_FRAGMENT;
        let view_bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("view"),
            entries: &[uniform_entry(0, false, vf)],
        });
        let draw_bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("draw"),
            entries: &[uniform_entry(0, true, vf)],
        });
        let t = |binding: u32, sample_type: wgpu::TextureSampleType| wgpu::BindGroupLayoutEntry {
            binding,
            visibility: wgpu::ShaderStages::FRAGMENT,
            ty: wgpu::BindingType::Texture {
                sample_type,
                view_dimension: wgpu::TextureViewDimension::D2,
                multisampled: false,
            },
            count: None,
        };
        let unf = wgpu::TextureSampleType::Float { filterable: false };
        let tex_bgl = device.create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
            label: Some("composite textures"),
            entries: &[t(0, wgpu::TextureSampleType::Depth), t(1, unf), t(2, unf), t(3, unf), t(4, unf)],
        });
        let view_buf = device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("view uniform"),
            size: std::mem::size_of::<ViewUniform>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let view_bg = device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("view"),
            layout: &view_bgl,
            entries: &[wgpu::BindGroupEntry { binding: 0, resource: view_buf.as_entire_binding() }],
        });
        let layout = |groups: &[Option<&wgpu::BindGroupLayout>]| {
            device.create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
                label: None,
                bind_group_layouts: groups,
                immediate_size: 0,
            })
        };
        let l_view = layout(&[Some(&view_bgl)]);
        let l_debug = layout(&[Some(&view_bgl), Some(&draw_bgl)]);
        let l_comp = layout(&[Some(&view_bgl), None, Some(&tex_bgl)]);
        let depth = |write: bool| {
            Some(wgpu::DepthStencilState {
                format: DEPTH,
                depth_write_enabled: Some(write),
                depth_compare: Some(wgpu::CompareFunction::Less),
                stencil: wgpu::StencilState::default(),
                bias: wgpu::DepthBiasState::default(),
            })
        };
        let prim = wgpu::PrimitiveState { cull_mode: None, ..Default::default() };
        let pos_only = [wgpu::VertexAttribute { format: wgpu::VertexFormat::Float32x3, offset: 0, shader_location: 0 }];
        let occ_layout = wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<GpuVertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &pos_only,
        };
        let holo_attrs = wgpu::vertex_attr_array![0 => Float32x3, 1 => Float32x3, 2 => Float32x4];
        let holo_layout = wgpu::VertexBufferLayout {
            array_stride: std::mem::size_of::<HoloVertex>() as u64,
            step_mode: wgpu::VertexStepMode::Vertex,
            attributes: &holo_attrs,
        };
        let target = |f: wgpu::TextureFormat| {
            Some(wgpu::ColorTargetState { format: f, blend: None, write_mask: wgpu::ColorWrites::ALL })
        };
        let pipe = |label: &str,
                    layout: &wgpu::PipelineLayout,
                    vs: &str,
                    buffers: &[Option<wgpu::VertexBufferLayout>],
                    fs: Option<(&str, &[Option<wgpu::ColorTargetState>])>,
                    depth_stencil: Option<wgpu::DepthStencilState>| {
            device.create_render_pipeline(&wgpu::RenderPipelineDescriptor {
                label: Some(label),
                layout: Some(layout),
                vertex: wgpu::VertexState {
                    module: &module,
                    entry_point: Some(vs),
                    compilation_options: Default::default(),
                    buffers,
                },
                primitive: prim,
                depth_stencil,
                multisample: wgpu::MultisampleState::default(),
                fragment: fs.map(|(e, targets)| wgpu::FragmentState {
                    module: &module,
                    entry_point: Some(e),
                    compilation_options: Default::default(),
                    targets,
                }),
                multiview_mask: None,
                cache: None,
            })
        };
        let occluder_pipe = pipe("occluder pre-pass", &l_view, "occluder_vs", &[Some(occ_layout)], None, depth(true));
        let hologram_pipe = pipe(
            "holograms",
            &l_view,
            "hologram_vs",
            &[Some(holo_layout)],
            Some(("hologram_fs", &[target(RGBA), target(R32)])),
            depth(true),
        );
        let debug_pipe = pipe(
            "debug",
            &l_debug,
            "debug_vs",
            &[Some(GpuVertex::layout())],
            Some(("debug_fs", &[target(RGBA)])),
            depth(true),
        );
        let composite_pipe = pipe(
            "composite",
            &l_comp,
            "composite_vs",
            &[],
            Some(("composite_fs", &[target(RGBA), target(R8), target(R32)])),
            None,
        );
        GpuRenderer {
            device,
            queue,
            adapter,
            view_buf,
            view_bg,
            draw_bgl,
            tex_bgl,
            occluder_pipe,
            hologram_pipe,
            debug_pipe,
            composite_pipe,
            occluders: Vec::new(),
            holo: None,
            draw_buf: None,
            targets: None,
        }
    }

    /// Adapter name.
    pub fn adapter_name(&self) -> &str {
        &self.adapter
    }

    /// Upload occluder meshes (one vertex and index buffer per occluder, `GpuVertex`).
    pub fn set_occluders(&mut self, occluders: &[Occluder]) {
        self.occluders = occluders
            .iter()
            .filter(|o| o.mesh.triangle_count() > 0)
            .map(|o| {
                let m = &o.mesh;
                let verts: Vec<GpuVertex> = m
                    .positions
                    .iter()
                    .enumerate()
                    .map(|(i, p)| GpuVertex {
                        position: p.to_array(),
                        normal: m.normals.get(i).copied().unwrap_or(Vec3::Y).to_array(),
                    })
                    .collect();
                ExternalOccluder {
                    vertices: self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                        label: Some("occluder vertices"),
                        contents: bytemuck::cast_slice(&verts),
                        usage: wgpu::BufferUsages::VERTEX,
                    }),
                    indices: self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                        label: Some("occluder indices"),
                        contents: bytemuck::cast_slice(&m.indices),
                        usage: wgpu::BufferUsages::INDEX,
                    }),
                    first_index: 0,
                    index_count: (m.indices.len() / 3 * 3) as u32,
                    sector: o.sector,
                    lod: o.lod,
                    bounds: m.bounds(),
                }
            })
            .collect();
        self.draw_buf = None;
    }

    /// Use occluders that already live on this renderer's device (sector buffers of a
    /// [`GpuReconstruction`]); replaces the current ones.
    pub fn set_external_occluders(&mut self, occluders: Vec<ExternalOccluder>) {
        self.occluders = occluders.into_iter().filter(|o| o.index_count > 0).collect();
        self.draw_buf = None;
    }

    /// Upload the holograms (one merged buffer).
    pub fn set_holograms(&mut self, holograms: &[Hologram]) {
        let mut verts: Vec<HoloVertex> = Vec::new();
        let mut idx: Vec<u32> = Vec::new();
        for h in holograms {
            let base = verts.len() as u32;
            let m = &h.mesh;
            for (i, p) in m.positions.iter().enumerate() {
                verts.push(HoloVertex {
                    position: p.to_array(),
                    normal: m.normals.get(i).copied().unwrap_or(Vec3::Y).to_array(),
                    colour: h.colour.extend(1.0).to_array(),
                });
            }
            idx.extend(m.indices[..m.indices.len() / 3 * 3].iter().map(|i| base + i));
        }
        if idx.is_empty() {
            self.holo = None;
            return;
        }
        let vb = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("hologram vertices"),
            contents: bytemuck::cast_slice(&verts),
            usage: wgpu::BufferUsages::VERTEX,
        });
        let ib = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("hologram indices"),
            contents: bytemuck::cast_slice(&idx),
            usage: wgpu::BufferUsages::INDEX,
        });
        self.holo = Some((vb, ib, idx.len() as u32));
    }

    fn ensure_draw_uniforms(&mut self) {
        let n = self.occluders.len().max(1) * 3;
        if self.draw_buf.as_ref().is_some_and(|d| d.2 == n) {
            return;
        }
        // Per occluder three entries: normal view, LoD colour, sector colour.
        let mut bytes = vec![0u8; n * DRAW_STRIDE as usize];
        for (i, o) in self.occluders.iter().enumerate() {
            for (j, dv) in [DebugView::Normal, DebugView::Lod, DebugView::Sector].into_iter().enumerate() {
                let c = Occluder::debug_colour(o.sector, o.lod, dv);
                let u = DrawUniform { colour: c.extend(1.0).to_array(), mode: [(j > 0) as u32, 0, 0, 0] };
                let off = (i * 3 + j) * DRAW_STRIDE as usize;
                bytes[off..off + 32].copy_from_slice(bytemuck::bytes_of(&u));
            }
        }
        let buf = self.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("draw uniforms"),
            contents: &bytes,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let bg = self.device.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("draw"),
            layout: &self.draw_bgl,
            entries: &[wgpu::BindGroupEntry {
                binding: 0,
                resource: wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &buf,
                    offset: 0,
                    size: std::num::NonZeroU64::new(32),
                }),
            }],
        });
        self.draw_buf = Some((buf, bg, n));
    }

    fn ensure_targets(&mut self, w: u32, h: u32) {
        if self.targets.as_ref().is_some_and(|t| t.size == (w, h)) {
            return;
        }
        use wgpu::TextureUsages as U;
        let d = &self.device;
        let view = |t: &wgpu::Texture| t.create_view(&Default::default());
        let occ_depth = view(&tex(d, "occluder depth", w, h, DEPTH, U::RENDER_ATTACHMENT | U::TEXTURE_BINDING));
        let holo_depth = view(&tex(d, "hologram depth", w, h, DEPTH, U::RENDER_ATTACHMENT));
        let holo_colour = view(&tex(d, "hologram colour", w, h, RGBA, U::RENDER_ATTACHMENT | U::TEXTURE_BINDING));
        let holo_z = tex(d, "hologram z", w, h, R32, U::RENDER_ATTACHMENT | U::TEXTURE_BINDING | U::COPY_SRC);
        let live = tex(d, "live depth", w, h, R32, U::TEXTURE_BINDING | U::COPY_DST);
        let camera = tex(d, "camera colour", w, h, RGBA, U::TEXTURE_BINDING | U::COPY_DST);
        let out = U::RENDER_ATTACHMENT | U::COPY_SRC;
        let composite = tex(d, "composite", w, h, RGBA, out);
        let mask = tex(d, "mask", w, h, R8, out);
        let occ_z = tex(d, "occluder z", w, h, R32, out);
        let debug_colour = tex(d, "debug colour", w, h, RGBA, out);
        let debug_depth = view(&tex(d, "debug depth", w, h, DEPTH, U::RENDER_ATTACHMENT));
        let holo_z_view = view(&holo_z);
        let composite_bg = d.create_bind_group(&wgpu::BindGroupDescriptor {
            label: Some("composite textures"),
            layout: &self.tex_bgl,
            entries: &[
                wgpu::BindGroupEntry { binding: 0, resource: wgpu::BindingResource::TextureView(&occ_depth) },
                wgpu::BindGroupEntry { binding: 1, resource: wgpu::BindingResource::TextureView(&holo_colour) },
                wgpu::BindGroupEntry { binding: 2, resource: wgpu::BindingResource::TextureView(&holo_z_view) },
                wgpu::BindGroupEntry { binding: 3, resource: wgpu::BindingResource::TextureView(&view(&live)) },
                wgpu::BindGroupEntry { binding: 4, resource: wgpu::BindingResource::TextureView(&view(&camera)) },
            ],
        });
        let views = [view(&composite), view(&mask), view(&occ_z), view(&debug_colour)];
        self.targets = Some(Targets {
            size: (w, h),
            occ_depth,
            holo_depth,
            holo_colour,
            holo_z,
            holo_z_view,
            live,
            camera,
            composite,
            mask,
            occ_z,
            debug_colour,
            debug_depth,
            composite_bg,
            views,
        });
    }

    /// Render every view (each: passes, one submit, one batched readback).
    pub fn render(&mut self, views: &[ViewInput<'_>], s: &RenderSettings) -> Result<Vec<ViewOutput>> {
        views.iter().map(|v| self.render_view(v, s)).collect()
    }

    fn visible(cam: &Camera, s: &RenderSettings, bounds: Option<(Vec3, Vec3)>) -> bool {
        let Some((lo, hi)) = bounds else { return true };
        let k = cam.intrinsics;
        let corners: Vec<Vec3> = (0..8)
            .map(|i| {
                cam.to_camera(Vec3::new(
                    if i & 1 == 0 { lo.x } else { hi.x },
                    if i & 2 == 0 { lo.y } else { hi.y },
                    if i & 4 == 0 { lo.z } else { hi.z },
                ))
            })
            .collect();
        // Outside when all corners lie beyond one frustum plane (conservative).
        let (l, r) = (-(k.cx + 0.5) / k.fx, (k.width as f32 - 0.5 - k.cx) / k.fx);
        let (t, b) = (-(k.cy + 0.5) / k.fy, (k.height as f32 - 0.5 - k.cy) / k.fy);
        let all = |f: &dyn Fn(&Vec3) -> bool| corners.iter().all(f);
        !(all(&|p| p.z < s.projection.near_m)
            || all(&|p| p.z > s.projection.far_m)
            || all(&|p| p.x < l * p.z)
            || all(&|p| p.x > r * p.z)
            || all(&|p| p.y < t * p.z)
            || all(&|p| p.y > b * p.z))
    }

    fn render_view(&mut self, view: &ViewInput<'_>, s: &RenderSettings) -> Result<ViewOutput> {
        view.validate()?;
        let t0 = Instant::now();
        let cam = view.camera;
        let k = cam.intrinsics;
        let (w, h) = (k.width, k.height);
        self.ensure_targets(w, h);
        self.ensure_draw_uniforms();
        let (a, b) = s.projection.depth_coeffs();
        let u = ViewUniform {
            clip_from_world: mat(s.projection.clip_from_world(&cam)),
            camera_from_world: mat(cam.world_from_camera.inverse().to_mat4()),
            params: [a, b, s.hybrid_tolerance_m.unwrap_or(0.0), s.hologram_alpha],
            flags: [
                (s.mode == SeeThrough::Video) as u32,
                view.live_depth.is_some() as u32,
                view.colour.is_some() as u32,
                s.hybrid_tolerance_m.is_some() as u32,
            ],
        };
        self.queue.write_buffer(&self.view_buf, 0, bytemuck::bytes_of(&u));
        let tg = self.targets.as_ref().ok_or_else(|| RenderError::Wgpu("targets missing".into()))?;
        let extent = wgpu::Extent3d { width: w, height: h, depth_or_array_layers: 1 };
        if let Some(live) = view.live_depth {
            let clean: Vec<f32> = live.iter().map(|&z| if z.is_finite() && z > 0.0 { z } else { 0.0 }).collect();
            self.queue.write_texture(
                tg.live.as_image_copy(),
                bytemuck::cast_slice(&clean),
                wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(w * 4), rows_per_image: Some(h) },
                extent,
            );
        }
        if let Some(c) = view.colour {
            self.queue.write_texture(
                tg.camera.as_image_copy(),
                c,
                wgpu::TexelCopyBufferLayout { offset: 0, bytes_per_row: Some(w * 4), rows_per_image: Some(h) },
                extent,
            );
        }
        let visible: Vec<usize> =
            (0..self.occluders.len()).filter(|&i| Self::visible(&cam, s, self.occluders[i].bounds)).collect();
        let mut enc = self.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("view") });
        {
            // 1. Occluder pre-pass: depth only, one draw per visible sector.
            let mut rp = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("occluder pre-pass"),
                color_attachments: &[],
                depth_stencil_attachment: depth_att(&tg.occ_depth),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            rp.set_pipeline(&self.occluder_pipe);
            rp.set_bind_group(0, &self.view_bg, &[]);
            for &i in &visible {
                let o = &self.occluders[i];
                rp.set_vertex_buffer(0, o.vertices.slice(..));
                rp.set_index_buffer(o.indices.slice(..), wgpu::IndexFormat::Uint32);
                rp.draw_indexed(o.first_index..o.first_index + o.index_count, 0, 0..1);
            }
        }
        {
            // 2. Holograms: colour and z with their own depth buffer.
            let mut rp = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("holograms"),
                color_attachments: &[colour_att(&tg.holo_colour, 0.0), colour_att(&tg.holo_z_view, NONE_Z as f64)],
                depth_stencil_attachment: depth_att(&tg.holo_depth),
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            if let Some((vb, ib, n)) = &self.holo {
                rp.set_pipeline(&self.hologram_pipe);
                rp.set_bind_group(0, &self.view_bg, &[]);
                rp.set_vertex_buffer(0, vb.slice(..));
                rp.set_index_buffer(ib.slice(..), wgpu::IndexFormat::Uint32);
                rp.draw_indexed(0..*n, 0, 0..1);
            }
        }
        {
            // 3. Depth test against the occluder (hybrid) and composite.
            let mut rp = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                label: Some("composite"),
                color_attachments: &[
                    colour_att(&tg.views[0], 0.0),
                    colour_att(&tg.views[1], 0.0),
                    colour_att(&tg.views[2], NONE_Z as f64),
                ],
                depth_stencil_attachment: None,
                timestamp_writes: None,
                occlusion_query_set: None,
                multiview_mask: None,
            });
            rp.set_pipeline(&self.composite_pipe);
            rp.set_bind_group(0, &self.view_bg, &[]);
            rp.set_bind_group(2, &tg.composite_bg, &[]);
            rp.draw(0..3, 0..1);
        }
        // Readback layout: composite, mask, hologram z, occluder z, then debug views.
        let rows = [padded_row(w * 4), padded_row(w), padded_row(w * 4), padded_row(w * 4)];
        let n_dbg = s.debug.len();
        let img_bytes = |row: u32| row as u64 * h as u64;
        let mut offsets = Vec::new();
        let mut total = 0u64;
        for r in rows.iter().copied().chain(std::iter::repeat_n(padded_row(w * 4), n_dbg)) {
            offsets.push((total, r));
            total += img_bytes(r);
        }
        let readback = self.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("view readback"),
            size: total,
            usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        let copy = |enc: &mut wgpu::CommandEncoder, t: &wgpu::Texture, slot: usize| {
            let (offset, row) = offsets[slot];
            enc.copy_texture_to_buffer(
                t.as_image_copy(),
                wgpu::TexelCopyBufferInfo {
                    buffer: &readback,
                    layout: wgpu::TexelCopyBufferLayout { offset, bytes_per_row: Some(row), rows_per_image: Some(h) },
                },
                extent,
            );
        };
        copy(&mut enc, &tg.composite, 0);
        copy(&mut enc, &tg.mask, 1);
        copy(&mut enc, &tg.holo_z, 2);
        copy(&mut enc, &tg.occ_z, 3);
        if n_dbg > 0 {
            let (_, dbg_bg, _) = self.draw_buf.as_ref().ok_or_else(|| RenderError::Wgpu("draw uniforms".into()))?;
            for (j, dv) in s.debug.iter().enumerate() {
                {
                    let mut rp = enc.begin_render_pass(&wgpu::RenderPassDescriptor {
                        label: Some("debug view"),
                        color_attachments: &[colour_att(&tg.views[3], 0.0)],
                        depth_stencil_attachment: depth_att(&tg.debug_depth),
                        timestamp_writes: None,
                        occlusion_query_set: None,
                        multiview_mask: None,
                    });
                    rp.set_pipeline(&self.debug_pipe);
                    rp.set_bind_group(0, &self.view_bg, &[]);
                    let slot = match dv {
                        DebugView::Normal => 0,
                        DebugView::Lod => 1,
                        DebugView::Sector => 2,
                    };
                    for &i in &visible {
                        let o = &self.occluders[i];
                        rp.set_bind_group(1, dbg_bg, &[((i * 3 + slot) as u64 * DRAW_STRIDE) as u32]);
                        rp.set_vertex_buffer(0, o.vertices.slice(..));
                        rp.set_index_buffer(o.indices.slice(..), wgpu::IndexFormat::Uint32);
                        rp.draw_indexed(o.first_index..o.first_index + o.index_count, 0, 0..1);
                    }
                }
                copy(&mut enc, &tg.debug_colour, 4 + j);
            }
        }
        self.queue.submit([enc.finish()]);
        let slice = readback.slice(..);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        self.device.poll(wgpu::PollType::wait_indefinitely()).map_err(|e| RenderError::Wgpu(e.to_string()))?;
        rx.recv().map_err(|e| RenderError::Wgpu(e.to_string()))?.map_err(|e| RenderError::Wgpu(e.to_string()))?;
        let data = slice.get_mapped_range().map_err(|e| RenderError::Wgpu(e.to_string()))?;
        let unpad = |slot: usize, bpp: usize| -> Vec<u8> {
            let (off, row) = offsets[slot];
            let mut out = Vec::with_capacity(w as usize * h as usize * bpp);
            for y in 0..h as usize {
                let s0 = off as usize + y * row as usize;
                out.extend_from_slice(&data[s0..s0 + w as usize * bpp]);
            }
            out
        };
        let floats = |bytes: Vec<u8>| -> Vec<f32> {
            bytes
                .chunks_exact(4)
                .map(|c| {
                    let z = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                    if z >= 1.0e30 {
                        f32::INFINITY
                    } else {
                        z
                    }
                })
                .collect()
        };
        let composite = unpad(0, 4);
        let mask = unpad(1, 1);
        let hologram_depth = floats(unpad(2, 4));
        let occluder_depth = floats(unpad(3, 4));
        let debug = s.debug.iter().enumerate().map(|(j, &dv)| (dv, unpad(4 + j, 4))).collect();
        drop(data);
        readback.unmap();
        Ok(ViewOutput {
            width: w,
            height: h,
            composite,
            mask,
            hologram_depth,
            occluder_depth,
            debug,
            render_ms: t0.elapsed().as_secs_f64() * 1e3,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wgsl_validates_with_naga() {
        let module = naga::front::wgsl::parse_str(SHADER).expect("WGSL parses");
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
            .validate(&module)
            .expect("WGSL validates");
    }

    #[test]
    fn uniform_layouts_match_the_shader() {
        assert_eq!(std::mem::size_of::<ViewUniform>(), 160);
        assert_eq!(std::mem::offset_of!(ViewUniform, params), 128);
        assert_eq!(std::mem::offset_of!(ViewUniform, flags), 144);
        assert_eq!(std::mem::size_of::<DrawUniform>(), 32);
        assert_eq!(std::mem::size_of::<HoloVertex>(), 40);
    }
}
