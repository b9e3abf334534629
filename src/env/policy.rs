//! Policies that drive an environment: uniform random, the environment's scripted heuristic, and a hook for
//! learned policies (the trainer implements [`Policy`] for a checkpoint).

use super::{ActionSpace, EnvError, EnvSpec, MultiAgentEnv, Observation};
use crate::rng::Rng;

/// Chooses every agent's action tokens from an observation: `n_agents * action_dims` tokens.
pub trait Policy: Send {
    /// The action tokens for every agent; an error (e.g. a GPU failure or a diverged network) ends the
    /// episode runner with it instead of a panic.
    fn act(&mut self, obs: &Observation, spec: &EnvSpec) -> Result<Vec<u32>, EnvError>;
    /// Called at the start of every episode (recurrent policies reset their state here).
    fn reset(&mut self) {}
}

/// Uniform over each agent's available actions.
pub struct RandomPolicy {
    rng: Rng,
}

impl RandomPolicy {
    pub fn new(seed: u64) -> Self {
        RandomPolicy {
            rng: Rng::for_env(seed),
        }
    }
}

impl Policy for RandomPolicy {
    fn act(&mut self, obs: &Observation, spec: &EnvSpec) -> Result<Vec<u32>, EnvError> {
        let na = spec.n_actions;
        let mut out = Vec::with_capacity(spec.n_agents * spec.action_dims);
        for a in 0..spec.n_agents {
            for _ in 0..spec.action_dims {
                if spec.action_space != ActionSpace::Discrete {
                    out.push(self.rng.below(na) as u32);
                    continue;
                }
                let row = &obs.avail_actions[a * na..(a + 1) * na];
                let n = row.iter().filter(|&&v| v > 0.5).count();
                let mut k = self.rng.below(n.max(1));
                let mut pick = 0;
                for (i, &v) in row.iter().enumerate() {
                    if v > 0.5 {
                        if k == 0 {
                            pick = i;
                            break;
                        }
                        k -= 1;
                    }
                }
                out.push(pick as u32);
            }
        }
        Ok(out)
    }
}

/// What acts in an episode: the environment's own heuristic, or any [`Policy`].
pub enum Actor {
    Heuristic,
    Policy(Box<dyn Policy>),
}

impl Actor {
    /// `"random"` or `"heuristic"`.
    pub fn from_name(name: &str, seed: u64) -> Result<Actor, EnvError> {
        match name {
            "random" => Ok(Actor::Policy(Box::new(RandomPolicy::new(seed)))),
            "heuristic" => Ok(Actor::Heuristic),
            other => Err(EnvError::BadArgument(format!(
                "unknown policy '{other}' (random, heuristic)"
            ))),
        }
    }

    pub fn reset(&mut self) {
        if let Actor::Policy(p) = self {
            p.reset()
        }
    }

    pub fn act(
        &mut self,
        env: &mut dyn MultiAgentEnv,
        obs: &Observation,
    ) -> Result<Vec<u32>, EnvError> {
        match self {
            Actor::Heuristic => env.heuristic_actions().ok_or_else(|| {
                EnvError::BadArgument(format!(
                    "environment '{}' has no heuristic policy",
                    env.spec().name
                ))
            }),
            Actor::Policy(p) => p.act(obs, env.spec()),
        }
    }
}

#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct EpisodeStats {
    pub episode_return: f32,
    pub length: usize,
    pub won: bool,
    pub dead_allies: usize,
    pub dead_enemies: usize,
}

/// Plays one episode from `reset(seed)` to termination or truncation.
pub fn run_episode(
    env: &mut dyn MultiAgentEnv,
    actor: &mut Actor,
    seed: u64,
) -> Result<EpisodeStats, EnvError> {
    actor.reset();
    let mut obs = env.reset(seed)?;
    let mut stats = EpisodeStats::default();
    loop {
        let actions = actor.act(env, &obs)?;
        let step = env.step(&actions)?;
        stats.episode_return += step.reward;
        stats.length += 1;
        stats.won = step.info.won;
        stats.dead_allies = step.info.dead_allies;
        stats.dead_enemies = step.info.dead_enemies;
        if step.terminated || step.truncated {
            return Ok(stats);
        }
        obs = step.observation;
    }
}
