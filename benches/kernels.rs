//! `cargo bench --bench kernels`: the kernel throughput table of `marie-gpu bench kernels`.
//! Environment: `MARIE_ADAPTER` picks the adapter, `MARIE_BENCH_SHAPES` (comma-separated, as `--shapes`)
//! picks cases, `MARIE_BENCH_JSON` writes the rows as JSON.

use std::sync::Arc;

use marie::bench::kernels;
use marie::gpu::{AdapterChoice, Gpu};

fn main() {
    // `cargo test --all-targets` runs this binary without `--bench`: a short smoke run of two cheap cases.
    let smoke = !std::env::args().any(|a| a == "--bench");
    // `cargo bench` passes `--bench` (and maybe a filter); a filter selects cases like --shapes.
    let filter: Vec<String> = if smoke {
        vec!["empty dispatches".into(), "tokenizer.enc1".into()]
    } else {
        std::env::args()
            .skip(1)
            .filter(|a| !a.starts_with('-'))
            .collect()
    };
    let mut shapes: Vec<String> = std::env::var("MARIE_BENCH_SHAPES")
        .map(|s| s.split(',').map(str::to_string).collect())
        .unwrap_or_default();
    shapes.extend(filter);
    let gpu = Arc::new(
        Gpu::new(&AdapterChoice::from_env()).expect("the kernel benchmark needs a wgpu adapter"),
    );
    println!("adapter: {}", gpu.describe());
    let mut opts = kernels::BenchOptions {
        shapes,
        ..Default::default()
    };
    if smoke {
        opts.budget_s = 0.05;
        // Tests use the static heuristic and leave the autotune cache alone.
        std::env::set_var("MARIE_AUTOTUNE", "off");
    }
    let cases = kernels::select_cases(&opts.shapes);
    println!("{}", kernels::header());
    let rows = kernels::run(&gpu, &cases, &opts).expect("benchmark run");
    if let Ok(p) = std::env::var("MARIE_BENCH_JSON") {
        std::fs::write(&p, serde_json::to_string_pretty(&rows).unwrap())
            .expect("writing MARIE_BENCH_JSON");
    }
}
