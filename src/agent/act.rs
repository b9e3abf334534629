//! Acting in a real environment: the actor (and critic) on a batch of stacked observations, logits read
//! back once per step, actions sampled on the host from the masked categorical.

use std::sync::Arc;

use super::{Actor, AgentDims, Critic};
use crate::gpu::Gpu;
use crate::graph::params::ParamStore;
use crate::graph::{GpuExecutor, Graph, Result, Tensor};
use crate::rng::Rng;

/// Actor logits and critic values for `envs` environments at once. Inputs `obs [envs, N, in]`,
/// `avail [envs, N, A]`; logits `[envs, N, D, A]`.
pub struct ActGraph {
    pub exe: GpuExecutor,
    pub logits: Tensor,
    pub values: Tensor,
    pub envs: usize,
}

impl ActGraph {
    pub fn build(
        gpu: &Arc<Gpu>,
        store: &ParamStore,
        actor: &Actor,
        critic: &Critic,
        d: &AgentDims,
        envs: usize,
    ) -> Result<ActGraph> {
        let mut g = Graph::new();
        let obs = g.input_f32("obs", &[envs, d.n_agents, d.input_dim()])?;
        let avail = g.input_f32("avail", &[envs, d.n_agents, d.n_actions])?;
        let logits = actor.logits(&mut g, store, obs, avail)?;
        let values = critic.values(&mut g, store, obs)?;
        let exe = GpuExecutor::compile(gpu, &g, store, &[logits, values])?;
        Ok(ActGraph {
            exe,
            logits,
            values,
            envs,
        })
    }

    /// Logits `[envs * N * D * A]` and values `[envs * N]`.
    pub fn run(&self, obs: &[f32], avail: &[f32]) -> Result<(Vec<f32>, Vec<f32>)> {
        self.exe.set_input_f32("obs", obs)?;
        self.exe.set_input_f32("avail", avail)?;
        self.exe.run()?;
        let mut out = self.exe.read(&[self.logits, self.values])?;
        let v = out.pop().unwrap();
        Ok((out.pop().unwrap(), v))
    }
}

/// Each agent's mask `[rows, A]` repeated for its `dims` action tokens: `[rows * dims, A]`, aligned with
/// logits `[rows, dims, A]`.
pub fn token_masks(avail: &[f32], a: usize, dims: usize) -> Vec<f32> {
    avail
        .chunks(a)
        .flat_map(|m| std::iter::repeat_n(m, dims).flatten().copied())
        .collect()
}

/// `log sum exp` of a row's available logits, in f64; `None` when nothing is available.
pub fn masked_logsumexp(logits: &[f32], avail: &[f32]) -> Option<f64> {
    let max = logits
        .iter()
        .zip(avail)
        .filter(|(_, &m)| m > 0.5)
        .map(|(&x, _)| x as f64)
        .fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return None;
    }
    Some(
        max + logits
            .iter()
            .zip(avail)
            .filter(|(_, &m)| m > 0.5)
            .map(|(&x, _)| (x as f64 - max).exp())
            .sum::<f64>()
            .ln(),
    )
}

/// Samples one action per row of masked logits `[rows, A]` (or takes the argmax when `greedy`); returns the
/// actions and their log-probabilities. Rows with no available action pick 0.
pub fn sample_actions(
    logits: &[f32],
    avail: &[f32],
    a: usize,
    greedy: bool,
    rng: &mut Rng,
) -> (Vec<u32>, Vec<f32>) {
    let rows = logits.len() / a;
    let mut acts = Vec::with_capacity(rows);
    let mut logps = Vec::with_capacity(rows);
    for r in 0..rows {
        let l = &logits[r * a..(r + 1) * a];
        let m = &avail[r * a..(r + 1) * a];
        let Some(lse) = masked_logsumexp(l, m) else {
            acts.push(0);
            logps.push(0.0);
            continue;
        };
        let choice = if greedy {
            (0..a)
                .filter(|&j| m[j] > 0.5)
                .max_by(|&i, &j| l[i].partial_cmp(&l[j]).unwrap().then(j.cmp(&i)))
                .unwrap()
        } else {
            let u = rng.uniform();
            let mut acc = 0.0;
            let mut pick = None;
            for j in 0..a {
                if m[j] > 0.5 {
                    acc += (l[j] as f64 - lse).exp();
                    pick = Some(j);
                    if u < acc {
                        break;
                    }
                }
            }
            pick.unwrap()
        };
        acts.push(choice as u32);
        logps.push((l[choice] as f64 - lse) as f32);
    }
    (acts, logps)
}

/// Keeps the last `k` observations per agent, oldest first, zero-filled at episode start.
#[derive(Clone, Debug)]
pub struct FrameStack {
    pub k: usize,
    pub n_agents: usize,
    pub obs_dim: usize,
    frames: Vec<f32>,
}

impl FrameStack {
    pub fn new(k: usize, n_agents: usize, obs_dim: usize) -> FrameStack {
        FrameStack {
            k,
            n_agents,
            obs_dim,
            frames: vec![0.0; k * n_agents * obs_dim],
        }
    }
    pub fn reset(&mut self) {
        self.frames.iter_mut().for_each(|x| *x = 0.0);
    }
    /// Pushes `obs [N, obs_dim]` as the newest frame.
    pub fn push(&mut self, obs: &[f32]) {
        let f = self.n_agents * self.obs_dim;
        self.frames.copy_within(f.., 0);
        let k = self.k;
        self.frames[(k - 1) * f..].copy_from_slice(obs);
    }
    /// `[N, k * obs_dim]`: per agent, frames oldest to newest.
    pub fn stacked(&self) -> Vec<f32> {
        let (n, d, k) = (self.n_agents, self.obs_dim, self.k);
        let mut out = Vec::with_capacity(n * k * d);
        for a in 0..n {
            for t in 0..k {
                out.extend_from_slice(&self.frames[t * n * d + a * d..t * n * d + (a + 1) * d]);
            }
        }
        out
    }
}
