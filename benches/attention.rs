//! Fused attention vs the unfused composition (matmul q.kT, scale, mask, softmax, matmul with v), and the
//! KV-cache decode step, at MARIE's shapes. `cargo bench --bench attention`.
//!
//! Env: `ATTN_BENCH_N` agents (default 3), `ATTN_BENCH_SEQ` world-model sequences (default 30*N),
//! `ATTN_BENCH_REPS` (default 3), `ATTN_BENCH_STREAMS` imagination streams (default 600*N),
//! `ATTN_BENCH_CHUNK` streams per KV-cache graph (default 450: a [450, 270, 256] f32 cache is 124 MB,
//! under lavapipe's 128 MiB storage-binding limit; 1800 streams would be 498 MB per cache).
//!
//! FLOPs are counted the usual way for both variants, so GFLOP/s compare: forward 4*Dh per visible
//! (query, key) pair, backward 10*Dh (S recompute, dP, dV, dQ, dK); the fused kernels actually do 14*Dh
//! in the backward (S and dP recomputed in both backward kernels) and the unfused composition does the
//! full T x T square, masked entries included.

use std::sync::Arc;
use std::time::Instant;

use marie::gpu::{AdapterChoice, Gpu};
use marie::graph::{GpuExecutor, Graph, Meta, ParamStore, Result, Tensor};
use marie::rng::Rng;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(default)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time(gpu: &Gpu, exe: &GpuExecutor, reps: usize) -> Result<f64> {
    exe.run()?;
    gpu.wait()?;
    let mut ts = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        exe.run()?;
        gpu.wait()?;
        ts.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(ts))
}

fn random(rng: &mut Rng, n: usize) -> Vec<f32> {
    (0..n)
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect()
}

struct Row {
    case: String,
    shape: String,
    variant: &'static str,
    ms: f64,
    gflop: f64,
}

fn print(r: &Row) {
    println!(
        "| {} | {} | {} | {:.1} | {:.2} |",
        r.case,
        r.shape,
        r.variant,
        r.ms,
        r.gflop / (r.ms * 1e-3)
    );
}

/// Builds an attention graph over named inputs, compiles (a) forward only and (b) forward + backward
/// (seeded with an input `do`), fills inputs with random data and times both.
fn fwd_bwd(
    gpu: &Arc<Gpu>,
    reps: usize,
    shapes: &[(&str, Vec<usize>)],
    build: impl Fn(&mut Graph, &[Tensor]) -> Result<Tensor>,
) -> Result<(f64, f64)> {
    let mut rng = Rng::new(7);
    let store = ParamStore::new();
    let mut g = Graph::new();
    let ins: Vec<Tensor> = shapes
        .iter()
        .map(|(n, s)| g.input_f32(n, s))
        .collect::<Result<_>>()?;
    let o = build(&mut g, &ins)?;
    let oshape = g.shape(o).to_vec();
    let dout = g.input_f32("do", &oshape)?;
    let grads = g.backward_from(&[(o, dout)], &ins)?;
    let mut out = vec![];
    for wanted in [vec![o], grads] {
        let exe = GpuExecutor::compile(gpu, &g, &store, &wanted)?;
        for (n, s) in shapes {
            exe.set_input_f32(n, &random(&mut rng, s.iter().product()))?;
        }
        if wanted.len() > 1 {
            exe.set_input_f32("do", &random(&mut rng, g.meta(o).numel()))?;
        }
        out.push(time(gpu, &exe, reps)?);
    }
    Ok((out[0], out[1]))
}

