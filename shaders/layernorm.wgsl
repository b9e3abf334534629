// Layer norm over the last axis with gain and bias; backward in three deterministic passes.
// P: [rows, D, eps]

@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> gamma: array<f32>;
@group(0) @binding(3) var<storage, read> beta_or_dy: array<f32>;
@group(0) @binding(4) var<storage, read> stats_in: array<f32>;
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

// Pass 2, one invocation per column: bindings x, gamma (unused), dy, stats -> dgamma, dbeta
@compute @workgroup_size(64)
fn layer_norm_dparams(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let j = linear_id(gid, nwg, 64u);
    let d = prm(1u);
    if j >= d { return; }
    let rows = prm(0u);
    var dg = 0.0;
    var db = 0.0;
    for (var r = 0u; r < rows; r++) {
        let xh = (x[r * d + j] - stats_in[2u * r]) * stats_in[2u * r + 1u];
        let g = beta_or_dy[r * d + j];
        dg += g * xh;
        db += g;
    }
    out[j] = dg + gamma[0] * 0.0;
    out2[j] = db;
}
