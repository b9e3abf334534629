//! Vector quantization for the VQ-VAE tokenizer: nearest code, straight-through estimator, commitment
//! loss, EMA codebook update (decay, Laplace smoothing) and codebook usage statistics.
//!
//! The EMA recipe is the one of `vector-quantize-pytorch`'s `EuclideanCodebook` (which MARIE uses, decay
//! 0.8, eps 1e-5): with `k_n` the batch count of code `n` and `s_n` the batch sum of its rows,
//! `cluster_size = decay * cluster_size + (1 - decay) * k`, `embed_sum = decay * embed_sum + (1 - decay) * s`,
//! `codebook[n] = embed_sum[n] / ((cluster_size[n] + eps) / (sum(cluster_size) + N eps) * sum(cluster_size))`.
//! Initial state: `cluster_size = 0`, `embed_sum = codebook`.

use super::embedding::ScatterAdd;
use super::f;
use crate::graph::graph::{Graph, Tensor};
use crate::graph::op::{Bind, Launch, Op, Plan, PlanCtx, PlanStep};
use crate::graph::tensor::{DType, HostTensor, Meta};
use crate::graph::{GraphError, Result};

/// Batch rows per chunk of the counting sort (one workgroup each).
const CHUNK: usize = 256;

/// `[M, N, D, chunks, decay, eps]`, the params of every counting-sort and EMA kernel.
fn sort_params(m: usize, n: usize, d: usize, decay: f32, eps: f32) -> Vec<u32> {
    vec![
        m as u32,
        n as u32,
        d as u32,
        m.div_ceil(CHUNK) as u32,
        f(decay),
        f(eps),
    ]
}

fn check_zc(op: &str, z: &Meta, cb: &Meta) -> Result<(usize, usize, usize)> {
    if z.rank() != 2
        || cb.rank() != 2
        || z.dtype != DType::F32
        || cb.dtype != DType::F32
        || z.shape[1] != cb.shape[1]
    {
        return Err(GraphError::Shape(format!(
            "{op} takes f32 z [M, D] and codebook [N, D], got {:?} and {:?}",
            z.shape, cb.shape
        )));
    }
    if cb.shape[0] == 0 || z.shape[0] == 0 {
        return Err(GraphError::Shape(format!(
            "{op}: empty z {:?} or codebook {:?}",
            z.shape, cb.shape
        )));
    }
    Ok((z.shape[0], cb.shape[0], z.shape[1]))
}

/// f64 nearest code by squared Euclidean distance, ties to the lowest index.
pub fn nearest_ref(z: &[f64], cb: &[f64], d: usize) -> Vec<usize> {
    let n = cb.len() / d;
    z.chunks(d)
        .map(|row| {
            let mut best = (f64::INFINITY, 0usize);
            for k in 0..n {
                let dist: f64 = row
                    .iter()
                    .zip(&cb[k * d..(k + 1) * d])
                    .map(|(a, b)| (a - b) * (a - b))
                    .sum();
                if dist < best.0 {
                    best = (dist, k);
                }
            }
            best.1
        })
        .collect()
}

/// Outputs of a nearest-code op: the indices and the chosen codebook rows.
fn chosen_codes(idx: &[usize], codebook: &HostTensor, o: &[Meta]) -> Vec<HostTensor> {
    let d = codebook.shape[1];
    let q = idx
        .iter()
        .flat_map(|&k| codebook.data[k * d..(k + 1) * d].iter().copied())
        .collect();
    vec![
        HostTensor::new(&o[0].shape, idx.iter().map(|&k| k as f64).collect()),
        HostTensor::new(&o[1].shape, q),
    ]
}

/// The plan of a nearest-code op over `m` queries and an `[n, d]` codebook (input 1): squared code norms
/// into scratch 0, then `pick` (writes the indices, output 0), then the chosen rows gathered into output 1.
fn pick_codes_plan(m: usize, n: usize, d: usize, pick: Launch) -> Plan {
    Plan {
        scratch: vec![(n * 4) as u64],
        steps: vec![
            PlanStep::Dispatch(
                Launch::new("vq", "code_norms")
                    .params(vec![n as u32, d as u32])
                    .at(2, Bind::In(1))
                    .at(8, Bind::Scratch(0))
                    .grid(crate::gpu::grid_1d(n as u64, 64)),
            ),
            PlanStep::Dispatch(pick),
            PlanStep::Dispatch(
                Launch::new("vq", "gather_codes")
                    .params(vec![m as u32, d as u32, n as u32])
                    .at(2, Bind::In(1))
                    .at(3, Bind::Out(0))
                    .at(8, Bind::Out(1))
                    .threads(m * d),
            ),
        ],
    }
}

