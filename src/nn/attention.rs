//! Multi-head attention layers: GPT-style causal self-attention (fused qkv projection), cross-attention
//! (Perceiver: separate q and kv projections) and the post-norm Transformer encoder layer of the critic.
//!
//! `attend` is the one place that turns projected q, k, v into attention outputs, so a fused kernel can
//! replace the composition here without touching the layers.

use super::{Linear, LinearInit};
use crate::graph::params::ParamStore;
use crate::graph::{Graph, Result, Tensor};
use crate::rng::Rng;

/// Additive attention bias: 0 where a query may attend, `-1e9` where it may not.
pub const MASKED: f32 = -1e9;

/// Options for one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttendOpts {
    pub heads: usize,
    /// Additive bias broadcastable to `[B, H, Tq, Tk]` (causal and episode-segment masks).
    pub bias: Option<Tensor>,
    pub dropout: f32,
    /// `u32 [1]` seed for dropout (needed when `dropout > 0`).
    pub seed: Option<Tensor>,
}

/// `softmax(q k^T / sqrt(dh) + bias) v` per head; q `[B, Tq, H*dh]`, k and v `[B, Tk, H*dh]`.
pub fn attend(g: &mut Graph, q: Tensor, k: Tensor, v: Tensor, o: AttendOpts) -> Result<Tensor> {
    let (b, tq, c) = dims3(g, q)?;
    let tk = g.shape(k)[1];
    let h = o.heads;
    let dh = c / h;
    let split = |g: &mut Graph, x: Tensor, t: usize| -> Result<Tensor> {
        let x = g.reshape(x, &[b, t, h, dh])?;
        g.permute(x, &[0, 2, 1, 3])
    };
    let (qh, kh, vh) = (split(g, q, tq)?, split(g, k, tk)?, split(g, v, tk)?);
    let scores = g.matmul_t(qh, kh, false, true)?;
    let mut scores = g.scale(scores, 1.0 / (dh as f32).sqrt())?;
    if let Some(bias) = o.bias {
        scores = g.add(scores, bias)?;
    }
    let mut att = g.softmax(scores)?;
    if o.dropout > 0.0 {
        if let Some(seed) = o.seed {
            att = g.dropout(att, o.dropout, seed)?;
        }
    }
    let y = g.matmul(att, vh)?;
    let y = g.permute(y, &[0, 2, 1, 3])?;
    g.reshape(y, &[b, tq, c])
}

fn dims3(g: &Graph, x: Tensor) -> Result<(usize, usize, usize)> {
    match g.shape(x) {
        [b, t, c] => Ok((*b, *t, *c)),
        s => Err(crate::graph::GraphError::Shape(format!(
            "attention expects [B, T, C], got {s:?}"
        ))),
    }
}

/// GPT-2 style: one `C -> 3C` projection, heads, output projection.
#[derive(Clone, Debug)]
pub struct SelfAttention {
    pub qkv: Linear,
    pub proj: Linear,
    pub heads: usize,
}

impl SelfAttention {
    pub fn new(
        store: &mut ParamStore,
        rng: &mut Rng,
        name: &str,
        width: usize,
        heads: usize,
        init: LinearInit,
    ) -> Result<SelfAttention> {
        Ok(SelfAttention {
            qkv: Linear::new(
                store,
                rng,
                &format!("{name}.qkv"),
                width,
                3 * width,
                true,
                init,
            )?,
            proj: Linear::new(
                store,
                rng,
                &format!("{name}.proj"),
                width,
                width,
                true,
                init,
            )?,
            heads,
        })
    }

    pub fn forward(
        &self,
        g: &mut Graph,
        store: &ParamStore,
        x: Tensor,
        bias: Option<Tensor>,
        dropout: f32,
        seed: Option<Tensor>,
    ) -> Result<Tensor> {
        let c = self.qkv.in_dim;
        let qkv = self.qkv.forward(g, store, x)?;
        let q = g.slice(qkv, -1, 0, c)?;
        let k = g.slice(qkv, -1, c, c)?;
        let v = g.slice(qkv, -1, 2 * c, c)?;
        let y = attend(
            g,
            q,
            k,
            v,
            AttendOpts {
                heads: self.heads,
                bias,
                dropout,
                seed,
            },
        )?;
        self.proj.forward(g, store, y)
    }

    pub fn params(&self) -> Vec<crate::graph::ParamId> {
        [self.qkv.params(), self.proj.params()].concat()
    }
}

/// Perceiver-style attention: queries from one set, keys and values from another (bias-free q, kv).
#[derive(Clone, Debug)]
pub struct CrossAttention {
    pub to_q: Linear,
    pub to_kv: Linear,
    pub to_out: Linear,
    pub heads: usize,
    pub inner: usize,
}

impl CrossAttention {
    pub fn new(
        store: &mut ParamStore,
        rng: &mut Rng,
        name: &str,
        q_dim: usize,
        ctx_dim: usize,
        heads: usize,
        head_dim: usize,
    ) -> Result<CrossAttention> {
        let inner = heads * head_dim;
        Ok(CrossAttention {
            to_q: Linear::new(
                store,
                rng,
                &format!("{name}.to_q"),
                q_dim,
                inner,
                false,
                LinearInit::Default,
            )?,
            to_kv: Linear::new(
                store,
                rng,
                &format!("{name}.to_kv"),
                ctx_dim,
                2 * inner,
                false,
                LinearInit::Default,
            )?,
            to_out: Linear::new(
                store,
                rng,
                &format!("{name}.to_out"),
                inner,
                q_dim,
                true,
                LinearInit::Default,
            )?,
            heads,
            inner,
        })
    }

    pub fn forward(
        &self,
        g: &mut Graph,
        store: &ParamStore,
        x: Tensor,
        ctx: Tensor,
        dropout: f32,
        seed: Option<Tensor>,
    ) -> Result<Tensor> {
        let q = self.to_q.forward(g, store, x)?;
        let kv = self.to_kv.forward(g, store, ctx)?;
        let k = g.slice(kv, -1, 0, self.inner)?;
        let v = g.slice(kv, -1, self.inner, self.inner)?;
        let y = attend(
            g,
            q,
            k,
            v,
            AttendOpts {
                heads: self.heads,
                bias: None,
                dropout,
                seed,
            },
        )?;
        self.to_out.forward(g, store, y)
    }

    pub fn params(&self) -> Vec<crate::graph::ParamId> {
        [
            self.to_q.params(),
            self.to_kv.params(),
            self.to_out.params(),
        ]
        .concat()
    }
}

/// Sinusoidal position (or agent-index) encoding, `[n, dim]`, as in "Attention is all you need".
pub fn sinusoidal(n: usize, dim: usize) -> Vec<f32> {
    let mut out = vec![0.0; n * dim];
    for p in 0..n {
        for i in 0..dim / 2 {
            let f = (p as f64) / 10000f64.powf(2.0 * i as f64 / dim as f64);
            out[p * dim + 2 * i] = f.sin() as f32;
            out[p * dim + 2 * i + 1] = f.cos() as f32;
        }
    }
    out
}
