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
    /// Roll out a policy in an environment and print win rate, returns and steps/s.
    Env(EnvCmd),
    /// Train a small MLP regression end to end on the GPU (a smoke test of the whole runtime).
    Demo(cli::demo::DemoArgs),
}

#[derive(clap::Args, Debug)]
struct EnvCmd {
    /// Environment, e.g. python:pettingzoo:mpe2.simple_spread_v3 or python:mamujoco:HalfCheetah-2x3.
    #[arg(long)]
    env: String,
    /// Python interpreter for python:* environments (auto: $MARIE_PYTHON, .venv-bridge, python3).
    #[arg(long, default_value = "auto")]
    python: String,
    /// Adapter/environment argument key=value (repeatable), e.g. --env-arg bins=128.
    #[arg(long = "env-arg")]
    env_arg: Vec<String>,
    #[arg(long, default_value = "random")]
    policy: String,
    #[arg(long, default_value_t = 2)]
    episodes: usize,
    /// Print one JSON object instead of text.
    #[arg(long)]
    json: bool,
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
        Command::Env(a) => {
            if a.env.starts_with("python:") {
                cli::bridge::run_python_env(
                    &a.env, &a.python, &a.env_arg, &a.policy, a.episodes, a.json,
                )
            } else {
                anyhow::bail!(
                    "unknown environment '{}'; this build knows python:<adapter>:<name>",
                    a.env
                )
            }
        }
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
