// Batched matmul C[b] = op(A[b]) op(B[b]); op = transpose where TRANS_A / TRANS_B.
// The portable variant: 64x64 output tile per 16x16 workgroup, 4x4 per invocation, K in steps of 16
// through workgroup memory. P: [M, N, K, batch, a_batch_stride, b_batch_stride]

override TRANS_A: bool = false;
override TRANS_B: bool = false;

@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(8) var<storage, read_write> c: array<f32>;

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
                c[c_base + m * N + n] = acc[i * 4u + j];
            }
        }
    }
}