/// Gradient of a nearest-code op `(.., codebook) -> (indices, quantized)`: none to the first input (the
/// choice is locally constant), rows of `dquantized` summed into the chosen codes.
fn codebook_grad(
    g: &mut Graph,
    i: &[Tensor],
    o: &[Tensor],
    gr: &[Option<Tensor>],
    needs: &[bool],
) -> Result<Vec<Option<Tensor>>> {
    let n = g.shape(i[1])[0];
    let dcb = match (&gr[1], needs[1]) {
        (Some(dq), true) => Some(g.apply1(ScatterAdd { vocab: n }, &[*dq, o[0]])?),
        _ => None,
    };
    Ok(vec![None, dcb])
}

/// `z [M, D]`, `codebook [N, D]` -> `indices u32 [M]`, `quantized [M, D]` (the chosen codebook rows).
/// The GPU ranks codes by `||c||^2 - 2 z.c` in f32; the reference by the exact distance in f64, so the
/// two can differ only where two codes are within f32 rounding of each other.
/// Gradients: none to z (the choice is locally constant), rows of `dquantized` summed into the codebook.
#[derive(Debug)]
pub struct VqNearest;

impl Op for VqNearest {
    fn name(&self) -> String {
        "vq_nearest".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        let (m, _, d) = check_zc("vq_nearest", i[0], i[1])?;
        Ok(vec![Meta::u32(&[m]), Meta::f32(&[m, d])])
    }
    fn reference(&self, i: &[&HostTensor], o: &[Meta]) -> Vec<HostTensor> {
        let d = i[0].shape[1];
        let idx = nearest_ref(&i[0].data, &i[1].data, d);
        chosen_codes(&idx, i[1], o)
    }
    fn backward(
        &self,
        g: &mut Graph,
        i: &[Tensor],
        o: &[Tensor],
        gr: &[Option<Tensor>],
        needs: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        codebook_grad(g, i, o, gr, needs)
    }
    fn plan(&self, _: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        let (m, n, d) = (i[0].shape[0], i[1].shape[0], i[0].shape[1]);
        // 64x64 shared-memory distance tiles with a workgroup argmin, one workgroup per 64 queries.
        let nearest = Launch::new("vq", "nearest")
            .grid(crate::gpu::grid_1d(m.div_ceil(64) as u64, 1))
            .params(vec![m as u32, n as u32, d as u32])
            .at(1, Bind::In(0))
            .at(2, Bind::In(1))
            .at(6, Bind::Scratch(0))
            .at(9, Bind::Out(0));
        Ok(pick_codes_plan(m, n, d, nearest))
    }
}

/// `dots [M, N] = z codebook^T`, `codebook [N, D]` -> `indices u32 [M]`, `quantized [M, D]`: the argmin of
/// `||c||^2 - 2 z.c` per row (ties to the lowest index) and the chosen rows. With the product from the
/// matmul op this is the lookup `Graph::vq_nearest` builds, so it runs at the tuned matmul's speed.
/// Gradients: none to the dot products, rows of `dquantized` summed into the codebook.
#[derive(Debug)]
pub struct VqArgmin;

impl Op for VqArgmin {
    fn name(&self) -> String {
        "vq_argmin".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        let ok = i[0].rank() == 2
            && i[1].rank() == 2
            && i[0].dtype == DType::F32
            && i[1].dtype == DType::F32
            && i[0].shape[1] == i[1].shape[0];
        if !ok || i[0].numel() == 0 || i[1].numel() == 0 {
            return Err(GraphError::Shape(format!(
                "vq_argmin takes f32 dots [M, N] and codebook [N, D], got {:?} and {:?}",
                i[0].shape, i[1].shape
            )));
        }
        Ok(vec![
            Meta::u32(&[i[0].shape[0]]),
            Meta::f32(&[i[0].shape[0], i[1].shape[1]]),
        ])
    }
    fn reference(&self, i: &[&HostTensor], o: &[Meta]) -> Vec<HostTensor> {
        let (n, d) = (i[1].shape[0], i[1].shape[1]);
        let norms: Vec<f64> = i[1]
            .data
            .chunks(d)
            .map(|c| c.iter().map(|x| x * x).sum())
            .collect();
        let idx: Vec<usize> = i[0]
            .data
            .chunks(n)
            .map(|row| {
                let mut best = (f64::INFINITY, 0usize);
                for k in 0..n {
                    let dist = norms[k] - 2.0 * row[k];
                    if dist < best.0 {
                        best = (dist, k);
                    }
                }
                best.1
            })
            .collect();
        chosen_codes(&idx, i[1], o)
    }
    fn backward(
        &self,
        g: &mut Graph,
        i: &[Tensor],
        o: &[Tensor],
        gr: &[Option<Tensor>],
        needs: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        codebook_grad(g, i, o, gr, needs)
    }
    fn plan(&self, _: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        let (m, n, d) = (i[0].shape[0], i[1].shape[0], i[1].shape[1]);
        let argmin = Launch::new("vq", "argmin_dots")
            .params(vec![m as u32, n as u32])
            .at(1, Bind::In(0))
            .at(6, Bind::Scratch(0))
            .at(9, Bind::Out(0))
            .grid(crate::gpu::grid_1d(m as u64, 64));
        Ok(pick_codes_plan(m, n, d, argmin))
    }
}

