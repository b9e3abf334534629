//! Vector quantization: nearest code against the f64 reference, ties, straight-through and commitment
//! gradients, the EMA codebook update over several steps, usage statistics.
//!
//! Tolerances: indices are compared exactly where the nearest code is separated (queries drawn near a
//! code); on plain random data the GPU ranks by `||c||^2 - 2 z.c` in f32, so it may pick a code whose
//! exact distance is within f32 rounding (1e-4 relative here, D up to 128) of the minimum. Quantized rows are
//! copies, compared exactly. EMA state: f32 against f64 over a few steps, sums of up to a few hundred rows
//! of order-1 values, so atol 1e-4 + rtol 1e-4; the codebook divides by smoothed counts that can be as
//! small as eps for dead codes, so it gets rtol 1e-3 (its error is the embed_sum error over that count).

mod common;
use common::*;

use std::collections::HashMap;

use marie::graph::ops::vq::{nearest_ref, VqEmaState, MARIE_VQ_DECAY, MARIE_VQ_EPS};
use marie::graph::reference::RefState;
use marie::graph::{DType, GpuExecutor, Graph, HostTensor, Meta, ParamStore, RefExecutor};
use marie::rng::Rng;

fn uniform(rng: &mut Rng, n: usize, lo: f64, hi: f64) -> Vec<f32> {
    (0..n).map(|_| rng.uniform_range(lo, hi) as f32).collect()
}

/// Runs `vq_nearest` (matmul + argmin) and `vq_nearest_fused` on the GPU; checks they agree and returns
/// (indices, quantized).
fn gpu_nearest(z: &[f32], cb: &[f32], m: usize, n: usize, d: usize) -> (Vec<u32>, Vec<f32>) {
    let a = gpu_nearest_variant(z, cb, m, n, d, false);
    let b = gpu_nearest_variant(z, cb, m, n, d, true);
    for r in 0..m {
        if a.0[r] != b.0[r] {
            // Only a near-tie may split them (different f32 rounding of the distance).
            let zr = &z[r * d..(r + 1) * d];
            let (da, db) = (
                dist(zr, &cb[a.0[r] as usize * d..][..d]),
                dist(zr, &cb[b.0[r] as usize * d..][..d]),
            );
            assert!(
                (da - db).abs() <= 1e-4 * (1.0 + da),
                "row {r}: composed {} ({da}) vs fused {} ({db})",
                a.0[r],
                b.0[r]
            );
        }
    }
    a
}

fn gpu_nearest_variant(
    z: &[f32],
    cb: &[f32],
    m: usize,
    n: usize,
    d: usize,
    fused: bool,
) -> (Vec<u32>, Vec<f32>) {
    let mut g = Graph::new();
    let zt = g.input_f32("z", &[m, d]).unwrap();
    let ct = g.input_f32("cb", &[n, d]).unwrap();
    let (idx, q) = if fused {
        g.vq_nearest_fused(zt, ct).unwrap()
    } else {
        g.vq_nearest(zt, ct).unwrap()
    };
    let store = ParamStore::new();
    let exe = GpuExecutor::compile(&gpu(), &g, &store, &[idx, q]).unwrap();
    exe.set_input_f32("z", z).unwrap();
    exe.set_input_f32("cb", cb).unwrap();
    exe.run().unwrap();
    let w = exe.read_words(&[idx, q]).unwrap();
    (w[0].clone(), bytemuck::cast_slice(&w[1]).to_vec())
}

fn dist(z: &[f32], c: &[f32]) -> f64 {
    z.iter()
        .zip(c)
        .map(|(&a, &b)| (a as f64 - b as f64).powi(2))
        .sum()
}

