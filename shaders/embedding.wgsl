// Embedding gather and its deterministic scatter-add backward (a counting sort by row, no atomics):
// count per row -> exclusive scan -> positions in index order -> per (row, column) sums in that order.

@group(0) @binding(1) var<storage, read> table_or_dy: array<f32>;
@group(0) @binding(2) var<storage, read> idx: array<u32>;
@group(0) @binding(3) var<storage, read> counter: array<u32>;
@group(0) @binding(5) var<storage, read> counts_in: array<u32>;
@group(0) @binding(6) var<storage, read> offsets_in: array<u32>;
@group(0) @binding(7) var<storage, read> order_in: array<u32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;
@group(0) @binding(9) var<storage, read_write> counts: array<u32>;
@group(0) @binding(10) var<storage, read_write> offsets: array<u32>;
@group(0) @binding(11) var<storage, read_write> order: array<u32>;

// P: [n_idx, D, V]; out[i, :] = table[min(idx[i], V - 1), :]
@compute @workgroup_size(256)
fn gather(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let d = prm(1u);
    if t >= prm(0u) * d { return; }
    let i = t / d;
    let j = t % d;
    let row = min(idx[i], prm(2u) - 1u);
    out[t] = table_or_dy[row * d + j];
}

// P: [n, D, V, scale, offset, slots]; out[i, :] = table[min(idx[slot * n + i], V - 1), :] with
// slot = (counter * scale + offset) % slots.
@compute @workgroup_size(256)
fn gather_at(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let n = prm(0u);
    let d = prm(1u);
    if t >= n * d { return; }
    let slot = (counter[0] * prm(3u) + prm(4u)) % prm(5u);
    let i = t / d;
    let row = min(idx[slot * n + i], prm(2u) - 1u);
    out[t] = table_or_dy[row * d + (t % d)];
}

@compute @workgroup_size(64)
fn scatter_count(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let v = linear_id(gid, nwg, 64u);
    let vocab = prm(2u);
    if v >= vocab { return; }
    let n = prm(0u);
    var c = 0u;
    for (var i = 0u; i < n; i++) {
        if min(idx[i], vocab - 1u) == v { c++; }
    }
    counts[v] = c;
}

@compute @workgroup_size(1)
fn scatter_scan() {
    let vocab = prm(2u);
    var acc = 0u;
    for (var v = 0u; v < vocab; v++) {
        offsets[v] = acc;
        acc += counts_in[v];
    }
    offsets[vocab] = acc;
}

@compute @workgroup_size(64)
fn scatter_order(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let v = linear_id(gid, nwg, 64u);
    let vocab = prm(2u);
    if v >= vocab { return; }
    let n = prm(0u);
    var pos = offsets_in[v];
    for (var i = 0u; i < n; i++) {
        if min(idx[i], vocab - 1u) == v {
            order[pos] = i;
            pos++;
        }
    }
}

@compute @workgroup_size(256)
fn scatter_sum(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let d = prm(1u);
    let vocab = prm(2u);
    if t >= vocab * d { return; }
    let v = t / d;
    let j = t % d;
    var acc = 0.0;
    for (var p = offsets_in[v]; p < offsets_in[v + 1u]; p++) {
        acc += table_or_dy[order_in[p] * d + j];
    }
    out[t] = acc;
}
