//! Masked categorical distributions over the last axis: Gumbel-max sampling with a temperature (and argmax),
//! the log-prob of given actions and the entropy, with gradients.
//!
//! Masks are f32 (> 0 = available) of the logits' shape; a row with no available action counts as all
//! available. Sampling draws its noise from the counter-based hash of `(seed, salt, row * V + column)`
//! (`seed` a `u32 [1]` graph value, `salt` fixed per node), mirrored here on the host, so the reference
//! picks the same actions as the GPU and the same seed gives the same samples.

use super::elementwise::hash_u32;
use super::f;
use crate::graph::graph::{Graph, Tensor};
use crate::graph::op::{Bind, Launch, Op, Plan, PlanCtx};
use crate::graph::tensor::{DType, HostTensor, Meta};
use crate::graph::{GraphError, Result};

/// Uniform in the open interval (0, 1) from the hash (24 bits, offset by half a step).
pub fn uniform_open(seed: u32, salt: u32, index: u32) -> f32 {
    let h = hash_u32(hash_u32(hash_u32(seed) ^ salt).wrapping_add(index));
    ((h >> 8) as f32 + 0.5) * (1.0 / 16_777_216.0)
}

/// The Gumbel noise the sampler adds at `(seed, salt, index)`, in f64 from the same f32 uniform.
pub fn gumbel(seed: u32, salt: u32, index: u32) -> f64 {
    -(-(uniform_open(seed, salt, index) as f64).ln()).ln()
}

/// Invocations per row for vocabulary `v`: on GPUs a power of two, at most 64, about 8 columns each; on the
/// software adapter 1 (its workgroup barriers cost more than a serial row). An op's `tpr` field, then
/// `MARIE_ROW_TPR`, override (so tests cover every variant on one adapter).
fn tpr(cx: &PlanCtx, v: usize, forced: Option<usize>) -> usize {
    let env = || {
        std::env::var("MARIE_ROW_TPR")
            .ok()
            .and_then(|s| s.parse::<usize>().ok())
    };
    if let Some(t) = forced.or_else(env) {
        return t.clamp(1, 64).next_power_of_two();
    }
    if cx.profile.software {
        return 1;
    }
    v.div_ceil(8).next_power_of_two().min(64)
}

fn row_plan(
    cx: &PlanCtx,
    forced: Option<usize>,
    entry: &'static str,
    logits: &Meta,
    extra: Vec<u32>,
    reads: &[(u32, Bind)],
    writes: &[(u32, Bind)],
) -> Plan {
    let (rows, v) = (logits.rows(), logits.last());
    let t = tpr(cx, v, forced);
    let groups = rows.div_ceil(64 / t);
    let mut p = vec![rows as u32, v as u32];
    p.extend(extra);
    let mut l = Launch::new("sample", entry)
        .constant("TPR", t as f64)
        .params(p)
        .grid(crate::gpu::grid_1d(groups as u64, 1));
    for &(b, x) in reads.iter().chain(writes) {
        l = l.at(b, x);
    }
    Plan::one(l)
}

fn check_logits_mask(op: &str, i: &[&Meta]) -> Result<Vec<usize>> {
    if i[0].dtype != DType::F32
        || i[0].rank() == 0
        || i[0].last() == 0
        || i[1].dtype != DType::F32
        || i[1].shape != i[0].shape
    {
        return Err(GraphError::Shape(format!(
            "{op} takes f32 logits [.., V >= 1] and an f32 mask of the same shape, got {:?} and {:?}",
            i[0].shape, i[1].shape
        )));
    }
    Ok(i[0].shape[..i[0].rank() - 1].to_vec())
}

/// Available columns of a row (all of them if none is).
fn avail(mask: &[f64]) -> Vec<bool> {
    let any = mask.iter().any(|&m| m > 0.0);
    mask.iter().map(|&m| !any || m > 0.0).collect()
}

/// Log-sum-exp of `row * scale` over the available columns.
fn lse(row: &[f64], av: &[bool], scale: f64) -> f64 {
    let m = row
        .iter()
        .zip(av)
        .filter(|(_, &a)| a)
        .map(|(x, _)| x * scale)
        .fold(f64::NEG_INFINITY, f64::max);
    m + row
        .iter()
        .zip(av)
        .filter(|(_, &a)| a)
        .map(|(x, _)| (x * scale - m).exp())
        .sum::<f64>()
        .ln()
}

