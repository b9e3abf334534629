//! Host-side training infrastructure: configuration, replay buffer, logging (CSV, TensorBoard, marl-eval JSON),
//! progress line and learning-curve plots. The GPU training loop builds on these.

pub mod checksum;
pub mod config;
pub mod logger;
pub mod marie;
pub mod plot;
pub mod replay;
pub mod signals;
pub mod tensorboard;

pub use config::TrainConfig;
pub use logger::{Logger, Progress};
pub use replay::{ReplayBuffer, ReplaySpec, Sampling};
