//! Benchmark cases shared by `marie-gpu bench` and `cargo bench`.

pub mod kernels;
pub mod overhead;