#[test]
fn nearest_matches_reference_when_separated() {
    let mut rng = Rng::new(seed("vq nearest separated"));
    for (m, n, d) in [
        (1usize, 1usize, 1usize),
        (7, 3, 5),
        (67, 129, 17),
        (130, 1000, 33),
        (300, 512, 128),
    ] {
        let cb = uniform(&mut rng, n * d, -1.0, 1.0);
        let picks: Vec<usize> = (0..m).map(|_| rng.below(n)).collect();
        let z: Vec<f32> = picks
            .iter()
            .flat_map(|&k| {
                (0..d)
                    .map(|j| cb[k * d + j] + rng.uniform_range(-0.01, 0.01) as f32)
                    .collect::<Vec<_>>()
            })
            .collect();
        let want = nearest_ref(
            &z.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            &cb.iter().map(|&x| x as f64).collect::<Vec<_>>(),
            d,
        );
        let (idx, q) = gpu_nearest(&z, &cb, m, n, d);
        for r in 0..m {
            assert_eq!(idx[r] as usize, want[r], "M={m} N={n} D={d}: row {r}");
            assert_eq!(
                &q[r * d..(r + 1) * d],
                &cb[want[r] * d..(want[r] + 1) * d],
                "quantized row {r}"
            );
        }
    }
}

#[test]
fn nearest_on_random_data_is_nearest_within_rounding() {
    let mut rng = Rng::new(seed("vq nearest random"));
    for (m, n, d) in [(200usize, 512usize, 128usize), (97, 61, 16), (513, 7, 3)] {
        let cb = uniform(&mut rng, n * d, -1.0, 1.0);
        let z = uniform(&mut rng, m * d, -1.0, 1.0);
        let (idx, _) = gpu_nearest(&z, &cb, m, n, d);
        let mut exact = 0;
        for r in 0..m {
            let zr = &z[r * d..(r + 1) * d];
            let all: Vec<f64> = (0..n).map(|k| dist(zr, &cb[k * d..(k + 1) * d])).collect();
            let best = all.iter().cloned().fold(f64::INFINITY, f64::min);
            let got = all[idx[r] as usize];
            assert!(
                got <= best + 1e-4 * (1.0 + best),
                "row {r}: chose distance {got}, min {best}"
            );
            exact += (got == best) as usize;
        }
        assert!(
            exact * 100 >= m * 99,
            "only {exact} of {m} rows picked the exact nearest"
        );
    }
}

#[test]
fn nearest_breaks_ties_to_the_lowest_index() {
    let mut rng = Rng::new(seed("vq ties"));
    let (n, d) = (300usize, 20usize);
    let mut cb = uniform(&mut rng, n * d, -1.0, 1.0);
    // Row 3 duplicated at 70 and 250 (other tiles), row 130 at 131 (same thread block).
    for (src, dst) in [(3usize, 70usize), (3, 250), (130, 131)] {
        let row: Vec<f32> = cb[src * d..(src + 1) * d].to_vec();
        cb[dst * d..(dst + 1) * d].copy_from_slice(&row);
    }
    let mut z = vec![];
    let targets = [3usize, 70, 250, 130, 131, 5];
    for &t in &targets {
        z.extend(cb[t * d..(t + 1) * d].iter().map(|&x| x + 0.001));
    }
    let (idx, _) = gpu_nearest(&z, &cb, targets.len(), n, d);
    assert_eq!(idx, vec![3, 3, 3, 130, 130, 5]);
}

#[test]
fn commitment_gradient() {
    // d/dz mean((z - sg(q))^2) = 2 (z - q) / (M D): no gradient through the (locally constant) argmin.
    for (m, n, d) in [(1usize, 1usize, 1usize), (5, 7, 3), (70, 13, 9)] {
        check_op(
            &format!("vq commitment M={m} N={n} D={d}"),
            &[
                f(&[m, d], Gen::Uniform(-1.0, 1.0)),
                fixed(&[n, d], Gen::Uniform(-1.0, 1.0)),
            ],
            F32_TOL,
            F32_TOL,
            |g, x| Ok(g.vq(x[0], x[1])?.commitment),
        );
    }
    // Without EMA, the codebook gets the quantized rows' gradients summed per code.
    check_op(
        "vq codebook gradient",
        &[
            fixed(&[40, 5], Gen::Uniform(-1.0, 1.0)),
            f(&[9, 5], Gen::Uniform(-1.0, 1.0)),
        ],
        F32_TOL,
        F32_TOL,
        |g, x| Ok(g.vq_nearest(x[0], x[1])?.1),
    );
}

