//! Launch overhead: dispatches per second for a graph of many small ops, and one MLP training step.

use std::time::Instant;

use crate::graph::ops::optim::AdamWConfig;
use crate::graph::{Device, Executor, Graph, ParamStore, Result};
use crate::nn::{Activation, LinearInit, Mlp};
use crate::rng::Rng;

#[derive(Clone, Debug, serde::Serialize)]
pub struct OverheadReport {
    pub adapter: String,
    pub small_ops: usize,
    pub dispatches: usize,
    pub run_ms: f64,
    pub dispatches_per_second: f64,
    pub mlp_step_ms: f64,
    pub mlp_dispatches: usize,
    pub mlp_batch: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

/// Times `run` + wait, median of `reps` after one warm-up.
pub fn time_runs(device: &Device, exe: &Executor, reps: usize) -> Result<f64> {
    exe.run()?;
    device.wait()?;
    let mut ts = Vec::with_capacity(reps);
    for _ in 0..reps {
        let t = Instant::now();
        exe.run()?;
        device.wait()?;
        ts.push(t.elapsed().as_secs_f64() * 1e3);
    }
    Ok(median(ts))
}

pub fn run(device: &Device, small_ops: usize, reps: usize) -> Result<OverheadReport> {
    // A chain of tiny elementwise ops: each one is a dispatch on 256 floats.
    let mut g = Graph::new();
    let x = g.input_f32("x", &[256])?;
    let mut y = x;
    for i in 0..small_ops {
        y = if i % 2 == 0 {
            g.scale(y, 0.999)?
        } else {
            g.affine(y, 1.0, 0.001)?
        };
    }
    let store = ParamStore::new();
    let exe = Executor::compile(device, &g, &store, &[y])?;
    exe.set_input_f32("x", &vec![1.0; 256])?;
    let run_ms = time_runs(device, &exe, reps)?;

    // One MLP training step (forward, backward, clip, AdamW) at a batch of 256.
    let batch = 256;
    let mut rng = Rng::new(0);
    let mut store = ParamStore::new();
    let mlp = Mlp::new(
        &mut store,
        &mut rng,
        "mlp",
        &[64, 256, 256, 16],
        Activation::Relu,
        LinearInit::Default,
    )?;
    let mut g = Graph::new();
    let xi = g.input_f32("x", &[batch, 64])?;
    let yi = g.input_f32("y", &[batch, 16])?;
    let pred = mlp.forward(&mut g, &store, xi)?;
    let loss = g.mse(pred, yi)?;
    let params = crate::nn::param_values(&mut g, &store, &mlp.params());
    let grads = g.backward(loss, &params)?;
    g.adamw(
        &mut store,
        "opt",
        &params,
        &grads,
        &AdamWConfig {
            max_grad_norm: Some(10.0),
            ..Default::default()
        },
    )?;
    store.attach(device)?;
    let mexe = Executor::compile(device, &g, &store, &[loss])?;
    mexe.set_input_f32(
        "x",
        &(0..batch * 64)
            .map(|_| rng.normal() as f32)
            .collect::<Vec<_>>(),
    )?;
    mexe.set_input_f32(
        "y",
        &(0..batch * 16)
            .map(|_| rng.normal() as f32)
            .collect::<Vec<_>>(),
    )?;
    let mlp_step_ms = time_runs(device, &mexe, reps)?;
    if std::env::var("MARIE_PROFILE").is_ok() {
        for (label, ms) in mexe.profile()? {
            eprintln!("{ms:9.3} ms  {label}");
        }
    }

    Ok(OverheadReport {
        adapter: device.describe(),
        small_ops,
        dispatches: exe.dispatch_count(),
        run_ms,
        dispatches_per_second: exe.dispatch_count() as f64 / (run_ms / 1e3),
        mlp_step_ms,
        mlp_dispatches: mexe.dispatch_count(),
        mlp_batch: batch,
    })
}
