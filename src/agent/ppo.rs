//! PPO on a batch of (imagined or real) experience: one graph that gathers a minibatch by index, runs the
//! actor and critic, computes the clipped surrogate, entropy bonus and value loss, and updates both
//! networks with their own Adam optimizers. Returns and advantages come from `lambda_returns`.

use std::sync::Arc;

use super::{Actor, AgentDims, Critic};
use crate::gpu::Gpu;
use crate::graph::ops::optim::AdamWConfig;
use crate::graph::params::ParamStore;
use crate::graph::{DType, GpuExecutor, Graph, Result, Tensor};

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PpoConfig {
    pub gamma: f32,
    pub lambda: f32,
    pub clip: f32,
    pub entropy_coef: f32,
    pub value_coef: f32,
    pub epochs: usize,
    pub minibatches: usize,
    pub lr: f32,
    pub weight_decay: f32,
    pub max_grad_norm: f32,
}

impl Default for PpoConfig {
    fn default() -> Self {
        // The MARIE reference's SMAC settings.
        PpoConfig {
            gamma: 0.99,
            lambda: 0.95,
            clip: 0.2,
            entropy_coef: 0.001,
            value_coef: 0.5,
            epochs: 5,
            minibatches: 5,
            lr: 5e-4,
            weight_decay: 1e-5,
            max_grad_norm: 100.0,
        }
    }
}

/// `R_t = r_t + gamma d_t ((1 - lambda) V_{t+1} + lambda R_{t+1})`, `R_H = V_H`, per stream, in f64.
/// `rewards`, `discounts`: `[H][S]`; `values`: `[H+1][S]`. Returns `[H][S]`.
pub fn lambda_returns(
    rewards: &[f32],
    discounts: &[f32],
    values: &[f32],
    h: usize,
    s: usize,
    gamma: f32,
    lambda: f32,
) -> Vec<f32> {
    let (g, l) = (gamma as f64, lambda as f64);
    let mut out = vec![0f32; h * s];
    for j in 0..s {
        let mut next = values[h * s + j] as f64;
        for t in (0..h).rev() {
            let v1 = values[(t + 1) * s + j] as f64;
            let r = rewards[t * s + j] as f64
                + g * discounts[t * s + j] as f64 * ((1.0 - l) * v1 + l * next);
            out[t * s + j] = r as f32;
            next = r;
        }
    }
    out
}

/// Normalises advantages over the whole batch: `(a - mean) / (std + 1e-4)` (the reference's epsilon).
pub fn normalize(adv: &mut [f32]) {
    let n = adv.len().max(1) as f64;
    let mean = adv.iter().map(|&x| x as f64).sum::<f64>() / n;
    let var = adv.iter().map(|&x| (x as f64 - mean).powi(2)).sum::<f64>() / n;
    let std = var.sqrt();
    for a in adv.iter_mut() {
        *a = ((*a as f64 - mean) / (std + 1e-4)) as f32;
    }
}

/// Scalars a PPO update reports, in this order.
pub const PPO_STATS: [&str; 6] = [
    "losses/policy_loss",
    "losses/value_loss",
    "losses/entropy",
    "losses/approx_kl",
    "losses/clipfrac",
    "losses/explained_variance",
];

/// The compiled PPO minibatch step. Inputs (whole batch of `samples` rows, each row one time step of all
/// agents): `obs [samples, N, in]`, `avail [samples, N, A]`, `actions u32 [samples, N]`,
/// `old_logp [samples, N]`, `advantages [samples, N]`, `returns [samples, N]`; and per step `perm u32 [mb]`.
pub struct PpoStep {
    pub exe: GpuExecutor,
    pub stats: Vec<Tensor>,
    pub samples: usize,
    pub minibatch: usize,
}

