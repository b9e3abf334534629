//! `marie-gpu demo`: a 2-hidden-layer MLP fits a random teacher network; every step is one graph run.

use std::time::Instant;

use anyhow::Result;
use marie::graph::ops::optim::AdamWConfig;
use marie::graph::Device;
use marie::graph::{Executor, Graph, ParamStore};
use marie::nn::{Activation, LinearInit, Mlp};
use marie::rng::Rng;

#[derive(clap::Args, Debug)]
pub struct DemoArgs {
    #[arg(long, default_value_t = 500)]
    pub steps: usize,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

pub fn run(args: &DemoArgs, device: &Device) -> Result<()> {
    let (n, d) = (256, 8);
    let mut rng = Rng::new(args.seed);
    let mut store = ParamStore::new();
    let teacher = Mlp::new(
        &mut store,
        &mut rng,
        "teacher",
        &[d, 32, 1],
        Activation::Tanh,
        LinearInit::Default,
    )?;
    let student = Mlp::new(
        &mut store,
        &mut rng,
        "student",
        &[d, 64, 64, 1],
        Activation::Gelu,
        LinearInit::Default,
    )?;
    let mut g = Graph::new();
    let x = g.input_f32("x", &[n, d])?;
    let target = teacher.forward(&mut g, &store, x)?;
    let target = g.stop_gradient(target)?;
    let pred = student.forward(&mut g, &store, x)?;
    let loss = g.mse(pred, target)?;
    let params = marie::nn::param_values(&mut g, &store, &student.params());
    let grads = g.backward(loss, &params)?;
    let cfg = AdamWConfig {
        lr: 3e-3,
        max_grad_norm: Some(1.0),
        ..Default::default()
    };
    let opt = g.adamw(&mut store, "opt", &params, &grads, &cfg)?;
    store.attach(device)?;
    let exe = Executor::compile(device, &g, &store, &[loss, opt.grad_norm])?;
    exe.set_input_f32(
        "x",
        &(0..n * d)
            .map(|_| rng.uniform_range(-1.5, 1.5) as f32)
            .collect::<Vec<_>>(),
    )?;
    let t0 = Instant::now();
    let mut first = None;
    for step in 1..=args.steps {
        exe.run()?;
        if step == 1 || step % 100 == 0 || step == args.steps {
            let v = exe.read(&[loss, opt.grad_norm])?;
            first.get_or_insert(v[0][0]);
            println!(
                "step {step:5}  losses/mse {:.6}  losses/grad_norm {:.4}  steps/s {:.0}",
                v[0][0],
                v[1][0],
                step as f64 / t0.elapsed().as_secs_f64()
            );
        }
    }
    let last = exe.read_one(loss)?[0];
    println!(
        "loss {:.6} -> {:.6} ({:.0}x lower) in {:.2} s, {} dispatches per step",
        first.unwrap_or(last),
        last,
        first.unwrap_or(last) / last,
        t0.elapsed().as_secs_f64(),
        exe.dispatch_count()
    );
    Ok(())
}
