//! `cargo bench --bench rl_kernels`: the VQ, sampling and PPO cases of `marie-gpu bench kernels`, plus
//! layer norm and softmax-CE (see `marie::bench::kernels`). Same environment as `benches/kernels.rs`.

fn main() -> marie::graph::Result<()> {
    // Without `--bench` (`cargo test --all-targets`): a smoke run of the cheapest case.
    marie::bench::kernels::cargo_bench_main(
        &["vq", "sample", "ppo", "layernorm", "softmax_ce"],
        &["ppo.value"],
    )
}