/// `(z, q) -> q` forward, `dz = dy` backward (q gets none): the straight-through estimator, without the
/// rounding of `z + stop_gradient(q - z)`. A view of q's buffer.
#[derive(Debug)]
pub struct StraightThrough;

impl Op for StraightThrough {
    fn name(&self) -> String {
        "straight_through".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        if i[0] != i[1] || i[0].dtype != DType::F32 {
            return Err(GraphError::Shape(format!(
                "straight_through needs two f32 tensors of one shape, got {:?} and {:?}",
                i[0].shape, i[1].shape
            )));
        }
        Ok(vec![i[1].clone()])
    }
    fn reference(&self, i: &[&HostTensor], _: &[Meta]) -> Vec<HostTensor> {
        vec![i[1].clone()]
    }
    fn backward(
        &self,
        _: &mut Graph,
        _: &[Tensor],
        _: &[Tensor],
        gr: &[Option<Tensor>],
        _: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        Ok(vec![gr[0], None])
    }
    fn plan(&self, _: &PlanCtx, _: &[Meta], _: &[Meta]) -> Result<Plan> {
        Ok(Plan::empty())
    }
    fn shares_buffer(&self) -> Vec<(usize, usize)> {
        vec![(0, 1)]
    }
}

/// Counting sort of `indices` by code, as plan steps with the shared params `p` (see `sort_params`).
/// Scratch: 0 chunk offsets `[chunks, N]`, 1 counts `[N]`, 2 code offsets `[N + 1]`, 3 order `[M]` (if `order`).
fn sort_steps(idx: Bind, m: usize, n: usize, p: &[u32], order: bool) -> (Vec<u64>, Vec<PlanStep>) {
    let chunks = m.div_ceil(CHUNK);
    let l = |e: &'static str| Launch::new("vq", e).params(p.to_vec());
    let s = Bind::Scratch;
    let chunk_grid = crate::gpu::grid_1d(chunks as u64, 1);
    let mut scratch = vec![
        (chunks * n * 4) as u64,
        (n * 4) as u64,
        ((n + 1) * 4) as u64,
    ];
    let mut steps = vec![
        PlanStep::Dispatch(l("chunk_hist").at(3, idx).at(9, s(0)).grid(chunk_grid)),
        PlanStep::Dispatch(
            l("scan_chunks")
                .at(9, s(0))
                .at(11, s(1))
                .grid(crate::gpu::grid_1d(n as u64, 64)),
        ),
    ];
    if order {
        scratch.push((m * 4) as u64);
        steps.push(PlanStep::Dispatch(l("scan_codes").at(4, s(1)).at(9, s(2))));
        steps.push(PlanStep::Dispatch(
            l("order_rows")
                .at(3, idx)
                .at(4, s(0))
                .at(5, s(2))
                .at(9, s(3))
                .grid(chunk_grid),
        ));
    }
    (scratch, steps)
}

/// In-place EMA codebook update: inputs `(z [M, D], indices u32 [M], cluster_size [N], embed_sum [N, D],
/// codebook [N, D])` (the last three parameters / state), outputs their new values (written in place).
#[derive(Debug)]
pub struct VqEmaUpdate {
    pub decay: f32,
    pub eps: f32,
}

