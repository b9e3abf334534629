//! The `marie-gpu` subcommands.

pub mod bench;
pub mod demo;
pub mod info;
pub mod plot;
