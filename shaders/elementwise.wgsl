// Elementwise kernels: unary maps, broadcasting binary maps (including the pointwise losses), their
// gradients, broadcast-expand and fill. The op is an override constant, so each op is its own pipeline.
// Broadcast layout in P: [n, rank, out_dims[6], a_strides[6], b_strides[6], alpha, beta].

override OP: u32 = 0u;
override WHICH: u32 = 0u;
// Index mode: 0 general broadcast; 1 both operands have the output's shape; 2 b repeats over leading axes
// (bias-like, b index = i % P[20]); 3 a repeats over leading axes. The fast modes skip the per-axis
// divisions, which llvmpipe runs lane by lane.
override MODE: u32 = 0u;

// Read-only inputs at bindings 1.., outputs at 8 (the convention of every shader here).
@group(0) @binding(1) var<storage, read> in0: array<f32>;
@group(0) @binding(2) var<storage, read> in1: array<f32>;
@group(0) @binding(3) var<storage, read> in2: array<f32>;
@group(0) @binding(8) var<storage, read_write> out: array<f32>;

const GELU_C: f32 = 0.7978845608028654;

fn unary_f(x: f32, alpha: f32, beta: f32) -> f32 {
    switch OP {
        case 0u: { return max(x, 0.0); }
        case 1u: {
            let u = clamp(GELU_C * (x + 0.044715 * x * x * x), -15.0, 15.0);
            return 0.5 * x * (1.0 + tanh(u));
        }
        case 2u: { return 1.0 / (1.0 + exp(-x)); }
        case 3u: { return tanh(clamp(x, -15.0, 15.0)); }
        case 4u: { return exp(x); }
        case 5u: { return log(x); }
        case 6u: { return -x; }
        case 7u: { return alpha * x + beta; }
        case 8u: { return x * x; }
        case 9u: { return sqrt(x); }
        case 10u: { return abs(x); }
        case 11u: { return sign(x) * log(1.0 + abs(x)); }
        case 12u: { return clamp(x, alpha, beta); }
        case 13u: { return select(0.0, 1.0, x > 0.0); }
        default: { return x; }
    }
}

fn unary_df(x: f32, y: f32, alpha: f32, beta: f32) -> f32 {
    switch OP {
        case 0u: { return select(0.0, 1.0, x > 0.0); }
        case 1u: {
            let u = clamp(GELU_C * (x + 0.044715 * x * x * x), -15.0, 15.0);
            let t = tanh(u);
            return 0.5 * (1.0 + t) + 0.5 * x * (1.0 - t * t) * GELU_C * (1.0 + 3.0 * 0.044715 * x * x);
        }
        case 2u: { return y * (1.0 - y); }
        case 3u: { return 1.0 - y * y; }
        case 4u: { return y; }
        case 5u: { return 1.0 / x; }
        case 6u: { return -1.0; }
        case 7u: { return alpha; }
        case 8u: { return 2.0 * x; }
        case 9u: { return 0.5 / y; }
        case 10u: { return sign(x); }
        case 11u: { return 1.0 / (1.0 + abs(x)); }
        case 12u: { return select(0.0, 1.0, x > alpha && x < beta); }
        case 13u: { return 0.0; }
        default: { return 1.0; }
    }
}

fn binary_f(a: f32, b: f32) -> f32 {
    switch OP {
        case 0u: { return a + b; }
        case 1u: { return a - b; }
        case 2u: { return a * b; }
        case 3u: { return a / b; }
        case 4u: { let d = a - b; return d * d; }
        case 5u: { return abs(a - b); }
        case 6u: { let d = abs(a - b); return select(d - 0.5, 0.5 * d * d, d < 1.0); }
        case 7u: { return max(a, 0.0) - a * b + log(1.0 + exp(-abs(a))); }
        case 8u: { return max(a, b); }
        case 9u: { return min(a, b); }
        default: { return a; }
    }
}