impl Op for VqEmaUpdate {
    fn name(&self) -> String {
        "vq_ema_update".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        let (m, n, d) = check_zc("vq_ema_update", i[0], i[4])?;
        if i[1].shape != [m]
            || i[1].dtype != DType::U32
            || i[2].shape != [n]
            || i[3].shape != [n, d]
        {
            return Err(GraphError::Shape(format!(
                "vq_ema_update: z {:?} needs indices [{m}] (u32), cluster_size [{n}], embed_sum [{n}, {d}]; got {:?} {:?} {:?}",
                i[0].shape, i[1].shape, i[2].shape, i[3].shape
            )));
        }
        Ok(vec![i[2].clone(), i[3].clone(), i[4].clone()])
    }
    fn reference(&self, i: &[&HostTensor], _: &[Meta]) -> Vec<HostTensor> {
        let (n, d) = (i[4].shape[0], i[4].shape[1]);
        let (decay, eps) = (self.decay as f64, self.eps as f64);
        let mut count = vec![0.0; n];
        let mut sum = vec![0.0; n * d];
        for (r, &k) in i[1].data.iter().enumerate() {
            let k = (k as usize).min(n - 1);
            count[k] += 1.0;
            for j in 0..d {
                sum[k * d + j] += i[0].data[r * d + j];
            }
        }
        let cs: Vec<f64> = (0..n)
            .map(|k| decay * i[2].data[k] + (1.0 - decay) * count[k])
            .collect();
        let es: Vec<f64> = (0..n * d)
            .map(|t| decay * i[3].data[t] + (1.0 - decay) * sum[t])
            .collect();
        let total: f64 = cs.iter().sum();
        let cb = (0..n * d)
            .map(|t| {
                let smoothed = (cs[t / d] + eps) / (total + n as f64 * eps) * total;
                es[t] / smoothed
            })
            .collect();
        vec![
            HostTensor::new(&[n], cs),
            HostTensor::new(&[n, d], es),
            HostTensor::new(&[n, d], cb),
        ]
    }
    fn plan(&self, _: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        let (m, n, d) = (i[0].shape[0], i[4].shape[0], i[0].shape[1]);
        let p = sort_params(m, n, d, self.decay, self.eps);
        let (mut scratch, mut steps) = sort_steps(Bind::In(1), m, n, &p, true);
        scratch.push(4); // total cluster size
        let l = |e: &'static str| Launch::new("vq", e).params(p.clone());
        steps.push(PlanStep::Dispatch(
            l("ema_counts")
                .at(4, Bind::Scratch(1))
                .at(10, Bind::Out(0))
                .grid(crate::gpu::grid_1d(n as u64, 64)),
        ));
        steps.push(PlanStep::Dispatch(
            l("total").at(6, Bind::Out(0)).at(8, Bind::Scratch(4)),
        ));
        steps.push(PlanStep::Dispatch(
            l("ema_embed")
                .at(1, Bind::In(0))
                .at(4, Bind::Scratch(3))
                .at(5, Bind::Scratch(2))
                .at(6, Bind::Out(0))
                .at(7, Bind::Scratch(4))
                .at(8, Bind::Out(2))
                .at(10, Bind::Out(1))
                .threads(n * d),
        ));
        Ok(Plan { scratch, steps })
    }
    fn shares_buffer(&self) -> Vec<(usize, usize)> {
        vec![(0, 2), (1, 3), (2, 4)]
    }
    fn has_side_effects(&self) -> bool {
        true
    }
}

/// `indices u32 [M]` -> `[perplexity, dead codes, used codes]` over a codebook of `codes` entries, with
/// `perplexity = exp(-sum_n p_n ln(p_n + 1e-10))`, `p_n = count_n / M`; dead = codes unused in this batch.
#[derive(Debug)]
pub struct VqUsage {
    pub codes: usize,
}

impl Op for VqUsage {
    fn name(&self) -> String {
        "vq_usage".into()
    }
    fn infer(&self, i: &[&Meta]) -> Result<Vec<Meta>> {
        if i[0].dtype != DType::U32 || i[0].rank() != 1 || i[0].numel() == 0 || self.codes == 0 {
            return Err(GraphError::Shape(format!(
                "vq_usage takes u32 indices [M > 0], got {:?} {:?}",
                i[0].shape, i[0].dtype
            )));
        }
        Ok(vec![Meta::f32(&[3])])
    }
    fn reference(&self, i: &[&HostTensor], _: &[Meta]) -> Vec<HostTensor> {
        let n = self.codes;
        let mut count = vec![0usize; n];
        for &k in &i[0].data {
            count[(k as usize).min(n - 1)] += 1;
        }
        let m = i[0].numel() as f64;
        let h: f64 = count
            .iter()
            .filter(|&&k| k > 0)
            .map(|&k| -(k as f64 / m) * (k as f64 / m + 1e-10).ln())
            .sum();
        let dead = count.iter().filter(|&&k| k == 0).count() as f64;
        vec![HostTensor::new(&[3], vec![h.exp(), dead, n as f64 - dead])]
    }
    fn plan(&self, _: &PlanCtx, i: &[Meta], _: &[Meta]) -> Result<Plan> {
        let (m, n) = (i[0].numel(), self.codes);
        let (scratch, mut steps) =
            sort_steps(Bind::In(0), m, n, &sort_params(m, n, 0, 0.0, 0.0), false);
        steps.push(PlanStep::Dispatch(
            Launch::new("vq", "usage")
                .params(vec![m as u32, n as u32])
                .at(4, Bind::Scratch(1))
                .at(8, Bind::Out(0)),
        ));
        Ok(Plan { scratch, steps })
    }
}

