//! Kernel throughput at MARIE's shapes (`marie-gpu bench kernels`, `cargo bench --bench kernels`).
//!
//! A case is an entry of `default_cases()`: a name, the shape text, and what to run. Matmul cases time the
//! autotuned variant (or every candidate) and, in the same run, the CPU sgemm of the `matrixmultiply` crate
//! on 2 threads for the ratio. More kernel families (attention, VQ, PPO) are added as `CaseKind::Graph`
//! entries: a graph builder plus the FLOP and byte counts of one run.

use std::sync::Arc;

use crate::gpu::{autotune, timing, Gpu};
use crate::graph::ops::matmul::{
    autotune_gemm, candidates, gemm_operand_shapes, time_variant, Gemm, MatmulVariant,
};
use crate::graph::{GpuExecutor, Graph, ParamStore, Result, Tensor};
use crate::rng::Rng;

/// What a case runs.
pub enum CaseKind {
    Matmul {
        gemm: Gemm,
        trans_a: bool,
        trans_b: bool,
    },
    /// Any graph: `build` returns the output to compute; every f32 input is filled with U(-1, 1).
    Graph {
        build: fn(&mut Graph) -> Result<Tensor>,
        flops: f64,
        bytes: f64,
    },
    /// Launch overhead: a chain of `n` dispatches on 4 floats each.
    Launches { n: usize },
}

impl BenchCase {
    fn kind_name(&self) -> &'static str {
        self.kernel
    }
}

pub struct BenchCase {
    /// Kernel family ("matmul", "launch", ...).
    pub kernel: &'static str,
    /// Where the shape comes from in MARIE ("wm.ffn_up", ...).
    pub name: String,
    pub kind: CaseKind,
}

/// One row of the report (also the `--json` schema).
#[derive(Clone, Debug, serde::Serialize)]
pub struct BenchRow {
    pub kernel: String,
    pub name: String,
    pub shape: String,
    pub variant: String,
    pub ms: f64,
    pub gflops: f64,
    pub gbps: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub cpu_sgemm_gflops: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub ratio_vs_cpu: Option<f64>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub dispatches_per_second: Option<f64>,
    pub runs: usize,
}

#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// Case name substrings or square sizes ("4096"); empty = the default list.
    pub shapes: Vec<String>,
    /// Time every candidate variant, not only the autotuned choice.
    pub all_variants: bool,
    /// Skip the CPU sgemm comparison.
    pub no_cpu: bool,
    /// Seconds of timed runs per measurement (at least one run).
    pub budget_s: f64,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            shapes: vec![],
            all_variants: false,
            no_cpu: false,
            budget_s: 2.0,
        }
    }
}

fn mm(
    name: &str,
    batch: usize,
    m: usize,
    k: usize,
    n: usize,
    trans_a: bool,
    trans_b: bool,
) -> BenchCase {
    let gemm = Gemm {
        batch,
        m,
        n,
        k,
        a_batch_stride: if batch > 1 { m * k } else { 0 },
        b_batch_stride: if batch > 1 { k * n } else { 0 },
    };
    BenchCase {
        kernel: "matmul",
        name: name.to_string(),
        kind: CaseKind::Matmul {
            gemm,
            trans_a,
            trans_b,
        },
    }
}

