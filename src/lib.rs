//! marie-gpu: MARIE, a sample-efficient multi-agent world model, on wgpu compute shaders.
//!
//! Layers, lowest first: `gpu` (adapters, device, pipelines) and `cpu` (the native backend's pool and buffers), `graph` (ops, autodiff, executors),
//! `nn`, `world_model`, `agent`, `imagination`, `env`, `train`. A lower layer never imports a higher one.

pub mod agent;
pub mod bench;
pub mod cpu;
pub mod env;
pub mod gpu;
pub mod graph;
pub mod imagination;
pub mod nn;
pub mod rng;
pub mod train;
pub mod world_model;
