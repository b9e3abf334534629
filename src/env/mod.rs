//! Multi-agent environments behind one trait: the native SMAC-rules simulator, MPE, and the Python bridge.
//!
//! Every environment speaks in flat, row-major `f32` arrays so that the trainer can copy them straight
//! into GPU buffers: observations are `[n_agents * obs_dim]`, masks `[n_agents * n_actions]`.
//! Actions are discrete tokens: `action_dims` tokens per agent, each in `0..n_actions`
//! (SMAC and MPE: one token; a continuous task binned into 256 levels per dimension: one token per dimension).

pub mod augment;
pub mod bridge;

use thiserror::Error;

pub mod mpe;
pub mod policy;
pub mod registry;
pub mod render;
pub mod smac;
pub mod vec_env;

/// How the action tokens map to the environment's real action space.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub enum ActionSpace {
    /// One categorical action per agent, `n_actions` choices, masked by `avail_actions`.
    Discrete,
    /// Continuous boxes, one token per dimension, `n_actions` uniform bins over `[low, high]`.
    BinnedContinuous { low: Vec<f32>, high: Vec<f32> },
}

/// Sizes known before the first reset.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EnvSpec {
    pub name: String,
    pub n_agents: usize,
    pub obs_dim: usize,
    pub state_dim: usize,
    /// Choices per action token (discrete actions, or bins per continuous dimension).
    pub n_actions: usize,
    /// Action tokens per agent per step (1 for discrete environments).
    pub action_dims: usize,
    pub episode_limit: usize,
    pub action_space: ActionSpace,
}

/// What an environment returns on reset and on every step.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Observation {
    /// `[n_agents * obs_dim]`
    pub obs: Vec<f32>,
    /// `[state_dim]`
    pub state: Vec<f32>,
    /// `[n_agents * n_actions]`, 1.0 where the action may be taken. All ones for binned continuous actions.
    pub avail_actions: Vec<f32>,
}

/// End-of-episode and per-step statistics.
#[derive(Clone, Debug, Default, PartialEq, serde::Serialize)]
pub struct StepInfo {
    pub won: bool,
    pub dead_allies: usize,
    pub dead_enemies: usize,
}

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Step {
    pub observation: Observation,
    /// Team reward, shared by all agents.
    pub reward: f32,
    /// The episode ended by the rules (a side was wiped out, or the task's own end).
    pub terminated: bool,
    /// The episode hit the time limit.
    pub truncated: bool,
    pub info: StepInfo,
}

#[derive(Debug, Error)]
pub enum EnvError {
    #[error("agent {agent}: action {action} is invalid: {reason}")]
    InvalidAction {
        agent: usize,
        action: u32,
        reason: String,
    },
    #[error("expected {expected} action tokens ({n_agents} agents x {action_dims}), got {got}")]
    WrongActionCount {
        expected: usize,
        got: usize,
        n_agents: usize,
        action_dims: usize,
    },
    #[error("unknown environment '{name}'; known: {known}")]
    UnknownEnv { name: String, known: String },
    #[error("step called before reset, or after the episode ended; call reset first")]
    NeedsReset,
    #[error("bad environment argument: {0}")]
    BadArgument(String),
    #[error("python bridge: {0}")]
    Bridge(String),
    /// The policy acting in the env failed (e.g. a trained policy whose GPU run failed or whose outputs
    /// are not finite).
    #[error("policy failed: {0}")]
    Policy(String),
    /// The Python side raised; `traceback` is Python's own. `env` is the index, in its
    /// [`PythonEnvPool`](crate::env::bridge::PythonEnvPool), of the env that raised.
    #[error(
        "python raised {kind}{}: {message}\n--- python traceback ---\n{traceback}",
        env.map(|e| format!(" in env {e} of the pool")).unwrap_or_default()
    )]
    PythonException {
        env: Option<usize>,
        kind: String,
        message: String,
        traceback: String,
    },
    /// A package an adapter needs is not installed; `pip_command` fixes it.
    #[error("{message}")]
    MissingPackage {
        module: String,
        pip_command: String,
        message: String,
    },
    /// The Python process did not answer in time and was killed.
    #[error(
        "python bridge timed out after {secs:.1} s while {what}; the process was killed{stderr}"
    )]
    Timeout {
        what: String,
        secs: f64,
        stderr: String,
    },
    /// The Python process exited or was killed.
    #[error("python bridge process died while {what}: {status}{stderr}")]
    ProcessDied {
        what: String,
        status: String,
        stderr: String,
    },
    /// A frame from Python failed validation and was refused.
    #[error("python bridge sent a malformed frame, refused: {0}")]
    MalformedFrame(String),
    #[error("io error in environment: {0}")]
    Io(#[from] std::io::Error),
}

/// A cooperative multi-agent environment with a shared team reward.
pub trait MultiAgentEnv: Send {
    fn spec(&self) -> &EnvSpec;
    /// Starts a new episode. The same seed gives the same episode.
    fn reset(&mut self, seed: u64) -> Result<Observation, EnvError>;
    /// `actions` holds `n_agents * action_dims` tokens. Unavailable or out-of-range actions are an error.
    fn step(&mut self, actions: &[u32]) -> Result<Step, EnvError>;
    /// The environment's own scripted policy for the current state, if it has one (SMAC: attack the closest
    /// enemy and stick to it; medivacs heal). Always returns available actions. `None` if unsupported.
    fn heuristic_actions(&mut self) -> Option<Vec<u32>> {
        None
    }
}

/// Checks the action count and, for discrete spaces, range and availability; shared by every environment.
pub fn validate_actions(spec: &EnvSpec, avail: &[f32], actions: &[u32]) -> Result<(), EnvError> {
    let expected = spec.n_agents * spec.action_dims;
    if actions.len() != expected {
        return Err(EnvError::WrongActionCount {
            expected,
            got: actions.len(),
            n_agents: spec.n_agents,
            action_dims: spec.action_dims,
        });
    }
    for (i, &a) in actions.iter().enumerate() {
        let agent = i / spec.action_dims;
        if a as usize >= spec.n_actions {
            return Err(EnvError::InvalidAction {
                agent,
                action: a,
                reason: format!("out of range 0..{}", spec.n_actions),
            });
        }
        if spec.action_space == ActionSpace::Discrete
            && avail[agent * spec.n_actions + a as usize] < 0.5
        {
            return Err(EnvError::InvalidAction {
                agent,
                action: a,
                reason: "not available now".into(),
            });
        }
    }
    Ok(())
}
