//! Fused attention against the f64 reference: causal self-attention (with and without segment masks),
//! cross-attention, and KV-cache decoding step by step against full causal attention.
//!
//! Shapes are awkward on purpose: T = 1, primes (13, 37), T above a workgroup (8 queries) and not a multiple
//! of the 8-key block, T = 270 (the world model's sequence), B*H above one workgroup row, head dims 32 and 64.
//!
//! Tolerances: inputs are U(-1, 1), so scaled scores are O(1) and outputs/gradients O(1). The GPU sums
//! Dh (<= 64) products per score and up to T (<= 270) terms per output in f32 (relative rounding
//! ~ sqrt(n) * 6e-8 per sum, ~1e-6 here), so forward uses atol 1e-4 + rtol 1e-3. Gradients chain
//! three such sums (score, dP, dS·K) and subtract delta = rowsum(dO*O) from dP, which cancels: atol 5e-4 +
//! rtol 2e-3 (2e-3 / 5e-3 at T = 270). Reference gradients vs central differences: 1e-5 (check_op).

mod common;
use common::*;

use marie::graph::{GpuExecutor, Graph, HostTensor, ParamStore, RefExecutor};

const GRAD_TOL: Tol = Tol {
    atol: 5e-4,
    rtol: 2e-3,
};
const LONG_TOL: Tol = Tol {
    atol: 2e-3,
    rtol: 5e-3,
};

fn qkv(b: usize, tq: usize, tk: usize, c: usize) -> Vec<InputSpec> {
    vec![
        f(&[b, tq, c], Gen::Uniform(-1.0, 1.0)),
        f(&[b, tk, c], Gen::Uniform(-1.0, 1.0)),
        f(&[b, tk, c], Gen::Uniform(-1.0, 1.0)),
    ]
}

#[test]
fn causal_attention_shapes() {
    // (B, T, H, Dh)
    for (b, t, h, dh) in [
        (1, 1, 1, 32),
        (2, 13, 2, 32),
        (1, 37, 1, 64),
        (3, 9, 4, 64),
        (2, 20, 1, 8),
    ] {
        check_op(
            &format!("causal B{b} T{t} H{h} Dh{dh}"),
            &qkv(b, t, t, h * dh),
            F32_TOL,
            GRAD_TOL,
            |g, x| g.causal_attention(x[0], x[1], x[2], h, None),
        );
    }
}

#[test]
fn causal_attention_world_model_length() {
    check_op(
        "causal T270",
        &qkv(1, 270, 270, 2 * 32),
        F32_TOL,
        LONG_TOL,
        |g, x| g.causal_attention(x[0], x[1], x[2], 2, None),
    );
}

#[test]
fn segmented_attention_random_ids() {
    // Random ids: segments interleave, the hardest case for the mask (every query still sees itself).
    for (b, t, h, dh, nseg) in [(2, 37, 2, 32, 3), (1, 13, 1, 64, 5)] {
        let mut specs = qkv(b, t, t, h * dh);
        specs.push(fixed(&[b, t], Gen::Index(nseg)));
        check_op(
            &format!("segmented random B{b} T{t}"),
            &specs,
            F32_TOL,
            GRAD_TOL,
            |g, x| g.causal_attention(x[0], x[1], x[2], h, Some(x[3])),
        );
    }
}

#[test]
fn segmented_attention_episode_ends() {
    // Contiguous segments as episode ends inside a training window produce them, different per sequence.
    let (b, t, h, dh) = (3, 29, 2, 32);
    let ends: [&[usize]; 3] = [&[7, 20], &[1], &[]];
    let mut ids = Vec::new();
    for e in ends {
        let mut s = 0u32;
        for i in 0..t {
            if e.contains(&i) {
                s += 1;
            }
            ids.push(s);
        }
    }
    check_op(
        "segmented episodes",
        &qkv(b, t, t, h * dh),
        F32_TOL,
        GRAD_TOL,
        |g, x| {
            let seg = g.constant_u32(&[b, t], &ids)?;
            g.causal_attention(x[0], x[1], x[2], h, Some(seg))
        },
    );
}

#[test]
fn cross_attention_perceiver() {
    // N latents against N*(K+1) context tokens, 8 heads of 64 (N = 3), plus a small odd case.
    for (b, nq, nk, h, dh) in [(2, 3, 51, 8, 64), (3, 5, 1, 2, 32), (1, 11, 23, 1, 64)] {
        check_op(
            &format!("cross B{b} Nq{nq} Nk{nk} H{h}"),
            &qkv(b, nq, nk, h * dh),
            F32_TOL,
            GRAD_TOL,
            |g, x| g.cross_attention(x[0], x[1], x[2], h),
        );
    }
}

#[test]
fn shape_errors_are_reported() {
    let mut g = Graph::new();
    let q = g.input_f32("q", &[2, 5, 64]).unwrap();
    let k = g.input_f32("k", &[2, 6, 64]).unwrap();
    let e = g
        .causal_attention(q, k, k, 2, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("Tq == Tk"), "{e}");
    let e = g.cross_attention(q, k, k, 3).unwrap_err().to_string();
    assert!(e.contains("multiple of 3 heads"), "{e}");
    let s = g.input_u32("s", &[2, 4]).unwrap();
    let e = g
        .causal_attention(q, q, q, 2, Some(s))
        .unwrap_err()
        .to_string();
    assert!(e.contains("segment ids"), "{e}");
}