/// `(logits [.., V], mask [.., V], seed u32 [1])` -> `(actions u32 [..], logp [..])`.
/// Gumbel-max at temperature `temperature` (`greedy`: argmax, ties to the lowest index); `logp` is the
/// log-probability of the action under the masked softmax at that temperature (T = 1 when greedy).
#[derive(Debug)]
pub struct SampleCategorical {
    /// Invocations per row (None: chosen per adapter).
    pub tpr: Option<usize>,
    pub salt: u32,
    pub temperature: f32,
    pub greedy: bool,
}

impl SampleCategorical {
    fn inv_temp(&self) -> f32 {
        if self.greedy {
            1.0
        } else {
            1.0 / self.temperature
        }
    }
}

impl Op for SampleCategorical {
    fn name(&self) -> String {
        if self.greedy {
            "argmax_categorical"
        } else {
            "sample_categorical"
        }
        .into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        let rows = check_logits_mask(&self.name(), i)?;
        if i[2].dtype != DType::U32 || i[2].numel() != 1 {
            return Err(GraphError::Shape(format!(
                "{}: the seed must be a u32 [1], got {:?}",
                self.name(),
                i[2].shape
            )));
        }
        let temperature_ok = self.temperature > 0.0 && self.temperature.is_finite();
        if !self.greedy && !temperature_ok {
            return Err(GraphError::Shape(format!(
                "{}: temperature must be positive and finite, got {}",
                self.name(),
                self.temperature
            )));
        }
        Ok(vec![Meta::u32(&rows), Meta::f32(&rows)])
    }
    fn reference(&self, i: &[&HostTensor], o: &[Meta]) -> Vec<HostTensor> {
        let v = i[0].last();
        let seed = i[2].data[0] as u32;
        let scale = self.inv_temp() as f64;
        let (mut acts, mut logps) = (vec![], vec![]);
        for (r, (row, mrow)) in i[0].data.chunks(v).zip(i[1].data.chunks(v)).enumerate() {
            let av = avail(mrow);
            let mut best = (f64::NEG_INFINITY, usize::MAX);
            for j in 0..v {
                if !av[j] {
                    continue;
                }
                let mut p = row[j] * scale;
                if !self.greedy {
                    p += gumbel(seed, self.salt, (r * v + j) as u32);
                }
                if best.1 == usize::MAX || p > best.0 {
                    best = (p, j);
                }
            }
            acts.push(best.1 as f64);
            logps.push(row[best.1] * scale - lse(row, &av, scale));
        }
        vec![
            HostTensor::new(&o[0].shape, acts),
            HostTensor::new(&o[1].shape, logps),
        ]
    }
    fn backward(
        &self,
        _: &mut Graph,
        _: &[Tensor],
        _: &[Tensor],
        gr: &[Option<Tensor>],
        _: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        if gr[1].is_some() {
            return Err(GraphError::NotDifferentiable(format!(
                "{} log-prob output (recompute it with masked_log_prob for a gradient)",
                self.name()
            )));
        }
        Ok(vec![None, None, None])
    }
    fn plan(&self, cx: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        Ok(row_plan(
            cx,
            self.tpr,
            "sample",
            &i[0],
            vec![self.salt, self.greedy as u32, f(self.inv_temp())],
            &[(1, Bind::In(0)), (2, Bind::In(1)), (3, Bind::In(2))],
            &[(8, Bind::Out(1)), (9, Bind::Out(0))],
        ))
    }
}

/// `(logits [.., V], mask [.., V])` -> entropy of the masked softmax, `[..]`.
#[derive(Debug)]
pub struct MaskedEntropy {
    /// Invocations per row (None: chosen per adapter).
    pub tpr: Option<usize>,
}

fn entropy_row(row: &[f64], av: &[bool]) -> (f64, f64) {
    let l = lse(row, av, 1.0);
    let h = -row
        .iter()
        .zip(av)
        .filter(|(_, &a)| a)
        .map(|(x, _)| (x - l).exp() * (x - l))
        .sum::<f64>();
    (l, h)
}

