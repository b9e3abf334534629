//! Steps many environments in parallel on threads. Every environment is independent and seeded from
//! `(base seed, env index, episode index)`, so results do not depend on the thread count or timing.

use super::rng::Rng;
use super::{EnvError, EnvSpec, MultiAgentEnv, Observation, Step};

use std::sync::mpsc::{channel, Receiver, Sender};
use std::thread::JoinHandle;

enum Cmd {
    Reset(Vec<u64>),
    Step(Vec<Vec<u32>>, Vec<u64>, bool),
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
        Cmd::Heuristic => {
            Reply::Heuristic(envs.iter_mut().map(|e| e.heuristic_actions()).collect())
        }
    }
}

pub struct VecEnv {
    /// Environments stepped on the calling thread (single-threaded mode).
    local: Vec<Box<dyn MultiAgentEnv>>,
    workers: Vec<Worker>,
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
        Rng::derive(self.seed, ((i as u64) << 32) ^ episode)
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
        for (i, s) in out.iter().enumerate() {
            if s.reset_obs.is_some() {
                self.episodes[i] += 1;
            }
        }
        Ok(out)
    }

    /// The environments' scripted heuristic actions (`None` where unsupported).
    pub fn heuristic_actions(&mut self) -> Vec<Option<Vec<u32>>> {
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
