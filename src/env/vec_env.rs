//! Steps many environments in parallel on threads. Every environment is independent and seeded from
//! `(base seed, env index, episode index)`, so results do not depend on the thread count or timing.

use super::rng::Rng;
use super::{EnvError, EnvSpec, MultiAgentEnv, Observation, Step};

pub struct VecEnv {
    envs: Vec<Box<dyn MultiAgentEnv>>,
    threads: usize,
    seed: u64,
    episodes: Vec<u64>,
    auto_reset: bool,
}

/// One environment's result in a vectorized step. With auto-reset, `reset_obs` holds the first observation
/// of the next episode when this step ended one (`step.observation` is still the final observation).
#[derive(Debug)]
pub struct VecStep {
    pub step: Step,
    pub reset_obs: Option<Observation>,
}

impl VecEnv {
    /// `threads == 0` uses the machine's available parallelism.
    pub fn new(envs: Vec<Box<dyn MultiAgentEnv>>, threads: usize, auto_reset: bool) -> Self {
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            threads
        };
        let n = envs.len();
        VecEnv {
            envs,
            threads: threads.max(1),
            seed: 0,
            episodes: vec![0; n],
            auto_reset,
        }
    }

    /// `n` copies made by `make`.
    pub fn from_fn(
        n: usize,
        threads: usize,
        auto_reset: bool,
        mut make: impl FnMut() -> Result<Box<dyn MultiAgentEnv>, EnvError>,
    ) -> Result<Self, EnvError> {
        let envs = (0..n).map(|_| make()).collect::<Result<Vec<_>, _>>()?;
        Ok(Self::new(envs, threads, auto_reset))
    }

    pub fn len(&self) -> usize {
        self.envs.len()
    }
    pub fn is_empty(&self) -> bool {
        self.envs.is_empty()
    }
    pub fn spec(&self) -> &EnvSpec {
        self.envs[0].spec()
    }

    fn episode_seed(&self, i: usize) -> u64 {
        Rng::derive(self.seed, ((i as u64) << 32) ^ self.episodes[i])
    }

    /// Resets every environment; environment `i`'s k-th episode uses a seed derived from `(seed, i, k)`.
    pub fn reset(&mut self, seed: u64) -> Result<Vec<Observation>, EnvError> {
        self.seed = seed;
        self.episodes.iter_mut().for_each(|e| *e = 0);
        let seeds: Vec<u64> = (0..self.envs.len()).map(|i| self.episode_seed(i)).collect();
        self.par_map(|i, env| env.reset(seeds[i]))
    }

    /// Steps environment `i` with `actions[i]` (each `n_agents * action_dims` tokens).
    pub fn step(&mut self, actions: &[Vec<u32>]) -> Result<Vec<VecStep>, EnvError> {
        if actions.len() != self.envs.len() {
            return Err(EnvError::BadArgument(format!(
                "vec env: {} action lists for {} environments",
                actions.len(),
                self.envs.len()
            )));
        }
        let auto = self.auto_reset;
        let next_seeds: Vec<u64> = (0..self.envs.len())
            .map(|i| Rng::derive(self.seed, ((i as u64) << 32) ^ (self.episodes[i] + 1)))
            .collect();
        let out = self.par_map(|i, env| {
            let step = env.step(&actions[i])?;
            let reset_obs = if auto && (step.terminated || step.truncated) {
                Some(env.reset(next_seeds[i])?)
            } else {
                None
            };
            Ok(VecStep { step, reset_obs })
        })?;
        for (i, s) in out.iter().enumerate() {
            if s.reset_obs.is_some() {
                self.episodes[i] += 1;
            }
        }
        Ok(out)
    }

    /// The environments' scripted heuristic actions (`None` where unsupported).
    pub fn heuristic_actions(&mut self) -> Vec<Option<Vec<u32>>> {
        self.envs
            .iter_mut()
            .map(|e| e.heuristic_actions())
            .collect()
    }

    fn par_map<T: Send>(
        &mut self,
        f: impl Fn(usize, &mut dyn MultiAgentEnv) -> Result<T, EnvError> + Sync,
    ) -> Result<Vec<T>, EnvError> {
        let n = self.envs.len();
        let chunk = n.div_ceil(self.threads).max(1);
        if self.threads == 1 || n <= 1 {
            return self
                .envs
                .iter_mut()
                .enumerate()
                .map(|(i, e)| f(i, e.as_mut()))
                .collect();
        }
        let f = &f;
        let results: Vec<Vec<Result<T, EnvError>>> = std::thread::scope(|s| {
            let handles: Vec<_> = self
                .envs
                .chunks_mut(chunk)
                .enumerate()
                .map(|(c, envs)| {
                    s.spawn(move || {
                        envs.iter_mut()
                            .enumerate()
                            .map(|(k, e)| f(c * chunk + k, e.as_mut()))
                            .collect::<Vec<_>>()
                    })
                })
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("vec env worker panicked"))
                .collect()
        });
        results.into_iter().flatten().collect()
    }
}
