//! marie-gpu: MARIE, a sample-efficient multi-agent world model, on wgpu compute shaders.
//!
//! Layers, lowest first: `gpu` (adapters, device, pipelines) and `cpu` (the native backend's pool and buffers), `graph` (ops, autodiff, executors),
//! `nn`, `world_model`, `agent`, `imagination`, `env`, `train`. A lower layer never imports a higher one.
//!
//! `env` (and the host `rng`) build alone: without the default `trainer` feature the crate is just the
//! simulators and the Python bridge, with no wgpu (the `marie-sim` Python package links this).

#[cfg(feature = "trainer")]
pub mod agent;
#[cfg(feature = "trainer")]
pub mod bench;
#[cfg(feature = "trainer")]
pub mod cpu;
pub mod env;
#[cfg(feature = "trainer")]
pub mod gpu;
#[cfg(feature = "trainer")]
pub mod graph;
#[cfg(feature = "trainer")]
pub mod imagination;
#[cfg(feature = "trainer")]
pub mod nn;
pub mod rng;
#[cfg(feature = "trainer")]
pub mod train;
#[cfg(feature = "trainer")]
pub mod world_model;
