// Fused attention (flash-style: online softmax, no T x T matrix), forward and backward.
//
// Layout: q [B, Tq, H*DH], k and v [B, Tk, H*DH] (heads interleaved in the last axis, as a Linear
// writes them), o like q, lse [B, H, Tq] (natural log of the softmax denominator of the scaled scores).
// Optional causal mask (query i attends key j iff j <= i + qoff), optional segment mask (u32 [B, T]:
// also seg[i] == seg[j]), and a KV-cache mode where qoff = pos[0] and Tk = min(pos[0] + Tq, Tmax).
//
// Design for the software adapter (lavapipe): one invocation per query row (forward, dq) or key row
// (dk/dv); the loop over the other side runs in lockstep over the workgroup, so every K/V (or Q/dO) load
// has a workgroup-uniform address: llvmpipe turns it into one scalar load and a broadcast, where a
// divergent load costs a loop over the 8 lanes. The row held by an invocation lives in registers
// (DV vec4s). No workgroup memory is needed: the uniform loads already share each K/V row.
//
// P: [B, H, Tq, Tk (Tmax in KV mode), scale (f32 bits), BH, grid_y]

override DV: u32 = 16u;          // head dim / 4 (at most 16: head dim <= 64)
override CAUSAL: bool = true;
override SEGMENTED: bool = false;
override KV: bool = false;
override WG: u32 = 8u;

const KB: u32 = 8u;               // keys per online-softmax block in the forward
const MASKED: f32 = -3.0e38;

@group(0) @binding(1) var<storage, read> q: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> k: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> v: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> seg: array<u32>;
@group(0) @binding(5) var<storage, read> pos: array<u32>;
@group(0) @binding(8) var<storage, read_write> o: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> lse: array<f32>;

// Backward bindings (q, k, v, seg as above).
@group(0) @binding(6) var<storage, read> o_in: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read> lse_in: array<f32>;
@group(0) @binding(10) var<storage, read> d_o: array<vec4<f32>>;
@group(0) @binding(11) var<storage, read_write> delta: array<f32>;   // rowsum(dO * O), [B, H, Tq]
@group(0) @binding(12) var<storage, read> delta_in: array<f32>;
@group(0) @binding(13) var<storage, read_write> dq: array<vec4<f32>>;
@group(0) @binding(14) var<storage, read_write> dk: array<vec4<f32>>;
@group(0) @binding(15) var<storage, read_write> dv: array<vec4<f32>>;

fn hsum(a: vec4<f32>) -> f32 {
    return (a.x + a.y) + (a.z + a.w);
}

@compute @workgroup_size(WG)
fn attn_fwd(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let H = prm(1u);
    let Tq = prm(2u);
    let scale = prmf(4u);
    let bh = wid.y + wid.z * prm(6u);
    if bh >= prm(5u) { return; }
    var qoff = 0u;
    var Tk = prm(3u);
    if KV {
        qoff = pos[0];
        Tk = min(qoff + Tq, prm(3u));
    }
    let Tkmax = prm(3u);
    let b = bh / H;
    let h = bh % H;
    let C4 = H * DV;
    let i0 = wid.x * WG;
    let i = i0 + lid.x;
    let ic = min(i, Tq - 1u);
    let qbase = (b * Tq + ic) * C4 + h * DV;
    var qr: array<vec4<f32>, 16>;
    var acc: array<vec4<f32>, 16>;
    for (var d = 0u; d < DV; d++) {
        qr[d] = q[qbase + d] * scale;
        acc[d] = vec4<f32>(0.0);
    }
    let ipos = ic + qoff;
    var si = 0u;
    if SEGMENTED { si = seg[b * Tq + ic]; }
    var kend = Tk;
    if CAUSAL { kend = min(Tk, i0 + WG + qoff); }
    var m = -1.0e30;
    var l = 0.0;
    for (var j0 = 0u; j0 < kend; j0 += KB) {
        var s: array<f32, KB>;
        var mb = m;
        for (var jj = 0u; jj < KB; jj++) {
            let j = j0 + jj;
            let jc = min(j, Tk - 1u);
            let kb = (b * Tkmax + jc) * C4 + h * DV;
            var a = vec4<f32>(0.0);
            for (var d = 0u; d < DV; d++) { a = fma(qr[d], k[kb + d], a); }
            var ok = j < Tk;
            if CAUSAL { ok = ok && j <= ipos; }
            if SEGMENTED { ok = ok && seg[b * Tk + jc] == si; }
            let x = select(MASKED, hsum(a), ok);
            s[jj] = x;
            mb = max(mb, x);
        }
        let alpha = exp(m - mb);
        l *= alpha;
        for (var d = 0u; d < DV; d++) { acc[d] *= alpha; }
        for (var jj = 0u; jj < KB; jj++) {
            let p = exp(s[jj] - mb);
            l += p;
            let jc = min(j0 + jj, Tk - 1u);
            let vb = (b * Tkmax + jc) * C4 + h * DV;
            for (var d = 0u; d < DV; d++) { acc[d] = fma(vec4<f32>(p), v[vb + d], acc[d]); }
        }
        m = mb;
    }
    if i < Tq {
        let inv = select(0.0, 1.0 / l, l > 0.0);
        for (var d = 0u; d < DV; d++) { o[qbase + d] = acc[d] * inv; }
        lse[bh * Tq + i] = m + log(l);
    }
}

