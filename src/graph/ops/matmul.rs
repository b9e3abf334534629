//! Batched matmul with transpose flags; `[.., M, K] x [K, N]` folds the batch into M (one big GEMM).

use crate::graph::graph::{Graph, Tensor};
use crate::graph::op::{Bind, Launch, Op, Plan, PlanCtx};
use crate::graph::tensor::{DType, HostTensor, Meta};
use crate::graph::{GraphError, Result};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Matmul {
    pub trans_a: bool,
    pub trans_b: bool,
}

/// The GEMM a matmul node runs: `batch` products of `[m, k] x [k, n]`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gemm {
    pub batch: usize,
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub a_batch_stride: usize,
    pub b_batch_stride: usize,
}

impl Matmul {
    pub fn gemm(&self, a: &[usize], b: &[usize]) -> Result<(Gemm, Vec<usize>)> {
        if a.len() < 2 || b.len() < 2 {
            return Err(GraphError::Shape(format!(
                "matmul needs rank >= 2, got {a:?} and {b:?}"
            )));
        }
        let (ra, rb) = (a.len(), b.len());
        let (m, ka) = if self.trans_a {
            (a[ra - 1], a[ra - 2])
        } else {
            (a[ra - 2], a[ra - 1])
        };
        let (kb, n) = if self.trans_b {
            (b[rb - 1], b[rb - 2])
        } else {
            (b[rb - 2], b[rb - 1])
        };
        if ka != kb {
            return Err(GraphError::Shape(format!(
                "matmul inner sizes differ: {a:?}{} x {b:?}{}",
                if self.trans_a { "^T" } else { "" },
                if self.trans_b { "^T" } else { "" }
            )));
        }
        let (la, lb) = (&a[..ra - 2], &b[..rb - 2]);
        let (ba, bb): (usize, usize) = (la.iter().product(), lb.iter().product());
        let lead = if la.len() >= lb.len() { la } else { lb };
        if !(ba == bb && (la == lb || la.is_empty() || lb.is_empty()) || ba == 1 || bb == 1) {
            return Err(GraphError::Shape(format!(
                "matmul batch dims differ: {a:?} x {b:?}"
            )));
        }
        let mut out = lead.to_vec();
        out.extend([m, n]);
        let batch = ba.max(bb);
        let g = if bb == 1 && !self.trans_a {
            Gemm {
                batch: 1,
                m: ba * m,
                n,
                k: ka,
                a_batch_stride: 0,
                b_batch_stride: 0,
            }
        } else {
            Gemm {
                batch,
                m,
                n,
                k: ka,
                a_batch_stride: if ba == 1 { 0 } else { m * ka },
                b_batch_stride: if bb == 1 { 0 } else { ka * n },
            }
        };
        Ok((g, out))
    }
}

/// f64 GEMM used by the reference.
pub fn gemm_ref(g: &Gemm, trans_a: bool, trans_b: bool, a: &[f64], b: &[f64]) -> Vec<f64> {
    let mut c = vec![0.0; g.batch * g.m * g.n];
    for bi in 0..g.batch {
        let (ao, bo, co) = (bi * g.a_batch_stride, bi * g.b_batch_stride, bi * g.m * g.n);
        for i in 0..g.m {
            for kk in 0..g.k {
                let av = if trans_a {
                    a[ao + kk * g.m + i]
                } else {
                    a[ao + i * g.k + kk]
                };
                if av == 0.0 {
                    continue;
                }
                for j in 0..g.n {
                    let bv = if trans_b {
                        b[bo + j * g.k + kk]
                    } else {
                        b[bo + kk * g.n + j]
                    };
                    c[co + i * g.n + j] += av * bv;
                }
            }
        }
    }
    c
}

