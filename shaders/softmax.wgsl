// Row-wise softmax, log-softmax and fused masked softmax-cross-entropy over the last axis.
// One invocation per row (vocabularies here are 2..1024). P: [rows, V]

@group(0) @binding(1) var<storage, read> in0: array<f32>;
@group(0) @binding(2) var<storage, read> in1: array<f32>;
@group(0) @binding(3) var<storage, read> in2: array<f32>;
@group(0) @binding(4) var<storage, read> in3: array<f32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;

fn row_lse(base: u32, v: u32) -> f32 {
    var m = -3.4e38;
    for (var j = 0u; j < v; j++) { m = max(m, in0[base + j]); }
    var s = 0.0;
    for (var j = 0u; j < v; j++) { s += exp(in0[base + j] - m); }
    return m + log(s);
}

@compute @workgroup_size(64)
fn softmax(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let v = prm(1u);
    let base = r * v;
    let lse = row_lse(base, v);
    for (var j = 0u; j < v; j++) { out[base + j] = exp(in0[base + j] - lse); }
}

@compute @workgroup_size(64)
fn log_softmax(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let v = prm(1u);
    let base = r * v;
    let lse = row_lse(base, v);
    for (var j = 0u; j < v; j++) { out[base + j] = in0[base + j] - lse; }
}

// dx = y * (dy - sum(dy * y)); bindings: y, dy.
@compute @workgroup_size(64)
fn softmax_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let v = prm(1u);
    let base = r * v;
    var d = 0.0;
    for (var j = 0u; j < v; j++) { d += in0[base + j] * in1[base + j]; }
    for (var j = 0u; j < v; j++) { out[base + j] = in0[base + j] * (in1[base + j] - d); }
}

// dx = dy - exp(y) * sum(dy); bindings: y (log-probs), dy.
@compute @workgroup_size(64)
fn log_softmax_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let v = prm(1u);
    let base = r * v;
    var s = 0.0;
    for (var j = 0u; j < v; j++) { s += in1[base + j]; }
    for (var j = 0u; j < v; j++) { out[base + j] = in1[base + j] - exp(in0[base + j]) * s; }
}

// loss[r] = mask[r] * (lse(logits[r]) - logits[r, target[r]]); bindings: logits, targets (u32 bits), mask.
@compute @workgroup_size(64)
fn cross_entropy(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let v = prm(1u);
    let base = r * v;
    let t = min(bitcast<u32>(in1[r]), v - 1u);
    let w = in2[r];
    if w == 0.0 { out[r] = 0.0; return; }
    out[r] = w * (row_lse(base, v) - in0[base + t]);
}

// dlogits = dloss[r] * mask[r] * (softmax - onehot(target)); bindings: logits, targets, mask, dloss.
@compute @workgroup_size(64)
fn cross_entropy_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    if r >= prm(0u) { return; }
    let v = prm(1u);
    let base = r * v;
    let t = min(bitcast<u32>(in1[r]), v - 1u);
    let w = in2[r] * in3[r];
    if w == 0.0 {
        for (var j = 0u; j < v; j++) { out[base + j] = 0.0; }
        return;
    }
    let lse = row_lse(base, v);
    for (var j = 0u; j < v; j++) {
        out[base + j] = w * (exp(in0[base + j] - lse) - select(0.0, 1.0, j == t));
    }
}
