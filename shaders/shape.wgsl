// Data movement as strided copies over raw 32-bit words (f32 and u32 alike, bits untouched).
// P: [n, rank, dims[6], strides[6], base]: `dims` is the shape walked, `strides` map it into the strided side.

@group(0) @binding(1) var<storage, read> src: array<u32>;
@group(0) @binding(8) var<storage, read_write> dst: array<u32>;

fn strided(i: u32) -> u32 {
    let rank = prm(1u);
    var rem = i;
    var off = prm(14u);
    for (var k = 0u; k < rank; k++) {
        let axis = rank - 1u - k;
        let d = prm(2u + axis);
        off += (rem % d) * prm(8u + axis);
        rem = rem / d;
    }
    return off;
}

// dst contiguous, src strided (permute, slice).
@compute @workgroup_size(256)
fn gather_strided(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    dst[i] = src[strided(i)];
}

// src contiguous, dst strided (concat, slice backward).
@compute @workgroup_size(256)
fn scatter_strided(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    dst[strided(i)] = src[i];
}

@group(0) @binding(2) var<storage, read> rows: array<u32>;

// dst[i, :] = src[min(rows[i], V - 1), :] on raw words (u32 tables). P: [n_idx, D, V]
@compute @workgroup_size(256)
fn gather_rows_words(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let d = prm(1u);
    if t >= prm(0u) * d { return; }
    let r = min(rows[t / d], prm(2u) - 1u);
    dst[t] = src[r * d + t % d];
}

@group(0) @binding(3) var<storage, read> counter: array<u32>;

// dst[(counter[0] * P[1] + P[2]) % P[3] * P[4] + i] = src[i]: writes a block into persistent state at a
// GPU-side position (rollout step, cache slot), so a replayed graph needs no host write.
// P: [n, scale, offset, slots, block]
@compute @workgroup_size(256)
fn write_at(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let slot = (counter[0] * prm(1u) + prm(2u)) % prm(3u);
    dst[slot * prm(4u) + i] = src[i];
}

// dst[i] = src[slot * block + i] with the same slot rule. P: [n, scale, offset, slots, block]
@compute @workgroup_size(256)
fn read_at(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let slot = (counter[0] * prm(1u) + prm(2u)) % prm(3u);
    dst[i] = src[slot * prm(4u) + i];
}

// dst[i] = src[i] (assignment into persistent state). P: [n]
@compute @workgroup_size(256)
fn copy_words(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    dst[i] = src[i];
}

// dst[i] = min(counter[0] + i, limit - 1): positions of the next n tokens. P: [n, limit]
@compute @workgroup_size(64)
fn counter_range(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 64u);
    if i >= prm(0u) { return; }
    dst[i] = min(counter[0] + i, prm(1u) - 1u);
}
