//! Environment names -> environments.
//!
//! - SMAC maps: `3m`, `8m`, `2s3z`, ..., optionally prefixed `smac:` (see [`crate::env::smac::maps::SMAC_MAPS`]);
//! - SMACv2: `smacv2:protoss_5_vs_5` (or bare `protoss_5_vs_5`), `terran_5_vs_5`, `zerg_5_vs_5`;
//! - MPE: `mpe:simple_spread` (or bare `simple_spread`);
//! - Python environments through the bridge: `python:<adapter>:<name>` (see `docs/bridge.md`).

use super::augment::ObsAugment;
use super::bridge::{BridgeOptions, PythonEnv, PythonEnvPool};
use super::mpe::SimpleSpread;
use super::smac::{maps, SmacConfig, SmacEnv};
use super::vec_env::VecEnv;
use super::{EnvError, MultiAgentEnv};

/// Options that apply to the environments that support them.
#[derive(Clone, Debug)]
pub struct EnvOptions {
    /// SMAC: +1 win / -1 loss instead of the dense reward.
    pub reward_sparse: bool,
    /// Python bridge: interpreter (`auto`: `$MARIE_PYTHON`, `.venv-bridge`, `python3`).
    pub python: String,
    /// Python bridge: adapter arguments `key=value`.
    pub env_args: Vec<String>,
    /// Python bridge, vectorized use ([`make_vec_env`]): environment copies per Python process.
    pub envs_per_process: usize,
    /// Python bridge: send the global state with every observation ([`BridgeOptions::global_state`];
    /// `false`: `state_dim` 0, and the Python side skips computing it).
    pub global_state: bool,
    /// Append each agent's one-hot id to its observation ([`ObsAugment`]).
    pub obs_agent_id: bool,
    /// Append each agent's own last action, one-hot, to its observation ([`ObsAugment`]).
    pub obs_last_action: bool,
}

impl Default for EnvOptions {
    fn default() -> Self {
        EnvOptions {
            reward_sparse: false,
            python: "auto".into(),
            env_args: vec![],
            envs_per_process: 1,
            global_state: true,
            obs_agent_id: false,
            obs_last_action: false,
        }
    }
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
    let env = make_base_env(name, opts)?;
    if opts.obs_agent_id || opts.obs_last_action {
        return Ok(Box::new(ObsAugment::new(
            env,
            opts.obs_agent_id,
            opts.obs_last_action,
        )?));
    }
    Ok(env)
}

fn make_base_env(name: &str, opts: &EnvOptions) -> Result<Box<dyn MultiAgentEnv>, EnvError> {
    let smac_cfg = SmacConfig {
        reward_sparse: opts.reward_sparse,
        ..SmacConfig::default()
    };
    let native_smac =
        !name.starts_with("mpe:") && name != "simple_spread" && !name.starts_with("python:");
    if opts.reward_sparse && !native_smac {
        return Err(EnvError::BadArgument(format!(
            "env.reward_sparse (+1 win / -1 loss) is the native SMAC simulator's reward; {name} has no \
             wins or losses this build can reward sparsely: remove env.reward_sparse (a Python env's own \
             reward options are adapter arguments, `marie-gpu env --env-arg key=value`)"
        )));
    }
    if let Some(rest) = name.strip_prefix("mpe:") {
        return match rest {
            "simple_spread" | "simple_spread_v3" => Ok(Box::new(SimpleSpread::new(3, 25))),
            _ => Err(unknown(name)),
        };
    }
    if name == "simple_spread" {
        return Ok(Box::new(SimpleSpread::new(3, 25)));
    }
    if name.starts_with("python:") {
        return Ok(Box::new(PythonEnv::spawn(&bridge_options(name, opts)?)?));
    }
    let bare = name.strip_prefix("smac:").unwrap_or(name);
    let bare = bare.strip_prefix("smacv2:").unwrap_or(bare);
    if maps::SMAC_MAPS.iter().any(|m| m.0 == bare) || maps::SMACV2_MAPS.iter().any(|m| m.0 == bare)
    {
        return Ok(Box::new(SmacEnv::new(bare, smac_cfg)?));
    }
    Err(unknown(name))
}

/// `n` environments stepped together: Python specs through a [`PythonEnvPool`] with
/// `opts.envs_per_process` copies per process, everything else on `threads` threads (0: all cores).
pub fn make_vec_env(
    name: &str,
    n: usize,
    threads: usize,
    auto_reset: bool,
    opts: &EnvOptions,
) -> Result<VecEnv, EnvError> {
    if name.starts_with("python:") {
        if opts.obs_agent_id || opts.obs_last_action {
            return Err(EnvError::BadArgument(
                "agent ids and last actions in the observation are not built for a pool of Python \
                 processes; step one env (make_env_with) or leave them off"
                    .into(),
            ));
        }
        let pool = PythonEnvPool::spawn(&bridge_options(name, opts)?, n)?;
        return Ok(VecEnv::from_python_pool(pool, auto_reset));
    }
    if n == 0 {
        return Err(EnvError::BadArgument(
            "a vectorized environment needs at least one copy".into(),
        ));
    }
    VecEnv::from_fn(n, threads, auto_reset, || make_env_with(name, opts))
}

fn bridge_options(name: &str, opts: &EnvOptions) -> Result<BridgeOptions, EnvError> {
    let mut b = BridgeOptions::from_spec(name)?
        .python(&opts.python)
        .envs_per_process(opts.envs_per_process)
        .global_state(opts.global_state);
    for kv in &opts.env_args {
        b = b.arg(kv);
    }
    Ok(b)
}

fn unknown(name: &str) -> EnvError {
    EnvError::UnknownEnv {
        name: name.to_string(),
        known: known_envs().join(", "),
    }
}
