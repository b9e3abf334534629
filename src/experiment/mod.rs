//! Experiments as a researcher runs them: run records and collision-free run directory names (`record.rs`),
//! sweep grids of configs x algorithms x seeds x overrides with their manifest (`sweep.rs`), and the Slurm job
//! array script (`slurm.rs`). `marie-gpu sweep` runs them; `crate::report` aggregates the results.

pub mod record;
pub mod slurm;
pub mod sweep;

/// Bad sweep or run input, with what to change.
#[derive(Debug, thiserror::Error)]
pub enum ExperimentError {
    #[error("{what}: {reason}")]
    Invalid { what: String, reason: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error(transparent)]
    Config(#[from] crate::train::config::ConfigError),
}

impl ExperimentError {
    pub fn invalid(what: impl Into<String>, reason: impl Into<String>) -> ExperimentError {
        ExperimentError::Invalid {
            what: what.into(),
            reason: reason.into(),
        }
    }
    pub fn io(path: &std::path::Path, source: std::io::Error) -> ExperimentError {
        ExperimentError::Io {
            path: path.display().to_string(),
            source,
        }
    }
}

pub type Result<T> = std::result::Result<T, ExperimentError>;

/// 64-bit FNV-1a: a hash that is the same on every build and platform (std's `DefaultHasher` promises
/// neither), for run directory names.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}