/// MARIE's shapes with N = 3 agents: tokenizer MLP on 256 observations (obs_dim 80); world model over
/// 30 * N = 90 sequences of 15 * 18 = 270 tokens (24300 rows), width 256, 4 heads, FFN 1024; Perceiver
/// (N latents against N * 17 tokens per step, 8 heads of 64; K/V projected a third of the batch at a
/// time); imagination (600 * N streams, one token);
/// PPO actor/critic MLP on 8400 samples. Backward GEMMs appear as the transposed cases.
pub fn default_cases() -> Vec<BenchCase> {
    let rows = 90 * 270;
    vec![
        BenchCase {
            kernel: "launch",
            name: "empty dispatches".into(),
            kind: CaseKind::Launches { n: 500 },
        },
        mm(
            "tokenizer.enc1 256xobs80->256",
            1,
            256,
            80,
            256,
            false,
            false,
        ),
        mm("tokenizer.enc2 256->256", 1, 256, 256, 256, false, false),
        mm(
            "tokenizer.codes 256->16*128",
            1,
            256,
            256,
            2048,
            false,
            false,
        ),
        mm("wm.qkv 256->768", 1, rows, 256, 768, false, false),
        mm("wm.attn_out 256->256", 1, rows, 256, 256, false, false),
        mm("wm.ffn_up 256->1024", 1, rows, 256, 1024, false, false),
        mm("wm.ffn_down 1024->256", 1, rows, 1024, 256, false, false),
        mm("wm.ffn_up dX (B^T)", 1, rows, 1024, 256, false, true),
        mm("wm.ffn_up dW (A^T)", 1, 256, rows, 1024, true, false),
        mm(
            "wm.attn scores per head (batched, B^T)",
            90 * 4,
            270,
            64,
            270,
            false,
            true,
        ),
        mm(
            // 90 * 15 * 51 rows x 1024 outputs would exceed a 128 MiB binding: a third of the batch per launch.
            "perceiver.kv 256->2x8x64 (30 seqs)",
            1,
            30 * 15 * 51,
            256,
            1024,
            false,
            false,
        ),
        mm(
            "perceiver.q 256->8x64",
            1,
            90 * 15 * 3,
            256,
            512,
            false,
            false,
        ),
        mm("imagine.qkv 1800 streams", 1, 1800, 256, 768, false, false),
        mm("ppo.mlp1 8400x80->256", 1, 8400, 80, 256, false, false),
        mm("ppo.mlp2 8400x256->256", 1, 8400, 256, 256, false, false),
        mm("ppo.head 8400x256->16", 1, 8400, 256, 16, false, false),
    ]
}

/// The cases an option list selects: names containing any entry, and `S` (a number) as an S^3 matmul.
pub fn select_cases(shapes: &[String]) -> Vec<BenchCase> {
    if shapes.is_empty() {
        return default_cases();
    }
    let mut out = Vec::new();
    for s in shapes {
        if let Ok(n) = s.parse::<usize>() {
            out.push(mm(&format!("square {n}"), 1, n, n, n, false, false));
        } else if let Ok(d) = s
            .split('x')
            .map(|d| d.parse::<usize>())
            .collect::<std::result::Result<Vec<_>, _>>()
        {
            if let [m, k, n] = d[..] {
                out.push(mm(&format!("{m}x{k}x{n}"), 1, m, k, n, false, false));
            }
        }
    }
    out.extend(default_cases().into_iter().filter(|c| {
        shapes
            .iter()
            .any(|s| s.parse::<usize>().is_err() && c.name.contains(s.as_str()))
    }));
    out
}

fn shape_text(g: &Gemm, ta: bool, tb: bool) -> String {
    let b = if g.batch > 1 {
        format!("{}x", g.batch)
    } else {
        String::new()
    };
    format!(
        "{b}{}x{}x{}{}{}",
        g.m,
        g.k,
        g.n,
        if ta { " A^T" } else { "" },
        if tb { " B^T" } else { "" }
    )
}

/// CPU sgemm (matrixmultiply) of the same GEMM, GFLOP/s.
pub fn cpu_sgemm_gflops(g: &Gemm, ta: bool, tb: bool, budget_s: f64) -> f64 {
    let (sa, sb) = gemm_operand_shapes(g, ta, tb);
    let mut rng = Rng::new(3);
    let a: Vec<f32> = (0..sa.iter().product::<usize>())
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect();
    let b: Vec<f32> = (0..sb.iter().product::<usize>())
        .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
        .collect();
    let mut c = vec![0f32; g.batch * g.m * g.n];
    // Row/column strides of op(A) [m, k] and op(B) [k, n].
    let (rsa, csa) = if ta {
        (1isize, g.m as isize)
    } else {
        (g.k as isize, 1)
    };
    let (rsb, csb) = if tb {
        (1isize, g.k as isize)
    } else {
        (g.n as isize, 1)
    };
    let t = timing::time_host(5, budget_s, || {
        for bi in 0..g.batch {
            let (ao, bo, co) = (bi * g.a_batch_stride, bi * g.b_batch_stride, bi * g.m * g.n);
            // SAFETY: the strides describe matrices inside the slices (checked by construction above).
            unsafe {
                matrixmultiply::sgemm(
                    g.m,
                    g.k,
                    g.n,
                    1.0,
                    a.as_ptr().add(ao),
                    rsa,
                    csa,
                    b.as_ptr().add(bo),
                    rsb,
                    csb,
                    0.0,
                    c.as_mut_ptr().add(co),
                    g.n as isize,
                    1,
                );
            }
        }
    });
    2.0 * (g.batch * g.m * g.n * g.k) as f64 / t.median / 1e9
}

