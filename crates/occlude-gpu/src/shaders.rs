//! WGSL sources, included at compile time. Kernels that touch voxels get `common.wgsl`
//! prepended.

/// Voxel packing helpers shared by the kernels.
pub const COMMON: &str = include_str!("../shaders/common.wgsl");
/// Projective depth fusion.
pub const FUSION_DEPTH: &str = include_str!("../shaders/fusion_depth.wgsl");
/// Projective depth fusion with the moving-object mechanisms (compiled after
/// `fusion_depth.wgsl`, whose params and bindings it shares).
pub const FUSION_DYNAMIC: &str = include_str!("../shaders/fusion_dynamic.wgsl");
/// Point-cloud ray fusion.
pub const FUSION_POINTS: &str = include_str!("../shaders/fusion_points.wgsl");
/// Marching cubes: count, scan, emit.
pub const MESH: &str = include_str!("../shaders/mesh.wgsl");
/// Clear brick slots.
pub const CLEAR_SLOTS: &str = include_str!("../shaders/clear_slots.wgsl");

/// Every shader module as compiled: (name, full source).
pub fn modules() -> Vec<(&'static str, String)> {
    vec![
        ("fusion_depth", format!("{COMMON}\n{FUSION_DEPTH}")),
        ("fusion_dynamic", format!("{COMMON}\n{FUSION_DEPTH}\n{FUSION_DYNAMIC}")),
        ("fusion_points", format!("{COMMON}\n{FUSION_POINTS}")),
        ("mesh", format!("{COMMON}\n{MESH}")),
        ("clear_slots", CLEAR_SLOTS.to_string()),
    ]
}

#[cfg(test)]
mod tests {
    /// Every WGSL module parses and validates with naga (no GPU needed).
    #[test]
    fn all_wgsl_validates_with_naga() {
        for (name, src) in super::modules() {
            let module = naga::front::wgsl::parse_str(&src)
                .unwrap_or_else(|e| panic!("{name}.wgsl: {}", e.emit_to_string(&src)));
            naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::default())
                .validate(&module)
                .unwrap_or_else(|e| panic!("{name}.wgsl fails validation: {e:?}"));
        }
        // The shared helpers are also validated on their own.
        let m = naga::front::wgsl::parse_str(super::COMMON).expect("common.wgsl parses");
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::default())
            .validate(&m)
            .expect("common.wgsl validates");
    }
}