#[test]
fn straight_through_passes_the_gradient_to_z() {
    // Finite differences see a locally constant q (the estimator is biased by design), so this checks the
    // definition: forward is exactly q, and d sum(W * st) / dz is exactly W.
    let mut rng = Rng::new(seed("vq straight-through"));
    let (m, n, d) = (70usize, 13usize, 9usize);
    let mut g = Graph::new();
    let z = g.input_f32("z", &[m, d]).unwrap();
    let cb = g.input_f32("cb", &[n, d]).unwrap();
    let w = g.input_f32("w", &[m, d]).unwrap();
    let o = g.vq(z, cb).unwrap();
    let p = g.mul(o.straight_through, w).unwrap();
    let loss = g.sum_all(p).unwrap();
    let dz = g.backward(loss, &[z]).unwrap()[0];
    let exe = GpuExecutor::compile(
        &gpu(),
        &g,
        &ParamStore::new(),
        &[o.straight_through, o.quantized, dz],
    )
    .unwrap();
    let ws = uniform(&mut rng, m * d, -1.0, 1.0);
    exe.set_input_f32("z", &uniform(&mut rng, m * d, -1.0, 1.0))
        .unwrap();
    exe.set_input_f32("cb", &uniform(&mut rng, n * d, -1.0, 1.0))
        .unwrap();
    exe.set_input_f32("w", &ws).unwrap();
    exe.run().unwrap();
    let out = exe.read(&[o.straight_through, o.quantized, dz]).unwrap();
    assert_eq!(
        out[0], out[1],
        "straight-through forward is the quantized value"
    );
    assert_eq!(out[2], ws, "straight-through gradient is the identity");
}

struct EmaSetup {
    g: Graph,
    store: ParamStore,
    ids: [marie::graph::ParamId; 3],
    idx: marie::graph::Tensor,
}

fn ema_graph(m: usize, n: usize, d: usize, init_cb: &[f32]) -> EmaSetup {
    let mut store = ParamStore::new();
    let cs = store
        .add_state("vq.cluster_size", Meta::f32(&[n]), None)
        .unwrap();
    let es = store
        .add_state(
            "vq.embed_sum",
            Meta::f32(&[n, d]),
            Some(bytemuck::cast_slice(init_cb).to_vec()),
        )
        .unwrap();
    let cb = store
        .add_state(
            "vq.codebook",
            Meta::f32(&[n, d]),
            Some(bytemuck::cast_slice(init_cb).to_vec()),
        )
        .unwrap();
    let mut g = Graph::new();
    let z = g.input_f32("z", &[m, d]).unwrap();
    let (cst, est, cbt) = (
        g.param(&store, cs),
        g.param(&store, es),
        g.param(&store, cb),
    );
    let (idx, _) = g.vq_nearest(z, cbt).unwrap();
    g.vq_ema_update(
        z,
        idx,
        VqEmaState {
            cluster_size: cst,
            embed_sum: est,
            codebook: cbt,
        },
        MARIE_VQ_DECAY,
        MARIE_VQ_EPS,
    )
    .unwrap();
    EmaSetup {
        g,
        store,
        ids: [cs, es, cb],
        idx,
    }
}

