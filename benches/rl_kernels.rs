//! VQ, sampling and PPO kernels at MARIE's shapes: `cargo bench --bench rl_kernels` (release).
//!
//! Each case is one compiled graph; a run is its dispatches in one submit. Runs are timed in batches
//! (submit K runs, wait once) after a warm-up; the table gives the median per-run time over batches.
//! GB/s counts the bytes each case must read and write at least once (inputs, outputs, state), so it
//! is a lower bound on the traffic; GFLOP/s is given for the distance GEMM of the VQ lookup only.
//! `--json FILE` also writes the rows as a JSON list.

use std::sync::Arc;
use std::time::Instant;

use marie::gpu::{AdapterChoice, Gpu};
use marie::graph::ops::vq::{VqEmaState, MARIE_VQ_DECAY, MARIE_VQ_EPS};
use marie::graph::{GpuExecutor, Graph, Meta, ParamStore, Tensor};
use marie::rng::Rng;

struct Row {
    kernel: String,
    shape: String,
    ms: f64,
    gbps: f64,
    gflops: Option<f64>,
    dispatches: usize,
}

fn time_runs(gpu: &Gpu, exe: &GpuExecutor) -> f64 {
    for _ in 0..2 {
        exe.run().unwrap();
    }
    gpu.wait().unwrap();
    let t0 = Instant::now();
    exe.run().unwrap();
    gpu.wait().unwrap();
    let one = t0.elapsed().as_secs_f64();
    let k = ((0.25 / one.max(1e-6)) as usize).clamp(1, 200);
    let mut per_run: Vec<f64> = (0..5)
        .map(|_| {
            let t0 = Instant::now();
            for _ in 0..k {
                exe.run().unwrap();
            }
            gpu.wait().unwrap();
            t0.elapsed().as_secs_f64() / k as f64
        })
        .collect();
    per_run.sort_by(|a, b| a.partial_cmp(b).unwrap());
    per_run[2] * 1e3
}

fn uniform(rng: &mut Rng, n: usize, lo: f64, hi: f64) -> Vec<f32> {
    (0..n).map(|_| rng.uniform_range(lo, hi) as f32).collect()
}

struct Case {
    g: Graph,
    store: ParamStore,
    outputs: Vec<Tensor>,
    inputs: Vec<(String, Vec<f32>)>,
    u32_inputs: Vec<(String, Vec<u32>)>,
}

