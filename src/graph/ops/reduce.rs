//! Sums and means over axes, all through one op: `SumTo`, which reduces a tensor to a shape it broadcasts from.

use super::{check_rank, f, padded, row_major, MAX_RANK};
use crate::graph::graph::{Graph, Tensor};
use crate::graph::op::{Bind, Launch, Op, Plan, PlanCtx, PlanStep};
use crate::graph::tensor::{broadcast_shapes, HostTensor, Meta};
use crate::graph::{GraphError, Result};

/// Sums `x` down to `shape` (the axes where `shape` has 1 or is missing), times `alpha`.
#[derive(Debug)]
pub struct SumTo {
    pub shape: Vec<usize>,
    pub alpha: f32,
}

struct Layout {
    out_keep: Vec<usize>,
    kept_strides: Vec<usize>,
    red_dims: Vec<usize>,
    red_strides: Vec<usize>,
}

fn layout(x: &[usize], target: &[usize]) -> Layout {
    let r = x.len();
    let mut t = vec![1; r - target.len()];
    t.extend_from_slice(target);
    let st = row_major(x);
    let mut red_dims = vec![];
    let mut red_strides = vec![];
    let mut kept_strides = vec![];
    for k in 0..r {
        if t[k] == 1 && x[k] != 1 {
            red_dims.push(x[k]);
            red_strides.push(st[k]);
            kept_strides.push(0);
        } else {
            kept_strides.push(st[k]);
        }
    }
    Layout {
        out_keep: t,
        kept_strides,
        red_dims,
        red_strides,
    }
}

impl Op for SumTo {
    fn name(&self) -> String {
        "sum_to".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        check_rank("sum_to", &i[0].shape)?;
        if self.shape.len() > i[0].rank()
            || broadcast_shapes(&i[0].shape, &self.shape)? != i[0].shape
        {
            return Err(GraphError::Shape(format!(
                "cannot sum {:?} down to {:?}",
                i[0].shape, self.shape
            )));
        }
        Ok(vec![Meta::f32(&self.shape)])
    }
    fn reference(&self, i: &[&HostTensor], o: &[Meta]) -> Vec<HostTensor> {
        let l = layout(&i[0].shape, &self.shape);
        let n_out = o[0].numel();
        let red_total: usize = l.red_dims.iter().product();
        let data = (0..n_out)
            .map(|oi| {
                let idx = super::unravel(oi, &l.out_keep);
                let base = super::offset(&idx, &l.kept_strides);
                let mut acc = 0.0;
                for r in 0..red_total {
                    let ridx = super::unravel(r, &l.red_dims);
                    acc += i[0].data[base + super::offset(&ridx, &l.red_strides)];
                }
                acc * self.alpha as f64
            })
            .collect();
        vec![HostTensor::new(&self.shape, data)]
    }
    fn backward(
        &self,
        g: &mut Graph,
        i: &[Tensor],
        _: &[Tensor],
        gr: &[Option<Tensor>],
        _: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        let s = g.shape(i[0]).to_vec();
        let dy = if self.alpha != 1.0 {
            g.scale(gr[0].unwrap(), self.alpha)?
        } else {
            gr[0].unwrap()
        };
        Ok(vec![Some(g.expand(dy, &s)?)])
    }
    fn plan(&self, _: &PlanCtx, i: &[Meta], o: &[Meta]) -> Result<Plan> {
        let l = layout(&i[0].shape, &self.shape);
        let n_out = o[0].numel();
        let red_total: usize = l.red_dims.iter().product();
        // Reductions over a leading block of axes (bias gradients, batch sums) read x as [R, n_out]: no
        // per-element index arithmetic, and enough chunks of rows to keep both cores busy.
        let r = i[0].rank();
        let first_kept = l.out_keep.iter().position(|&d| d != 1).unwrap_or(r);
        let leading = (0..r).all(|k| {
            (k < first_kept) == (l.out_keep[k] == 1 && i[0].shape[k] != 1) || i[0].shape[k] == 1
        });
        if leading && n_out > 1 && red_total > 1 {
            let chunks = (red_total / 64).clamp(1, (16384 / n_out).max(1));
            let leading_launch =
                |entry: &'static str, p: Vec<u32>, src: Bind, dst: Bind, threads: usize| {
                    Launch::new("reduce", entry)
                        .params(p)
                        .reads(&[src])
                        .writes(&[dst])
                        .threads(threads)
                };
            if chunks == 1 {
                return Ok(Plan::one(leading_launch(
                    "sum_leading",
                    vec![n_out as u32, red_total as u32, 1, f(self.alpha)],
                    Bind::In(0),
                    Bind::Out(0),
                    n_out,
                )));
            }
            return Ok(Plan {
                scratch: vec![(n_out * chunks * 4) as u64],
                steps: vec![
                    PlanStep::Dispatch(leading_launch(
                        "sum_leading",
                        vec![n_out as u32, red_total as u32, chunks as u32, f(self.alpha)],
                        Bind::In(0),
                        Bind::Scratch(0),
                        n_out * chunks,
                    )),
                    PlanStep::Dispatch(leading_launch(
                        "sum_leading_chunks",
                        vec![n_out as u32, chunks as u32, f(self.alpha)],
                        Bind::Scratch(0),
                        Bind::Out(0),
                        n_out,
                    )),
                ],
            });
        }
        // Few outputs over a long reduction: split it into chunks so many invocations share the work.
        let chunks = if red_total >= 4096 && n_out < 4096 {
            (red_total / 1024).clamp(1, 1024)
        } else {
            1
        };
        let mut p = vec![n_out as u32, i[0].rank() as u32];
        p.extend(padded(&l.out_keep));
        p.extend(padded(&l.kept_strides));
        p.push(l.red_dims.len() as u32);
        p.extend(padded(&l.red_dims));
        p.extend(padded(&l.red_strides));
        p.extend([f(self.alpha), red_total as u32, chunks as u32]);
        debug_assert!(l.red_dims.len() <= MAX_RANK);
        if chunks == 1 {
            return Ok(Plan::one(
                Launch::new("reduce", "sum_partial")
                    .params(p)
                    .reads(&[Bind::In(0)])
                    .writes(&[Bind::Out(0)])
                    .threads(n_out),
            ));
        }
        Ok(Plan {
            scratch: vec![(n_out * chunks * 4) as u64],
            steps: vec![
                PlanStep::Dispatch(
                    Launch::new("reduce", "sum_partial")
                        .params(p)
                        .reads(&[Bind::In(0)])
                        .writes(&[Bind::Scratch(0)])
                        .threads(n_out * chunks),
                ),
                PlanStep::Dispatch(
                    Launch::new("reduce", "sum_chunks")
                        .params(vec![n_out as u32, chunks as u32, f(self.alpha)])
                        .reads(&[Bind::Scratch(0)])
                        .writes(&[Bind::Out(0)])
                        .threads(n_out),
                ),
            ],
        })
    }
}

