//! `cargo bench --bench attention`: the attention cases of `marie-gpu bench kernels` (fused causal
//! self-attention forward and forward+backward vs the unfused composition, Perceiver cross-attention,
//! KV-cache decode at 1800 streams x 270 cache; see `marie::bench::kernels`). Same environment as
//! `benches/kernels.rs`.

fn main() -> marie::graph::Result<()> {
    // Without `--bench` (`cargo test --all-targets`): skip the minutes-long timing.
    marie::bench::kernels::cargo_bench_main(&["attention"], &[])
}
