//! `marie_sim._native`: many copies of one native environment stepped in one call, numpy in and out.
//!
//! The Python classes (`marie_sim.StarCraft2Env`, `marie_sim.pettingzoo.parallel_env`, `marie_sim.VecSim`)
//! are thin layers over [`VecSim`]; every step of every copy runs here with the GIL released.

use marie::rng::Rng;
use marie::env::smac::{maps, SmacConfig, SmacEnv};
use marie::env::{registry, EnvError, EnvSpec, MultiAgentEnv};
use numpy::{PyArray1, PyArrayMethods, PyReadonlyArray2, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use std::sync::{Mutex, MutexGuard};
use std::time::Instant;

fn py_err(e: EnvError) -> PyErr {
    match e {
        EnvError::InvalidAction { .. }
        | EnvError::WrongActionCount { .. }
        | EnvError::UnknownEnv { .. }
        | EnvError::BadArgument(_) => PyValueError::new_err(e.to_string()),
        _ => PyRuntimeError::new_err(e.to_string()),
    }
}

/// The SMAC map or SMACv2 scenario `name` names, without its `smac:`/`smacv2:` prefix; `None` for MPE and others.
fn smac_map(name: &str) -> Option<&str> {
    let bare = name.strip_prefix("smac:").unwrap_or(name);
    let bare = bare.strip_prefix("smacv2:").unwrap_or(bare);
    let known = maps::SMAC_MAPS.iter().any(|m| m.0 == bare)
        || maps::SMACV2_MAPS.iter().any(|m| m.0 == bare);
    known.then_some(bare)
}

fn make_env(name: &str, smac: &SmacConfig) -> Result<Box<dyn MultiAgentEnv>, EnvError> {
    if name.starts_with("python:") {
        return Err(EnvError::BadArgument(format!(
            "'{name}' is a Python-bridge environment; marie_sim serves the native ones only ({})",
            registry::known_envs().join(", ")
        )));
    }
    match smac_map(name) {
        Some(map) => Ok(Box::new(SmacEnv::new(map, smac.clone())?)),
        None => registry::make_env(name),
    }
}

/// `n` copies of one environment. Copy `i`'s episode `k` starts from a seed drawn from stream `i` of `seed`,
/// so a run is fixed by (`name`, `n`, `seed`) whatever the caller does between steps.
#[pyclass(module = "marie_sim._native")]
pub struct VecSim {
    // The environments are `Send`, not `Sync`; a Python object must be both. Methods taking `&mut self`
    // reach it with `get_mut` (no locking).
    batch: Mutex<Batch>,
}

struct Batch {
    envs: Vec<Box<dyn MultiAgentEnv>>,
    spec: EnvSpec,
    n_enemies: usize,
    seed_streams: Vec<Rng>,
    auto_reset: bool,
    /// False until reset and after an episode end without auto-reset.
    running: Vec<bool>,
    obs: Vec<f32>,
    state: Vec<f32>,
    avail: Vec<i8>,
    actions: Vec<u32>,
}

impl Batch {
    fn store(&mut self, i: usize, o: &marie::env::Observation) {
        let (od, sd, ad) = self.row_sizes();
        self.obs[i * od..(i + 1) * od].copy_from_slice(&o.obs);
        self.state[i * sd..(i + 1) * sd].copy_from_slice(&o.state);
        for (dst, &m) in self.avail[i * ad..(i + 1) * ad]
            .iter_mut()
            .zip(&o.avail_actions)
        {
            *dst = (m > 0.5) as i8;
        }
    }

    fn row_sizes(&self) -> (usize, usize, usize) {
        let s = &self.spec;
        (
            s.n_agents * s.obs_dim,
            s.state_dim,
            s.n_agents * s.n_actions,
        )
    }

    fn reset_copy(&mut self, i: usize, seed: u64) -> Result<(), EnvError> {
        let o = self.envs[i].reset(seed)?;
        self.store(i, &o);
        self.running[i] = true;
        Ok(())
    }

    /// Steps every copy with `self.actions`; fills the per-copy outputs. Runs without the GIL.
    fn step_all(&mut self, out: &mut StepOut) -> Result<(), EnvError> {
        let per = self.spec.n_agents * self.spec.action_dims;
        for i in 0..self.envs.len() {
            if !self.running[i] {
                return Err(EnvError::NeedsReset);
            }
            let st = self.envs[i]
                .step(&self.actions[i * per..(i + 1) * per])
                .map_err(|e| match e {
                    EnvError::InvalidAction {
                        agent,
                        action,
                        reason,
                    } => EnvError::InvalidAction {
                        agent,
                        action,
                        reason: format!("{reason} (env copy {i})"),
                    },
                    e => e,
                })?;
            out.reward[i] = st.reward;
            out.terminated[i] = st.terminated;
            out.truncated[i] = st.truncated;
            out.won[i] = st.info.won;
            out.dead_allies[i] = st.info.dead_allies as u32;
            out.dead_enemies[i] = st.info.dead_enemies as u32;
            if st.terminated || st.truncated {
                self.running[i] = false;
                if self.auto_reset {
                    let seed = self.seed_streams[i].next_u64();
                    self.reset_copy(i, seed)?;
                    continue;
                }
            }
            self.store(i, &st.observation);
        }
        Ok(())
    }
}

#[derive(Default)]
struct StepOut {
    reward: Vec<f32>,
    terminated: Vec<bool>,
    truncated: Vec<bool>,
    won: Vec<bool>,
    dead_allies: Vec<u32>,
    dead_enemies: Vec<u32>,
}

impl StepOut {
    fn new(n: usize) -> StepOut {
        StepOut {
            reward: vec![0.0; n],
            terminated: vec![false; n],
            truncated: vec![false; n],
            won: vec![false; n],
            dead_allies: vec![0; n],
            dead_enemies: vec![0; n],
        }
    }
}

impl VecSim {
    fn batch(&mut self) -> PyResult<&mut Batch> {
        self.batch.get_mut().map_err(|_| poisoned())
    }
    fn lock(&self) -> PyResult<MutexGuard<'_, Batch>> {
        self.batch.lock().map_err(|_| poisoned())
    }
}

