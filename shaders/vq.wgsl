// Vector quantization: nearest code (squared distance as ||c||^2 - 2 z.c, a tiled matmul fused with a
// running argmin, ties to the lowest index), the gather of the chosen codes, the EMA codebook update
// (deterministic: a counting sort of the batch by code, then per (code, column) sums in batch order),
// and codebook usage (perplexity, dead codes). No float atomics anywhere; integer workgroup atomics only
// for histograms, whose result does not depend on order.

@group(0) @binding(1) var<storage, read> z: array<f32>;
@group(0) @binding(2) var<storage, read> cb: array<f32>;
@group(0) @binding(3) var<storage, read> idx: array<u32>;
@group(0) @binding(4) var<storage, read> ua: array<u32>;
@group(0) @binding(5) var<storage, read> ub: array<u32>;
@group(0) @binding(6) var<storage, read> fa: array<f32>;
@group(0) @binding(7) var<storage, read> fb: array<f32>;
@group(0) @binding(8) var<storage, read_write> of1: array<f32>;
@group(0) @binding(9) var<storage, read_write> ou1: array<u32>;
@group(0) @binding(10) var<storage, read_write> of2: array<f32>;
@group(0) @binding(11) var<storage, read_write> ou2: array<u32>;

// P: [N, D]; of1[n] = ||cb[n]||^2. Bindings: cb -> of1.
@compute @workgroup_size(64)
fn code_norms(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_id(gid, nwg, 64u);
    if n >= prm(0u) { return; }
    let d = prm(1u);
    var s = 0.0;
    for (var j = 0u; j < d; j++) {
        let c = cb[n * d + j];
        s = fma(c, c, s);
    }
    of1[n] = s;
}

var<workgroup> tile_z: array<f32, 1024>; // [k][row], 16 x 64
var<workgroup> tile_c: array<f32, 1024>; // [k][code], 16 x 64
var<workgroup> best_d: array<f32, 64>;
var<workgroup> best_i: array<u32, 64>;