impl Op for MaskedEntropy {
    fn name(&self) -> String {
        "masked_entropy".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        Ok(vec![Meta::f32(&check_logits_mask("masked_entropy", i)?)])
    }
    fn reference(&self, i: &[&HostTensor], o: &[Meta]) -> Vec<HostTensor> {
        let v = i[0].last();
        let d = i[0]
            .data
            .chunks(v)
            .zip(i[1].data.chunks(v))
            .map(|(row, m)| entropy_row(row, &avail(m)).1)
            .collect();
        vec![HostTensor::new(&o[0].shape, d)]
    }
    fn backward(
        &self,
        g: &mut Graph,
        i: &[Tensor],
        _: &[Tensor],
        gr: &[Option<Tensor>],
        needs: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        if needs[1] {
            return Err(GraphError::NotDifferentiable(
                "masked_entropy with respect to its mask".into(),
            ));
        }
        Ok(vec![
            Some(g.apply1(
                MaskedEntropyGrad { tpr: self.tpr },
                &[i[0], i[1], gr[0].unwrap()],
            )?),
            None,
        ])
    }
    fn plan(&self, cx: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        Ok(row_plan(
            cx,
            self.tpr,
            "entropy",
            &i[0],
            vec![],
            &[(1, Bind::In(0)), (2, Bind::In(1))],
            &[(8, Bind::Out(0))],
        ))
    }
}

/// `dlogits_j = -dH p_j (log p_j + H)` on available columns, 0 elsewhere.
#[derive(Debug)]
pub struct MaskedEntropyGrad {
    /// Invocations per row (None: chosen per adapter).
    pub tpr: Option<usize>,
}

impl Op for MaskedEntropyGrad {
    fn name(&self) -> String {
        "masked_entropy_grad".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        Ok(vec![i[0].clone()])
    }
    fn reference(&self, i: &[&HostTensor], _: &[Meta]) -> Vec<HostTensor> {
        let v = i[0].last();
        let mut d = Vec::with_capacity(i[0].numel());
        for (r, (row, m)) in i[0].data.chunks(v).zip(i[1].data.chunks(v)).enumerate() {
            let av = avail(m);
            let (l, h) = entropy_row(row, &av);
            let gy = i[2].data[r];
            d.extend(row.iter().zip(&av).map(|(x, &a)| {
                if a {
                    -gy * (x - l).exp() * (x - l + h)
                } else {
                    0.0
                }
            }));
        }
        vec![HostTensor::new(&i[0].shape, d)]
    }
    fn plan(&self, cx: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        Ok(row_plan(
            cx,
            self.tpr,
            "entropy_grad",
            &i[0],
            vec![],
            &[(1, Bind::In(0)), (2, Bind::In(1)), (4, Bind::In(2))],
            &[(8, Bind::Out(0))],
        ))
    }
}

/// `(logits [.., V], mask [.., V], actions u32 [..])` -> `log softmax(logits)[action]` over available
/// columns (an unavailable action is not excluded from its own numerator: keep actions available).
#[derive(Debug)]
pub struct MaskedLogProb {
    /// Invocations per row (None: chosen per adapter).
    pub tpr: Option<usize>,
}

impl Op for MaskedLogProb {
    fn name(&self) -> String {
        "masked_log_prob".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        let rows = check_logits_mask("masked_log_prob", i)?;
        if i[2].dtype != DType::U32 || i[2].shape != rows {
            return Err(GraphError::Shape(format!(
                "masked_log_prob: logits {:?} need u32 actions {rows:?}, got {:?}",
                i[0].shape, i[2].shape
            )));
        }
        Ok(vec![Meta::f32(&rows)])
    }
    fn reference(&self, i: &[&HostTensor], o: &[Meta]) -> Vec<HostTensor> {
        let v = i[0].last();
        let d = i[0]
            .data
            .chunks(v)
            .zip(i[1].data.chunks(v))
            .enumerate()
            .map(|(r, (row, m))| row[(i[2].data[r] as usize).min(v - 1)] - lse(row, &avail(m), 1.0))
            .collect();
        vec![HostTensor::new(&o[0].shape, d)]
    }
    fn backward(
        &self,
        g: &mut Graph,
        i: &[Tensor],
        _: &[Tensor],
        gr: &[Option<Tensor>],
        needs: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        if needs[1] {
            return Err(GraphError::NotDifferentiable(
                "masked_log_prob with respect to its mask".into(),
            ));
        }
        Ok(vec![
            Some(g.apply1(
                MaskedLogProbGrad { tpr: self.tpr },
                &[i[0], i[1], i[2], gr[0].unwrap()],
            )?),
            None,
            None,
        ])
    }
    fn plan(&self, cx: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        Ok(row_plan(
            cx,
            self.tpr,
            "log_prob",
            &i[0],
            vec![],
            &[(1, Bind::In(0)), (2, Bind::In(1)), (3, Bind::In(2))],
            &[(8, Bind::Out(0))],
        ))
    }
}