impl PpoStep {
    pub fn build(
        gpu: &Arc<Gpu>,
        store: &mut ParamStore,
        actor: &Actor,
        critic: &Critic,
        d: &AgentDims,
        samples: usize,
        cfg: &PpoConfig,
    ) -> Result<PpoStep> {
        let mb = (samples / cfg.minibatches.max(1)).max(1);
        let (n, a, inp) = (d.n_agents, d.n_actions, d.input_dim());
        let mut g = Graph::new();
        let obs = g.input_f32("obs", &[samples, n * inp])?;
        let avail = g.input_f32("avail", &[samples, n * a])?;
        let actions = g.input("actions", &[samples, n], DType::U32)?;
        let old_logp = g.input_f32("old_logp", &[samples, n])?;
        let adv = g.input_f32("advantages", &[samples, n])?;
        let ret = g.input_f32("returns", &[samples, n])?;
        let perm = g.input("perm", &[mb], DType::U32)?;
        // The minibatch: rows of the whole batch picked by `perm` (a fresh permutation slice per step).
        let obs_m = g.gather_rows(obs, perm)?;
        let obs_m = g.reshape(obs_m, &[mb, n, inp])?;
        let avail_m = g.gather_rows(avail, perm)?;
        let avail_m = g.reshape(avail_m, &[mb, n, a])?;
        let old_m = g.gather_rows(old_logp, perm)?;
        let adv_m = g.gather_rows(adv, perm)?;
        let ret_m = g.gather_rows(ret, perm)?;
        let act_m = g.gather_rows_u32(actions, perm)?;

        let logits = actor.logits(&mut g, store, obs_m, avail_m)?; // [mb, N, A]
        let ones = g.full(&[mb, n], 1.0)?;
        let nll = g.cross_entropy(logits, act_m, ones)?;
        let logp = g.neg(nll)?;
        let lsm = g.log_softmax(logits)?;
        let p = g.softmax(logits)?;
        let plogp = g.mul(p, lsm)?;
        let neg_ent = g.sum_axis(plogp, -1, false)?; // [mb, N]
        let entropy = g.neg(neg_ent)?;
        let entropy_mean = g.mean_all(entropy)?;

        let diff = g.sub(logp, old_m)?;
        let ratio = g.exp(diff)?;
        let s1 = g.mul(ratio, adv_m)?;
        let clipped = g.clamp(ratio, 1.0 - cfg.clip, 1.0 + cfg.clip)?;
        let s2 = g.mul(clipped, adv_m)?;
        let surr = g.minimum(s1, s2)?;
        let surr_mean = g.mean_all(surr)?;
        let policy_loss = g.neg(surr_mean)?;
        let ent_term = g.scale(entropy_mean, -cfg.entropy_coef)?;
        let actor_loss = g.add(policy_loss, ent_term)?;

        let values = critic.values(&mut g, store, obs_m)?; // [mb, N]
        let verr = g.squared_error(values, ret_m)?;
        let vmean = g.mean_all(verr)?;
        let value_loss = g.scale(vmean, cfg.value_coef)?;

        // Statistics, all reduced on the GPU.
        let ratio_m1 = g.affine(ratio, 1.0, -1.0)?;
        let kl = g.sub(ratio_m1, diff)?;
        let approx_kl = g.mean_all(kl)?;
        let dev = g.abs(ratio_m1)?;
        let over = g.affine(dev, 1.0, -cfg.clip)?;
        let over = g.stop_gradient(over)?;
        let clip_ind = g.step(over)?;
        let clipfrac = g.mean_all(clip_ind)?;
        let ev = explained_variance(&mut g, values, ret_m)?;

        let ap = crate::nn::param_values(&mut g, store, &actor.params());
        let cp = crate::nn::param_values(&mut g, store, &critic.params());
        let ag = g.backward(actor_loss, &ap)?;
        let cg = g.backward(value_loss, &cp)?;
        let opt = AdamWConfig {
            lr: cfg.lr,
            weight_decay: cfg.weight_decay,
            max_grad_norm: Some(cfg.max_grad_norm),
            eps: 1e-5,
            ..Default::default()
        };
        g.adamw(store, "actor_opt", &ap, &ag, &opt)?;
        g.adamw(store, "critic_opt", &cp, &cg, &opt)?;
        let stats = vec![policy_loss, vmean, entropy_mean, approx_kl, clipfrac, ev];
        let exe = GpuExecutor::compile(gpu, &g, store, &stats)?;
        Ok(PpoStep {
            exe,
            stats,
            samples,
            minibatch: mb,
        })
    }
}

/// `1 - Var(returns - values) / Var(returns)`, as a `[1]` tensor (no gradient).
fn explained_variance(g: &mut Graph, values: Tensor, returns: Tensor) -> Result<Tensor> {
    let v = g.stop_gradient(values)?;
    let resid = g.sub(returns, v)?;
    let var = |g: &mut Graph, x: Tensor| -> Result<Tensor> {
        let m = g.mean_all(x)?;
        let c = g.sub(x, m)?;
        let c2 = g.square(c)?;
        g.mean_all(c2)
    };
    let vr = var(g, resid)?;
    let vy = var(g, returns)?;
    let eps = g.scalar(1e-8)?;
    let vy = g.add(vy, eps)?;
    let frac = g.div(vr, vy)?;
    g.affine(frac, -1.0, 1.0)
}
