//! Row kernels of the CPU backend: layer norm (forward and backward) and softmax / log-softmax /
//! cross-entropy over the last axis, with the formulas of `shaders/layernorm.wgsl` and
//! `shaders/softmax.wgsl` in f32.
//!
//! Rows go to tasks with `par_rows` (one row computed by one task, in a fixed order), row sums use
//! eight fixed lanes combined in a fixed order (so they vectorize and stay bitwise the same whatever
//! the thread count), and the layer-norm parameter gradients are summed over fixed chunks of rows
//! (`chunk_rows`, the GPU's chunking) whose partial sums are then added in chunk order.

use std::cell::Cell;

use super::{par_chunks, par_for, par_rows, SharedMut, MIN_PARALLEL_WORK};

/// Lanes of the row sums.
const LANES: usize = 8;

/// The lanes combined pairwise in a fixed order.
#[inline(always)]
fn fold_lanes(acc: [f32; LANES]) -> f32 {
    ((acc[0] + acc[4]) + (acc[1] + acc[5])) + ((acc[2] + acc[6]) + (acc[3] + acc[7]))
}

/// `sum_j f(a[j])` over `LANES` fixed accumulators (lane k takes `j % LANES == k`), combined in a
/// fixed order: deterministic, and it vectorizes (no bounds checks in the fixed-width chunks).
#[inline(always)]
pub(crate) fn lane_sum1(a: &[f32], f: impl Fn(f32) -> f32) -> f32 {
    let mut acc = [0.0f32; LANES];
    let ca = a.chunks_exact(LANES);
    let ra = ca.remainder();
    for x in ca {
        for k in 0..LANES {
            acc[k] += f(x[k]);
        }
    }
    for (k, &x) in ra.iter().enumerate() {
        acc[k] += f(x);
    }
    fold_lanes(acc)
}

/// `sum_j f(a[j], b[j])` in the lanes of `lane_sum1` (`a` and `b` of equal length).
#[inline(always)]
pub(crate) fn lane_sum2(a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> f32) -> f32 {
    debug_assert_eq!(a.len(), b.len());
    let mut acc = [0.0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for k in 0..LANES {
            acc[k] += f(x[k], y[k]);
        }
    }
    for (k, (&x, &y)) in ra.iter().zip(rb).enumerate() {
        acc[k] += f(x, y);
    }
    fold_lanes(acc)
}

/// `sum_j f(a[j], b[j], c[j])` in the lanes of `lane_sum1` (slices of equal length).
#[inline(always)]
pub(crate) fn lane_sum3(a: &[f32], b: &[f32], c: &[f32], f: impl Fn(f32, f32, f32) -> f32) -> f32 {
    debug_assert!(a.len() == b.len() && a.len() == c.len());
    let mut acc = [0.0f32; LANES];
    let (ca, cb, cc) = (
        a.chunks_exact(LANES),
        b.chunks_exact(LANES),
        c.chunks_exact(LANES),
    );
    let (ra, rb, rc) = (ca.remainder(), cb.remainder(), cc.remainder());
    for ((x, y), z) in ca.zip(cb).zip(cc) {
        for k in 0..LANES {
            acc[k] += f(x[k], y[k], z[k]);
        }
    }
    for (k, ((&x, &y), &z)) in ra.iter().zip(rb).zip(rc).enumerate() {
        acc[k] += f(x, y, z);
    }
    fold_lanes(acc)
}

/// A scratch `[f32]` of `len` elements (contents unspecified) from a per-thread buffer
/// ([`super::with_thread_scratch`]).
pub(crate) fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    thread_local! {
        static SCRATCH: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
    }
    super::with_thread_scratch(&SCRATCH, len, f)
}

/// `(mean, 1 / sqrt(biased variance + eps))` of a row, two passes as in the shader.
#[inline(always)]
fn mean_rstd(x: &[f32], eps: f32) -> (f32, f32) {
    let d = x.len() as f32;
    let mean = lane_sum1(x, |a| a) / d;
    let var = lane_sum1(x, |a| {
        let c = a - mean;
        c * c
    }) / d;
    (mean, 1.0 / (var + eps).sqrt())
}

