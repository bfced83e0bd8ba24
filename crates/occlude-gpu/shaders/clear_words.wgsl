// Clears a whole pooled buffer (mesh buffers reused from a size-class pool).

@group(0) @binding(0) var<storage, read_write> words: array<u32>;

@compute @workgroup_size(256, 1, 1)
fn clear_words(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = gid.x + gid.y * nwg.x * 256u;
    if i < arrayLength(&words) {
        words[i] = 0u;
    }
}

