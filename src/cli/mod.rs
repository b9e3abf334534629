//! The `marie-gpu` subcommands.

pub mod bench;
pub mod bridge;
pub mod demo;
pub mod info;
