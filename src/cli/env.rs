//! `marie-gpu env` and `marie-gpu render`.

use anyhow::Context;
use marie::env::policy::{run_episode, Actor};
use marie::env::registry::{make_env_with, EnvOptions};
use std::time::Instant;

#[derive(clap::Args, Debug)]
pub struct EnvArgs {
    /// Environment: a SMAC map (3m, 8m, 2s3z, ..., corridor), smacv2:protoss_5_vs_5, mpe:simple_spread,
    /// or a Python environment python:<adapter>:<name> (e.g. python:mamujoco:HalfCheetah-2x3).
    #[arg(long, alias = "env", default_value = "3m")]
    pub map: String,
    /// Python interpreter for python:* environments (auto: $MARIE_PYTHON, .venv-bridge, python3).
    #[arg(long, default_value = "auto")]
    pub python: String,
    /// Adapter argument key=value for python:* environments (repeatable), e.g. --env-arg bins=128.
    #[arg(long = "env-arg")]
    pub env_arg: Vec<String>,
    /// random | heuristic
    #[arg(long, default_value = "random")]
    pub policy: String,
    #[arg(long, default_value_t = 100)]
    pub episodes: usize,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Sparse reward (+1 win, -1 loss).
    #[arg(long)]
    pub sparse: bool,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &EnvArgs) -> anyhow::Result<()> {
    let opts = EnvOptions {
        reward_sparse: args.sparse,
        python: args.python.clone(),
        env_args: args.env_arg.clone(),
        ..EnvOptions::default()
    };
    let mut env = make_env_with(&args.map, &opts)?;
    let mut actor = Actor::from_name(&args.policy, args.seed ^ 0x5EED)?;
    let spec = env.spec().clone();
    let mut wins = 0usize;
    let mut ret = 0.0f64;
    let mut len = 0usize;
    let t0 = Instant::now();
    for ep in 0..args.episodes {
        let s = run_episode(env.as_mut(), &mut actor, args.seed.wrapping_add(ep as u64))
            .with_context(|| format!("episode {ep}"))?;
        wins += s.won as usize;
        ret += s.episode_return as f64;
        len += s.length;
    }
    let secs = t0.elapsed().as_secs_f64().max(1e-9);
    let n = args.episodes.max(1) as f64;
    let out = serde_json::json!({
        "map": spec.name,
        "policy": args.policy,
        "episodes": args.episodes,
        "n_agents": spec.n_agents,
        "obs_dim": spec.obs_dim,
        "state_dim": spec.state_dim,
        "n_actions": spec.n_actions,
        "episode_limit": spec.episode_limit,
        "win_rate": wins as f64 / n,
        "mean_return": ret / n,
        "mean_length": len as f64 / n,
        "steps_per_second": len as f64 / secs,
        "agent_steps_per_second": (len * spec.n_agents) as f64 / secs,
    });
    if args.json {
        println!("{out}");
    } else {
        println!(
            "{}: {} agents, obs {}, state {}, actions {}, limit {}",
            spec.name,
            spec.n_agents,
            spec.obs_dim,
            spec.state_dim,
            spec.n_actions,
            spec.episode_limit
        );
        println!(
            "policy {} over {} episodes: win rate {:.3}, mean return {:.3}, mean length {:.1}, {:.0} steps/s (includes policy time)",
            args.policy,
            args.episodes,
            wins as f64 / n,
            ret / n,
            len as f64 / n,
            len as f64 / secs
        );
    }
    Ok(())
}

#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// A SMAC map or SMACv2 scenario.
    #[arg(long, default_value = "3m")]
    pub map: String,
    /// random | heuristic
    #[arg(long, default_value = "heuristic")]
    pub policy: String,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output SVG file.
    #[arg(long, default_value = "replay.svg")]
    pub out: std::path::PathBuf,
    /// Seconds of replay per agent step.
    #[arg(long, default_value_t = 0.25)]
    pub step_seconds: f32,
    /// Act with the policy of this run directory's last checkpoint (the map comes from its config).
    #[arg(long)]
    pub checkpoint: Option<std::path::PathBuf>,
    /// With --checkpoint: take the most likely action instead of sampling.
    #[arg(long)]
    pub greedy: bool,
}

pub fn run_render(
    args: &RenderArgs,
    device: impl FnOnce() -> anyhow::Result<marie::graph::Device>,
) -> anyhow::Result<()> {
    let (mut actor, map) = match &args.checkpoint {
        Some(dir) => {
            super::train::check_run_dir(dir)?;
            let t = marie::train::Trainer::load(device()?, dir)
                .with_context(|| format!("loading the run in {}", dir.display()))?;
            let map = t.cfg.env.name.clone();
            let map = map.strip_prefix("smac:").unwrap_or(&map).to_string();
            (
                Actor::Policy(Box::new(marie::train::CheckpointPolicy::new(
                    t,
                    args.greedy,
                ))),
                map,
            )
        }
        None => (
            Actor::from_name(&args.policy, args.seed ^ 0x5EED)?,
            args.map.clone(),
        ),
    };
    let (svg, stats) =
        marie::env::render::render_episode(&map, &mut actor, args.seed, args.step_seconds)?;
    std::fs::write(&args.out, svg).with_context(|| format!("writing {}", args.out.display()))?;
    println!(
        "wrote {} ({} steps, return {:.2}, {})",
        args.out.display(),
        stats.length,
        stats.episode_return,
        if stats.won { "won" } else { "not won" }
    );
    Ok(())
}