/// Runs the cases, printing one line per row as it goes.
pub fn run(gpu: &Arc<Gpu>, cases: &[BenchCase], opts: &BenchOptions) -> Result<Vec<BenchRow>> {
    // The comparison is defined as matrixmultiply on 2 threads; its pool reads this once, at first use.
    if std::env::var_os("MATMUL_NUM_THREADS").is_none() {
        std::env::set_var("MATMUL_NUM_THREADS", "2");
    }
    let mut rows = Vec::new();
    for case in cases {
        // A case that cannot run here (too big for a binding, unsupported) is reported and skipped.
        if let Err(e) = run_case(gpu, case, opts, &mut rows) {
            println!("{:<6} {:<40} error: {e}", case.kind_name(), case.name);
        }
    }
    Ok(rows)
}

fn run_case(
    gpu: &Arc<Gpu>,
    case: &BenchCase,
    opts: &BenchOptions,
    rows: &mut Vec<BenchRow>,
) -> Result<()> {
    match &case.kind {
        CaseKind::Matmul {
            gemm,
            trans_a,
            trans_b,
        } => {
            let (g, ta, tb) = (*gemm, *trans_a, *trans_b);
            let flops = 2.0 * (g.batch * g.m * g.n * g.k) as f64;
            let bytes = 4.0
                * (g.batch * (g.m * g.k + g.m * g.n)
                    + if g.b_batch_stride > 0 { g.batch } else { 1 } * g.k * g.n)
                    as f64;
            let variants: Vec<MatmulVariant> = if opts.all_variants {
                candidates(&gpu.profile, &g, ta, tb)
            } else {
                vec![autotune_gemm(gpu, &g, ta, tb)?]
            };
            // The machine is shared, so its speed drifts: the CPU sgemm is timed right before and right
            // after the GPU runs and the two medians are averaged.
            let cpu_time =
                || (!opts.no_cpu).then(|| cpu_sgemm_gflops(&g, ta, tb, opts.budget_s / 2.0));
            let before = cpu_time();
            let mut timed = Vec::new();
            for v in variants {
                timed.push((v, time_variant(gpu, &g, ta, tb, v, 20, opts.budget_s)?));
            }
            let after = cpu_time();
            let cpu = before.zip(after).map(|(a, b)| 0.5 * (a + b));
            for (v, t) in timed {
                let gflops = flops / t.median / 1e9;
                let row = BenchRow {
                    kernel: case.kernel.into(),
                    name: case.name.clone(),
                    shape: shape_text(&g, ta, tb),
                    variant: v.name().into(),
                    ms: t.median * 1e3,
                    gflops,
                    gbps: bytes / t.median / 1e9,
                    cpu_sgemm_gflops: cpu,
                    ratio_vs_cpu: cpu.map(|c| gflops / c),
                    dispatches_per_second: None,
                    runs: t.runs,
                };
                print_row(&row);
                rows.push(row);
            }
        }
        CaseKind::Graph {
            build,
            flops,
            bytes,
        } => {
            let mut g = Graph::new();
            let out = build(&mut g)?;
            let t = time_graph(gpu, &g, out, opts.budget_s)?;
            let row = BenchRow {
                kernel: case.kernel.into(),
                name: case.name.clone(),
                shape: format!("{:?}", g.shape(out)),
                variant: "default".into(),
                ms: t.median * 1e3,
                gflops: flops / t.median / 1e9,
                gbps: bytes / t.median / 1e9,
                cpu_sgemm_gflops: None,
                ratio_vs_cpu: None,
                dispatches_per_second: None,
                runs: t.runs,
            };
            print_row(&row);
            rows.push(row);
        }
        CaseKind::Launches { n } => {
            let mut g = Graph::new();
            let x = g.input_f32("x", &[4])?;
            let mut y = x;
            for _ in 0..*n {
                y = g.scale(y, 1.0)?;
            }
            let t = time_graph(gpu, &g, y, opts.budget_s)?;
            let row = BenchRow {
                kernel: case.kernel.into(),
                name: case.name.clone(),
                shape: format!("{n} dispatches x 4 floats, one submit"),
                variant: "scale".into(),
                ms: t.median * 1e3,
                gflops: 0.0,
                gbps: 0.0,
                cpu_sgemm_gflops: None,
                ratio_vs_cpu: None,
                dispatches_per_second: Some(*n as f64 / t.median),
                runs: t.runs,
            };
            print_row(&row);
            rows.push(row);
        }
    }
    Ok(())
}

