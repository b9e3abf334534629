//! Loops shared by the CPU kernels of the RL ops (vector quantization, sampling, PPO reductions):
//! row blocks written through raw splits, blocked f64 sums of several terms at once, the 256-lane
//! strided tree sum of the WGSL kernels (for bitwise agreement with the GPU where it is cheap), and
//! per-thread scratch that grows once.
//!
//! Everything is deterministic whatever the thread count: a row's values depend only on the row, and
//! sums go by fixed blocks combined in block order.

use std::cell::Cell;

use super::{par_for, SharedMut, MIN_PARALLEL_WORK, REDUCE_BLOCK};

/// `f(lo, hi)` over blocks of rows `[lo, hi)` of `rows` rows costing about `work_per_row` each; blocks
/// hold about `MIN_PARALLEL_WORK` work, so small inputs run inline in one call.
pub fn row_blocks(rows: usize, work_per_row: usize, f: impl Fn(usize, usize) + Sync + Send) {
    let per = (MIN_PARALLEL_WORK / work_per_row.max(1)).max(1);
    let blocks = rows.div_ceil(per);
    par_for(blocks, |b| {
        let lo = b * per;
        f(lo, (lo + per).min(rows))
    });
}

/// `out[i] = f(i)` for every i, in parallel chunks of `MIN_PARALLEL_WORK` (inline when smaller).
pub fn par_fill<T: Send>(out: &mut [T], f: impl Fn(usize) -> T + Sync + Send) {
    super::par_chunks(out, MIN_PARALLEL_WORK, |c, chunk| {
        let base = c * MIN_PARALLEL_WORK;
        for (k, o) in chunk.iter_mut().enumerate() {
            *o = f(base + k);
        }
    });
}

thread_local! {
    static SUMS: Cell<Vec<f64>> = const { Cell::new(Vec::new()) };
    static SCRATCH_U32: Cell<Vec<u32>> = const { Cell::new(Vec::new()) };
    static SCRATCH_F32: Cell<Vec<f32>> = const { Cell::new(Vec::new()) };
}

/// The sums over `0..n` of the `K` terms `term(i)`, in f64: blocks of `REDUCE_BLOCK` summed in order,
/// then the block sums in block order (so the result does not depend on the thread count). The block
/// partials live in per-thread scratch that grows once.
pub fn blocked_sums<const K: usize>(
    n: usize,
    term: impl Fn(usize) -> [f64; K] + Sync + Send,
) -> [f64; K] {
    let blocks = n.div_ceil(REDUCE_BLOCK);
    let block = |b: usize| {
        let mut s = [0.0f64; K];
        for i in b * REDUCE_BLOCK..((b + 1) * REDUCE_BLOCK).min(n) {
            let t = term(i);
            for k in 0..K {
                s[k] += t[k];
            }
        }
        s
    };
    if blocks <= 1 {
        return block(0);
    }
    super::with_thread_scratch(&SUMS, blocks * K, |partial| {
        let out = SharedMut::new(partial);
        par_for(blocks, |b| {
            let s = block(b);
            // SAFETY: block b writes only its own K entries.
            unsafe { out.slice(b * K, K) }.copy_from_slice(&s);
        });
        let mut total = [0.0f64; K];
        for b in 0..blocks {
            for k in 0..K {
                total[k] += partial[b * K + k];
            }
        }
        total
    })
}

/// The sum of `x(i)` over `0..n` in f32 as the WGSL kernels reduce in one 256-wide workgroup: lane `l`
/// adds `x(l), x(l + 256), ...` in order, then a tree halves the lanes (`red[l] += red[l + off]`, off =
/// 128 .. 1). Sequential; for the short per-code vectors where it gives the GPU's bits.
pub fn workgroup_tree_sum(n: usize, x: impl Fn(usize) -> f32) -> f32 {
    let mut red = [0.0f32; 256];
    for (l, r) in red.iter_mut().enumerate() {
        let mut s = 0.0f32;
        let mut i = l;
        while i < n {
            s += x(i);
            i += 256;
        }
        *r = s;
    }
    let mut off = 128;
    while off > 0 {
        for l in 0..off {
            red[l] += red[l + off];
        }
        off >>= 1;
    }
    red[0]
}

/// Runs `f` with this thread's u32 scratch of at least `len` words ([`super::with_thread_scratch`]).
pub fn with_scratch_u32<R>(len: usize, f: impl FnOnce(&mut [u32]) -> R) -> R {
    super::with_thread_scratch(&SCRATCH_U32, len, f)
}

/// Runs `f` with this thread's f32 scratch of at least `len` values ([`super::with_thread_scratch`]).
pub fn with_scratch_f32<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    super::with_thread_scratch(&SCRATCH_F32, len, f)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blocked_sums_do_not_depend_on_threads() {
        let n = 3 * REDUCE_BLOCK + 17;
        let term = |i: usize| [(i as f64 * 0.37).sin(), 1.0 / (1.0 + i as f64)];
        let one = crate::cpu::Cpu::new(Some(1)).install(|| blocked_sums(n, term));
        let three = crate::cpu::Cpu::new(Some(3)).install(|| blocked_sums(n, term));
        assert_eq!(one.map(f64::to_bits), three.map(f64::to_bits));
        let plain: f64 = (0..n).map(|i| term(i)[1]).sum();
        assert!((one[1] - plain).abs() < 1e-12);
    }

    #[test]
    fn tree_sum_is_the_sum() {
        let s = workgroup_tree_sum(1000, |i| i as f32);
        assert_eq!(s, 499_500.0);
        assert_eq!(workgroup_tree_sum(0, |_| 1.0), 0.0);
    }
}
