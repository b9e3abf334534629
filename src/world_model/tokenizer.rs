//! VQ-VAE tokenizer: MLP encoder to K code vectors, nearest-code quantization against an EMA codebook,
//! MLP decoder back to the observation.

use super::WorldModelDims;
use crate::graph::params::{ParamId, ParamStore};
use crate::graph::{Graph, Meta, Result, Tensor};
use crate::nn::{Activation, LinearInit, Mlp};
use crate::rng::Rng;

#[derive(Clone, Debug)]
pub struct Tokenizer {
    pub encoder: Mlp,
    pub decoder: Mlp,
    /// `[codes, code_dim]`, updated by EMA (not by the optimizer).
    pub codebook: ParamId,
    pub ema_cluster_size: ParamId,
    pub ema_embed_sum: ParamId,
    pub tokens: usize,
    pub codes: usize,
    pub code_dim: usize,
    pub obs_dim: usize,
}

impl Tokenizer {
    pub fn new(store: &mut ParamStore, rng: &mut Rng, d: &WorldModelDims) -> Result<Tokenizer> {
        let h = d.tokenizer_hidden;
        let z = d.tokens * d.code_dim;
        let encoder = Mlp::new(
            store,
            rng,
            "tokenizer.encoder",
            &[d.obs_dim, h, h, z],
            Activation::Gelu,
            LinearInit::Default,
        )?;
        let decoder = Mlp::new(
            store,
            rng,
            "tokenizer.decoder",
            &[z, h, h, d.obs_dim],
            Activation::Gelu,
            LinearInit::Default,
        )?;
        // Kaiming-uniform codebook (the reference), mirrored into the EMA sum with unit cluster sizes.
        let bound = (3.0f64 / d.code_dim as f64).sqrt();
        let init: Vec<f32> = (0..d.codes * d.code_dim)
            .map(|_| rng.uniform_range(-bound, bound) as f32)
            .collect();
        let codebook = store.add_state(
            "tokenizer.codebook",
            Meta::f32(&[d.codes, d.code_dim]),
            Some(bytemuck::cast_slice(&init).to_vec()),
        )?;
        let ones = vec![1.0f32; d.codes];
        let ema_cluster_size = store.add_state(
            "tokenizer.ema_cluster_size",
            Meta::f32(&[d.codes]),
            Some(bytemuck::cast_slice(&ones).to_vec()),
        )?;
        let ema_embed_sum = store.add_state(
            "tokenizer.ema_embed_sum",
            Meta::f32(&[d.codes, d.code_dim]),
            Some(bytemuck::cast_slice(&init).to_vec()),
        )?;
        Ok(Tokenizer {
            encoder,
            decoder,
            codebook,
            ema_cluster_size,
            ema_embed_sum,
            tokens: d.tokens,
            codes: d.codes,
            code_dim: d.code_dim,
            obs_dim: d.obs_dim,
        })
    }

    /// Continuous code vectors `[rows, K, code_dim]` for observations `[rows, obs_dim]`.
    pub fn encode(&self, g: &mut Graph, store: &ParamStore, obs: Tensor) -> Result<Tensor> {
        let rows = g.shape(obs)[0];
        let z = self.encoder.forward(g, store, obs)?;
        g.reshape(z, &[rows, self.tokens, self.code_dim])
    }

    /// Observations `[rows, obs_dim]` from code vectors `[rows, K, code_dim]`.
    pub fn decode(&self, g: &mut Graph, store: &ParamStore, codes: Tensor) -> Result<Tensor> {
        let rows = g.shape(codes)[0];
        let z = g.reshape(codes, &[rows, self.tokens * self.code_dim])?;
        self.decoder.forward(g, store, z)
    }

    pub fn params(&self) -> Vec<ParamId> {
        [self.encoder.params(), self.decoder.params()].concat()
    }
}