fn time_graph(gpu: &Arc<Gpu>, g: &Graph, out: Tensor, budget_s: f64) -> Result<timing::Timing> {
    let ex = GpuExecutor::compile(gpu, g, &ParamStore::new(), &[out])?;
    let mut rng = Rng::new(11);
    for (name, t) in g.inputs() {
        let n = g.meta(*t).numel();
        if g.meta(*t).dtype == crate::graph::DType::F32 {
            ex.set_input_f32(
                name,
                &(0..n)
                    .map(|_| rng.uniform_range(-1.0, 1.0) as f32)
                    .collect::<Vec<_>>(),
            )?;
        } else {
            ex.set_input_u32(name, &vec![0; n])?;
        }
    }
    Ok(timing::time_gpu(gpu, 20, budget_s, || {
        ex.run()
            .map_err(|e| crate::gpu::GpuError::Validation(e.to_string()))
    })?)
}

pub fn header() -> String {
    format!(
        "{:<6} {:<40} {:<26} {:<13} {:>9} {:>8} {:>7} {:>8} {:>6}",
        "kernel", "case", "shape (MxKxN)", "variant", "ms", "GFLOP/s", "GB/s", "CPU GF/s", "ratio"
    )
}

pub fn print_row(r: &BenchRow) {
    if let Some(d) = r.dispatches_per_second {
        println!(
            "{:<6} {:<40} {:<26} {:<13} {:>9.3}  {:.0} dispatches/s ({:.1} us each)",
            r.kernel,
            r.name,
            r.shape,
            r.variant,
            r.ms,
            d,
            1e6 / d
        );
        return;
    }
    let cpu = r
        .cpu_sgemm_gflops
        .map_or("-".to_string(), |c| format!("{c:.1}"));
    let ratio = r
        .ratio_vs_cpu
        .map_or("-".to_string(), |c| format!("{c:.2}"));
    println!(
        "{:<6} {:<40} {:<26} {:<13} {:>9.3} {:>8.2} {:>7.2} {:>8} {:>6}",
        r.kernel, r.name, r.shape, r.variant, r.ms, r.gflops, r.gbps, cpu, ratio
    );
}

/// Markdown table of rows (for BENCHMARKS files).
pub fn markdown(rows: &[BenchRow]) -> String {
    let mut s = String::from("| kernel | case | shape (MxKxN) | variant | ms | GFLOP/s | GB/s | CPU sgemm GFLOP/s | ratio |\n|---|---|---|---|---|---|---|---|---|\n");
    for r in rows {
        if let Some(d) = r.dispatches_per_second {
            s += &format!(
                "| {} | {} | {} | {} | {:.3} | {:.0} dispatches/s ({:.1} us each) | | | |\n",
                r.kernel,
                r.name,
                r.shape,
                r.variant,
                r.ms,
                d,
                1e6 / d
            );
        } else {
            s += &format!(
                "| {} | {} | {} | {} | {:.3} | {:.2} | {:.2} | {} | {} |\n",
                r.kernel,
                r.name,
                r.shape,
                r.variant,
                r.ms,
                r.gflops,
                r.gbps,
                r.cpu_sgemm_gflops.map_or("-".into(), |c| format!("{c:.1}")),
                r.ratio_vs_cpu.map_or("-".into(), |c| format!("{c:.2}"))
            );
        }
    }
    s
}

/// The autotune cache entries of this adapter, for the report.
pub fn tuned(gpu: &Gpu) -> Vec<(String, String)> {
    autotune::entries(&gpu.profile).into_iter().collect()
}
