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
    f()?;
    gpu.wait()?;
    let start = Instant::now();
    let mut ts = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f()?;
        gpu.wait()?;
        ts.push(t.elapsed().as_secs_f64());
        if start.elapsed().as_secs_f64() > budget_s {
            break;
        }
    }
    Ok(summarize(ts))
}

/// Times a host closure the same way (used for the CPU sgemm comparison).
pub fn time_host(runs: usize, budget_s: f64, mut f: impl FnMut()) -> Timing {
    f();
    let start = Instant::now();
    let mut ts = Vec::with_capacity(runs);
    for _ in 0..runs.max(1) {
        let t = Instant::now();
        f();
        ts.push(t.elapsed().as_secs_f64());
        if start.elapsed().as_secs_f64() > budget_s {
            break;
        }
    }
    summarize(ts)
}

fn summarize(mut ts: Vec<f64>) -> Timing {
    ts.sort_by(|a, b| a.partial_cmp(b).unwrap());
    Timing {
        median: ts[ts.len() / 2],
        min: ts[0],
        runs: ts.len(),
    }
}