impl Op for Matmul {
    fn name(&self) -> String {
        format!(
            "matmul{}{}",
            if self.trans_a { "_ta" } else { "" },
            if self.trans_b { "_tb" } else { "" }
        )
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        if i[0].dtype != DType::F32 || i[1].dtype != DType::F32 {
            return Err(GraphError::Shape("matmul takes f32".into()));
        }
        let (_, out) = self.gemm(&i[0].shape, &i[1].shape)?;
        Ok(vec![Meta::f32(&out)])
    }
    fn reference(&self, i: &[&HostTensor], o: &[Meta]) -> Vec<HostTensor> {
        let (g, _) = self
            .gemm(&i[0].shape, &i[1].shape)
            .expect("checked by infer");
        vec![HostTensor::new(
            &o[0].shape,
            gemm_ref(&g, self.trans_a, self.trans_b, &i[0].data, &i[1].data),
        )]
    }
    fn backward(
        &self,
        g: &mut Graph,
        i: &[Tensor],
        _: &[Tensor],
        gr: &[Option<Tensor>],
        needs: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        let (a, b, dc) = (i[0], i[1], gr[0].unwrap());
        let (sa, sb) = (g.shape(a).to_vec(), g.shape(b).to_vec());
        let mut out = vec![None, None];
        if needs[0] {
            let da = if !self.trans_a {
                g.matmul_t(dc, b, false, !self.trans_b)?
            } else {
                g.matmul_t(b, dc, self.trans_b, true)?
            };
            out[0] = Some(g.sum_to(da, &sa)?);
        }
        if needs[1] {
            let db = if sb.len() == 2 && sa.len() > 2 {
                // Fold the batch of A and dC into rows so dB is one GEMM instead of a batch plus a sum.
                let rows = g.meta(dc).numel() / g.shape(dc).last().unwrap();
                let n = *g.shape(dc).last().unwrap();
                let ka = *sa.last().unwrap();
                let dc2 = g.reshape(dc, &[rows, n])?;
                if self.trans_a {
                    // A is [.., K, M]: dB needs A^T per batch; fall back to the batched form and sum.
                    let db = if !self.trans_b {
                        g.matmul_t(a, dc, !self.trans_a, false)?
                    } else {
                        g.matmul_t(dc, a, true, self.trans_a)?
                    };
                    g.sum_to(db, &sb)?
                } else {
                    let a2 = g.reshape(a, &[rows, ka])?;
                    if !self.trans_b {
                        g.matmul_t(a2, dc2, true, false)?
                    } else {
                        g.matmul_t(dc2, a2, true, false)?
                    }
                }
            } else {
                let db = if !self.trans_b {
                    g.matmul_t(a, dc, !self.trans_a, false)?
                } else {
                    g.matmul_t(dc, a, true, self.trans_a)?
                };
                g.sum_to(db, &sb)?
            };
            out[1] = Some(db);
        }
        Ok(out)
    }
    fn plan(&self, cx: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        let (g, _) = self.gemm(&i[0].shape, &i[1].shape)?;
        Ok(Plan::one(matmul_launch(cx, &g, self.trans_a, self.trans_b)))
    }
}

/// Chooses the kernel variant for a GEMM on this adapter.
pub fn matmul_launch(_cx: &PlanCtx, g: &Gemm, trans_a: bool, trans_b: bool) -> Launch {
    Launch::new("matmul", "matmul_tiled")
        .constant("TRANS_A", trans_a as u8 as f64)
        .constant("TRANS_B", trans_b as u8 as f64)
        .params(vec![
            g.m as u32,
            g.n as u32,
            g.k as u32,
            g.batch as u32,
            g.a_batch_stride as u32,
            g.b_batch_stride as u32,
        ])
        .reads(&[Bind::In(0), Bind::In(1)])
        .writes(&[Bind::Out(0)])
        .grid([
            g.n.div_ceil(64) as u32,
            g.m.div_ceil(64) as u32,
            g.batch as u32,
        ])
}

impl Graph {
    pub fn matmul(&mut self, a: Tensor, b: Tensor) -> Result<Tensor> {
        self.apply1(
            Matmul {
                trans_a: false,
                trans_b: false,
            },
            &[a, b],
        )
    }
    pub fn matmul_t(
        &mut self,
        a: Tensor,
        b: Tensor,
        trans_a: bool,
        trans_b: bool,
    ) -> Result<Tensor> {
        self.apply1(Matmul { trans_a, trans_b }, &[a, b])
    }
}
