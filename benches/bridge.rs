//! Bridge overhead per step: the same env stepped (a) in Python alone, (b) through the adapter class in
//! Python (no IPC), (c) from Rust through the bridge. Overhead = (c - a) / a.
//!
//! `cargo bench --bench bridge` (needs `bash python/install.sh ci`; `MARIE_PYTHON` overrides the venv).
//! Env vars: BRIDGE_BENCH_STEPS (default 5000), BRIDGE_BENCH_REPEATS (default 3; the best run counts).

use std::process::Command;
use std::time::Instant;

use marie::env::bridge::{BridgeOptions, PythonEnv};
use marie::env::MultiAgentEnv;

fn python() -> Option<String> {
    if let Ok(p) = std::env::var("MARIE_PYTHON") {
        return Some(p);
    }
    let venv = concat!(env!("CARGO_MANIFEST_DIR"), "/.venv-bridge/bin/python");
    std::path::Path::new(venv)
        .exists()
        .then(|| venv.to_string())
}

fn python_alone(py: &str, adapter: &str, name: &str, mode: &str, steps: usize) -> f64 {
    let out = Command::new(py)
        .args([
            "-m",
            "marie_bridge.bench",
            "--adapter",
            adapter,
            "--name",
            name,
            "--mode",
            mode,
        ])
        .arg("--steps")
        .arg(steps.to_string())
        .env("PYTHONPATH", concat!(env!("CARGO_MANIFEST_DIR"), "/python"))
        .stderr(std::process::Stdio::null())
        .output()
        .expect("run python bench");
    assert!(out.status.success(), "python bench failed");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("bench json");
    v["us_per_step"].as_f64().unwrap()
}

fn through_bridge(py: &str, adapter: &str, name: &str, steps: usize) -> f64 {
    let mut env = PythonEnv::spawn(&BridgeOptions::new(adapter, name).python(py)).expect("spawn");
    let s = env.spec().clone();
    let n = s.n_agents * s.action_dims;
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    let table: Vec<Vec<u32>> = (0..1024)
        .map(|_| {
            (0..n)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x % s.n_actions as u64) as u32
                })
                .collect()
        })
        .collect();
    env.reset(0).unwrap();
    let mut ep = 1;
    let t0 = Instant::now();
    for i in 0..steps {
        let st = env.step(&table[i % 1024]).unwrap();
        if st.terminated || st.truncated {
            env.reset(ep).unwrap();
            ep += 1;
        }
    }
    let us = t0.elapsed().as_secs_f64() / steps as f64 * 1e6;
    env.close();
    us
}

fn main() {
    let Some(py) = python() else {
        eprintln!("bridge bench SKIPPED: no .venv-bridge; run `bash python/install.sh ci`");
        return;
    };
    let steps: usize = std::env::var("BRIDGE_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(5000);
    let repeats: usize = std::env::var("BRIDGE_BENCH_REPEATS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(3);
    println!("bridge overhead, {steps} steps, best of {repeats}; python {py}");
    println!("| env | python alone (us/step) | adapter, no IPC (us/step) | through bridge (us/step) | bridge steps/s | overhead vs python alone |");
    println!("|---|---|---|---|---|---|");
    // Fixed cost of one round trip: the numpy-only test env, whose own step is a few microseconds.
    let null = (0..repeats)
        .map(|_| {
            let o = BridgeOptions::new("test", "counter")
                .python(&py)
                .arg("limit=1000000000");
            let mut env = PythonEnv::spawn(&o).expect("spawn");
            env.reset(0).unwrap();
            let t0 = Instant::now();
            for i in 0..steps {
                env.step(&[(i % 4) as u32, 0]).unwrap();
            }
            t0.elapsed().as_secs_f64() / steps as f64 * 1e6
        })
        .fold(f64::INFINITY, f64::min);
    println!(
        "| python:test:counter (round trip, near-empty env) | - | - | {null:.1} | {:.0} | - |",
        1e6 / null
    );
    for (adapter, name) in [
        ("pettingzoo", "mpe2.simple_spread_v3"),
        ("mamujoco", "HalfCheetah-2x3"),
    ] {
        let best = |f: &dyn Fn() -> f64| (0..repeats).map(|_| f()).fold(f64::INFINITY, f64::min);
        let raw = best(&|| python_alone(&py, adapter, name, "raw", steps));
        let ad = best(&|| python_alone(&py, adapter, name, "adapter", steps));
        let br = best(&|| through_bridge(&py, adapter, name, steps));
        println!(
            "| python:{adapter}:{name} | {raw:.1} | {ad:.1} | {br:.1} | {:.0} | {:+.1}% |",
            1e6 / br,
            (br - raw) / raw * 100.0
        );
    }
}
