//! `marie-gpu`: train, evaluate and benchmark MARIE on any wgpu adapter.

mod cli;

use std::sync::Arc;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use marie::gpu::{AdapterChoice, Gpu};

#[derive(Parser, Debug)]
#[command(
    name = "marie-gpu",
    version,
    about = "MARIE multi-agent world model on wgpu compute shaders"
)]
struct Cli {
    /// auto | hardware | software | <adapter name substring>
    #[arg(long, global = true, env = "MARIE_ADAPTER", default_value = "auto")]
    adapter: String,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// List adapters with their compute limits and features.
    Info(cli::info::InfoArgs),
    /// Benchmarks (launch overhead, kernels).
    Bench(cli::bench::BenchArgs),
    /// Run episodes of an environment with a random or heuristic policy and print statistics.
    Env(cli::env::EnvArgs),
    /// Write an episode replay as an animated SVG.
    Render(cli::env::RenderArgs),
    /// Train a small MLP regression end to end on the GPU (a smoke test of the whole runtime).
    Demo(cli::demo::DemoArgs),
    /// Train MARIE (or the MAPPO baseline) on an environment.
    Train(cli::train::TrainArgs),
    /// Evaluate the policy of a run's last checkpoint in the real environment (no world model).
    Eval(cli::train::EvalArgs),
    /// Learning curves (PNG or SVG) from run directories' metrics.csv.
    Plot(cli::plot::PlotArgs),
}

fn open_gpu(choice: &AdapterChoice) -> Result<Arc<Gpu>> {
    let gpu = Gpu::new(choice).context("opening a GPU adapter")?;
    eprintln!("adapter: {}", gpu.describe());
    Ok(Arc::new(gpu))
}

fn run(cli: &Cli) -> Result<()> {
    let choice: AdapterChoice = cli.adapter.parse().unwrap();
    match &cli.command {
        Command::Info(a) => cli::info::run(a, &choice),
        Command::Bench(a) => cli::bench::run(a, &open_gpu(&choice)?),
        Command::Demo(a) => cli::demo::run(a, &open_gpu(&choice)?),
        Command::Env(a) => cli::env::run(a),
        Command::Render(a) => cli::env::run_render(a, || open_gpu(&choice)),
        Command::Plot(a) => cli::plot::run(a),
        Command::Train(a) => cli::train::run(a, &open_gpu(&choice)?),
        Command::Eval(a) => cli::train::run_eval(a, &open_gpu(&choice)?),
    }
}

fn main() -> std::process::ExitCode {
    // Mesa's device-select layer prints XDG_RUNTIME_DIR warnings on headless machines; it picks nothing for us.
    if std::env::var_os("NODEVICE_SELECT").is_none() {
        std::env::set_var("NODEVICE_SELECT", "1");
    }
    let cli = Cli::parse();
    match run(&cli) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
