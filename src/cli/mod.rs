//! The `marie-gpu` subcommands.

pub mod bench;
pub mod demo;
pub mod env;
pub mod info;
pub mod plot;
pub mod report;
pub mod sweep;
pub mod train;
