//! The actor acting on real observations (through the tokenizer's reconstructions for MARIE), shared by
//! collection, evaluation, `render --checkpoint` and MAPPO's recomputed old log-probs.

use crate::agent::act::HeadValues;
use crate::agent::{Actor, AgentDims};
use crate::graph::params::ParamStore;
use crate::graph::{Device, Executor, Graph, Tensor};
use crate::rng::Rng;
use crate::train::error::Result;
use crate::world_model::ObsTokenizer;

/// The actor acting on (reconstructed) observations: `obs [N, od]`, `prev [N, (F-1)*od]` (earlier
/// reconstructions, oldest first), `avail [N, A]` -> the head's outputs (masked logits `[N, D, A]`, or
/// Gaussian means `[N, D]` and stds `[D]`: `ActionDist::head`) and the reconstruction.
pub struct PolicyGraph {
    exe: Executor,
    head: Vec<Tensor>,
    recon: Tensor,
    ad: AgentDims,
}

/// One acting step's outputs, before sampling.
pub struct Acted {
    /// The head's values (see [`HeadValues::new`]).
    pub head: Vec<Vec<f32>>,
    /// The reconstructed observation `[N, od]` (the observation itself without a tokenizer).
    pub recon: Vec<f32>,
}

impl Acted {
    /// The first non-finite output, if any (a diverged policy or world model).
    pub fn non_finite(&self) -> Option<f32> {
        self.head
            .iter()
            .flatten()
            .chain(&self.recon)
            .copied()
            .find(|v| !v.is_finite())
    }
}

impl PolicyGraph {
    /// `tok`: the tokenizer whose reconstructions the actor sees (MARIE), or none (raw observations).
    pub fn build(
        device: &Device,
        store: &ParamStore,
        tok: Option<&ObsTokenizer>,
        actor: &Actor,
        ad: &AgentDims,
        clamp: bool,
    ) -> Result<PolicyGraph> {
        let (n, od, f) = (ad.n_agents, ad.obs_dim, ad.frame_stack);
        let mut g = Graph::new();
        let obs = g.input_f32("obs", &[n, od])?;
        let avail = g.input_f32("avail", &[n, ad.n_actions])?;
        let recon = match tok {
            Some(t) => {
                let toks = t.tokenize(&mut g, store, obs)?;
                t.decode_tokens(&mut g, store, toks, clamp)?
            }
            None => g.affine(obs, 1.0, 0.0)?,
        };
        let stack = if f > 1 {
            let prev = g.input_f32("prev", &[n, (f - 1) * od])?;
            g.concat(&[prev, recon], 1)?
        } else {
            recon
        };
        let head = actor.dist(&mut g, store, stack, avail)?.head();
        let mut outs = head.clone();
        outs.push(recon);
        let exe = Executor::compile(device, &g, store, &outs)?;
        Ok(PolicyGraph {
            exe,
            head,
            recon,
            ad: ad.clone(),
        })
    }

    /// Runs the graph on one step; `prev` is read only when frames are stacked.
    pub fn run(&self, obs: &[f32], avail: &[f32], prev: &[f32]) -> Result<Acted> {
        let x = &self.exe;
        x.set_input_f32("obs", obs)?;
        x.set_input_f32("avail", avail)?;
        if self.ad.frame_stack > 1 {
            x.set_input_f32("prev", prev)?;
        }
        x.run()?;
        let mut outs = self.head.clone();
        outs.push(self.recon);
        let mut head = x.read(&outs)?;
        let recon = head.pop().unwrap();
        Ok(Acted { head, recon })
    }