// dQ (and delta = rowsum(dO * O)), one invocation per query row.
@compute @workgroup_size(WG)
fn attn_bwd_dq(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let H = prm(1u);
    let Tq = prm(2u);
    let Tk = prm(3u);
    let scale = prmf(4u);
    let bh = wid.y + wid.z * prm(6u);
    if bh >= prm(5u) { return; }
    let b = bh / H;
    let h = bh % H;
    let C4 = H * DV;
    let i0 = wid.x * WG;
    let i = i0 + lid.x;
    let ic = min(i, Tq - 1u);
    let qbase = (b * Tq + ic) * C4 + h * DV;
    var qr: array<vec4<f32>, 16>;
    var dor: array<vec4<f32>, 16>;
    var acc: array<vec4<f32>, 16>;
    var dl = vec4<f32>(0.0);
    for (var d = 0u; d < DV; d++) {
        qr[d] = q[qbase + d] * scale;
        dor[d] = d_o[qbase + d];
        dl = fma(dor[d], o_in[qbase + d], dl);
        acc[d] = vec4<f32>(0.0);
    }
    let D = hsum(dl);
    let L = lse_in[bh * Tq + ic];
    var si = 0u;
    if SEGMENTED { si = seg[b * Tq + ic]; }
    var kend = Tk;
    if CAUSAL { kend = min(Tk, i0 + WG); }
    for (var j = 0u; j < kend; j++) {
        let kb = (b * Tk + j) * C4 + h * DV;
        var a = vec4<f32>(0.0);
        var e = vec4<f32>(0.0);
        for (var d = 0u; d < DV; d++) {
            a = fma(qr[d], k[kb + d], a);
            e = fma(dor[d], v[kb + d], e);
        }
        var ok = true;
        if CAUSAL { ok = j <= ic; }
        if SEGMENTED { ok = ok && seg[b * Tk + j] == si; }
        let p = select(0.0, exp(hsum(a) - L), ok);
        let ds = p * (hsum(e) - D);
        for (var d = 0u; d < DV; d++) { acc[d] = fma(vec4<f32>(ds), k[kb + d], acc[d]); }
    }
    if i < Tq {
        for (var d = 0u; d < DV; d++) { dq[qbase + d] = acc[d] * scale; }
        delta[bh * Tq + i] = D;
    }
}

// dK and dV, one invocation per key row; reads delta from attn_bwd_dq.
@compute @workgroup_size(WG)
fn attn_bwd_dkv(@builtin(local_invocation_id) lid: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>) {
    let H = prm(1u);
    let Tq = prm(2u);
    let Tk = prm(3u);
    let scale = prmf(4u);
    let bh = wid.y + wid.z * prm(6u);
    if bh >= prm(5u) { return; }
    let b = bh / H;
    let h = bh % H;
    let C4 = H * DV;
    let j0 = wid.x * WG;
    let j = j0 + lid.x;
    let jc = min(j, Tk - 1u);
    let kbase = (b * Tk + jc) * C4 + h * DV;
    var kr: array<vec4<f32>, 16>;
    var vr: array<vec4<f32>, 16>;
    var ak: array<vec4<f32>, 16>;
    var av: array<vec4<f32>, 16>;
    for (var d = 0u; d < DV; d++) {
        kr[d] = k[kbase + d] * scale;
        vr[d] = v[kbase + d];
        ak[d] = vec4<f32>(0.0);
        av[d] = vec4<f32>(0.0);
    }
    var sj = 0u;
    if SEGMENTED { sj = seg[b * Tk + jc]; }
    var istart = 0u;
    if CAUSAL { istart = j0; }
    for (var i = istart; i < Tq; i++) {
        let qb = (b * Tq + i) * C4 + h * DV;
        let r = bh * Tq + i;
        var a = vec4<f32>(0.0);
        var e = vec4<f32>(0.0);
        for (var d = 0u; d < DV; d++) {
            a = fma(kr[d], q[qb + d], a);
            e = fma(vr[d], d_o[qb + d], e);
        }
        var ok = true;
        if CAUSAL { ok = jc <= i; }
        if SEGMENTED { ok = ok && seg[b * Tq + i] == sj; }
        let p = select(0.0, exp(hsum(a) - lse_in[r]), ok);
        let ds = p * (hsum(e) - delta_in[r]);
        for (var d = 0u; d < DV; d++) {
            av[d] = fma(vec4<f32>(p), d_o[qb + d], av[d]);
            ak[d] = fma(vec4<f32>(ds), q[qb + d], ak[d]);
        }
    }
    if j < Tk {
        for (var d = 0u; d < DV; d++) {
            dk[kbase + d] = ak[d] * scale;
            dv[kbase + d] = av[d];
        }
    }
}

// KV cache append: cache[b, pos + t, :] = new[b, t, :] for pos + t < Tmax. P: [B, n, C, Tmax]
@group(0) @binding(16) var<storage, read> kv_new: array<f32>;
@group(0) @binding(17) var<storage, read_write> kv_cache: array<f32>;

@compute @workgroup_size(256)
fn kv_append(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let idx = linear_id(gid, nwg, 256u);
    let n = prm(1u);
    let C = prm(2u);
    let Tmax = prm(3u);
    if idx >= prm(0u) * n * C { return; }
    let c = idx % C;
    let t = (idx / C) % n;
    let b = idx / (C * n);
    let p = pos[0] + t;
    if p < Tmax {
        kv_cache[(b * Tmax + p) * C + c] = kv_new[idx];
    }
}