/// What `Graph::vq` returns.
#[derive(Clone, Copy, Debug)]
pub struct VqOut {
    pub indices: Tensor,
    /// The chosen codebook rows (no gradient to z).
    pub quantized: Tensor,
    /// `quantized` forward, identity gradient to z: feed this to the decoder.
    pub straight_through: Tensor,
    /// `mean((z - stop_gradient(quantized))^2)`, shape `[1]` (MARIE weights it by 10).
    pub commitment: Tensor,
}

/// The persistent state of an EMA codebook, as graph values of store parameters.
#[derive(Clone, Copy, Debug)]
pub struct VqEmaState {
    /// `[N]`, initially zeros.
    pub cluster_size: Tensor,
    /// `[N, D]`, initially the codebook.
    pub embed_sum: Tensor,
    /// `[N, D]`.
    pub codebook: Tensor,
}

/// MARIE's EMA decay and Laplace smoothing.
pub const MARIE_VQ_DECAY: f32 = 0.8;
pub const MARIE_VQ_EPS: f32 = 1e-5;

impl Graph {
    /// Nearest codes of `z [M, D]` in `codebook [N, D]`: indices and quantized rows. Composed as the
    /// matmul `z codebook^T` plus a row argmin (`VqArgmin`), so it follows the tuned matmul.
    pub fn vq_nearest(&mut self, z: Tensor, codebook: Tensor) -> Result<(Tensor, Tensor)> {
        let dots = self.matmul_t(z, codebook, false, true)?;
        let o = self.apply(VqArgmin, &[dots, codebook])?;
        Ok((o[0], o[1]))
    }

    /// `vq_nearest` as one fused op (`VqNearest`: distance tiles and argmin in one kernel, no `[M, N]`
    /// product in memory).
    pub fn vq_nearest_fused(&mut self, z: Tensor, codebook: Tensor) -> Result<(Tensor, Tensor)> {
        let o = self.apply(VqNearest, &[z, codebook])?;
        Ok((o[0], o[1]))
    }

    /// `q` forward, gradient straight to `z`.
    pub fn straight_through(&mut self, z: Tensor, q: Tensor) -> Result<Tensor> {
        self.apply1(StraightThrough, &[z, q])
    }

    /// Quantizes `z` against `codebook`, with the straight-through output and the commitment loss.
    pub fn vq(&mut self, z: Tensor, codebook: Tensor) -> Result<VqOut> {
        let (indices, quantized) = self.vq_nearest(z, codebook)?;
        let straight_through = self.straight_through(z, quantized)?;
        let sq = self.stop_gradient(quantized)?;
        let commitment = self.mse(z, sq)?;
        Ok(VqOut {
            indices,
            quantized,
            straight_through,
            commitment,
        })
    }

    /// Appends the in-place EMA update of the codebook state (store parameters) from the batch `z` and its
    /// `indices`. Build it after every use of the old codebook in the graph (nodes run in build order).
    pub fn vq_ema_update(
        &mut self,
        z: Tensor,
        indices: Tensor,
        state: VqEmaState,
        decay: f32,
        eps: f32,
    ) -> Result<()> {
        let z = self.stop_gradient(z)?;
        self.apply(
            VqEmaUpdate { decay, eps },
            &[
                z,
                indices,
                state.cluster_size,
                state.embed_sum,
                state.codebook,
            ],
        )?;
        Ok(())
    }

    /// `[perplexity, dead codes, used codes]` of a batch of code indices, computed on the GPU.
    pub fn vq_usage(&mut self, indices: Tensor, codes: usize) -> Result<Tensor> {
        let n = self.meta(indices).numel();
        let flat = self.reshape(indices, &[n])?;
        self.apply1(VqUsage { codes }, &[flat])
    }
}
