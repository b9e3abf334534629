//! The paper's discretization of continuous actions: every action dimension becomes one token with
//! `bins` (256 by default) uniform levels over `[low, high]`, endpoints included:
//! token `k` means `low + (high - low) * k / (bins - 1)`.
//!
//! The arithmetic is done in `f64` and rounded once to `f32`, in the same order as
//! `python/marie_bridge/adapters/base.py::tokens_to_continuous`, so both sides agree bit for bit.

use crate::env::{ActionSpace, EnvSpec};

/// Continuous value of token `token` (clamped to the last bin).
pub fn token_to_value(token: u32, low: f32, high: f32, bins: usize) -> f32 {
    assert!(bins >= 2, "need at least 2 bins");
    let k = (token as usize).min(bins - 1) as f64;
    let (lo, hi) = (low as f64, high as f64);
    (lo + (hi - lo) * (k / (bins - 1) as f64)) as f32
}

/// Nearest token of a continuous value, clipped into `0..bins` (ties go to the even token, like numpy's rint).
pub fn value_to_token(value: f32, low: f32, high: f32, bins: usize) -> u32 {
    assert!(bins >= 2, "need at least 2 bins");
    let (lo, hi) = (low as f64, high as f64);
    let k = ((value as f64 - lo) / (hi - lo) * (bins - 1) as f64).round_ties_even();
    if k.is_nan() {
        return 0;
    }
    k.clamp(0.0, (bins - 1) as f64) as u32
}

/// Bounds of token `dim` of `agent`. `low`/`high` hold either one bound per token position
/// (`action_dims` entries, the same for every agent) or one per agent and token (`n_agents * action_dims`,
/// agent-major) when the agents' bounds differ. `None` for a discrete space.
pub fn bounds(spec: &EnvSpec, agent: usize, dim: usize) -> Option<(f32, f32)> {
    match &spec.action_space {
        ActionSpace::Discrete => None,
        ActionSpace::BinnedContinuous { low, high } => {
            let i = if low.len() == spec.action_dims {
                dim
            } else {
                agent * spec.action_dims + dim
            };
            Some((*low.get(i)?, *high.get(i)?))
        }
    }
}

/// Tokens `[n_agents * action_dims]` to continuous values, as the Python adapter hands them to the env.
pub fn decode_actions(spec: &EnvSpec, tokens: &[u32]) -> Option<Vec<f32>> {
    let d = spec.action_dims;
    tokens
        .iter()
        .enumerate()
        .map(|(i, &t)| {
            bounds(spec, i / d, i % d).map(|(lo, hi)| token_to_value(t, lo, hi, spec.n_actions))
        })
        .collect()
}

/// Continuous values `[n_agents * action_dims]` to their nearest tokens.
pub fn encode_actions(spec: &EnvSpec, values: &[f32]) -> Option<Vec<u32>> {
    let d = spec.action_dims;
    values
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            bounds(spec, i / d, i % d).map(|(lo, hi)| value_to_token(v, lo, hi, spec.n_actions))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn endpoints_and_round_trip() {
        assert_eq!(token_to_value(0, -1.0, 1.0, 256), -1.0);
        assert_eq!(token_to_value(255, -1.0, 1.0, 256), 1.0);
        for k in 0..256u32 {
            let v = token_to_value(k, -1.0, 1.0, 256);
            assert_eq!(value_to_token(v, -1.0, 1.0, 256), k);
        }
        let w = 2.0 / 255.0;
        for i in 0..=1000 {
            let x = -1.0 + 2.0 * i as f32 / 1000.0;
            let back = token_to_value(value_to_token(x, -1.0, 1.0, 256), -1.0, 1.0, 256);
            assert!((back - x).abs() <= w / 2.0 + 1e-6, "{x} -> {back}");
        }
        assert_eq!(value_to_token(5.0, -1.0, 1.0, 256), 255);
        assert_eq!(value_to_token(-5.0, -1.0, 1.0, 256), 0);
        assert_eq!(value_to_token(f32::NAN, -1.0, 1.0, 256), 0);
    }
}
