//! Benchmark cases shared by `marie-gpu bench` and `cargo bench`.

pub mod overhead;
