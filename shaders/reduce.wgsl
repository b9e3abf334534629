// Sums over any set of axes, in a fixed order per output (deterministic, no atomics).
// P: [n_out, rank, out_dims[6], kept_strides[6], n_red_axes, red_dims[6], red_strides[6], alpha, red_total, chunks]

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;

fn base_offset(o: u32) -> u32 {
    let rank = prm(1u);
    var rem = o;
    var off = 0u;
    for (var k = 0u; k < rank; k++) {
        let axis = rank - 1u - k;
        let d = prm(2u + axis);
        off += (rem % d) * prm(8u + axis);
        rem = rem / d;
    }
    return off;
}

fn red_offset(r: u32) -> u32 {
    let n = prm(14u);
    var rem = r;
    var off = 0u;
    for (var k = 0u; k < n; k++) {
        let axis = n - 1u - k;
        let d = prm(15u + axis);
        off += (rem % d) * prm(21u + axis);
        rem = rem / d;
    }
    return off;
}

// One invocation per (output, chunk): sums reduced indices [chunk*len, (chunk+1)*len).
@compute @workgroup_size(256)
fn sum_partial(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let chunks = prm(29u);
    if t >= prm(0u) * chunks { return; }
    let o = t / chunks;
    let c = t % chunks;
    let total = prm(28u);
    let len = (total + chunks - 1u) / chunks;
    let base = base_offset(o);
    var acc = 0.0;
    let end = min(total, (c + 1u) * len);
    for (var r = c * len; r < end; r++) {
        acc += x[base + red_offset(r)];
    }
    out[t] = acc * select(1.0, prmf(27u), chunks == 1u);
}

// out[o] = alpha * sum_c x[o * chunks + c]. P: [n_out, chunks, alpha]
@compute @workgroup_size(256)
fn sum_chunks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = linear_id(gid, nwg, 256u);
    if o >= prm(0u) { return; }
    let chunks = prm(1u);
    var acc = 0.0;
    for (var c = 0u; c < chunks; c++) {
        acc += x[o * chunks + c];
    }
    out[o] = acc * prmf(2u);
}

// Sums over leading axes: x viewed as [R, n_out], one invocation per (output, chunk of rows), rows in order.
// P: [n_out, R, chunks, alpha (applied when chunks == 1)]
@compute @workgroup_size(256)
fn sum_leading(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n_out = prm(0u);
    let chunks = prm(2u);
    let t = linear_id(gid, nwg, 256u);
    if t >= n_out * chunks { return; }
    let o = t % n_out;
    let c = t / n_out;
    let rows = prm(1u);
    let len = (rows + chunks - 1u) / chunks;
    let end = min(rows, (c + 1u) * len);
    var acc = 0.0;
    for (var r = c * len; r < end; r++) {
        acc += x[r * n_out + o];
    }
    out[c * n_out + o] = acc * select(1.0, prmf(3u), chunks == 1u);
}

// out[o] = alpha * sum_c x[c * n_out + o]. P: [n_out, chunks, alpha]
@compute @workgroup_size(256)
fn sum_leading_chunks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = linear_id(gid, nwg, 256u);
    let n_out = prm(0u);
    if o >= n_out { return; }
    var acc = 0.0;
    for (var c = 0u; c < prm(1u); c++) {
        acc += x[c * n_out + o];
    }
    out[o] = acc * prmf(2u);
}

// out[o] = alpha * sum_c x[c * stride + o]: partial sums whose rows start at aligned offsets (the windows of
// a chunked dispatch, see src/graph/ops/chunk.rs). P: [n_out, chunks, alpha, stride]
@compute @workgroup_size(256)
fn sum_strided_chunks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let o = linear_id(gid, nwg, 256u);
    let n_out = prm(0u);
    if o >= n_out { return; }
    let stride = prm(3u);
    var acc = 0.0;
    for (var c = 0u; c < prm(1u); c++) {
        acc += x[c * stride + o];
    }
    out[o] = acc * prmf(2u);
}