#[test]
fn ema_update_matches_reference_over_steps() {
    let mut rng = Rng::new(seed("vq ema"));
    // M above one chunk (256) and not a multiple of it; N above the 2048-code histogram block.
    for (m, n, d) in [
        (1usize, 1usize, 1usize),
        (600, 37, 19),
        (1000, 512, 128),
        (300, 2100, 4),
    ] {
        let init = uniform(&mut rng, n * d, -1.0, 1.0);
        let mut s = ema_graph(m, n, d, &init);
        let mut state = RefState::from_store(&s.store);
        s.store.attach(&gpu()).unwrap();
        let exe = GpuExecutor::compile(&gpu(), &s.g, &s.store, &[s.idx]).unwrap();
        for step in 0..3 {
            // Queries near a few codes, so the assignment is unambiguous and some codes stay dead.
            let live = n.min(25);
            let z: Vec<f32> = (0..m)
                .flat_map(|_| {
                    let k = rng.below(live);
                    (0..d)
                        .map(|j| init[k * d + j] + rng.uniform_range(-0.05, 0.05) as f32)
                        .collect::<Vec<_>>()
                })
                .collect();
            exe.set_input_f32("z", &z).unwrap();
            exe.run().unwrap();
            let mut inputs = HashMap::new();
            inputs.insert("z".to_string(), HostTensor::from_f32(&[m, d], &z));
            let ref_idx = RefExecutor::run(&s.g, &mut state, &inputs, &[s.idx]).unwrap();
            let gpu_idx = exe.read_one(s.idx).unwrap();
            assert_eq!(
                gpu_idx,
                ref_idx[0].to_f32(),
                "M={m} N={n} D={d} step {step}: indices"
            );
            for (k, (&id, tol)) in s
                .ids
                .iter()
                .zip([
                    Tol {
                        atol: 1e-4,
                        rtol: 1e-4,
                    },
                    Tol {
                        atol: 1e-4,
                        rtol: 1e-4,
                    },
                    Tol {
                        atol: 1e-4,
                        rtol: 1e-3,
                    },
                ])
                .enumerate()
            {
                let got = s.store.read_f32(id).unwrap();
                assert_close(
                    &format!("M={m} N={n} D={d} step {step} state {k}"),
                    &got,
                    &state.values[s.store.ids().position(|x| x == id).unwrap()].data,
                    tol,
                );
            }
        }
    }
}

#[test]
fn ema_update_is_deterministic() {
    let mut rng = Rng::new(seed("vq ema determinism"));
    let (m, n, d) = (777usize, 64usize, 32usize);
    let init = uniform(&mut rng, n * d, -1.0, 1.0);
    let z = uniform(&mut rng, m * d, -1.0, 1.0);
    let mut results = vec![];
    for _ in 0..2 {
        let mut s = ema_graph(m, n, d, &init);
        s.store.attach(&gpu()).unwrap();
        let exe = GpuExecutor::compile(&gpu(), &s.g, &s.store, &[s.idx]).unwrap();
        for _ in 0..2 {
            exe.set_input_f32("z", &z).unwrap();
            exe.run().unwrap();
        }
        s.store.pull().unwrap();
        results.push(
            s.ids
                .iter()
                .map(|&id| s.store.host_words(id).to_vec())
                .collect::<Vec<_>>(),
        );
    }
    assert_eq!(
        results[0], results[1],
        "EMA state must be bitwise reproducible"
    );
}

#[test]
fn usage_statistics() {
    let mut rng = Rng::new(seed("vq usage"));
    for (m, n, used) in [
        (1usize, 1usize, 1usize),
        (1000, 512, 300),
        (257, 3000, 2500),
        (4096, 16, 16),
    ] {
        let idx: Vec<u32> = (0..m).map(|_| rng.below(used) as u32).collect();
        let mut g = Graph::new();
        let it = g.input("idx", &[m], DType::U32).unwrap();
        let u = g.vq_usage(it, n).unwrap();
        let store = ParamStore::new();
        let exe = GpuExecutor::compile(&gpu(), &g, &store, &[u]).unwrap();
        exe.set_input_u32("idx", &idx).unwrap();
        exe.run().unwrap();
        let got = exe.read_one(u).unwrap();
        let mut inputs = HashMap::new();
        inputs.insert(
            "idx".to_string(),
            HostTensor::new(&[m], idx.iter().map(|&x| x as f64).collect()),
        );
        let want = RefExecutor::run(&g, &mut RefState::from_store(&store), &inputs, &[u]).unwrap();
        assert_close(
            &format!("usage M={m} N={n}"),
            &got,
            &want[0].data,
            Tol {
                atol: 1e-4,
                rtol: 1e-4,
            },
        );
        let distinct = idx.iter().collect::<std::collections::HashSet<_>>().len();
        assert_eq!(got[1] as usize, n - distinct, "dead codes");
        assert_eq!(got[2] as usize, distinct, "used codes");
    }
}
