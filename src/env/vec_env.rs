//! Steps many environments in parallel on threads, or, for Python environments, through a
//! [`PythonEnvPool`] (processes in parallel, several envs per process and frame). Every environment is
//! independent and seeded from `(base seed, env index, episode index)`, so results do not depend on the
//! thread count, the envs per process or timing.

use super::bridge::PythonEnvPool;
use super::{EnvError, EnvSpec, MultiAgentEnv, Observation, Step};
use crate::rng::Rng;

use std::sync::mpsc::{channel, Receiver, Sender};
use std::thread::JoinHandle;

enum Cmd {
    Reset(Vec<u64>),
    Step(Vec<Vec<u32>>, Vec<u64>, bool),
    /// Reset with each seed, then step with each action list (one step per `n_agents * action_dims`).
    Replay(Vec<u64>, Vec<Vec<u32>>),
    Heuristic,
}

enum Reply {
    Obs(Result<Vec<Observation>, EnvError>),
    Steps(Result<Vec<VecStep>, EnvError>),
    Heuristic(Vec<Option<Vec<u32>>>),
}

/// A persistent worker thread owning a contiguous chunk of the environments.
struct Worker {
    tx: Option<Sender<Cmd>>,
    rx: Receiver<Reply>,
    handle: Option<JoinHandle<()>>,
    start: usize,
    len: usize,
}

fn serve(envs: &mut [Box<dyn MultiAgentEnv>], cmd: Cmd) -> Reply {
    match cmd {
        Cmd::Reset(seeds) => Reply::Obs(
            envs.iter_mut()
                .zip(seeds)
                .map(|(e, s)| e.reset(s))
                .collect(),
        ),
        Cmd::Step(actions, next_seeds, auto) => Reply::Steps(
            envs.iter_mut()
                .zip(actions.iter().zip(next_seeds))
                .map(|(env, (a, seed))| {
                    let step = env.step(a)?;
                    let reset_obs = if auto && (step.terminated || step.truncated) {
                        Some(env.reset(seed)?)
                    } else {
                        None
                    };
                    Ok(VecStep { step, reset_obs })
                })
                .collect(),
        ),
        Cmd::Replay(seeds, actions) => Reply::Obs(
            envs.iter_mut()
                .zip(seeds.into_iter().zip(actions))
                .map(|(env, (seed, actions))| replay_episode(env.as_mut(), seed, &actions))
                .collect(),
        ),
        Cmd::Heuristic => {
            Reply::Heuristic(envs.iter_mut().map(|e| e.heuristic_actions()).collect())
        }
    }
}

/// Resets `env` with `seed` and steps it through `actions` (whole steps, in order): the observation the
/// running episode had reached. The recorded episode was still running after its last action, so one that
/// ends during the replay is not the same episode.
fn replay_episode(
    env: &mut dyn MultiAgentEnv,
    seed: u64,
    actions: &[u32],
) -> Result<Observation, EnvError> {
    let spec = env.spec();
    let per = spec.n_agents * spec.action_dims;
    if !actions.len().is_multiple_of(per) {
        return Err(EnvError::BadArgument(format!(
            "replay: {} action tokens are not whole steps of {per}",
            actions.len()
        )));
    }
    let steps = actions.len() / per;
    let mut obs = env.reset(seed)?;
    for (k, a) in actions.chunks(per).enumerate() {
        let s = env.step(a)?;
        if s.terminated || s.truncated {
            return Err(EnvError::BadArgument(format!(
                "replay: the episode (seed {seed}) ended after {} of its {steps} recorded steps; the \
                 environment did not repeat itself (is it deterministic for a seed?)",
                k + 1
            )));
        }
        obs = s.observation;
    }
    Ok(obs)
}

