//! Timing helpers for benchmarks and the autotuner: wall-clock around submit + wait.
//!
//! Wall clock (not timestamp queries) because it is what a training step pays and it works on every
//! backend; it includes one submit and the wait (tens of microseconds on lavapipe, see launch overhead in
//! the kernel benchmark), which is small against the kernels timed here.

use std::time::Instant;

use super::{Gpu, GpuError};

/// Summary of repeated timings, in seconds.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    pub median: f64,
    pub min: f64,
    pub runs: usize,
}

/// Runs `f` (which records and submits work) once untimed (pipeline compilation happens at the first
/// dispatch), then `runs` times, each followed by a wait; stops early once `budget_s` is spent (at least one run).
pub fn time_gpu(
    gpu: &Gpu,
    runs: usize,
    budget_s: f64,
    mut f: impl FnMut() -> Result<(), GpuError>,
) -> Result<Timing, GpuError> {
    let mut run = || {
        f()?;
        gpu.wait()
    };
    Ok(time_interleaved(runs, budget_s, &mut [&mut run])?.remove(0))
}

/// Times a host closure the same way (used for the CPU sgemm comparison).
pub fn time_host(runs: usize, budget_s: f64, mut f: impl FnMut()) -> Timing {
    let mut run = || {
        f();
        Ok(())
    };
    time_interleaved(runs, budget_s, &mut [&mut run])
        .expect("host closure cannot fail")
        .remove(0)
}

/// One alternative for `time_interleaved`: runs its work to completion.
pub type Timed<'a> = &'a mut dyn FnMut() -> Result<(), GpuError>;

/// Times alternatives against each other on a shared machine: one untimed warm-up round, then rounds in
/// which each runs once, in turn, so a change of machine load hits all of them alike; `rounds` rounds or
/// until `budget_s` is spent (at least one). Each closure must finish its work before it returns (GPU work:
/// submit and wait). Returns one summary per closure, in order.
pub fn time_interleaved(
    rounds: usize,
    budget_s: f64,
    fs: &mut [Timed<'_>],
) -> Result<Vec<Timing>, GpuError> {
    for f in fs.iter_mut() {
        f()?;
    }
    let start = Instant::now();
    let mut ts: Vec<Vec<f64>> = vec![Vec::with_capacity(rounds); fs.len()];
    for _ in 0..rounds.max(1) {
        for (f, t) in fs.iter_mut().zip(&mut ts) {
            let t0 = Instant::now();
            f()?;
            t.push(t0.elapsed().as_secs_f64());
        }
        if start.elapsed().as_secs_f64() > budget_s {
            break;
        }
    }
    Ok(ts.into_iter().map(summarize).collect())
}

fn summarize(mut ts: Vec<f64>) -> Timing {
    ts.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Timing {
        median: ts[ts.len() / 2],
        min: ts[0],
        runs: ts.len(),
    }
}
