//! Shared by tests/bridge_*.rs: finds the bridge's Python and a tiny RNG.
#![allow(dead_code)]

use std::io::Write;
use std::path::{Path, PathBuf};

use marie::env::bridge::BridgeOptions;
use marie::env::{ActionSpace, EnvSpec};

/// `$MARIE_PYTHON`, else `.venv-bridge/bin/python` at the repository root. Without either the test is
/// skipped with a message on the real stderr (not captured by the test harness) — except when `CI=true`,
/// where a missing venv is a failure: CI must run `bash python/install.sh ci` first.
pub fn python(test: &str) -> Option<String> {
    if let Ok(p) = std::env::var("MARIE_PYTHON") {
        if !p.is_empty() {
            assert!(
                Path::new(&p).exists() || !p.contains('/'),
                "MARIE_PYTHON={p} does not exist"
            );
            return Some(p);
        }
    }
    let venv = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(".venv-bridge/bin/python");
    if venv.exists() {
        return Some(venv.to_string_lossy().into_owned());
    }
    let ci = std::env::var("CI")
        .map(|v| v == "true" || v == "1")
        .unwrap_or(false);
    if ci {
        panic!(
            "CI=true but no bridge Python: {} does not exist and MARIE_PYTHON is unset. \
             Run `bash python/install.sh ci` before `cargo test`.",
            venv.display()
        );
    }
    let _ = writeln!(
        std::io::stderr(),
        "\n!!!!!!!! SKIPPED {test}: no bridge Python ({} missing, MARIE_PYTHON unset). \
         Run `bash python/install.sh ci` to enable the Python bridge tests. !!!!!!!!\n",
        venv.display()
    );
    None
}

/// Options for `python:<adapter>:<name>` with the test interpreter, or None (skip).
pub fn opts(test: &str, adapter: &str, name: &str) -> Option<BridgeOptions> {
    let py = python(test)?;
    Some(BridgeOptions::new(adapter, name).python(&py))
}

pub struct SplitMix(pub u64);

impl SplitMix {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    pub fn below(&mut self, n: usize) -> u32 {
        (self.next_u64() % n as u64) as u32
    }
}

/// Uniform random available actions.
pub fn random_actions(spec: &EnvSpec, avail: &[f32], rng: &mut SplitMix) -> Vec<u32> {
    let mut out = Vec::with_capacity(spec.n_agents * spec.action_dims);
    for agent in 0..spec.n_agents {
        for _ in 0..spec.action_dims {
            if spec.action_space == ActionSpace::Discrete {
                let row = &avail[agent * spec.n_actions..(agent + 1) * spec.n_actions];
                let ok: Vec<u32> = (0..spec.n_actions as u32)
                    .filter(|&a| row[a as usize] > 0.5)
                    .collect();
                out.push(ok[rng.below(ok.len()) as usize]);
            } else {
                out.push(rng.below(spec.n_actions));
            }
        }
    }
    out
}
