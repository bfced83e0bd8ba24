// Clears brick slots that were (re)assigned to a new brick. slots[0] holds the count,
// slots[1..] the slot indices.

@group(0) @binding(0) var<storage, read_write> voxels: array<u32>;
@group(0) @binding(1) var<storage, read> slots: array<u32>;

// One workgroup per slot, 64 threads × 8 words.
@compute @workgroup_size(64, 1, 1)
fn clear_slots(
    @builtin(workgroup_id) wid: vec3<u32>,
    @builtin(num_workgroups) nwg: vec3<u32>,
    @builtin(local_invocation_index) li: u32,
) {
    let s = wid.x + wid.y * nwg.x;
    if s >= slots[0] {
        return;
    }
    let base = slots[s + 1u] * 512u;
    for (var k = 0u; k < 8u; k++) {
        voxels[base + li + 64u * k] = 0u;
    }
}
