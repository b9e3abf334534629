//! `cargo bench --bench kernels`: every case of `marie-gpu bench kernels` (see `marie::bench::kernels`).
//! `MARIE_ADAPTER` picks the adapter, `MARIE_BENCH_SHAPES` (comma-separated, as `--shapes`) or a filter
//! argument picks cases, `MARIE_BENCH_JSON` writes the rows as JSON.

fn main() -> marie::graph::Result<()> {
    // `cargo test --all-targets` runs this binary without `--bench`: a short smoke run of two cheap cases.
    marie::bench::kernels::cargo_bench_main(&[], &["empty dispatches", "tokenizer.enc1"])
}