/// `y = (x - mean) * rstd * gamma + beta` per row of `d = gamma.len()`.
pub fn layer_norm(x: &[f32], gamma: &[f32], beta: &[f32], eps: f32, y: &mut [f32]) {
    let d = gamma.len();
    if d == 0 || y.is_empty() {
        return;
    }
    par_rows(y, d, |r0, ys| {
        for (k, yr) in ys.chunks_exact_mut(d).enumerate() {
            let xr = &x[(r0 + k) * d..(r0 + k + 1) * d];
            let (mean, rstd) = mean_rstd(xr, eps);
            for (((o, &a), &g), &b) in yr.iter_mut().zip(xr).zip(gamma).zip(&beta[..d]) {
                *o = (a - mean) * rstd * g + b;
            }
        }
    });
}

/// Layer-norm backward: `dx` per row (`rstd * (g - mean(g) - xh * mean(g * xh))` with
/// `g = dy * gamma`), and `dgamma = sum_r dy * xh`, `dbeta = sum_r dy` summed per chunk of
/// `chunk_rows` rows, then over chunks in order.
#[allow(clippy::too_many_arguments)]
pub fn layer_norm_grad(
    x: &[f32],
    gamma: &[f32],
    dy: &[f32],
    eps: f32,
    chunk_rows: usize,
    dx: &mut [f32],
    dgamma: &mut [f32],
    dbeta: &mut [f32],
) {
    let d = gamma.len();
    if d == 0 {
        return;
    }
    let rows = x.len() / d;
    if rows == 0 {
        dgamma.fill(0.0);
        dbeta.fill(0.0);
        return;
    }
    let chunk_rows = chunk_rows.max(1);
    let chunks = rows.div_ceil(chunk_rows);
    // Chunks per task: about MIN_PARALLEL_WORK elements each.
    let per_task = (MIN_PARALLEL_WORK / (chunk_rows * d)).max(1);
    let tasks = chunks.div_ceil(per_task);
    // partial: [chunks, 2, d] (dgamma then dbeta of each chunk).
    with_scratch(chunks * 2 * d, |partial| {
        let dx_w = SharedMut::new(dx);
        let part_w = SharedMut::new(partial);
        par_for(tasks, |t| {
            let c0 = t * per_task;
            let c1 = (c0 + per_task).min(chunks);
            for c in c0..c1 {
                // SAFETY: chunk c's rows of dx and its partial slab belong to this task only.
                let (pg, pb) = unsafe { part_w.slice(c * 2 * d, 2 * d) }.split_at_mut(d);
                pg.fill(0.0);
                pb.fill(0.0);
                let r0 = c * chunk_rows;
                let r1 = (r0 + chunk_rows).min(rows);
                for r in r0..r1 {
                    let xr = &x[r * d..(r + 1) * d];
                    let dyr = &dy[r * d..(r + 1) * d];
                    let dxr = unsafe { dx_w.slice(r * d, d) };
                    let (mean, rstd) = mean_rstd(xr, eps);
                    let m1 = lane_sum2(dyr, gamma, |u, g| u * g) / d as f32;
                    let m2 =
                        lane_sum3(dyr, gamma, xr, |u, g, a| u * g * ((a - mean) * rstd)) / d as f32;
                    for (((o, &u), &g), &a) in dxr.iter_mut().zip(dyr).zip(gamma).zip(xr) {
                        let xh = (a - mean) * rstd;
                        *o = rstd * (u * g - m1 - xh * m2);
                    }
                    for (((pg, pb), &u), &a) in pg.iter_mut().zip(pb.iter_mut()).zip(dyr).zip(xr) {
                        *pg += u * ((a - mean) * rstd);
                        *pb += u;
                    }
                }
            }
        });
        let partial: &[f32] = partial;
        // Columns in blocks; each column's chunk sums added in chunk order.
        let col_block = (MIN_PARALLEL_WORK / chunks).max(64);
        for (which, out) in [(0usize, &mut *dgamma), (1, &mut *dbeta)] {
            par_chunks(out, col_block, |b, o| {
                let j0 = b * col_block;
                o.fill(0.0);
                for c in 0..chunks {
                    let p = &partial[(c * 2 + which) * d + j0..][..o.len()];
                    for (a, &v) in o.iter_mut().zip(p) {
                        *a += v;
                    }
                }
            });
        }
    });
}

