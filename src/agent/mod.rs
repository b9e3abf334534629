//! MAPPO-style behaviour: an actor on stacked decoded observations and a critic with attention across
//! agents; both are trained with PPO on imagined rollouts.

pub mod act;
pub mod ppo;

use crate::graph::params::{ParamId, ParamStore};
use crate::graph::{Graph, Result, Tensor};
use crate::nn::attention::sinusoidal;
use crate::nn::blocks::EncoderLayer;
use crate::nn::{Activation, Linear, LinearInit, Mlp};
use crate::rng::Rng;

/// Sizes of the actor and critic.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct AgentDims {
    pub n_agents: usize,
    pub obs_dim: usize,
    pub n_actions: usize,
    pub frame_stack: usize,
    pub actor_hidden: Vec<usize>,
    pub critic_width: usize,
    pub critic_heads: usize,
}

impl AgentDims {
    pub fn smac(n_agents: usize, obs_dim: usize, n_actions: usize) -> AgentDims {
        AgentDims {
            n_agents,
            obs_dim,
            n_actions,
            frame_stack: 5,
            actor_hidden: vec![256, 256],
            critic_width: 256,
            critic_heads: 8,
        }
    }
    pub fn input_dim(&self) -> usize {
        self.obs_dim * self.frame_stack
    }
}

/// Masked categorical policy over one discrete action per agent.
#[derive(Clone, Debug)]
pub struct Actor {
    pub mlp: Mlp,
    pub n_actions: usize,
}

impl Actor {
    pub fn new(store: &mut ParamStore, rng: &mut Rng, d: &AgentDims) -> Result<Actor> {
        let mut dims = vec![d.input_dim()];
        dims.extend(&d.actor_hidden);
        dims.push(d.n_actions);
        let mut mlp = Mlp::new(
            store,
            rng,
            "actor",
            &dims,
            Activation::Relu,
            LinearInit::Orthogonal(2f32.sqrt()),
        )?;
        // A small output gain keeps the initial policy close to uniform (MAPPO's 0.01).
        let last = mlp.layers.last_mut().unwrap();
        let w = store
            .host_f32(last.w)
            .iter()
            .map(|x| x * 0.01 / 2f32.sqrt())
            .collect::<Vec<_>>();
        store.set_f32(last.w, &w)?;
        Ok(Actor {
            mlp,
            n_actions: d.n_actions,
        })
    }

    /// Masked logits `[.., A]`: unavailable actions get -1e10 (the reference's masking).
    pub fn logits(
        &self,
        g: &mut Graph,
        store: &ParamStore,
        obs_stack: Tensor,
        avail: Tensor,
    ) -> Result<Tensor> {
        let l = self.mlp.forward(g, store, obs_stack)?;
        let penalty = g.affine(avail, 1e10, -1e10)?;
        g.add(l, penalty)
    }

    pub fn params(&self) -> Vec<ParamId> {
        self.mlp.params()
    }
}

/// Per-agent values from all agents' inputs: Linear + ReLU, agent-index encoding, one encoder layer
/// across agents, then an MLP to one value.
#[derive(Clone, Debug)]
pub struct Critic {
    pub input: Linear,
    pub encoder: EncoderLayer,
    pub hidden: Linear,
    pub out: Linear,
    pub n_agents: usize,
    pub width: usize,
}

impl Critic {
    pub fn new(store: &mut ParamStore, rng: &mut Rng, d: &AgentDims) -> Result<Critic> {
        let w = d.critic_width;
        Ok(Critic {
            input: Linear::new(
                store,
                rng,
                "critic.input",
                d.input_dim(),
                w,
                true,
                LinearInit::Default,
            )?,
            encoder: EncoderLayer::new(store, rng, "critic.encoder", w, d.critic_heads, w)?,
            hidden: Linear::new(store, rng, "critic.hidden", w, w, true, LinearInit::Default)?,
            out: Linear::new(store, rng, "critic.out", w, 1, true, LinearInit::Default)?,
            n_agents: d.n_agents,
            width: w,
        })
    }

    /// Values `[S, N]` from inputs `[S, N, in]`.
    pub fn values(&self, g: &mut Graph, store: &ParamStore, x: Tensor) -> Result<Tensor> {
        let (s, n) = (g.shape(x)[0], g.shape(x)[1]);
        let h = self.input.forward(g, store, x)?;
        let h = g.relu(h)?;
        let ids = g.constant_f32(&[n, self.width], &sinusoidal(n, self.width))?;
        let h = g.add(h, ids)?;
        let h = self.encoder.forward(g, store, h)?;
        let h = g.relu(h)?;
        let h = self.hidden.forward(g, store, h)?;
        let h = g.relu(h)?;
        let v = self.out.forward(g, store, h)?;
        g.reshape(v, &[s, n])
    }

    pub fn params(&self) -> Vec<ParamId> {
        [
            self.input.params(),
            self.encoder.params(),
            self.hidden.params(),
            self.out.params(),
        ]
        .concat()
    }
}
