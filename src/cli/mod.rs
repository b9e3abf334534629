//! Command-line pieces of `marie-gpu`.

pub mod bridge;