/// Decodes T tokens in blocks of n through the KV cache (GPU) and compares with full causal attention
/// (f64 reference) on the same q, k, v.
fn kv_cache_matches_full(b: usize, t: usize, n: usize, tmax: usize, h: usize, dh: usize) {
    let c = h * dh;
    let mut rng = marie::rng::Rng::new(seed(&format!("kv B{b} T{t} n{n}")));
    let spec = f(&[b, t, c], Gen::Uniform(-1.0, 1.0));
    let (q, k, v) = (
        draw(&spec, &mut rng),
        draw(&spec, &mut rng),
        draw(&spec, &mut rng),
    );

    // Full causal attention in f64.
    let mut fg = Graph::new();
    let (fq, fk, fv) = (
        fg.input_f32("q", &[b, t, c]).unwrap(),
        fg.input_f32("k", &[b, t, c]).unwrap(),
        fg.input_f32("v", &[b, t, c]).unwrap(),
    );
    let fo = fg.causal_attention(fq, fk, fv, h, None).unwrap();
    let ins = [("q", &q), ("k", &k), ("v", &v)]
        .into_iter()
        .map(|(n, x)| (n.to_string(), x.clone()))
        .collect();
    let mut st = marie::graph::reference::RefState::from_store(&ParamStore::new());
    let want = RefExecutor::run(&fg, &mut st, &ins, &[fo])
        .unwrap()
        .remove(0);

    // One decode step: append n rows of K and V, attend n queries, advance the counter.
    let gpu = gpu();
    let mut store = ParamStore::new();
    let kc = store
        .add_state("kcache", marie::graph::Meta::f32(&[b, tmax, c]), None)
        .unwrap();
    let vc = store
        .add_state("vcache", marie::graph::Meta::f32(&[b, tmax, c]), None)
        .unwrap();
    let pc = store
        .add_state("pos", marie::graph::Meta::u32(&[1]), None)
        .unwrap();
    store.attach(&gpu).unwrap();
    let mut g = Graph::new();
    let (sq, sk, sv) = (
        g.input_f32("q", &[b, n, c]).unwrap(),
        g.input_f32("k", &[b, n, c]).unwrap(),
        g.input_f32("v", &[b, n, c]).unwrap(),
    );
    let (kc, vc, pos) = (
        g.param(&store, kc),
        g.param(&store, vc),
        g.param(&store, pc),
    );
    let kc = g.kv_append(kc, sk, pos).unwrap();
    let vc = g.kv_append(vc, sv, pos).unwrap();
    let o = g.kv_attention(sq, kc, vc, pos, h).unwrap();
    g.increment(pos, n as u32).unwrap();
    let exe = GpuExecutor::compile(&gpu, &g, &store, &[o]).unwrap();

    let rows = |x: &HostTensor, s: usize| -> Vec<f32> {
        (0..b)
            .flat_map(|bi| {
                x.data[(bi * t + s) * c..(bi * t + s + n) * c]
                    .iter()
                    .map(|&y| y as f32)
                    .collect::<Vec<_>>()
            })
            .collect()
    };
    let mut got = vec![0f32; b * t * c];
    for s in (0..t).step_by(n) {
        exe.set_input_f32("q", &rows(&q, s)).unwrap();
        exe.set_input_f32("k", &rows(&k, s)).unwrap();
        exe.set_input_f32("v", &rows(&v, s)).unwrap();
        exe.run().unwrap();
        let out = exe.read_one(o).unwrap();
        for bi in 0..b {
            got[(bi * t + s) * c..(bi * t + s + n) * c]
                .copy_from_slice(&out[bi * n * c..(bi + 1) * n * c]);
        }
    }
    assert_close(
        &format!("kv cache B{b} T{t} n{n} vs full causal attention"),
        &got,
        &want.data,
        F32_TOL,
    );
}

#[test]
fn kv_cache_single_query_matches_full_attention() {
    kv_cache_matches_full(3, 13, 1, 16, 2, 32);
    kv_cache_matches_full(2, 11, 1, 11, 1, 64);
}

#[test]
fn kv_cache_query_blocks_match_full_attention() {
    kv_cache_matches_full(2, 12, 3, 20, 4, 64);
}

#[test]
fn kv_ops_reference_on_random_cache() {
    // kv_attention alone on a random cache at a random position, GPU vs reference (forward only).
    let (b, n, tmax, h, dh) = (5, 2, 19, 2, 32);
    let specs = vec![
        fixed(&[b, n, h * dh], Gen::Uniform(-1.0, 1.0)),
        fixed(&[b, tmax, h * dh], Gen::Uniform(-1.0, 1.0)),
        fixed(&[b, tmax, h * dh], Gen::Uniform(-1.0, 1.0)),
        fixed(&[1], Gen::Index(tmax - n)),
    ];
    check_op("kv_attention", &specs, F32_TOL, GRAD_TOL, |g, x| {
        g.kv_attention(x[0], x[1], x[2], x[3], h)
    });
}
