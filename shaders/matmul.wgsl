// Batched matmul C[b] = act(op(A[b]) op(B[b]) + bias); op = transpose where TRANS_A / TRANS_B.
// P: [M, N, K, batch, a_batch_stride, b_batch_stride] (strides in floats).
// Bindings: 1 a, 2 b, 3 bias (any buffer when BIAS is false), 4 a as vec4, 5 b as vec4, 8 c.
// Kernels for real GPUs; the software adapter's kernels are in matmul_sw.wgsl / matmul_swu.wgsl.

override TRANS_A: bool = false;
override TRANS_B: bool = false;
override BIAS: bool = false;
// 0 none, 1 relu, 2 tanh, 3 sigmoid
override ACT: u32 = 0u;
// matmul_rb: the contiguous dims of A and B are multiples of 4, so global loads may be vec4.
override ALIGNED: bool = false;

@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> a4: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> b4: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> c: array<f32>;

fn epilogue(v_in: f32, n: u32) -> f32 {
    var v = v_in;
    if BIAS { v += bias[n]; }
    if ACT == 1u { return max(v, 0.0); }
    if ACT == 2u { return tanh(v); }
    if ACT == 3u { return 1.0 / (1.0 + exp(-v)); }
    return v;
}

// ---- portable: 64x64 output tile per 16x16 workgroup, 4x4 per invocation, K in steps of 16 ----

var<workgroup> tile_a: array<f32, 1024>; // [k][m], 16 x 64
var<workgroup> tile_b: array<f32, 1024>; // [k][n], 16 x 64

fn load_a(base: u32, m: u32, k: u32, M: u32, K: u32) -> f32 {
    if m >= M || k >= K { return 0.0; }
    if TRANS_A { return a[base + k * M + m]; }
    return a[base + m * K + k];
}

fn load_b(base: u32, k: u32, n: u32, K: u32, N: u32) -> f32 {
    if k >= K || n >= N { return 0.0; }
    if TRANS_B { return b[base + n * K + k]; }
    return b[base + k * N + n];
}