fn poisoned() -> PyErr {
    PyRuntimeError::new_err("a previous call into this VecSim panicked; make a new one")
}

#[pymethods]
impl VecSim {
    /// `name`: a native environment (`marie_sim.map_names()`); `n_envs` copies; SMAC reward options apply to
    /// SMAC maps and SMACv2 scenarios only.
    #[new]
    #[pyo3(signature = (name, n_envs=1, seed=0, auto_reset=false, reward_sparse=false, reward_death_value=10.0, reward_win=200.0, reward_scale_rate=20.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        name: &str,
        n_envs: usize,
        seed: u64,
        auto_reset: bool,
        reward_sparse: bool,
        reward_death_value: f32,
        reward_win: f32,
        reward_scale_rate: f32,
    ) -> PyResult<VecSim> {
        if n_envs == 0 {
            return Err(PyValueError::new_err(
                "n_envs must be at least 1 (the number of environment copies stepped together)",
            ));
        }
        let smac = SmacConfig {
            reward_sparse,
            reward_death_value,
            reward_win,
            reward_scale_rate,
        };
        if smac_map(name).is_none() && !smac_defaults(&smac) {
            return Err(PyValueError::new_err(format!(
                "reward_sparse, reward_death_value, reward_win and reward_scale_rate apply to SMAC maps only, \
                 not to '{name}'; leave them at their defaults"
            )));
        }
        if !(reward_scale_rate > 0.0 && reward_win.is_finite() && reward_death_value.is_finite()) {
            return Err(PyValueError::new_err(format!(
                "reward_scale_rate must be > 0 and the rewards finite (got reward_scale_rate={reward_scale_rate}, \
                 reward_win={reward_win}, reward_death_value={reward_death_value})"
            )));
        }
        let envs = (0..n_envs)
            .map(|_| make_env(name, &smac))
            .collect::<Result<Vec<_>, _>>()
            .map_err(py_err)?;
        let spec = envs[0].spec().clone();
        // SMAC's actions are no-op, stop, 4 moves, then one attack (or heal) per enemy.
        let n_enemies = if smac_map(name).is_some() {
            spec.n_actions - 6
        } else {
            0
        };
        let s = &spec;
        let batch = Batch {
            seed_streams: (0..n_envs as u64)
                .map(|i| Rng::for_env(Rng::env_stream_seed(seed, i)))
                .collect(),
            auto_reset,
            running: vec![false; n_envs],
            obs: vec![0.0; n_envs * s.n_agents * s.obs_dim],
            state: vec![0.0; n_envs * s.state_dim],
            avail: vec![0; n_envs * s.n_agents * s.n_actions],
            actions: vec![0; n_envs * s.n_agents * s.action_dims],
            n_enemies,
            spec,
            envs,
        };
        Ok(VecSim {
            batch: Mutex::new(batch),
        })
    }

    #[getter]
    fn n_envs(&self) -> PyResult<usize> {
        let b = self.lock()?;
        Ok(b.envs.len())
    }

    /// Sizes: `name`, `n_agents`, `n_enemies` (0 outside SMAC), `obs_dim`, `state_dim`, `n_actions`,
    /// `episode_limit`.
    fn spec<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let b = self.lock()?;
        let d = PyDict::new(py);
        let s = &b.spec;
        d.set_item("name", &s.name)?;
        d.set_item("n_agents", s.n_agents)?;
        d.set_item("n_enemies", b.n_enemies)?;
        d.set_item("obs_dim", s.obs_dim)?;
        d.set_item("state_dim", s.state_dim)?;
        d.set_item("n_actions", s.n_actions)?;
        d.set_item("episode_limit", s.episode_limit)?;
        Ok(d)
    }

    /// Starts a new episode in every copy, each from the next seed of its own stream.
    fn reset(&mut self, py: Python<'_>) -> PyResult<()> {
        let b = self.batch()?;
        py.detach(|| {
            (0..b.envs.len()).try_for_each(|i| {
                let seed = b.seed_streams[i].next_u64();
                b.reset_copy(i, seed)
            })
        })
        .map_err(py_err)
    }

    /// Restarts copy `i`'s seed stream from `seed` (what `VecSim(seed=...)` does for every copy).
    fn reseed(&mut self, i: usize, seed: u64) -> PyResult<()> {
        let b = self.batch()?;
        let n = b.envs.len();
        let stream = b.seed_streams.get_mut(i).ok_or_else(|| {
            PyValueError::new_err(format!("env copy {i} does not exist (n_envs = {n})"))
        })?;
        *stream = Rng::for_env(Rng::env_stream_seed(seed, i as u64));
        Ok(())
    }

    /// Starts copy `i` from exactly `seed` (an episode seed, not a stream seed).
    fn reset_copy_with(&mut self, py: Python<'_>, i: usize, seed: u64) -> PyResult<()> {
        let b = self.batch()?;
        if i >= b.envs.len() {
            return Err(PyValueError::new_err(format!(
                "env copy {i} does not exist (n_envs = {})",
                b.envs.len()
            )));
        }
        py.detach(|| b.reset_copy(i, seed)).map_err(py_err)
    }

    /// `actions`: int64 `[n_envs, n_agents]`, each available under the current mask. Returns `(reward,
    /// terminated, truncated, won, dead_allies, dead_enemies)`, each `[n_envs]`; `obs()`, `state()` and
    /// `avail()` then hold the next observation (with `auto_reset`, a finished copy's first observation
    /// of its next episode).
    #[allow(clippy::type_complexity)]
    fn step<'py>(
        &mut self,
        py: Python<'py>,
        actions: PyReadonlyArray2<'py, i64>,
    ) -> PyResult<(
        Bound<'py, PyArray1<f32>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<bool>>,
        Bound<'py, PyArray1<u32>>,
        Bound<'py, PyArray1<u32>>,
    )> {
        let b = self.batch()?;
        let shape = actions.shape();
        let per = b.spec.n_agents * b.spec.action_dims;
        if shape != [b.envs.len(), per] {
            return Err(PyValueError::new_err(format!(
                "actions must have shape (n_envs, n_agents) = ({}, {per}), got {shape:?}",
                b.envs.len()
            )));
        }
        for (dst, &a) in b.actions.iter_mut().zip(actions.as_array().iter()) {
            *dst = u32::try_from(a).map_err(|_| {
                PyValueError::new_err(format!(
                    "action {a} is out of range 0..{}",
                    b.spec.n_actions
                ))
            })?;
        }
        let mut out = StepOut::new(b.envs.len());
        py.detach(|| b.step_all(&mut out)).map_err(py_err)?;
        Ok((
            PyArray1::from_vec(py, out.reward),
            PyArray1::from_vec(py, out.terminated),
            PyArray1::from_vec(py, out.truncated),
            PyArray1::from_vec(py, out.won),
            PyArray1::from_vec(py, out.dead_allies),
            PyArray1::from_vec(py, out.dead_enemies),
        ))
    }

    /// float32 `[n_envs, n_agents, obs_dim]`, a copy.
    fn obs<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let b = self.lock()?;
        let s = &b.spec;
        let a = PyArray1::from_slice(py, &b.obs).reshape([b.envs.len(), s.n_agents, s.obs_dim])?;
        Ok(a.into_any())
    }

    /// float32 `[n_envs, state_dim]`, a copy.
    fn state<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let b = self.lock()?;
        let a = PyArray1::from_slice(py, &b.state).reshape([b.envs.len(), b.spec.state_dim])?;
        Ok(a.into_any())
    }

    /// int8 `[n_envs, n_agents, n_actions]`, 1 where the action is available; a copy.
    fn avail<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let b = self.lock()?;
        let s = &b.spec;
        let a =
            PyArray1::from_slice(py, &b.avail).reshape([b.envs.len(), s.n_agents, s.n_actions])?;
        Ok(a.into_any())
    }

    /// The environment's scripted policy (SMAC: attack the closest enemy; medivacs heal) for every copy,
    /// int64 `[n_envs, n_agents]`; an error where the environment has none.
    fn heuristic_actions<'py>(&mut self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        let b = self.batch()?;
        let per = b.spec.n_agents * b.spec.action_dims;
        let mut all = Vec::with_capacity(b.envs.len() * per);
        for env in b.envs.iter_mut() {
            let a = env.heuristic_actions().ok_or_else(|| {
                PyValueError::new_err(format!("'{}' has no scripted policy", b.spec.name))
            })?;
            all.extend(a.into_iter().map(i64::from));
        }
        Ok(PyArray1::from_vec(py, all)
            .reshape([b.envs.len(), per])?
            .into_any())
    }
}