fn main() -> Result<()> {
    // `cargo test --all-targets` runs bench binaries without `--bench`: skip the minutes-long timing there.
    if !std::env::args().any(|a| a == "--bench") {
        println!("attention bench: run with `cargo bench --bench attention`");
        return Ok(());
    }
    let gpu = Arc::new(Gpu::new(&AdapterChoice::from_env())?);
    let n = env("ATTN_BENCH_N", 3);
    let reps = env("ATTN_BENCH_REPS", 3);
    let bseq = env("ATTN_BENCH_SEQ", 30 * n);
    println!("adapter: {}", gpu.describe());
    println!("| case | shape | variant | ms | GFLOP/s |");
    println!("|---|---|---|---|---|");

    // World model: (30*N) sequences of 270 tokens, 4 heads of 64, causal (+ segment mask).
    let (t, h, dh) = (270usize, 4usize, 64usize);
    let c = h * dh;
    let pairs = (bseq * h * t * (t + 1) / 2) as f64;
    let (ff, fb) = (
        pairs * 4.0 * dh as f64 * 1e-9,
        pairs * 10.0 * dh as f64 * 1e-9,
    );
    let shape = format!("B={bseq} T={t} H={h} Dh={dh}");
    let qkv = vec![
        ("q", vec![bseq, t, c]),
        ("k", vec![bseq, t, c]),
        ("v", vec![bseq, t, c]),
    ];
    let (f0, f1) = fwd_bwd(&gpu, reps, &qkv, |g, x| {
        g.causal_attention(x[0], x[1], x[2], h, None)
    })?;
    for (v, ms, fl) in [("fused fwd", f0, ff), ("fused fwd+bwd", f1, ff + fb)] {
        print(&Row {
            case: "causal self-attention".into(),
            shape: shape.clone(),
            variant: v,
            ms,
            gflop: fl,
        });
    }
    // Segment mask with two episode ends per window.
    let seg: Vec<u32> = (0..bseq * t).map(|i| ((i % t) / 100) as u32).collect();
    let (s0, s1) = fwd_bwd(&gpu, reps, &qkv, |g, x| {
        let s = g.constant_u32(&[bseq, t], &seg)?;
        g.causal_attention(x[0], x[1], x[2], h, Some(s))
    })?;
    for (v, ms, fl) in [
        ("fused+segments fwd", s0, ff),
        ("fused+segments fwd+bwd", s1, ff + fb),
    ] {
        print(&Row {
            case: "causal self-attention".into(),
            shape: shape.clone(),
            variant: v,
            ms,
            gflop: fl,
        });
    }
    // Unfused on [B*H, T, Dh] (already split into heads: the transposes are not counted).
    let bh = bseq * h;
    let mask: Vec<f32> = (0..t * t)
        .map(|k| if k % t <= k / t { 0.0 } else { -1e9 })
        .collect();
    let qkv_h = vec![
        ("q", vec![bh, t, dh]),
        ("k", vec![bh, t, dh]),
        ("v", vec![bh, t, dh]),
    ];
    let (u0, u1) = fwd_bwd(&gpu, reps, &qkv_h, |g, x| {
        let s = g.matmul_t(x[0], x[1], false, true)?;
        let s = g.scale(s, 1.0 / (dh as f32).sqrt())?;
        let m = g.constant_f32(&[t, t], &mask)?;
        let s = g.add(s, m)?;
        let p = g.softmax(s)?;
        g.matmul(p, x[2])
    })?;
    for (v, ms, fl) in [("unfused fwd", u0, ff), ("unfused fwd+bwd", u1, ff + fb)] {
        print(&Row {
            case: "causal self-attention".into(),
            shape: shape.clone(),
            variant: v,
            ms,
            gflop: fl,
        });
    }
    println!(
        "speedup fused vs unfused: fwd {:.2}x, fwd+bwd {:.2}x",
        u0 / f0,
        u1 / f1
    );

    // Perceiver: N latents against N*17 tokens, 8 heads of 64, one aggregation per (sequence, step).
    let (bp, nq, nk, hp) = (bseq * 15, n, n * 17, 8usize);
    let cp = hp * dh;
    let pp = (bp * hp * nq * nk) as f64;
    let (pf, pb) = (pp * 4.0 * dh as f64 * 1e-9, pp * 10.0 * dh as f64 * 1e-9);
    let pshape = format!("B={bp} Nq={nq} Nk={nk} H={hp} Dh={dh}");
    let pq = vec![
        ("q", vec![bp, nq, cp]),
        ("k", vec![bp, nk, cp]),
        ("v", vec![bp, nk, cp]),
    ];
    let (c0, c1) = fwd_bwd(&gpu, reps, &pq, |g, x| {
        g.cross_attention(x[0], x[1], x[2], hp)
    })?;
    let pq_h = vec![
        ("q", vec![bp * hp, nq, dh]),
        ("k", vec![bp * hp, nk, dh]),
        ("v", vec![bp * hp, nk, dh]),
    ];
    let (d0, d1) = fwd_bwd(&gpu, reps, &pq_h, |g, x| {
        let s = g.matmul_t(x[0], x[1], false, true)?;
        let s = g.scale(s, 1.0 / (dh as f32).sqrt())?;
        let p = g.softmax(s)?;
        g.matmul(p, x[2])
    })?;
    for (v, ms, fl) in [
        ("fused fwd", c0, pf),
        ("fused fwd+bwd", c1, pf + pb),
        ("unfused fwd", d0, pf),
        ("unfused fwd+bwd", d1, pf + pb),
    ] {
        print(&Row {
            case: "cross-attention".into(),
            shape: pshape.clone(),
            variant: v,
            ms,
            gflop: fl,
        });
    }

    // Imagination: one decode step of one layer (append K and V, attend one query) with a full cache.
    let streams = env("ATTN_BENCH_STREAMS", 600 * n);
    let chunk = env("ATTN_BENCH_CHUNK", 450).min(streams);
    let tmax = 270;
    for at in [135usize, 269] {
        let mut store = ParamStore::new();
        let kc = store.add_state("k", Meta::f32(&[chunk, tmax, c]), None)?;
        let vc = store.add_state("v", Meta::f32(&[chunk, tmax, c]), None)?;
        let pc = store.add_state("pos", Meta::u32(&[1]), Some(vec![at as u32]))?;
        store.attach(&gpu)?;
        let mut g = Graph::new();
        let (q, kn, vn) = (
            g.input_f32("q", &[chunk, 1, c])?,
            g.input_f32("kn", &[chunk, 1, c])?,
            g.input_f32("vn", &[chunk, 1, c])?,
        );
        let (kc, vc, pos) = (
            g.param(&store, kc),
            g.param(&store, vc),
            g.param(&store, pc),
        );
        let kc = g.kv_append(kc, kn, pos)?;
        let vc = g.kv_append(vc, vn, pos)?;
        let o = g.kv_attention(q, kc, vc, pos, h)?;
        let exe = GpuExecutor::compile(&gpu, &g, &store, &[o])?;
        let mut rng = Rng::new(3);
        for name in ["q", "kn", "vn"] {
            exe.set_input_f32(name, &random(&mut rng, chunk * c))?;
        }
        let ms = time(&gpu, &exe, reps.max(5))? * streams.div_ceil(chunk) as f64;
        let keys = (at + 1) as f64;
        let gflop = streams as f64 * h as f64 * keys * 4.0 * dh as f64 * 1e-9;
        let gb = streams as f64 * keys * c as f64 * 2.0 * 4.0 * 1e-9;
        println!(
            "| kv-cache decode step (1 layer) | {streams} streams ({} graphs of {chunk}), cache {tmax}, pos {at}, H={h} Dh={dh} | fused | {ms:.1} | {:.2} ({:.1} GB/s of cache) |",
            streams.div_ceil(chunk),
            gflop / (ms * 1e-3),
            gb / (ms * 1e-3)
        );
    }
    Ok(())
}
