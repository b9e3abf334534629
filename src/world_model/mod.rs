//! The MARIE world model: a VQ-VAE tokenizer per agent observation, one shared GPT over each agent's
//! `[o_1..o_K, a, e]` token sequence, a Perceiver that aggregates all agents' step tokens into each
//! agent's `e`, and heads for next tokens, reward, discount and next available actions.

pub mod dynamics;
pub mod imagine;
pub mod reward;
pub mod tokenizer;
pub mod train;

use serde::{Deserialize, Serialize};

pub use dynamics::Dynamics;
pub use tokenizer::{ObsTokenizer, Tokenizer};

/// How the agents' step tokens are aggregated into `e`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Aggregation {
    /// N learned latents cross-attend to all agents' tokens (the paper's method).
    Perceiver,
    /// Plain self-attention over all N*(K+1) tokens, read at each agent's action token (FLOPs comparison).
    SelfAttention,
    /// No aggregation: `e` is a learned constant (the "without aggregation" ablation).
    None,
}

/// Reward head: regression or HL-Gauss two-hot over symlog bins.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RewardLoss {
    SmoothL1,
    HlGauss {
        bins: usize,
        low: f32,
        high: f32,
        sigma_bins: f32,
    },
}

/// How observations become tokens.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Tokenization {
    /// The VQ-VAE tokenizer (K tokens per observation, `codes` codes).
    Vq,
    /// One token per observation dimension, `codes` fixed-width bins over `[low, high]`.
    Bins { low: f32, high: f32 },
}

/// Every size the world model needs; defaults are the reference code's SMAC settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct WorldModelDims {
    pub n_agents: usize,
    pub obs_dim: usize,
    pub n_actions: usize,
    /// Observation tokens per agent per step (K).
    pub tokens: usize,
    /// Codebook size (obs vocabulary).
    pub codes: usize,
    pub code_dim: usize,
    pub tokenizer_hidden: usize,
    pub width: usize,
    pub layers: usize,
    pub heads: usize,
    pub mlp_mult: usize,
    pub dropout: f32,
    /// Steps of context the transformer sees (its position table covers `context_steps * (K + 2)`).
    pub context_steps: usize,
    pub perceiver_heads: usize,
    pub perceiver_head_dim: usize,
    pub perceiver_self_blocks: usize,
    /// GEGLU hidden size (the first projection is twice this).
    pub perceiver_ff_hidden: usize,
    pub aggregation: Aggregation,
    pub reward_loss: RewardLoss,
    pub head_hidden: usize,
    pub tokenization: Tokenization,
}

impl WorldModelDims {
    pub fn smac(n_agents: usize, obs_dim: usize, n_actions: usize) -> WorldModelDims {
        WorldModelDims {
            n_agents,
            obs_dim,
            n_actions,
            tokens: 16,
            codes: 512,
            code_dim: 128,
            tokenizer_hidden: 256,
            width: 256,
            layers: 10,
            heads: 4,
            mlp_mult: 4,
            dropout: 0.1,
            context_steps: 15,
            perceiver_heads: 8,
            perceiver_head_dim: 64,
            perceiver_self_blocks: 2,
            perceiver_ff_hidden: 1024,
            aggregation: Aggregation::Perceiver,
            reward_loss: RewardLoss::SmoothL1,
            head_hidden: 256,
            tokenization: Tokenization::Vq,
        }
    }

    /// Tokens per agent per step: K observation tokens, the action, the aggregated token.
    pub fn step_tokens(&self) -> usize {
        self.tokens + 2
    }
}

/// Parameter counts per component, as `marie-gpu info --model` prints them.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ParamCounts {
    pub tokenizer: usize,
    pub embeddings: usize,
    pub transformer: usize,
    pub perceiver: usize,
    pub heads: usize,
    pub actor: usize,
    pub critic: usize,
    pub total_params: usize,
    pub total_mib_f32: f64,
}

/// Builds every component at the given sizes in a fresh store and counts its weights.
pub fn count_params(
    wm: &WorldModelDims,
    agent: &crate::agent::AgentDims,
) -> crate::graph::Result<ParamCounts> {
    let mut store = crate::graph::ParamStore::new();
    let mut rng = crate::rng::Rng::new(0);
    ObsTokenizer::new(&mut store, &mut rng, wm)?;
    Dynamics::new(&mut store, &mut rng, wm)?;
    crate::agent::Actor::new(&mut store, &mut rng, agent)?;
    crate::agent::Critic::new(&mut store, &mut rng, agent)?;
    let c = |p: &str| store.count_under(p);
    let embeddings = c("wm.obs_emb") + c("wm.act_emb") + c("wm.pos_emb");
    let mut pc = ParamCounts {
        tokenizer: c("tokenizer."),
        embeddings,
        transformer: c("wm.") - embeddings,
        perceiver: c("perceiver."),
        heads: c("heads."),
        actor: c("actor."),
        critic: c("critic."),
        ..Default::default()
    };
    pc.total_params = pc.tokenizer
        + pc.embeddings
        + pc.transformer
        + pc.perceiver
        + pc.heads
        + pc.actor
        + pc.critic;
    pc.total_mib_f32 = pc.total_params as f64 * 4.0 / (1024.0 * 1024.0);
    Ok(pc)
}
