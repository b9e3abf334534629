//! Environment names -> environments.
//!
//! - SMAC maps: `3m`, `8m`, `2s3z`, ..., optionally prefixed `smac:` (see [`crate::env::smac::maps::SMAC_MAPS`]);
//! - SMACv2: `smacv2:protoss_5_vs_5` (or bare `protoss_5_vs_5`), `terran_5_vs_5`, `zerg_5_vs_5`;
//! - MPE: `mpe:simple_spread` (or bare `simple_spread`).

use super::mpe::SimpleSpread;
use super::smac::{maps, SmacConfig, SmacEnv};
use super::{EnvError, MultiAgentEnv};

/// Options that apply to the environments that support them.
#[derive(Clone, Debug, Default)]
pub struct EnvOptions {
    /// SMAC: +1 win / -1 loss instead of the dense reward.
    pub reward_sparse: bool,
}

/// Every name `make_env` accepts (canonical spellings).
pub fn known_envs() -> Vec<String> {
    let mut v = maps::known_names();
    v.push("mpe:simple_spread".into());
    v
}

pub fn make_env(name: &str) -> Result<Box<dyn MultiAgentEnv>, EnvError> {
    make_env_with(name, &EnvOptions::default())
}

pub fn make_env_with(name: &str, opts: &EnvOptions) -> Result<Box<dyn MultiAgentEnv>, EnvError> {
    let smac_cfg = SmacConfig {
        reward_sparse: opts.reward_sparse,
        ..SmacConfig::default()
    };
    if let Some(rest) = name.strip_prefix("mpe:") {
        return match rest {
            "simple_spread" | "simple_spread_v3" => Ok(Box::new(SimpleSpread::new(3, 25))),
            _ => Err(unknown(name)),
        };
    }
    if name == "simple_spread" {
        return Ok(Box::new(SimpleSpread::new(3, 25)));
    }
    // `python:<adapter>:<name>` environments (the Python bridge) are added here:
    // if let Some(rest) = name.strip_prefix("python:") { return crate::env::python::make(rest, opts); }
    let bare = name.strip_prefix("smac:").unwrap_or(name);
    let bare = bare.strip_prefix("smacv2:").unwrap_or(bare);
    if maps::SMAC_MAPS.iter().any(|m| m.0 == bare) || maps::SMACV2_MAPS.iter().any(|m| m.0 == bare)
    {
        return Ok(Box::new(SmacEnv::new(bare, smac_cfg)?));
    }
    Err(unknown(name))
}

fn unknown(name: &str) -> EnvError {
    EnvError::UnknownEnv {
        name: name.to_string(),
        known: known_envs().join(", "),
    }
}
