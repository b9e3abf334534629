//! Chunked dispatches for tensors bigger than the device's storage-binding limit (WebGPU's default is
//! 128 MiB, while a buffer may hold 256 MiB): a plan that would bind such a tensor whole splits its work
//! into launches that each bind a window of it (`Launch::ranges`), at offsets that are multiples of the
//! storage offset alignment. Plans whose tensors all fit are left exactly as they were.

use crate::graph::op::{Bind, Launch, PlanCtx};

/// The largest binding plans may use on this adapter, in bytes.
pub fn max_binding(cx: &PlanCtx) -> u64 {
    cx.profile.max_storage_binding
}

/// The storage offset alignment in bytes (at least 256, WebGPU's default, so plans do not depend on it).
pub fn align(cx: &PlanCtx) -> u64 {
    (cx.profile.storage_offset_alignment as u64).max(256)
}

/// True when `bytes` cannot be bound whole.
pub fn too_big(cx: &PlanCtx, bytes: u64) -> bool {
    bytes > max_binding(cx)
}

/// The greatest common divisor.
pub fn gcd(a: u64, b: u64) -> u64 {
    if b == 0 {
        a
    } else {
        gcd(b, a % b)
    }
}

/// The smallest multiple of `a` and `b`.
pub fn lcm(a: u64, b: u64) -> u64 {
    a / gcd(a, b) * b
}

/// Splits `0..n` items of `item_bytes` bytes each into windows `(start, len)`: each window's start is a
/// multiple of `unit` items and of the offset alignment in bytes, and each window is at most `max_bytes`.
/// None when not even one unit fits.
pub fn windows(
    cx: &PlanCtx,
    n: usize,
    item_bytes: u64,
    unit: usize,
    max_bytes: u64,
) -> Option<Vec<(usize, usize)>> {
    let item_bytes = item_bytes.max(1);
    // Items per aligned step: a multiple of `unit` whose bytes are a multiple of the alignment.
    let align_items = align(cx) / gcd(align(cx), item_bytes);
    let step = lcm(align_items, unit.max(1) as u64);
    let per = (max_bytes / item_bytes) / step * step;
    if per == 0 {
        return None;
    }
    let per = per as usize;
    Some(
        (0..n.div_ceil(per))
            .map(|w| (w * per, per.min(n - w * per)))
            .collect(),
    )
}

/// Binds only `bytes` bytes from `offset` wherever the launch binds `b`.
pub fn window(mut l: Launch, b: Bind, offset: u64, bytes: u64) -> Launch {
    for (k, bb) in l.bindings() {
        if bb == b {
            l = l.range(k, offset, bytes);
        }
    }
    l
}

/// A 1-D elementwise launch over `n` f32/u32 items (`params[0] = n`, one invocation per item) split into
/// windows when a binding of `flat` (bound at item `i` for invocation `i`) is over the binding limit;
/// other bindings stay whole. Windows start at multiples of `period` (a broadcast operand indexed by
/// `i % period` then sees the same indices). `index_param` names a params word that receives the
/// window's first item (for kernels whose result depends on the global index, e.g. dropout's hash).
/// None: `l` as it was (nothing too big), or windows cannot be made (the caller's misfit remains).
pub fn flat(
    cx: &PlanCtx,
    l: &Launch,
    n: usize,
    period: usize,
    flat: &[Bind],
    index_param: Option<usize>,
) -> Option<Vec<Launch>> {
    if !too_big(cx, n as u64 * 4) {
        return None;
    }
    let ws = windows(cx, n, 4, period, max_binding(cx))?;
    Some(
        ws.into_iter()
            .map(|(start, len)| {
                let mut w = l.clone().threads(len);
                w.params[0] = len as u32;
                if let Some(p) = index_param {
                    if w.params.len() <= p {
                        w.params.resize(p + 1, 0);
                    }
                    w.params[p] = start as u32;
                }
                for &b in flat {
                    w = window(w, b, start as u64 * 4, len as u64 * 4);
                }
                w
            })
            .collect(),
    )
}
