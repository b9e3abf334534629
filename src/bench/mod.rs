//! Benchmark cases shared by `marie-gpu bench` and `cargo bench`.

pub mod kernels;
pub mod mappo;
pub mod overhead;
pub mod world_model;
