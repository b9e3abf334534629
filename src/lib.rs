//! marie-gpu: MARIE, a sample-efficient multi-agent world model, on wgpu compute shaders.
//!
//! Layers, lowest first: `gpu` (adapters, device, pipelines) and `cpu` (the native backend's pool and buffers), `graph` (ops, autodiff, executors),
//! `nn`, `world_model`, `agent`, `env`, `train`, then `experiment` (sweeps, run records) and `report` (statistics
//! over runs). A lower layer never imports a higher one.

pub mod agent;
pub mod bench;
pub mod cpu;
pub mod env;
pub mod experiment;
pub mod gpu;
pub mod graph;
pub mod nn;
pub mod report;
pub mod rng;
pub mod train;
pub mod world_model;
