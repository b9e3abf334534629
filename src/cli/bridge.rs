//! `marie-gpu env --env python:<adapter>:<name>`: roll out a policy in a Python environment through the
//! bridge and print episode returns and steps per second.

use std::time::Instant;

use anyhow::{bail, Context};
use marie::env::bridge::{BridgeOptions, PythonEnv};
use marie::env::{ActionSpace, MultiAgentEnv};

/// A small deterministic generator for the random policy (splitmix64).
pub struct SplitMix(pub u64);

impl SplitMix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
}

/// Uniform random actions among the available ones (every token uniform for binned actions).
pub fn random_actions(
    env: &dyn MultiAgentEnv,
    avail: &[f32],
    rng: &mut SplitMix,
    out: &mut Vec<u32>,
) {
    let s = env.spec();
    out.clear();
    for agent in 0..s.n_agents {
        for _ in 0..s.action_dims {
            if s.action_space == ActionSpace::Discrete {
                let row = &avail[agent * s.n_actions..(agent + 1) * s.n_actions];
                let choices: Vec<u32> = (0..s.n_actions as u32)
                    .filter(|&a| row[a as usize] > 0.5)
                    .collect();
                out.push(if choices.is_empty() {
                    0
                } else {
                    choices[rng.below(choices.len())]
                });
            } else {
                out.push(rng.below(s.n_actions) as u32);
            }
        }
    }
}

/// Runs `episodes` episodes of `policy` (only `random` for now) in the Python env `spec`
/// (`python:<adapter>:<name>`), with interpreter `python` (`auto`: $MARIE_PYTHON, then .venv-bridge, then
/// python3) and adapter arguments `env_args` (`k=v`). Prints one line per episode and a summary, or one JSON
/// object when `json`.
pub fn run_python_env(
    spec: &str,
    python: &str,
    env_args: &[String],
    policy: &str,
    episodes: usize,
    json: bool,
) -> anyhow::Result<()> {
    if policy != "random" {
        bail!("unknown policy '{policy}' for python environments; available: random");
    }
    let mut opts = BridgeOptions::from_spec(spec)?.python(python);
    for a in env_args {
        if !a.contains('=') {
            bail!("--env-arg '{a}' is not key=value");
        }
        opts = opts.arg(a);
    }
    let t0 = Instant::now();
    let mut env = PythonEnv::spawn(&opts).with_context(|| format!("starting {spec}"))?;
    let startup = t0.elapsed().as_secs_f64();
    let s = env.spec().clone();
    if !json {
        println!(
            "{}: {} agents, obs_dim {}, state_dim {}, {} action token(s) x {} choices ({}), episode limit {} [python {} via {}; started in {:.2} s]",
            s.name,
            s.n_agents,
            s.obs_dim,
            s.state_dim,
            s.action_dims,
            s.n_actions,
            match s.action_space {
                ActionSpace::Discrete => "discrete",
                ActionSpace::BinnedContinuous { .. } => "binned continuous",
            },
            s.episode_limit,
            env.hello().python,
            env.python(),
            startup
        );
    }
    let mut rng = SplitMix(0x5EED);
    let mut actions = Vec::new();
    let mut returns = Vec::new();
    let mut lengths = Vec::new();
    let mut wins = 0usize;
    let mut total_steps = 0usize;
    let t1 = Instant::now();
    for ep in 0..episodes {
        let mut obs = env.reset(ep as u64)?;
        let (mut ret, mut len) = (0.0f64, 0usize);
        loop {
            random_actions(&env, &obs.avail_actions, &mut rng, &mut actions);
            let st = env.step(&actions)?;
            ret += st.reward as f64;
            len += 1;
            if st.terminated || st.truncated {
                wins += st.info.won as usize;
                break;
            }
            obs = st.observation;
        }
        total_steps += len;
        if !json {
            println!("episode {ep}: return {ret:.3}, length {len}");
        }
        returns.push(ret);
        lengths.push(len);
    }
    let secs = t1.elapsed().as_secs_f64();
    let sps = total_steps as f64 / secs.max(1e-9);
    let mean = if returns.is_empty() {
        0.0
    } else {
        returns.iter().sum::<f64>() / returns.len() as f64
    };
    if json {
        let v = serde_json::json!({
            "env": s.name, "spec": s, "policy": policy, "episodes": episodes, "returns": returns,
            "lengths": lengths, "mean_return": mean, "wins": wins, "steps": total_steps,
            "seconds": secs, "steps_per_second": sps, "startup_seconds": startup,
        });
        println!("{v}");
    } else {
        println!("{episodes} episodes, mean return {mean:.3}, {total_steps} steps in {secs:.2} s: {sps:.0} steps/s");
    }
    env.close();
    Ok(())
}
