// Masked categorical distributions over the last axis: Gumbel-max sampling (and argmax), log-prob of given
// actions, entropy, and their gradients. A row is an available-action mask (f32, > 0 = available) over
// logits; a row with no available action is treated as all available.
//
// TPR invocations share a row (an override constant, a power of two <= 64, chosen from V by the host); a
// 64-wide workgroup holds 64 / TPR rows. Lane j of a row reads columns j, j + TPR, ... and the row's lanes
// are merged by a tree in workgroup memory (fixed order: results do not depend on timing).

override TPR: u32 = 1u;

@group(0) @binding(1) var<storage, read> logits: array<f32>;
@group(0) @binding(2) var<storage, read> mask: array<f32>;
@group(0) @binding(3) var<storage, read> uin: array<u32>;   // seed [1] or actions [R]
@group(0) @binding(4) var<storage, read> dy: array<f32>;    // output gradient [R]
@group(0) @binding(8) var<storage, read_write> out: array<f32>;
@group(0) @binding(9) var<storage, read_write> out_u: array<u32>;

var<workgroup> rm: array<f32, 64>;
var<workgroup> rs: array<f32, 64>;
var<workgroup> rt: array<f32, 64>;
var<workgroup> ri: array<u32, 64>;

const NEG: f32 = -3.0e38;

struct RowCtx {
    row: u32,
    lane: u32,
    slot0: u32, // first workgroup slot of this row
    valid: bool,
    any: bool,  // whether the row has an available action
}

fn row_ctx(lid: u32, wid: vec3<u32>, nwg: vec3<u32>) -> RowCtx {
    var c: RowCtx;
    let group = wid.x + wid.y * nwg.x;
    c.lane = lid % TPR;
    c.slot0 = lid - c.lane;
    c.row = group * (64u / TPR) + lid / TPR;
    c.valid = c.row < prm(0u);
    c.any = false;
    return c;
}

// Sum of rs over each row's lanes, left in rs[slot0]. Call from uniform control flow.
fn reduce_sum(lid: u32, lane: u32) {
    for (var off = TPR / 2u; off > 0u; off >>= 1u) {
        workgroupBarrier();
        if lane < off { rs[lid] += rs[lid + off]; }
    }
    workgroupBarrier();
}

// Online log-sum-exp state (rm = max, rs = sum of exp(x - max), rt = sum of exp(x - max) * x) merged over lanes.
fn reduce_lse(lid: u32, lane: u32) {
    for (var off = TPR / 2u; off > 0u; off >>= 1u) {
        workgroupBarrier();
        if lane < off {
            let m1 = rm[lid];
            let m2 = rm[lid + off];
            let m = max(m1, m2);
            let a = exp(m1 - m);
            let b = exp(m2 - m);
            rm[lid] = m;
            rs[lid] = rs[lid] * a + rs[lid + off] * b;
            rt[lid] = rt[lid] * a + rt[lid + off] * b;
        }
    }
    workgroupBarrier();
}

// Counts the row's available actions; sets ctx.any.
fn count_available(c: ptr<function, RowCtx>, lid: u32) {
    let v = prm(1u);
    var k = 0.0;
    if (*c).valid {
        for (var j = (*c).lane; j < v; j += TPR) {
            if mask[(*c).row * v + j] > 0.0 { k += 1.0; }
        }
    }
    rs[lid] = k;
    reduce_sum(lid, (*c).lane);
    (*c).any = rs[(*c).slot0] > 0.0;
    workgroupBarrier();
}

fn available(c: RowCtx, j: u32) -> bool {
    return !c.any || mask[c.row * prm(1u) + j] > 0.0;
}

// lse (and, in rt/rs, the mean of the logits) of row x * scale over available columns; result in rm/rs/rt[slot0].
fn row_lse(c: RowCtx, lid: u32, scale: f32) {
    let v = prm(1u);
    var m = NEG;
    var s = 0.0;
    var t = 0.0;
    if c.valid {
        for (var j = c.lane; j < v; j += TPR) {
            if available(c, j) {
                let x = logits[c.row * v + j] * scale;
                if x > m {
                    let a = exp(m - x);
                    s = s * a;
                    t = t * a;
                    m = x;
                }
                let e = exp(x - m);
                s += e;
                t += e * x;
            }
        }
    }
    rm[lid] = m;
    rs[lid] = s;
    rt[lid] = t;
    reduce_lse(lid, c.lane);
}

// Gumbel noise from the counter-based hash, with u in the open interval (0, 1).
fn gumbel(seed: u32, salt: u32, index: u32) -> f32 {
    let u = (f32(hash3(seed, salt, index) >> 8u) + 0.5) * (1.0 / 16777216.0);
    return -log(-log(u));
}