impl Graph {
    /// Sums down to a shape `x` broadcasts from (the gradient of broadcasting).
    pub fn sum_to(&mut self, x: Tensor, shape: &[usize]) -> Result<Tensor> {
        if self.shape(x) == shape {
            return Ok(x);
        }
        self.apply1(
            SumTo {
                shape: shape.to_vec(),
                alpha: 1.0,
            },
            &[x],
        )
    }

    fn reduce_axis(&mut self, x: Tensor, axis: isize, keepdim: bool, mean: bool) -> Result<Tensor> {
        let s = self.shape(x).to_vec();
        let a = normalize_axis(axis, s.len())?;
        let mut k = s.clone();
        k[a] = 1;
        let alpha = if mean { 1.0 / s[a] as f32 } else { 1.0 };
        let y = self.apply1(
            SumTo {
                shape: k.clone(),
                alpha,
            },
            &[x],
        )?;
        if keepdim {
            return Ok(y);
        }
        let mut r = s;
        r.remove(a);
        self.reshape(y, &r)
    }

    pub fn sum_axis(&mut self, x: Tensor, axis: isize, keepdim: bool) -> Result<Tensor> {
        self.reduce_axis(x, axis, keepdim, false)
    }

    pub fn mean_axis(&mut self, x: Tensor, axis: isize, keepdim: bool) -> Result<Tensor> {
        self.reduce_axis(x, axis, keepdim, true)
    }

    /// Sum of every element, shape `[1]`.
    pub fn sum_all(&mut self, x: Tensor) -> Result<Tensor> {
        let n = self.meta(x).numel();
        let flat = self.reshape(x, &[n])?;
        self.apply1(
            SumTo {
                shape: vec![1],
                alpha: 1.0,
            },
            &[flat],
        )
    }

    /// Mean of every element, shape `[1]`.
    pub fn mean_all(&mut self, x: Tensor) -> Result<Tensor> {
        let n = self.meta(x).numel();
        let flat = self.reshape(x, &[n])?;
        self.apply1(
            SumTo {
                shape: vec![1],
                alpha: 1.0 / n.max(1) as f32,
            },
            &[flat],
        )
    }
}

pub fn normalize_axis(axis: isize, rank: usize) -> Result<usize> {
    let a = if axis < 0 { axis + rank as isize } else { axis };
    if a < 0 || a as usize >= rank {
        return Err(GraphError::Shape(format!(
            "axis {axis} out of range for rank {rank}"
        )));
    }
    Ok(a as usize)
}
