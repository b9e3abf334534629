// Layer norm over the last axis with gain and bias; backward in three deterministic passes.
// P: [rows, D, eps]

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta_or_dy: array<f32>;
@group(0) @binding(4) var<storage, read> stats_in: array<f32>;
@group(0) @binding(5) var<storage, read> partial_g: array<f32>;
@group(0) @binding(6) var<storage, read> partial_b: array<f32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;
@group(0) @binding(9) var<storage, read_write> out2: array<f32>;

fn mean_rstd(base: u32, d: u32) -> vec2<f32> {
    var s = 0.0;
    for (var j = 0u; j < d; j++) { s += x[base + j]; }
    let mean = s / f32(d);
    var v = 0.0;
    for (var j = 0u; j < d; j++) { let c = x[base + j] - mean; v += c * c; }
    return vec2<f32>(mean, inverseSqrt(v / f32(d) + prmf(2u)));
}

// bindings: x, gamma, beta -> y
@compute @workgroup_size(64)
fn layer_norm(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let d = prm(1u);
    let base = r * d;
    let st = mean_rstd(base, d);
    for (var j = 0u; j < d; j++) {
        out[base + j] = (x[base + j] - st.x) * st.y * gamma[j] + beta_or_dy[j];
    }
}

// Pass 1 of the backward, bindings: x, gamma, dy, (unused stats) -> dx, stats [rows, 2]
@compute @workgroup_size(64)
fn layer_norm_dx(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let d = prm(1u);
    let base = r * d;
    let st = mean_rstd(base, d);
    var m1 = 0.0;
    var m2 = 0.0;
    for (var j = 0u; j < d; j++) {
        let xh = (x[base + j] - st.x) * st.y;
        let g = beta_or_dy[base + j] * gamma[j];
        m1 += g;
        m2 += g * xh;
    }
    m1 = m1 / f32(d);
    m2 = m2 / f32(d);
    for (var j = 0u; j < d; j++) {
        let xh = (x[base + j] - st.x) * st.y;
        let g = beta_or_dy[base + j] * gamma[j];
        out[base + j] = st.y * (g - m1 - xh * m2);
    }
    out2[2u * r] = st.x;
    out2[2u * r + 1u] = st.y;
}

// Pass 2, per (row chunk, column): bindings x, dy, stats -> partial dgamma, dbeta [chunks, D].
// P: [rows, D, eps, chunk_rows, chunks]
@compute @workgroup_size(256)
fn layer_norm_dparams_partial(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let d = prm(1u);
    if t >= d * prm(4u) { return; }
    let j = t % d;
    let c = t / d;
    let r0 = c * prm(3u);
    let r1 = min(prm(0u), r0 + prm(3u));
    var dg = 0.0;
    var db = 0.0;
    for (var r = r0; r < r1; r++) {
        let xh = (x[r * d + j] - stats_in[2u * r]) * stats_in[2u * r + 1u];
        let g = beta_or_dy[r * d + j];
        dg += g * xh;
        db += g;
    }
    out[t] = dg;
    out2[t] = db;
}

// Pass 3, one invocation per column: the chunks' partial sums in order -> dgamma, dbeta.
@compute @workgroup_size(256)
fn layer_norm_dparams_sum(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = linear_id(gid, nwg, 256u);
    let d = prm(1u);
    if j >= d { return; }
    var dg = 0.0;
    var db = 0.0;
    for (var c = 0u; c < prm(4u); c++) {
        dg += partial_g[c * d + j];
        db += partial_b[c * d + j];
    }
    out[j] = dg;
    out2[j] = db;
}