// d out / d a (WHICH = 0) or d out / d b (WHICH = 1).
fn binary_df(a: f32, b: f32) -> f32 {
    let first = WHICH == 0u;
    switch OP {
        case 0u: { return 1.0; }
        case 1u: { return select(-1.0, 1.0, first); }
        case 2u: { return select(a, b, first); }
        case 3u: { return select(-a / (b * b), 1.0 / b, first); }
        case 4u: { let g = 2.0 * (a - b); return select(-g, g, first); }
        case 5u: { let g = sign(a - b); return select(-g, g, first); }
        case 6u: {
            let d = a - b;
            let g = select(sign(d), d, abs(d) < 1.0);
            return select(-g, g, first);
        }
        case 7u: { return select(-a, 1.0 / (1.0 + exp(-a)) - b, first); }
        case 8u: { let ga = select(0.0, 1.0, a >= b); return select(1.0 - ga, ga, first); }
        case 9u: { let ga = select(0.0, 1.0, a <= b); return select(1.0 - ga, ga, first); }
        default: { return 0.0; }
    }
}

// Offsets of output element i into a and b under broadcasting.
fn bcast_offsets(i: u32) -> vec2<u32> {
    if MODE == 1u { return vec2<u32>(i, i); }
    if MODE == 2u { return vec2<u32>(i, i % prm(20u)); }
    if MODE == 3u { return vec2<u32>(i % prm(20u), i); }
    let rank = prm(1u);
    var rem = i;
    var oa = 0u;
    var ob = 0u;
    for (var k = 0u; k < rank; k++) {
        let axis = rank - 1u - k;
        let d = prm(2u + axis);
        let c = rem % d;
        rem = rem / d;
        oa += c * prm(8u + axis);
        ob += c * prm(14u + axis);
    }
    return vec2<u32>(oa, ob);
}

@compute @workgroup_size(256)
fn unary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    out[i] = unary_f(in0[i], prmf(1u), prmf(2u));
}

// dx = dy * f'(x, y); bindings: x, y, dy, dx.
@compute @workgroup_size(256)
fn unary_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    out[i] = in2[i] * unary_df(in0[i], in1[i], prmf(1u), prmf(2u));
}

// bindings: a, b, out.
@compute @workgroup_size(256)
fn binary(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let o = bcast_offsets(i);
    out[i] = binary_f(in0[o.x], in1[o.y]);
}

// Gradient at the broadcast output shape; bindings: a, b, dy, out.
@compute @workgroup_size(256)
fn binary_grad(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let o = bcast_offsets(i);
    out[i] = in2[i] * binary_df(in0[o.x], in1[o.y]);
}

// out = a broadcast to the output shape; bindings: a, out.
@compute @workgroup_size(256)
fn expand(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let o = bcast_offsets(i);
    out[i] = in0[o.x];
}

// bindings: out; value in P[1].
@compute @workgroup_size(256)
fn fill(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    out[i] = prmf(1u);
}

// Dropout with a counter-based mask; bindings: x, seed (u32 bits in in1[0]), y. P: [n, p, scale, salt,
// first]: `first` is the global index of item 0 (non-zero in the windows of a chunked dispatch).
@compute @workgroup_size(256)
fn dropout(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let seed = bitcast<u32>(in1[0]);
    let keep = uniform01(seed, prm(3u), i + prm(4u)) >= prmf(1u);
    out[i] = select(0.0, in0[i] * prmf(2u), keep);
}

@group(0) @binding(9) var<storage, read_write> out_u: array<u32>;

// Rounds non-negative floats to u32 class ids. P: [n]
@compute @workgroup_size(256)
fn to_u32(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    out_u[i] = u32(max(round(in0[i]), 0.0));
}

@group(0) @binding(4) var<storage, read> in_u: array<u32>;

// u32 ids to floats. P: [n]
@compute @workgroup_size(256)
fn to_f32(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    out[i] = f32(in_u[i]);
}