fn smac_defaults(c: &SmacConfig) -> bool {
    let d = SmacConfig::default();
    c.reward_sparse == d.reward_sparse
        && c.reward_death_value == d.reward_death_value
        && c.reward_win == d.reward_win
        && c.reward_scale_rate == d.reward_scale_rate
}

/// Every name `VecSim` accepts (canonical spellings).
#[pyfunction]
fn map_names() -> Vec<String> {
    registry::known_envs()
}

/// The benchmark's baseline: env steps per second of `n_envs` copies stepped by a Rust loop (uniformly
/// random available actions drawn in Rust, auto-reset), for `seconds`.
#[pyfunction]
#[pyo3(signature = (name, n_envs, seconds, seed=0))]
fn rust_step_rate(
    py: Python<'_>,
    name: &str,
    n_envs: usize,
    seconds: f64,
    seed: u64,
) -> PyResult<f64> {
    let mut sim = VecSim::new(name, n_envs, seed, true, false, 10.0, 200.0, 20.0)?;
    let sim = sim.batch()?;
    py.detach(|| -> Result<f64, EnvError> {
        (0..n_envs).try_for_each(|i| {
            let s = sim.seed_streams[i].next_u64();
            sim.reset_copy(i, s)
        })?;
        let (n_agents, n_actions) = (sim.spec.n_agents, sim.spec.n_actions);
        let mut rng = Rng::for_env(seed ^ 0xA5A5);
        let mut out = StepOut::new(n_envs);
        let mut steps = 0usize;
        let t0 = Instant::now();
        while t0.elapsed().as_secs_f64() < seconds {
            for _ in 0..16 {
                for (k, act) in sim.actions.iter_mut().enumerate() {
                    let row = &sim.avail[k * n_actions..(k + 1) * n_actions];
                    let choices = row.iter().filter(|&&m| m == 1).count().max(1);
                    let pick = rng.below(choices);
                    *act = row
                        .iter()
                        .enumerate()
                        .filter(|(_, &m)| m == 1)
                        .nth(pick)
                        .map_or(0, |(a, _)| a as u32);
                }
                debug_assert_eq!(sim.actions.len(), n_envs * n_agents);
                sim.step_all(&mut out)?;
                steps += n_envs;
            }
        }
        Ok(steps as f64 / t0.elapsed().as_secs_f64())
    })
    .map_err(py_err)
}

/// The package's version (the Rust crate's).
#[pyfunction]
fn version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<VecSim>()?;
    m.add_function(wrap_pyfunction!(map_names, m)?)?;
    m.add_function(wrap_pyfunction!(rust_step_rate, m)?)?;
    m.add_function(wrap_pyfunction!(version, m)?)?;
    Ok(())
}
