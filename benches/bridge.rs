//! Bridge overhead per step: the same env stepped (a) in Python alone, (b) through the adapter class in
//! Python (no IPC), (c) from Rust through the bridge. Overhead = (c - a) / a.
//!
//! Two measures: wall-clock time per step, and CPU time per step (for (c): the Python child's plus this
//! process's, from /proc/<pid>/task/*/schedstat). On a shared, loaded machine the wall clock favours the
//! bridge (a process that sleeps on a pipe gets the scheduler's wake-up credit), so the CPU-time overhead
//! is the number to trust there.
//!
//! `cargo bench --bench bridge` (needs `bash python/install.sh ci`; `MARIE_PYTHON` overrides the venv).
//! Env vars: BRIDGE_BENCH_STEPS (default 5000), BRIDGE_BENCH_REPEATS (default 3; interleaved, best run counts).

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

/// CPU nanoseconds used so far by all threads of `pid` (Linux).
fn cpu_ns(pid: u32) -> f64 {
    let mut total = 0.0;
    if let Ok(dir) = std::fs::read_dir(format!("/proc/{pid}/task")) {
        for t in dir.flatten() {
            if let Ok(s) = std::fs::read_to_string(t.path().join("schedstat")) {
                total += s
                    .split_whitespace()
                    .next()
                    .and_then(|x| x.parse::<f64>().ok())
                    .unwrap_or(0.0);
            }
        }
    }
    total
}

/// (wall us/step, cpu us/step)
fn python_alone(py: &str, adapter: &str, name: &str, mode: &str, steps: usize) -> (f64, f64) {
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
    (
        v["us_per_step"].as_f64().unwrap(),
        v["cpu_us_per_step"].as_f64().unwrap(),
    )
}

fn through_bridge(py: &str, adapter: &str, name: &str, args: &[&str], steps: usize) -> (f64, f64) {
    let mut o = BridgeOptions::new(adapter, name).python(py);
    for a in args {
        o = o.arg(a);
    }
    let mut env = PythonEnv::spawn(&o).expect("spawn");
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
                    // the test env's action 4 is unavailable on odd steps
                    (x % s
                        .n_actions
                        .min(if adapter == "test" { 4 } else { usize::MAX })
                        as u64) as u32
                })
                .collect()
        })
        .collect();
    env.reset(0).unwrap();
    let mut ep = 1;
    let (me, child) = (std::process::id(), env.pid());
    let (c_me, c_child) = (cpu_ns(me), cpu_ns(child));
    let t0 = Instant::now();
    for i in 0..steps {
        let st = env.step(&table[i % 1024]).unwrap();
        if st.terminated || st.truncated {
            env.reset(ep).unwrap();
            ep += 1;
        }
    }
    let wall = t0.elapsed().as_secs_f64() / steps as f64 * 1e6;
    let cpu = (cpu_ns(me) - c_me + cpu_ns(child) - c_child) / steps as f64 / 1e3;
    env.close();
    (wall, cpu)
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
    println!("bridge overhead, {steps} steps, best of {repeats} interleaved runs; python {py}");
    println!("| env | measure | python alone (us/step) | adapter, no IPC (us/step) | through bridge (us/step) | overhead vs python alone |");
    println!("|---|---|---|---|---|---|");
    let min2 = |a: (f64, f64), b: (f64, f64)| (a.0.min(b.0), a.1.min(b.1));
    let inf = (f64::INFINITY, f64::INFINITY);
    let mut null = inf;
    for _ in 0..repeats {
        null = min2(
            null,
            through_bridge(&py, "test", "counter", &["limit=1000000000"], steps),
        );
    }
    println!("| python:test:counter (near-empty env: the round trip itself) | wall | - | - | {:.1} | - |", null.0);
    println!("| python:test:counter | cpu | - | - | {:.1} | - |", null.1);
    for (adapter, name) in [
        ("pettingzoo", "mpe2.simple_spread_v3"),
        ("mamujoco", "HalfCheetah-2x3"),
    ] {
        let (mut raw, mut ad, mut br) = (inf, inf, inf);
        for _ in 0..repeats {
            raw = min2(raw, python_alone(&py, adapter, name, "raw", steps));
            ad = min2(ad, python_alone(&py, adapter, name, "adapter", steps));
            br = min2(br, through_bridge(&py, adapter, name, &[], steps));
        }
        for (m, r, a, b) in [("wall", raw.0, ad.0, br.0), ("cpu", raw.1, ad.1, br.1)] {
            println!(
                "| python:{adapter}:{name} | {m} | {r:.1} | {a:.1} | {b:.1} | {:+.1}% |",
                (b - r) / r * 100.0
            );
        }
    }
}