fn measure(
    gpu: &Arc<Gpu>,
    mut c: Case,
    kernel: &str,
    shape: String,
    bytes: f64,
    flops: Option<f64>,
) -> Row {
    c.store.attach(gpu).unwrap();
    let exe = GpuExecutor::compile(gpu, &c.g, &c.store, &c.outputs).unwrap();
    for (name, v) in &c.inputs {
        exe.set_input_f32(name, v).unwrap();
    }
    for (name, v) in &c.u32_inputs {
        exe.set_input_u32(name, v).unwrap();
    }
    let ms = time_runs(gpu, &exe);
    let row = Row {
        kernel: kernel.into(),
        shape,
        ms,
        gbps: bytes / (ms * 1e-3) / 1e9,
        gflops: flops.map(|f| f / (ms * 1e-3) / 1e9),
        dispatches: exe.dispatch_count(),
    };
    eprintln!(
        "{:<34} {:<28} {:>9.3} ms {:>8.2} GB/s {:>9} {:>3} dispatches",
        row.kernel,
        row.shape,
        row.ms,
        row.gbps,
        row.gflops.map_or(String::new(), |g| format!("{g:.2} GF/s")),
        row.dispatches
    );
    row
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let json = args
        .iter()
        .position(|a| a == "--json")
        .and_then(|i| args.get(i + 1))
        .cloned();
    let gpu = Arc::new(Gpu::new(&AdapterChoice::from_env()).expect("a wgpu adapter"));
    eprintln!("adapter: {}", gpu.describe());
    let mut rng = Rng::new(1);
    let mut rows = vec![];
    let f4 = 4.0f64;

    // VQ at the tokenizer's shape: 256 timesteps x 3 agents x 16 tokens, code dim 128, 512 codes.
    let (m, n, d) = (256 * 3 * 16, 512usize, 128usize);
    let cb_init = uniform(&mut rng, n * d, -1.0, 1.0);
    let z_data: Vec<f32> = (0..m)
        .flat_map(|_| {
            let k = rng.below(n);
            cb_init[k * d..(k + 1) * d]
                .iter()
                .map(|&x| x + 0.1)
                .collect::<Vec<_>>()
        })
        .collect();
    for fused in [false, true] {
        let mut g = Graph::new();
        let z = g.input_f32("z", &[m, d]).unwrap();
        let cb = g.input_f32("cb", &[n, d]).unwrap();
        let (idx, q) = if fused {
            g.vq_nearest_fused(z, cb).unwrap()
        } else {
            g.vq_nearest(z, cb).unwrap()
        };
        let bytes = f4 * (m * d + n * d + m + m * d) as f64;
        let case = Case {
            g,
            store: ParamStore::new(),
            outputs: vec![idx, q],
            inputs: vec![("z".into(), z_data.clone()), ("cb".into(), cb_init.clone())],
            u32_inputs: vec![],
        };
        rows.push(measure(
            &gpu,
            case,
            if fused {
                "vq_nearest fused (tiles+argmin)"
            } else {
                "vq_nearest (matmul+argmin+gather)"
            },
            format!("M={m} N={n} D={d}"),
            bytes,
            Some(2.0 * (m * n * d) as f64),
        ));
    }
    let idx_data: Vec<u32> = (0..m).map(|_| rng.below(n) as u32).collect();
    {
        let mut store = ParamStore::new();
        let cs = store.add_state("cs", Meta::f32(&[n]), None).unwrap();
        let es = store
            .add_state(
                "es",
                Meta::f32(&[n, d]),
                Some(bytemuck::cast_slice(&cb_init).to_vec()),
            )
            .unwrap();
        let cbp = store
            .add_state(
                "cb",
                Meta::f32(&[n, d]),
                Some(bytemuck::cast_slice(&cb_init).to_vec()),
            )
            .unwrap();
        let mut g = Graph::new();
        let z = g.input_f32("z", &[m, d]).unwrap();
        let idx = g.input_u32("idx", &[m]).unwrap();
        let st = VqEmaState {
            cluster_size: g.param(&store, cs),
            embed_sum: g.param(&store, es),
            codebook: g.param(&store, cbp),
        };
        g.vq_ema_update(z, idx, st, MARIE_VQ_DECAY, MARIE_VQ_EPS)
            .unwrap();
        let bytes = f4 * (m * d + m + 2 * n + 4 * n * d + n * d) as f64;
        let case = Case {
            g,
            store,
            outputs: vec![],
            inputs: vec![("z".into(), z_data.clone())],
            u32_inputs: vec![("idx".into(), idx_data.clone())],
        };
        rows.push(measure(
            &gpu,
            case,
            "vq_ema_update",
            format!("M={m} N={n} D={d}"),
            bytes,
            None,
        ));
    }
    {
        let mut g = Graph::new();
        let idx = g.input_u32("idx", &[m]).unwrap();
        let u = g.vq_usage(idx, n).unwrap();
        let case = Case {
            g,
            store: ParamStore::new(),
            outputs: vec![u],
            inputs: vec![],
            u32_inputs: vec![("idx".into(), idx_data.clone())],
        };
        rows.push(measure(
            &gpu,
            case,
            "vq_usage (perplexity, dead codes)",
            format!("M={m} N={n}"),
            f4 * m as f64,
            None,
        ));
    }

    // Sampling: 600 imagination streams x 3 agents over the 512-code vocabulary (obs tokens), and actions.
    for (r, v, label) in [(1800usize, 512usize, "obs tokens"), (1800, 11, "actions")] {
        for greedy in [false, true] {
            let mut g = Graph::new();
            let x = g.input_f32("x", &[r, v]).unwrap();
            let mk = g.input_f32("m", &[r, v]).unwrap();
            let s = g.input_u32("seed", &[1]).unwrap();
            let (a, lp) = if greedy {
                g.argmax_categorical(x, mk).unwrap()
            } else {
                g.sample_categorical(x, mk, s, 1.0).unwrap()
            };
            let case = Case {
                g,
                store: ParamStore::new(),
                outputs: vec![a, lp],
                inputs: vec![
                    ("x".into(), uniform(&mut rng, r * v, -3.0, 3.0)),
                    ("m".into(), vec![1.0; r * v]),
                ],
                u32_inputs: vec![("seed".into(), vec![7])],
            };
            let kernel = if greedy {
                "argmax_categorical"
            } else {
                "sample_categorical (Gumbel)"
            };
            rows.push(measure(
                &gpu,
                case,
                kernel,
                format!("R={r} V={v} ({label})"),
                f4 * (2 * r * v + 2 * r) as f64,
                None,
            ));
        }
    }

    // PPO on 8400 samples (14 steps x 600 starts), SMAC-sized action set (11).
    let (h, s, b, na) = (14usize, 600usize, 8400usize, 11usize);
    {
        let mut g = Graph::new();
        let r = g.input_f32("r", &[h, s]).unwrap();
        let v = g.input_f32("v", &[h + 1, s]).unwrap();
        let dd = g.input_f32("d", &[h, s]).unwrap();
        let (ret, adv) = g.lambda_returns(r, v, dd, 0.99, 0.95).unwrap();
        let an = g.normalize_advantages(adv, 1e-4).unwrap();
        let case = Case {
            g,
            store: ParamStore::new(),
            outputs: vec![ret, an],
            inputs: vec![
                ("r".into(), uniform(&mut rng, h * s, -1.0, 1.0)),
                ("v".into(), uniform(&mut rng, (h + 1) * s, -1.0, 1.0)),
                ("d".into(), uniform(&mut rng, h * s, 0.9, 1.0)),
            ],
            u32_inputs: vec![],
        };
        rows.push(measure(
            &gpu,
            case,
            "lambda_returns + normalize",
            format!("H={h} S={s}"),
            f4 * (6 * h * s + s) as f64,
            None,
        ));
    }
    {
        let mut g = Graph::new();
        let x = g.input_f32("x", &[b, na]).unwrap();
        let mk = g.input_f32("m", &[b, na]).unwrap();
        let act = g.input_u32("a", &[b]).unwrap();
        let old = g.input_f32("old", &[b]).unwrap();
        let adv = g.input_f32("adv", &[b]).unwrap();
        let lp = g.masked_log_prob(x, mk, act).unwrap();
        let ent = g.masked_entropy(x, mk).unwrap();
        let (loss, stats) = g.ppo_policy_loss(lp, old, adv, ent, 0.2, 0.001).unwrap();
        let dx = g.backward(loss, &[x]).unwrap()[0];
        let case = Case {
            g,
            store: ParamStore::new(),
            outputs: vec![loss, stats, dx],
            inputs: vec![
                ("x".into(), uniform(&mut rng, b * na, -2.0, 2.0)),
                ("m".into(), vec![1.0; b * na]),
                ("old".into(), uniform(&mut rng, b, -3.0, -1.0)),
                ("adv".into(), uniform(&mut rng, b, -1.0, 1.0)),
            ],
            u32_inputs: vec![("a".into(), (0..b).map(|_| rng.below(na) as u32).collect())],
        };
        rows.push(measure(
            &gpu,
            case,
            "ppo actor loss fwd+bwd from logits",
            format!("B={b} A={na}"),
            f4 * (3 * b * na + 4 * b) as f64,
            None,
        ));
    }
    {
        let mut g = Graph::new();
        let v = g.input_f32("v", &[b]).unwrap();
        let ret = g.input_f32("ret", &[b]).unwrap();
        let (loss, stats) = g.ppo_value_loss(v, ret, None, None).unwrap();
        let dv = g.backward(loss, &[v]).unwrap()[0];
        let case = Case {
            g,
            store: ParamStore::new(),
            outputs: vec![loss, stats, dv],
            inputs: vec![
                ("v".into(), uniform(&mut rng, b, -1.0, 1.0)),
                ("ret".into(), uniform(&mut rng, b, -1.0, 1.0)),
            ],
            u32_inputs: vec![],
        };
        rows.push(measure(
            &gpu,
            case,
            "ppo value loss fwd+bwd + EV",
            format!("B={b}"),
            f4 * (3 * b) as f64,
            None,
        ));
    }

    println!("| kernel | shape | ms | GB/s | GFLOP/s | dispatches |");
    println!("|---|---|---|---|---|---|");
    for r in &rows {
        println!(
            "| {} | {} | {:.3} | {:.2} | {} | {} |",
            r.kernel,
            r.shape,
            r.ms,
            r.gbps,
            r.gflops.map_or("-".into(), |g| format!("{g:.2}")),
            r.dispatches
        );
    }
    if let Some(path) = json {
        let list: Vec<serde_json::Value> = rows
            .iter()
            .map(|r| {
                serde_json::json!({"kernel": r.kernel, "shape": r.shape, "variant": "default", "ms": r.ms,
                    "gbps": r.gbps, "gflops": r.gflops, "dispatches": r.dispatches, "adapter": gpu.describe()})
            })
            .collect();
        std::fs::write(&path, serde_json::to_string_pretty(&list).unwrap()).unwrap();
    }
}
