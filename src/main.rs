//! `marie-gpu`: the command-line entry point.

mod cli;

use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(name = "marie-gpu", about = "MARIE multi-agent world model on wgpu")]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Roll out a policy in an environment and print returns and steps/s.
    Env {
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
    },
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Cmd::Env {
            env,
            python,
            env_arg,
            policy,
            episodes,
            json,
        } => {
            if env.starts_with("python:") {
                cli::bridge::run_python_env(&env, &python, &env_arg, &policy, episodes, json)
            } else {
                anyhow::bail!(
                    "this build's `env` command knows python:<adapter>:<name> environments only"
                )
            }
        }
    }
}