/// `dlogits_j = dy ([j == a] - p_j [j available])`.
#[derive(Debug)]
pub struct MaskedLogProbGrad {
    /// Invocations per row (None: chosen per adapter).
    pub tpr: Option<usize>,
}

impl Op for MaskedLogProbGrad {
    fn name(&self) -> String {
        "masked_log_prob_grad".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        Ok(vec![i[0].clone()])
    }
    fn reference(&self, i: &[&HostTensor], _: &[Meta]) -> Vec<HostTensor> {
        let v = i[0].last();
        let mut d = Vec::with_capacity(i[0].numel());
        for (r, (row, m)) in i[0].data.chunks(v).zip(i[1].data.chunks(v)).enumerate() {
            let av = avail(m);
            let l = lse(row, &av, 1.0);
            let a = (i[2].data[r] as usize).min(v - 1);
            let gy = i[3].data[r];
            d.extend((0..v).map(|j| {
                gy * ((j == a) as u8 as f64 - if av[j] { (row[j] - l).exp() } else { 0.0 })
            }));
        }
        vec![HostTensor::new(&i[0].shape, d)]
    }
    fn plan(&self, cx: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        Ok(row_plan(
            cx,
            self.tpr,
            "log_prob_grad",
            &i[0],
            vec![],
            &[
                (1, Bind::In(0)),
                (2, Bind::In(1)),
                (3, Bind::In(2)),
                (4, Bind::In(3)),
            ],
            &[(8, Bind::Out(0))],
        ))
    }
}

impl Graph {
    /// Samples one action per row by Gumbel-max at `temperature`: `(actions u32, logp)`. Each call gets
    /// its own salt; `seed` (`u32 [1]`, e.g. a counter bumped by `increment`) varies the draw between runs.
    pub fn sample_categorical(
        &mut self,
        logits: Tensor,
        mask: Tensor,
        seed: Tensor,
        temperature: f32,
    ) -> Result<(Tensor, Tensor)> {
        let salt = self.fresh_salt();
        let o = self.apply(
            SampleCategorical {
                tpr: None,
                salt,
                temperature,
                greedy: false,
            },
            &[logits, mask, seed],
        )?;
        Ok((o[0], o[1]))
    }

    /// The most likely available action per row (ties to the lowest index) and its log-prob.
    pub fn argmax_categorical(&mut self, logits: Tensor, mask: Tensor) -> Result<(Tensor, Tensor)> {
        let seed = self.constant_u32(&[1], &[0])?;
        let o = self.apply(
            SampleCategorical {
                tpr: None,
                salt: 0,
                temperature: 1.0,
                greedy: true,
            },
            &[logits, mask, seed],
        )?;
        Ok((o[0], o[1]))
    }

    /// Entropy of the masked softmax of each row.
    pub fn masked_entropy(&mut self, logits: Tensor, mask: Tensor) -> Result<Tensor> {
        self.apply1(MaskedEntropy { tpr: None }, &[logits, mask])
    }

    /// Log-probability of `actions` under the masked softmax of each row.
    pub fn masked_log_prob(
        &mut self,
        logits: Tensor,
        mask: Tensor,
        actions: Tensor,
    ) -> Result<Tensor> {
        self.apply1(MaskedLogProb { tpr: None }, &[logits, mask, actions])
    }
}