/// `m + ln(sum exp(x - m))` with `m` the row max (from -3.4e38, as the shader).
#[inline(always)]
fn row_lse(x: &[f32]) -> f32 {
    let m = x.iter().fold(-3.4e38f32, |a, &b| a.max(b));
    m + lane_sum1(x, |a| (a - m).exp()).ln()
}

/// Softmax (`log`: log-softmax) of each row of `v`.
pub fn softmax(x: &[f32], v: usize, log: bool, y: &mut [f32]) {
    if v == 0 {
        return;
    }
    par_rows(y, v, |r0, ys| {
        for (k, yr) in ys.chunks_exact_mut(v).enumerate() {
            let xr = &x[(r0 + k) * v..(r0 + k + 1) * v];
            let lse = row_lse(xr);
            if log {
                for (o, &a) in yr.iter_mut().zip(xr) {
                    *o = a - lse;
                }
            } else {
                for (o, &a) in yr.iter_mut().zip(xr) {
                    *o = (a - lse).exp();
                }
            }
        }
    });
}

/// Backward of softmax from its output `y`: `y * (dy - sum(y * dy))`; of log-softmax (y holds
/// log-probabilities): `dy - exp(y) * sum(dy)`.
pub fn softmax_grad(y: &[f32], dy: &[f32], v: usize, log: bool, dx: &mut [f32]) {
    if v == 0 {
        return;
    }
    par_rows(dx, v, |r0, ds| {
        for (k, dr) in ds.chunks_exact_mut(v).enumerate() {
            let yr = &y[(r0 + k) * v..(r0 + k + 1) * v];
            let gr = &dy[(r0 + k) * v..(r0 + k + 1) * v];
            if log {
                let s = lane_sum1(gr, |a| a);
                for ((o, &g), &y) in dr.iter_mut().zip(gr).zip(yr) {
                    *o = g - y.exp() * s;
                }
            } else {
                let s = lane_sum2(yr, gr, |a, b| a * b);
                for ((o, &g), &y) in dr.iter_mut().zip(gr).zip(yr) {
                    *o = y * (g - s);
                }
            }
        }
    });
}

/// `loss[r] = mask[r] * (lse(logits[r]) - logits[r, min(target[r], v - 1)])`, 0 where the mask is 0
/// (the row is not read, so infinite logits there give no NaN).
pub fn cross_entropy(logits: &[f32], targets: &[u32], mask: &[f32], v: usize, loss: &mut [f32]) {
    if v == 0 {
        loss.fill(0.0);
        return;
    }
    let rows_per_task = (MIN_PARALLEL_WORK / v).max(1);
    par_chunks(loss, rows_per_task, |c, ls| {
        let r0 = c * rows_per_task;
        for (k, l) in ls.iter_mut().enumerate() {
            let r = r0 + k;
            let w = mask[r];
            if w == 0.0 {
                *l = 0.0;
                continue;
            }
            let row = &logits[r * v..(r + 1) * v];
            let t = (targets[r] as usize).min(v - 1);
            *l = w * (row_lse(row) - row[t]);
        }
    });
}

/// `dlogits[r] = dloss[r] * mask[r] * (softmax(logits[r]) - onehot(target[r]))`, zero rows where
/// that weight is 0.
pub fn cross_entropy_grad(
    logits: &[f32],
    targets: &[u32],
    mask: &[f32],
    dloss: &[f32],
    v: usize,
    dlogits: &mut [f32],
) {
    if v == 0 {
        return;
    }
    par_rows(dlogits, v, |r0, ds| {
        for (k, dr) in ds.chunks_exact_mut(v).enumerate() {
            let r = r0 + k;
            let w = mask[r] * dloss[r];
            if w == 0.0 {
                dr.fill(0.0);
                continue;
            }
            let row = &logits[r * v..(r + 1) * v];
            let t = (targets[r] as usize).min(v - 1);
            let lse = row_lse(row);
            for (j, (o, &a)) in dr.iter_mut().zip(row).enumerate() {
                *o = w * ((a - lse).exp() - if j == t { 1.0 } else { 0.0 });
            }
        }
    });
}
