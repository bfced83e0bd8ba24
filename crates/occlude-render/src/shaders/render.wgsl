// Occlude AR occlusion renderer. One view uniform for all passes:
//   occluder_vs            depth-only pre-pass of the sector meshes (no fragment stage)
//   hologram_vs/_fs        holograms: shaded colour + linear z-depth, own depth buffer
//   debug_vs/_fs           occluder mesh coloured by normal, LoD or sector
//   composite_vs/_fs       per-pixel depth test of holograms against the occluder depth
//                          (hybrid with live depth), optical / video see-through, mask
// Mirrors `view.rs` / `cpu.rs`; keep the rules identical.

struct View {
    clip_from_world: mat4x4<f32>,
    camera_from_world: mat4x4<f32>,
    // depth a, depth b (ndc = a + b / z), hybrid tolerance m, hologram alpha
    params: vec4<f32>,
    // mode (0 optical, 1 video), has live depth, has colour, hybrid on
    flags: vec4<u32>,
};

@group(0) @binding(0) var<uniform> view: View;

const NONE_Z: f32 = 3.0e38;

// ---- occluder pre-pass ------------------------------------------------------------

@vertex
fn occluder_vs(@location(0) position: vec3<f32>) -> @builtin(position) vec4<f32> {
    return view.clip_from_world * vec4<f32>(position, 1.0);
}

// ---- holograms ------------------------------------------------------------------

struct HoloOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) normal: vec3<f32>,
    @location(1) colour: vec4<f32>,
    @location(2) z: f32,
};

@vertex
fn hologram_vs(
    @location(0) position: vec3<f32>,
    @location(1) normal: vec3<f32>,
    @location(2) colour: vec4<f32>,
) -> HoloOut {
    var o: HoloOut;
    o.clip = view.clip_from_world * vec4<f32>(position, 1.0);
    o.normal = normal;
    o.colour = colour;
    o.z = (view.camera_from_world * vec4<f32>(position, 1.0)).z;
    return o;
}

fn headlight(n_cam_z: f32) -> f32 {
    return 0.3 + 0.7 * min(abs(n_cam_z), 1.0);
}

struct HoloTargets {
    @location(0) colour: vec4<f32>,
    @location(1) z: vec4<f32>,
};

@fragment
fn hologram_fs(i: HoloOut) -> HoloTargets {
    let n = normalize(i.normal);
    let nc = (view.camera_from_world * vec4<f32>(n, 0.0)).z;
    var t: HoloTargets;
    t.colour = vec4<f32>(i.colour.rgb * headlight(nc), 1.0);
    t.z = vec4<f32>(i.z, 0.0, 0.0, 0.0);
    return t;
}

// ---- debug views ----------------------------------------------------------------

struct Draw {
    colour: vec4<f32>,
    // x: 0 normal, 1 flat colour with head light
    mode: vec4<u32>,
};

@group(1) @binding(0) var<uniform> draw: Draw;

struct DebugOut {
    @builtin(position) clip: vec4<f32>,
    @location(0) normal: vec3<f32>,
};

@vertex
fn debug_vs(@location(0) position: vec3<f32>, @location(1) normal: vec3<f32>) -> DebugOut {
    var o: DebugOut;
    o.clip = view.clip_from_world * vec4<f32>(position, 1.0);
    o.normal = normal;
    return o;
}

@fragment
fn debug_fs(i: DebugOut) -> @location(0) vec4<f32> {
    let n = normalize(i.normal);
    if draw.mode.x == 0u {
        return vec4<f32>(n * 0.5 + vec3<f32>(0.5), 1.0);
    }
    let nc = (view.camera_from_world * vec4<f32>(n, 0.0)).z;
    return vec4<f32>(draw.colour.rgb * headlight(nc), 1.0);
}

// ---- composite ------------------------------------------------------------------

@group(2) @binding(0) var occ_depth: texture_depth_2d;
@group(2) @binding(1) var holo_colour: texture_2d<f32>;
@group(2) @binding(2) var holo_z: texture_2d<f32>;
@group(2) @binding(3) var live_depth: texture_2d<f32>;
@group(2) @binding(4) var camera_colour: texture_2d<f32>;

@vertex
fn composite_vs(@builtin(vertex_index) i: u32) -> @builtin(position) vec4<f32> {
    // One triangle covering the viewport.
    let x = f32((i << 1u) & 2u) * 2.0 - 1.0;
    let y = f32(i & 2u) * 2.0 - 1.0;
    return vec4<f32>(x, y, 0.0, 1.0);
}

struct CompositeTargets {
    @location(0) colour: vec4<f32>,
    @location(1) mask: vec4<f32>,
    @location(2) occ_z: vec4<f32>,
};

@fragment
fn composite_fs(@builtin(position) frag: vec4<f32>) -> CompositeTargets {
    let p = vec2<i32>(frag.xy);
    let d = textureLoad(occ_depth, p, 0);
    var mesh_z = NONE_Z;
    if d < 1.0 {
        mesh_z = view.params.y / (d - view.params.x);
    }
    var oz = mesh_z;
    if view.flags.w == 1u && view.flags.y == 1u {
        let live = textureLoad(live_depth, p, 0).r;
        // Same rule as `hybrid_depth`: a valid live sample that disagrees decides.
        if live > 0.0 && live < NONE_Z && abs(live - mesh_z) > view.params.z {
            oz = live;
        }
    }
    let hz = textureLoad(holo_z, p, 0).r;
    let present = hz < 1.0e30;
    let visible = present && hz < oz;
    var bg = vec4<f32>(0.0, 0.0, 0.0, 1.0);
    if view.flags.x == 1u && view.flags.z == 1u {
        bg = vec4<f32>(textureLoad(camera_colour, p, 0).rgb, 1.0);
    }
    let hc = textureLoad(holo_colour, p, 0).rgb;
    var t: CompositeTargets;
    if view.flags.x == 0u {
        t.colour = select(vec4<f32>(0.0, 0.0, 0.0, 1.0), vec4<f32>(hc, 1.0), visible);
    } else {
        t.colour = select(bg, vec4<f32>(mix(bg.rgb, hc, clamp(view.params.w, 0.0, 1.0)), 1.0), visible);
    }
    var m = 0.0;
    if present {
        m = select(1.0, 2.0, visible) / 255.0;
    }
    t.mask = vec4<f32>(m, 0.0, 0.0, 0.0);
    t.occ_z = vec4<f32>(oz, 0.0, 0.0, 0.0);
    return t;
}
