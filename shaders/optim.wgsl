// Optimizer kernels: AdamW (decoupled weight decay, bias correction from an on-GPU step counter),
// global-norm clip factor, and the counter increment.

@group(0) @binding(1) var<storage, read> grad: array<f32>;
@group(0) @binding(2) var<storage, read> step_in: array<u32>;
@group(0) @binding(3) var<storage, read> scale_in: array<f32>;
@group(0) @binding(4) var<storage, read> sumsq: array<f32>;
@group(0) @binding(8) var<storage, read_write> param: array<f32>;
@group(0) @binding(9) var<storage, read_write> m1: array<f32>;
@group(0) @binding(10) var<storage, read_write> m2: array<f32>;
@group(0) @binding(11) var<storage, read_write> counter: array<u32>;
@group(0) @binding(12) var<storage, read_write> clip_out: array<f32>;

@group(0) @binding(13) var<storage, read_write> counter1: array<u32>;
@group(0) @binding(14) var<storage, read_write> counter2: array<u32>;
@group(0) @binding(15) var<storage, read_write> counter3: array<u32>;

// Counters bumped by P[i]: one to four in one dispatch (imagination bumps several per token).
@compute @workgroup_size(1)
fn increment() {
    counter[0] = counter[0] + prm(0u);
}

@compute @workgroup_size(1)
fn increment2() {
    counter[0] = counter[0] + prm(0u);
    counter1[0] = counter1[0] + prm(1u);
}

@compute @workgroup_size(1)
fn increment3() {
    counter[0] = counter[0] + prm(0u);
    counter1[0] = counter1[0] + prm(1u);
    counter2[0] = counter2[0] + prm(2u);
}

@compute @workgroup_size(1)
fn increment4() {
    counter[0] = counter[0] + prm(0u);
    counter1[0] = counter1[0] + prm(1u);
    counter2[0] = counter2[0] + prm(2u);
    counter3[0] = counter3[0] + prm(3u);
}

// P: [n, lr, beta1, beta2, eps, weight_decay]
@compute @workgroup_size(256)
fn adamw(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let lr = prmf(1u);
    let b1 = prmf(2u);
    let b2 = prmf(3u);
    let t = f32(max(step_in[0], 1u));
    let g = grad[i] * scale_in[0];
    let m = b1 * m1[i] + (1.0 - b1) * g;
    let v = b2 * m2[i] + (1.0 - b2) * g * g;
    m1[i] = m;
    m2[i] = v;
    let mhat = m / (1.0 - pow(b1, t));
    let vhat = v / (1.0 - pow(b2, t));
    let p = param[i] * (1.0 - lr * prmf(5u));
    param[i] = p - lr * mhat / (sqrt(vhat) + prmf(4u));
}

// clip_out = [min(1, max_norm / (norm + 1e-6)), norm] from per-tensor sums of squares. P: [k, max_norm]
@compute @workgroup_size(1)
fn clip_scale() {
    var s = 0.0;
    for (var j = 0u; j < prm(0u); j++) { s += sumsq[j]; }
    let norm = sqrt(s);
    clip_out[0] = min(1.0, prmf(1u) / (norm + 1e-6));
    clip_out[1] = norm;
}
