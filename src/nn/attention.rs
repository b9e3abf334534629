//! Multi-head attention layers: GPT-style causal self-attention (fused qkv projection), cross-attention
//! (Perceiver: separate q and kv projections) and the post-norm Transformer encoder layer of the critic.
//!
//! `attend` is the one place that turns projected q, k, v into attention outputs, so a fused kernel can
//! replace the composition here without touching the layers.

use super::{Dropout, Linear, LinearInit};
use crate::graph::params::ParamStore;
use crate::graph::{Graph, Result, Tensor};
use crate::rng::Rng;

/// Options for one attention call.
#[derive(Clone, Copy, Debug)]
pub struct AttendOpts {
    pub heads: usize,
    /// Query i sees key j only if j <= i.
    pub causal: bool,
    /// `u32 [B, T]` segment ids: with `causal`, tokens see only their own segment (episode).
    pub seg: Option<Tensor>,
    /// Dropout on the attention probabilities (minGPT's `attn_pdrop`); `Dropout::OFF` for inference.
    pub drop: Dropout,
}

/// `dropout(softmax(q k^T / sqrt(dh) [masked])) v` per head with the fused kernels; q `[B, Tq, H*dh]`,
/// k and v `[B, Tk, H*dh]`. The kernels drop probabilities with a mask regenerated from the seed in the
/// backward (no T x T matrix); with `Dropout::OFF` (or p = 0) they are the plain kernels.
pub fn attend(g: &mut Graph, q: Tensor, k: Tensor, v: Tensor, o: AttendOpts) -> Result<Tensor> {
    dims3(g, q)?;
    let dropout = o.drop.seed.map(|seed| (o.drop.p, seed));
    let seg = if o.causal { o.seg } else { None };
    Ok(g.attention_full(q, k, v, o.heads, o.causal, seg, dropout)?
        .0)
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

    /// Self-attention over `x [B, T, C]`: causal (optionally within segments `seg u32 [B, T]`) or full;
    /// `drop` acts on the attention probabilities.
    pub fn forward(
        &self,
        g: &mut Graph,
        store: &ParamStore,
        x: Tensor,
        causal: bool,
        seg: Option<Tensor>,
        drop: Dropout,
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
                causal,
                seg,
                drop,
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

    /// Queries from `x`, keys and values from `ctx`; `drop` acts on the attention probabilities.
    pub fn forward(
        &self,
        g: &mut Graph,
        store: &ParamStore,
        x: Tensor,
        ctx: Tensor,
        drop: Dropout,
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
                causal: false,
                seg: None,
                drop,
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