    /// Samples actions from `acted` (or takes the greedy ones) with each agent's log-probability of its
    /// actions (summed over its action tokens, in f64, under the acting head: masked logits or the Gaussian
    /// density at the binned action's level), the quantity PPO's graph computes for the same policy
    /// (`Actor::log_prob_entropy`). Advances `prev` past the step.
    pub fn sample(
        &self,
        acted: &Acted,
        avail: &[f32],
        prev: &mut Vec<f32>,
        greedy: bool,
        rng: &mut Rng,
    ) -> (Vec<u32>, Vec<f32>) {
        let (n, od, a, f, dims) = (
            self.ad.n_agents,
            self.ad.obs_dim,
            self.ad.n_actions,
            self.ad.frame_stack,
            self.ad.action_dims,
        );
        let head = HeadValues::new(self.ad.policy, &acted.head);
        let (acts, _) = head.sample(avail, a, dims, greedy, rng);
        let logp = agent_log_probs(&head, avail, a, dims, &acts);
        if f > 1 {
            let mut next = Vec::with_capacity(prev.len());
            for ag in 0..n {
                let row = &prev[ag * (f - 1) * od..(ag + 1) * (f - 1) * od];
                next.extend_from_slice(&row[od..]);
                next.extend_from_slice(&acted.recon[ag * od..(ag + 1) * od]);
            }
            *prev = next;
        }
        (acts, logp)
    }

    /// Per-agent log-probabilities (summed over the agent's action tokens) of `acts [samples, N*D]` on
    /// stacked observations `obs [samples, N, F*od]`, recomputed step by step. Equal to `sample`'s for the
    /// same parameters.
    pub fn log_probs(&self, obs: &[f32], avail: &[f32], acts: &[u32]) -> Result<Vec<f32>> {
        let (n, a, od, f, dims) = (
            self.ad.n_agents,
            self.ad.n_actions,
            self.ad.obs_dim,
            self.ad.frame_stack,
            self.ad.action_dims,
        );
        let inp = self.ad.input_dim();
        let mut out = Vec::with_capacity(acts.len() / dims);
        for k in 0..acts.len() / (n * dims) {
            let row = &obs[k * n * inp..(k + 1) * n * inp];
            let mut cur = Vec::with_capacity(n * od);
            let mut prev = Vec::with_capacity(n * (f - 1) * od);
            for ag in 0..n {
                let r = &row[ag * inp..(ag + 1) * inp];
                prev.extend_from_slice(&r[..(f - 1) * od]);
                cur.extend_from_slice(&r[(f - 1) * od..]);
            }
            let step_avail = &avail[k * n * a..(k + 1) * n * a];
            let x = &self.exe;
            x.set_input_f32("obs", &cur)?;
            x.set_input_f32("avail", step_avail)?;
            if f > 1 {
                x.set_input_f32("prev", &prev)?;
            }
            x.run()?;
            let head = x.read(&self.head)?;
            let step_acts = &acts[k * n * dims..(k + 1) * n * dims];
            let head = HeadValues::new(self.ad.policy, &head);
            out.extend(agent_log_probs(&head, step_avail, a, dims, step_acts));
        }
        Ok(out)
    }

    /// Zeroed frame history for an episode start.
    pub fn fresh_history(&self) -> Vec<f32> {
        vec![0.0; self.ad.n_agents * (self.ad.frame_stack - 1) * self.ad.obs_dim]
    }

    /// The stacked input `[N, F * od]` after a step: each agent's `prev` row (advanced past the step)
    /// followed by its next observation.
    pub fn stack_next(&self, prev: &[f32], next_obs: &[f32]) -> Vec<f32> {
        let (n, od, f) = (self.ad.n_agents, self.ad.obs_dim, self.ad.frame_stack);
        let p = (f - 1) * od;
        let mut out = Vec::with_capacity(n * f * od);
        for ag in 0..n {
            out.extend_from_slice(&prev[ag * p..(ag + 1) * p]);
            out.extend_from_slice(&next_obs[ag * od..(ag + 1) * od]);
        }
        out
    }
}

/// Per-agent log-probabilities of `acts [rows * D]`: each agent's token log-probs summed in f64.
fn agent_log_probs(
    head: &HeadValues,
    avail: &[f32],
    a: usize,
    dims: usize,
    acts: &[u32],
) -> Vec<f32> {
    let logp = head.token_log_probs(avail, a, dims, acts);
    logp.chunks(dims)
        .map(|c| c.iter().sum::<f64>() as f32)
        .collect()
}