@compute @workgroup_size(16, 16)
fn matmul_tiled(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let M = prm(0u);
    let N = prm(1u);
    let K = prm(2u);
    let a_base = wid.z * prm(4u);
    let b_base = wid.z * prm(5u);
    let c_base = wid.z * M * N;
    let row0 = wid.y * 64u;
    let col0 = wid.x * 64u;
    let tid = lid.y * 16u + lid.x;
    var acc: array<f32, 16>;
    for (var i = 0u; i < 16u; i++) { acc[i] = 0.0; }
    for (var k0 = 0u; k0 < K; k0 += 16u) {
        for (var l = 0u; l < 4u; l++) {
            let e = tid + l * 256u;
            var mm: u32; var kk: u32;
            if TRANS_A { mm = e % 64u; kk = e / 64u; } else { mm = e / 16u; kk = e % 16u; }
            tile_a[kk * 64u + mm] = load_a(a_base, row0 + mm, k0 + kk, M, K);
            var nn: u32; var kb: u32;
            if TRANS_B { nn = e / 16u; kb = e % 16u; } else { nn = e % 64u; kb = e / 64u; }
            tile_b[kb * 64u + nn] = load_b(b_base, k0 + kb, col0 + nn, K, N);
        }
        workgroupBarrier();
        for (var kk = 0u; kk < 16u; kk++) {
            var ar: array<f32, 4>;
            var br: array<f32, 4>;
            for (var i = 0u; i < 4u; i++) {
                ar[i] = tile_a[kk * 64u + lid.y * 4u + i];
                br[i] = tile_b[kk * 64u + lid.x * 4u + i];
            }
            for (var i = 0u; i < 4u; i++) {
                for (var j = 0u; j < 4u; j++) {
                    acc[i * 4u + j] = fma(ar[i], br[j], acc[i * 4u + j]);
                }
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 4u; i++) {
        let m = row0 + lid.y * 4u + i;
        for (var j = 0u; j < 4u; j++) {
            let n = col0 + lid.x * 4u + j;
            if m < M && n < N {
                c[c_base + m * N + n] = epilogue(acc[i * 4u + j], n);
            }
        }
    }
}

// ---- register-blocked: 128x128 tile per 256 invocations, 8x8 per invocation (two 4-row and two 4-column
// groups 64 apart), K in steps of 16 through workgroup memory holding vec4s; vec4 global loads when ALIGNED ----

var<workgroup> as4: array<vec4<f32>, 512>; // [k][m / 4], 16 x 32
var<workgroup> bs4: array<vec4<f32>, 512>; // [k][n / 4], 16 x 32

// Four consecutive elements of A (flat index idx, along A's contiguous dim), the first `valid` of them real.
fn ld4_a(idx: u32, valid: u32) -> vec4<f32> {
    if ALIGNED && valid >= 4u { return a4[idx >> 2u]; }
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) { if j < valid { v[j] = a[idx + j]; } }
    return v;
}

fn ld4_b(idx: u32, valid: u32) -> vec4<f32> {
    if ALIGNED && valid >= 4u { return b4[idx >> 2u]; }
    var v = vec4<f32>(0.0);
    for (var j = 0u; j < 4u; j++) { if j < valid { v[j] = b[idx + j]; } }
    return v;
}

fn left(lim: u32, at: u32) -> u32 {
    if at >= lim { return 0u; }
    return min(lim - at, 4u);
}

@compute @workgroup_size(256)
fn matmul_rb(@builtin(local_invocation_index) tid: u32, @builtin(workgroup_id) wid: vec3<u32>) {
    let M = prm(0u);
    let N = prm(1u);
    let K = prm(2u);
    let a_base = wid.z * prm(4u);
    let b_base = wid.z * prm(5u);
    let c_base = wid.z * M * N;
    let row0 = wid.y * 128u;
    let col0 = wid.x * 128u;
    let tx = tid % 16u;
    let ty = tid / 16u;
    var acc: array<vec4<f32>, 16>;
    for (var i = 0u; i < 16u; i++) { acc[i] = vec4<f32>(0.0); }
    for (var k0 = 0u; k0 < K; k0 += 16u) {
        for (var s = 0u; s < 2u; s++) {
            let e = tid + s * 256u;
            if TRANS_A {
                // A is [K, M]: 16 rows of k, 32 vec4 along m.
                let kk = e / 32u; let mv = e % 32u;
                let k = k0 + kk; let m = row0 + 4u * mv;
                var valid = 0u;
                if k < K { valid = left(M, m); }
                as4[kk * 32u + mv] = ld4_a(a_base + k * M + m, valid);
            } else {
                // A is [M, K]: 128 rows of m, 4 vec4 along k; transposed into workgroup memory.
                let mr = e / 4u; let kv = e % 4u;
                let m = row0 + mr; let k = k0 + 4u * kv;
                var valid = 0u;
                if m < M { valid = left(K, k); }
                let v = ld4_a(a_base + m * K + k, valid);
                for (var j = 0u; j < 4u; j++) { as4[(4u * kv + j) * 32u + mr / 4u][mr % 4u] = v[j]; }
            }
            if TRANS_B {
                let nr = e / 4u; let kv = e % 4u;
                let n = col0 + nr; let k = k0 + 4u * kv;
                var valid = 0u;
                if n < N { valid = left(K, k); }
                let v = ld4_b(b_base + n * K + k, valid);
                for (var j = 0u; j < 4u; j++) { bs4[(4u * kv + j) * 32u + nr / 4u][nr % 4u] = v[j]; }
            } else {
                let kk = e / 32u; let nv = e % 32u;
                let k = k0 + kk; let n = col0 + 4u * nv;
                var valid = 0u;
                if k < K { valid = left(N, n); }
                bs4[kk * 32u + nv] = ld4_b(b_base + k * N + n, valid);
            }
        }
        workgroupBarrier();
        for (var kk = 0u; kk < 16u; kk++) {
            let a0 = as4[kk * 32u + ty];
            let a1 = as4[kk * 32u + 16u + ty];
            let b0 = bs4[kk * 32u + tx];
            let b1 = bs4[kk * 32u + 16u + tx];
            for (var i = 0u; i < 4u; i++) {
                acc[i * 2u] = fma(vec4<f32>(a0[i]), b0, acc[i * 2u]);
                acc[i * 2u + 1u] = fma(vec4<f32>(a0[i]), b1, acc[i * 2u + 1u]);
                acc[8u + i * 2u] = fma(vec4<f32>(a1[i]), b0, acc[8u + i * 2u]);
                acc[8u + i * 2u + 1u] = fma(vec4<f32>(a1[i]), b1, acc[8u + i * 2u + 1u]);
            }
        }
        workgroupBarrier();
    }
    for (var i = 0u; i < 8u; i++) {
        let m = row0 + (i / 4u) * 64u + ty * 4u + i % 4u;
        if m >= M { continue; }
        for (var gi = 0u; gi < 2u; gi++) {
            let v = acc[i * 2u + gi];
            let n0 = col0 + gi * 64u + tx * 4u;
            for (var j = 0u; j < 4u; j++) {
                let n = n0 + j;
                if n < N { c[c_base + m * N + n] = epilogue(v[j], n); }
            }
        }
    }
}