// P: [R, V, salt, greedy, inv_temp]. action = argmax over available j of x_j / T + G_j (greedy: of x_j),
// ties to the lowest index; logp = log softmax(x / T)[action] over available (greedy: T = 1).
// Bindings: logits, mask, uin = seed -> out = logp, out_u = action.
@compute @workgroup_size(64)
fn sample(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    var c = row_ctx(lid, wid, nwg);
    count_available(&c, lid);
    let v = prm(1u);
    let greedy = prm(3u) != 0u;
    let scale = select(prmf(4u), 1.0, greedy);
    let seed = uin[0];
    var bv = NEG;
    var bi = 0xffffffffu;
    if c.valid {
        for (var j = c.lane; j < v; j += TPR) {
            if available(c, j) {
                var p = logits[c.row * v + j] * scale;
                if !greedy { p += gumbel(seed, prm(2u), c.row * v + j); }
                if p > bv || bi == 0xffffffffu { bv = p; bi = j; }
            }
        }
    }
    rt[lid] = bv;
    ri[lid] = bi;
    for (var off = TPR / 2u; off > 0u; off >>= 1u) {
        workgroupBarrier();
        if c.lane < off {
            let v2 = rt[lid + off];
            let i2 = ri[lid + off];
            if i2 != 0xffffffffu && (ri[lid] == 0xffffffffu || v2 > rt[lid] || (v2 == rt[lid] && i2 < ri[lid])) {
                rt[lid] = v2;
                ri[lid] = i2;
            }
        }
    }
    workgroupBarrier();
    let a = ri[c.slot0];
    workgroupBarrier();
    row_lse(c, lid, scale);
    if c.valid && c.lane == 0u {
        out_u[c.row] = a;
        out[c.row] = logits[c.row * v + a] * scale - (rm[lid] + log(rs[lid]));
    }
}

// P: [R, V]. out[r] = entropy of the masked softmax = lse - sum p x. Bindings: logits, mask -> out.
@compute @workgroup_size(64)
fn entropy(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    var c = row_ctx(lid, wid, nwg);
    count_available(&c, lid);
    row_lse(c, lid, 1.0);
    if c.valid && c.lane == 0u {
        out[c.row] = rm[lid] + log(rs[lid]) - rt[lid] / rs[lid];
    }
}

// P: [R, V]. dx_j = -dH p_j (log p_j + H) on available j, else 0. Bindings: logits, mask, dy -> out.
@compute @workgroup_size(64)
fn entropy_grad(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    var c = row_ctx(lid, wid, nwg);
    count_available(&c, lid);
    row_lse(c, lid, 1.0);
    if !c.valid { return; }
    let v = prm(1u);
    let lse = rm[c.slot0] + log(rs[c.slot0]);
    let h = lse - rt[c.slot0] / rs[c.slot0];
    let g = dy[c.row];
    for (var j = c.lane; j < v; j += TPR) {
        var d = 0.0;
        if available(c, j) {
            let lp = logits[c.row * v + j] - lse;
            d = -g * exp(lp) * (lp + h);
        }
        out[c.row * v + j] = d;
    }
}

// P: [R, V]. out[r] = x[a] - lse over available (a = min(action, V - 1)). Bindings: logits, mask, uin = actions -> out.
@compute @workgroup_size(64)
fn log_prob(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    var c = row_ctx(lid, wid, nwg);
    count_available(&c, lid);
    row_lse(c, lid, 1.0);
    if c.valid && c.lane == 0u {
        let v = prm(1u);
        let a = min(uin[c.row], v - 1u);
        out[c.row] = logits[c.row * v + a] - (rm[lid] + log(rs[lid]));
    }
}

// P: [R, V]. dx_j = dy ([j == a] - p_j [j available]). Bindings: logits, mask, uin = actions, dy -> out.
@compute @workgroup_size(64)
fn log_prob_grad(@builtin(local_invocation_id) lid3: vec3<u32>, @builtin(workgroup_id) wid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let lid = lid3.x;
    var c = row_ctx(lid, wid, nwg);
    count_available(&c, lid);
    row_lse(c, lid, 1.0);
    if !c.valid { return; }
    let v = prm(1u);
    let lse = rm[c.slot0] + log(rs[c.slot0]);
    let a = min(uin[c.row], v - 1u);
    let g = dy[c.row];
    for (var j = c.lane; j < v; j += TPR) {
        var p = 0.0;
        if available(c, j) { p = exp(logits[c.row * v + j] - lse); }
        out[c.row * v + j] = g * (select(0.0, 1.0, j == a) - p);
    }
}

// P: [n, D, salt, bins]. out_u[i] = nearest of `bins` levels over [-1, 1] to clamp(mean_i + std_(i % D) z_i, -1, 1),
// z_i standard normal by Box-Muller (cosine branch) on the hash's uniforms at 2i (open, for the log) and 2i + 1.
// Bindings: logits = means, mask = stds [D], uin = seed -> out_u = tokens.
@compute @workgroup_size(256)
fn gaussian_tokens(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) nwg: vec3<u32>) {
    let i = linear_id(gid, nwg, 256u);
    if i >= prm(0u) { return; }
    let seed = uin[0];
    let u1 = (f32(hash3(seed, prm(2u), 2u * i) >> 8u) + 0.5) * (1.0 / 16777216.0);
    let u2 = uniform01(seed, prm(2u), 2u * i + 1u);
    // cos(2 pi u2) as -cos(2 pi u2 - pi): WGSL bounds cos's error only on [-pi, pi].
    let z = -sqrt(-2.0 * log(u1)) * cos(6.2831853 * u2 - 3.14159265);
    let x = clamp(logits[i] + mask[i % prm(1u)] * z, -1.0, 1.0);
    out_u[i] = u32(round((x + 1.0) * 0.5 * f32(prm(3u) - 1u)));
}