pub struct VecEnv {
    /// Environments stepped on the calling thread (single-threaded mode).
    local: Vec<Box<dyn MultiAgentEnv>>,
    workers: Vec<Worker>,
    /// Python environments: the pool steps them (its processes run in parallel; no threads here).
    python: Option<PythonEnvPool>,
    spec: EnvSpec,
    n: usize,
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
    /// `threads == 0` uses the machine's available parallelism. With more than one thread, the environments
    /// are moved onto persistent worker threads (contiguous chunks).
    pub fn new(envs: Vec<Box<dyn MultiAgentEnv>>, threads: usize, auto_reset: bool) -> Self {
        assert!(!envs.is_empty(), "VecEnv needs at least one environment");
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            threads
        };
        let n = envs.len();
        let spec = envs[0].spec().clone();
        let threads = threads.clamp(1, n);
        let mut v = VecEnv {
            local: vec![],
            workers: vec![],
            python: None,
            spec,
            n,
            seed: 0,
            episodes: vec![0; n],
            auto_reset,
        };
        if threads == 1 {
            v.local = envs;
            return v;
        }
        let chunk = n.div_ceil(threads);
        let mut envs = envs.into_iter();
        let mut start = 0;
        while start < n {
            let mut mine: Vec<Box<dyn MultiAgentEnv>> = envs.by_ref().take(chunk).collect();
            let len = mine.len();
            let (tx, crx) = channel::<Cmd>();
            let (ctx, rx) = channel::<Reply>();
            let handle = std::thread::spawn(move || {
                while let Ok(cmd) = crx.recv() {
                    if ctx.send(serve(&mut mine, cmd)).is_err() {
                        break;
                    }
                }
            });
            v.workers.push(Worker {
                tx: Some(tx),
                rx,
                handle: Some(handle),
                start,
                len,
            });
            start += len;
        }
        v
    }

    /// The envs of a Python pool, stepped one frame per process.
    pub fn from_python_pool(pool: PythonEnvPool, auto_reset: bool) -> Self {
        let n = pool.len();
        VecEnv {
            local: vec![],
            workers: vec![],
            spec: pool.spec().clone(),
            python: Some(pool),
            n,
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
        self.n
    }
    pub fn is_empty(&self) -> bool {
        self.n == 0
    }
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    fn seed_for(&self, i: usize, episode: u64) -> u64 {
        Rng::env_stream_seed(self.seed, ((i as u64) << 32) ^ episode)
    }

    /// Sends one command per worker (built from its index range) and gathers the replies in order.
    fn dispatch(&mut self, mut make: impl FnMut(usize, usize) -> Cmd) -> Vec<Reply> {
        if self.workers.is_empty() {
            let cmd = make(0, self.n);
            return vec![serve(&mut self.local, cmd)];
        }
        for w in &self.workers {
            let cmd = make(w.start, w.len);
            w.tx.as_ref()
                .expect("worker alive")
                .send(cmd)
                .expect("vec env worker died");
        }
        self.workers
            .iter()
            .map(|w| w.rx.recv().expect("vec env worker died"))
            .collect()
    }

    /// Resets every environment; environment `i`'s k-th episode uses a seed derived from `(seed, i, k)`.
    pub fn reset(&mut self, seed: u64) -> Result<Vec<Observation>, EnvError> {
        self.seed = seed;
        self.episodes.iter_mut().for_each(|e| *e = 0);
        let seeds: Vec<u64> = (0..self.n).map(|i| self.seed_for(i, 0)).collect();
        if let Some(pool) = &mut self.python {
            return pool.reset_all(&seeds);
        }
        let mut out = Vec::with_capacity(self.n);
        for r in self.dispatch(|s, l| Cmd::Reset(seeds[s..s + l].to_vec())) {
            match r {
                Reply::Obs(o) => out.extend(o?),
                _ => unreachable!(),
            }
        }
        Ok(out)
    }

    /// Steps environment `i` with `actions[i]` (each `n_agents * action_dims` tokens).
    pub fn step(&mut self, actions: &[Vec<u32>]) -> Result<Vec<VecStep>, EnvError> {
        if actions.len() != self.n {
            return Err(EnvError::BadArgument(format!(
                "vec env: {} action lists for {} environments",
                actions.len(),
                self.n
            )));
        }
        let auto = self.auto_reset;
        let next_seeds: Vec<u64> = (0..self.n)
            .map(|i| self.seed_for(i, self.episodes[i] + 1))
            .collect();
        let out = match &mut self.python {
            Some(pool) => step_pool(pool, actions, &next_seeds, auto)?,
            None => self.step_threads(actions, &next_seeds, auto)?,
        };
        for (i, s) in out.iter().enumerate() {
            if s.reset_obs.is_some() {
                self.episodes[i] += 1;
            }
        }
        Ok(out)
    }

    fn step_threads(
        &mut self,
        actions: &[Vec<u32>],
        next_seeds: &[u64],
        auto: bool,
    ) -> Result<Vec<VecStep>, EnvError> {
        let mut out = Vec::with_capacity(self.n);
        for r in self.dispatch(|s, l| {
            Cmd::Step(
                actions[s..s + l].to_vec(),
                next_seeds[s..s + l].to_vec(),
                auto,
            )
        }) {
            match r {
                Reply::Steps(o) => out.extend(o?),
                _ => unreachable!(),
            }
        }
        Ok(out)
    }

    /// Each environment's current episode index (its seed is derived from `(seed, env, episode)`).
    pub fn episodes(&self) -> &[u64] {
        &self.episodes
    }

    /// The base seed of the last [`VecEnv::reset`].
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Puts every environment back into a running episode: environment `i` is reset into its episode
    /// `episodes[i]` of base seed `seed` and stepped through `actions[i]`, the actions taken in it so far.
    /// Returns the observations reached. Environments are deterministic for a seed, so this restores the
    /// state exactly without serialising it (a resumed vectorized run uses it). Python pools step all their
    /// envs in lockstep and cannot replay episodes of different lengths: an error.
    pub fn replay(
        &mut self,
        seed: u64,
        episodes: &[u64],
        actions: &[Vec<u32>],
    ) -> Result<Vec<Observation>, EnvError> {
        if episodes.len() != self.n || actions.len() != self.n {
            return Err(EnvError::BadArgument(format!(
                "replay: {} episode indices and {} action lists for {} environments",
                episodes.len(),
                actions.len(),
                self.n
            )));
        }
        if self.python.is_some() {
            return Err(EnvError::BadArgument(
                "a pool of Python environments cannot replay its running episodes (its envs step in \
                 lockstep), so a vectorized run on one cannot resume; train with env.n_envs = 1 to \
                 resume, or start the run again"
                    .into(),
            ));
        }
        self.seed = seed;
        self.episodes = episodes.to_vec();
        let seeds: Vec<u64> = (0..self.n).map(|i| self.seed_for(i, episodes[i])).collect();
        let mut out = Vec::with_capacity(self.n);
        for r in
            self.dispatch(|s, l| Cmd::Replay(seeds[s..s + l].to_vec(), actions[s..s + l].to_vec()))
        {
            match r {
                Reply::Obs(o) => out.extend(o?),
                _ => unreachable!(),
            }
        }
        Ok(out)
    }

    /// The environments' scripted heuristic actions (`None` where unsupported).
    pub fn heuristic_actions(&mut self) -> Vec<Option<Vec<u32>>> {
        if self.python.is_some() {
            return vec![None; self.n];
        }
        let mut out = Vec::with_capacity(self.n);
        for r in self.dispatch(|_, _| Cmd::Heuristic) {
            match r {
                Reply::Heuristic(h) => out.extend(h),
                _ => unreachable!(),
            }
        }
        out
    }
}

