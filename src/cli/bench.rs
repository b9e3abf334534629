//! `marie-gpu bench`: kernel throughput, launch overhead.

use std::sync::Arc;

use anyhow::Result;
use marie::gpu::Gpu;

#[derive(clap::Args, Debug)]
pub struct BenchArgs {
    #[command(subcommand)]
    pub what: BenchWhat,
}

#[derive(clap::Subcommand, Debug)]
pub enum BenchWhat {
    /// Dispatches per second for a graph of many small ops, and one MLP training step.
    Overhead {
        #[arg(long, default_value_t = 1000)]
        ops: usize,
        #[arg(long, default_value_t = 20)]
        reps: usize,
        #[arg(long)]
        json: Option<std::path::PathBuf>,
    },
}

pub fn run(args: &BenchArgs, gpu: &Arc<Gpu>) -> Result<()> {
    match &args.what {
        BenchWhat::Overhead { ops, reps, json } => {
            let r = marie::bench::overhead::run(gpu, *ops, *reps)?;
            println!(
                "graph of {} small ops: {} dispatches in {:.2} ms -> {:.0} dispatches/s",
                r.small_ops, r.dispatches, r.run_ms, r.dispatches_per_second
            );
            println!(
                "MLP 64-256-256-16 training step, batch {}: {:.2} ms ({} dispatches)",
                r.mlp_batch, r.mlp_step_ms, r.mlp_dispatches
            );
            if let Some(p) = json {
                std::fs::write(p, serde_json::to_string_pretty(&r)?)?;
            }
        }
    }
    Ok(())
}
