use clap::{Parser, Subcommand};

mod cli;

#[derive(Parser)]
#[command(name = "marie-gpu", about = "MARIE multi-agent world model on wgpu")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run episodes of an environment with a random or heuristic policy and print statistics.
    Env(cli::env::EnvArgs),
    /// Write an episode replay as an animated SVG.
    Render(cli::env::RenderArgs),
}

fn main() -> anyhow::Result<()> {
    match Cli::parse().command {
        Command::Env(a) => cli::env::run(&a),
        Command::Render(a) => cli::env::run_render(&a),
    }
}