/// One frame per process for the step, one more for the envs whose episodes ended (auto-reset).
fn step_pool(
    pool: &mut PythonEnvPool,
    actions: &[Vec<u32>],
    next_seeds: &[u64],
    auto: bool,
) -> Result<Vec<VecStep>, EnvError> {
    let spec = pool.spec();
    let per = spec.n_agents * spec.action_dims;
    if let Some(bad) = actions.iter().find(|a| a.len() != per) {
        return Err(EnvError::WrongActionCount {
            expected: per,
            got: bad.len(),
            n_agents: spec.n_agents,
            action_dims: spec.action_dims,
        });
    }
    let steps = pool.step_all(&actions.concat())?;
    let ended: Vec<usize> = (0..steps.len())
        .filter(|&i| auto && (steps[i].terminated || steps[i].truncated))
        .collect();
    let seeds: Vec<u64> = ended.iter().map(|&i| next_seeds[i]).collect();
    let mut resets = if ended.is_empty() {
        Vec::new()
    } else {
        pool.reset_envs(&ended, &seeds)?
    }
    .into_iter();
    let mut ended = ended.into_iter().peekable();
    Ok(steps
        .into_iter()
        .enumerate()
        .map(|(i, step)| {
            let reset_obs =
                (ended.next_if_eq(&i).is_some()).then(|| resets.next().expect("one per ended env"));
            VecStep { step, reset_obs }
        })
        .collect())
}

impl Drop for VecEnv {
    fn drop(&mut self) {
        for w in &mut self.workers {
            w.tx.take();
            if let Some(h) = w.handle.take() {
                let _ = h.join();
            }
        }
    }
}