// P: [M, N, D]. One workgroup per 64 queries; code tiles of 64 in increasing order, each thread a 4x4 block.
// Bindings: z, cb, fa = code norms -> ou1 = indices.
@compute @workgroup_size(16, 16)
fn nearest(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let M = prm(0u);
    let N = prm(1u);
    let D = prm(2u);
    let row0 = (wid.x + wid.y * nwg.x) * 64u;
    let tid = lid.y * 16u + lid.x;
    if tid < 64u {
        best_d[tid] = 3.4e38;
        best_i[tid] = 0u;
    }
    for (var c0 = 0u; c0 < N; c0 += 64u) {
        var acc: array<f32, 16>;
        for (var i = 0u; i < 16u; i++) { acc[i] = 0.0; }
        for (var k0 = 0u; k0 < D; k0 += 16u) {
            for (var l = 0u; l < 4u; l++) {
                let e = tid + l * 256u;
                let rr = e / 16u;
                let kk = e % 16u;
                var zv = 0.0;
                if row0 + rr < M && k0 + kk < D { zv = z[(row0 + rr) * D + k0 + kk]; }
                tile_z[kk * 64u + rr] = zv;
                var cv = 0.0;
                if c0 + rr < N && k0 + kk < D { cv = cb[(c0 + rr) * D + k0 + kk]; }
                tile_c[kk * 64u + rr] = cv;
            }
            workgroupBarrier();
            for (var kk = 0u; kk < 16u; kk++) {
                var ar: array<f32, 4>;
                var br: array<f32, 4>;
                for (var i = 0u; i < 4u; i++) {
                    ar[i] = tile_z[kk * 64u + lid.y * 4u + i];
                    br[i] = tile_c[kk * 64u + lid.x * 4u + i];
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
            var bd = 3.4e38;
            var bi = 0xffffffffu;
            for (var j = 0u; j < 4u; j++) {
                let code = c0 + lid.x * 4u + j;
                if code < N {
                    let dist = fa[code] - 2.0 * acc[i * 4u + j];
                    if dist < bd || bi == 0xffffffffu { bd = dist; bi = code; }
                }
            }
            // The tiles are free after the K loop's last barrier: reuse them for the per-row partial minima.
            tile_z[(lid.y * 4u + i) * 16u + lid.x] = bd;
            tile_c[(lid.y * 4u + i) * 16u + lid.x] = select(f32(bi), -1.0, bi == 0xffffffffu); // exact below 2^24 codes
        }
        workgroupBarrier();
        if tid < 64u {
            // Column groups hold increasing codes, and earlier tiles lower ones: strict < keeps the lowest index.
            var bd = best_d[tid];
            var bi = best_i[tid];
            let first = c0 == 0u;
            for (var x = 0u; x < 16u; x++) {
                let pf = tile_c[tid * 16u + x];
                if pf >= 0.0 {
                    let pi = u32(pf);
                    let pd = tile_z[tid * 16u + x];
                    if pd < bd || (first && x == 0u) { bd = pd; bi = pi; }
                }
            }
            best_d[tid] = bd;
            best_i[tid] = bi;
        }
        workgroupBarrier();
    }
    if tid < 64u && row0 + tid < M {
        ou1[row0 + tid] = best_i[tid];
    }
}

// P: [M, D, N]; of1[i, :] = cb[idx[i], :]. Bindings: cb, idx -> of1.
@compute @workgroup_size(256)
fn gather_codes(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let d = prm(1u);
    if t >= prm(0u) * d { return; }
    let i = t / d;
    let row = min(idx[i], prm(2u) - 1u);
    of1[t] = cb[row * d + t % d];
}

// ---- counting sort by code. Chunks of 256 batch rows; P for all: [M, N, D, chunks, decay, eps] ----

const HIST: u32 = 2048u;
var<workgroup> hist: array<atomic<u32>, 2048>;
var<workgroup> chunk_idx: array<u32, 256>;

// ou1[c * N + n] = count of code n in chunk c. One workgroup per chunk. Bindings: idx -> ou1.
@compute @workgroup_size(256)
fn chunk_hist(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let M = prm(0u);
    let N = prm(1u);
    let c = wid.x + wid.y * nwg.x;
    let i = c * 256u + lid.x;
    var code = 0xffffffffu;
    if i < M { code = min(idx[i], N - 1u); }
    for (var base = 0u; base < N; base += HIST) {
        for (var k = lid.x; k < HIST; k += 256u) { atomicStore(&hist[k], 0u); }
        workgroupBarrier();
        if code != 0xffffffffu && code >= base && code < base + HIST {
            atomicAdd(&hist[code - base], 1u);
        }
        workgroupBarrier();
        for (var k = lid.x; k < HIST && base + k < N; k += 256u) {
            ou1[c * N + base + k] = atomicLoad(&hist[k]);
        }
        workgroupBarrier();
    }
}

// Per code: exclusive scan over chunks in place (ou1 = chunk offsets), total count to ou2[n].
@compute @workgroup_size(64)
fn scan_chunks(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_id(gid, nwg, 64u);
    let N = prm(1u);
    if n >= N { return; }
    var acc = 0u;
    for (var c = 0u; c < prm(3u); c++) {
        let k = ou1[c * N + n];
        ou1[c * N + n] = acc;
        acc += k;
    }
    ou2[n] = acc;
}

// ou1[n] = exclusive scan of counts ua, ou1[N] = M. One invocation (N is a few hundred to thousands).
@compute @workgroup_size(1)
fn scan_codes() {
    let N = prm(1u);
    var acc = 0u;
    for (var n = 0u; n < N; n++) {
        ou1[n] = acc;
        acc += ua[n];
    }
    ou1[N] = acc;
}

// ou1[pos] = i with pos = code offset + chunk offset + rank of i among equal codes earlier in its chunk,
// so each code's rows are listed in batch order. Bindings: idx, ua = chunk offsets, ub = code offsets -> ou1.
@compute @workgroup_size(256)
fn order_rows(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let M = prm(0u);
    let N = prm(1u);
    let c = wid.x + wid.y * nwg.x;
    let i = c * 256u + lid.x;
    var code = 0xffffffffu;
    if i < M { code = min(idx[i], N - 1u); }
    chunk_idx[lid.x] = code;
    workgroupBarrier();
    if i >= M { return; }
    var rank = 0u;
    for (var j = 0u; j < lid.x; j++) {
        if chunk_idx[j] == code { rank++; }
    }
    ou1[ub[code] + ua[c * N + code] + rank] = i;
}

// cluster_size (of2, in place) = decay * cluster_size + (1 - decay) * count (ua). One invocation per code.
@compute @workgroup_size(64)
fn ema_counts(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let n = linear_id(gid, nwg, 64u);
    if n >= prm(1u) { return; }
    let decay = prmf(4u);
    of2[n] = decay * of2[n] + (1.0 - decay) * f32(ua[n]);
}

var<workgroup> red: array<f32, 256>;

// of1[0] = sum of fa[0..N] (one workgroup, fixed tree order).
@compute @workgroup_size(256)
fn total(@builtin(local_invocation_id) lid: vec3<u32>) {
    let N = prm(1u);
    var s = 0.0;
    for (var n = lid.x; n < N; n += 256u) { s += fa[n]; }
    red[lid.x] = s;
    workgroupBarrier();
    for (var off = 128u; off > 0u; off >>= 1u) {
        if lid.x < off { red[lid.x] += red[lid.x + off]; }
        workgroupBarrier();
    }
    if lid.x == 0u { of1[0] = red[0]; }
}

// Per (code, column): embed_sum (of2, in place) = decay * embed_sum + (1 - decay) * sum of z rows of that code
// (in batch order); codebook (of1) = embed_sum / ((cluster_size + eps) / (total + N eps) * total).
// Bindings: z, ua = order, ub = code offsets, fa = cluster_size (updated), fb = total -> of1 = codebook, of2 = embed_sum.
@compute @workgroup_size(256)
fn ema_embed(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let t = linear_id(gid, nwg, 256u);
    let N = prm(1u);
    let D = prm(2u);
    if t >= N * D { return; }
    let n = t / D;
    let j = t % D;
    var s = 0.0;
    for (var p = ub[n]; p < ub[n + 1u]; p++) {
        s += z[ua[p] * D + j];
    }
    let decay = prmf(4u);
    let eps = prmf(5u);
    let es = decay * of2[t] + (1.0 - decay) * s;
    of2[t] = es;
    let tot = fb[0];
    let smoothed = (fa[n] + eps) / (tot + f32(N) * eps) * tot;
    of1[t] = es / smoothed;
}

// of1 = [perplexity, dead codes, used codes] from per-code counts ua (one workgroup).
// perplexity = exp(-sum p log(p + 1e-10)), p = count / M.
var<workgroup> red2: array<f32, 256>;
@compute @workgroup_size(256)
fn usage(@builtin(local_invocation_id) lid: vec3<u32>) {
    let M = prm(0u);
    let N = prm(1u);
    var h = 0.0;
    var dead = 0.0;
    for (var n = lid.x; n < N; n += 256u) {
        let k = ua[n];
        if k == 0u {
            dead += 1.0;
        } else {
            let p = f32(k) / f32(M);
            h -= p * log(p + 1e-10);
        }
    }
    red[lid.x] = h;
    red2[lid.x] = dead;
    workgroupBarrier();
    for (var off = 128u; off > 0u; off >>= 1u) {
        if lid.x < off {
            red[lid.x] += red[lid.x + off];
            red2[lid.x] += red2[lid.x + off];
        }
        workgroupBarrier();
    }
    if lid.x == 0u {
        of1[0] = exp(red[0]);
        of1[1] = red2[0];
        of1[2] = f32(N) - red2[0];
    }
}

// Argmin over codes from precomputed dot products (the matmul-composed lookup): one invocation per query
// row, codes in increasing order with strict <, so ties go to the lowest index.
// P: [M, N]. Bindings: z = dots [M, N], fa = code norms -> ou1 = indices.
@compute @workgroup_size(64)
fn argmin_dots(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let r = linear_id(gid, nwg, 64u);
    let M = prm(0u);
    let N = prm(1u);
    if r >= M { return; }
    var bd = fa[0] - 2.0 * z[r * N];
    var bi = 0u;
    for (var n = 1u; n < N; n++) {
        let dist = fa[n] - 2.0 * z[r * N + n];
        if dist < bd { bd = dist; bi = n; }
    }
    ou1[r] = bi;
}
