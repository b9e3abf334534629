//! Bridge overhead per env step: the same env stepped (a) in Python alone, (b) through the adapter class
//! in Python (no IPC), (c) from Rust through the bridge, with M copies per Python process (one frame per
//! M env steps; (a) and (b) then step M copies in turn too). Overhead = (c - a) / a; the transport alone
//! (frames, pipes, process hand-offs, the Rust side) = (c - b) / b. For MaMuJoCo (b) is faster than (a):
//! the adapter steps the single-agent env and gathers observations itself (python/marie_bridge/adapters/
//! mamujoco.py), the same values without MaMuJoCo's per-agent Python.
//! (b) and (c) run without the global state (`--no-state`, what the trainer asks for: the raw loop (a)
//! computes no state either); (d), the bridge with the state, is shown next to them.
//!
//! Two measures: wall-clock time per step, and CPU time per step (for (c): the Python child's plus this
//! process's, from /proc/<pid>/task/*/schedstat). On a shared, loaded machine the wall clock favours the
//! bridge (a process that sleeps on a pipe gets the scheduler's wake-up credit), so the CPU-time overhead
//! is the number to trust there.
//!
//! `cargo bench --bench bridge` (needs `bash python/install.sh ci`; `MARIE_PYTHON` overrides the venv).
//! Env vars: BRIDGE_BENCH_STEPS (env steps per run, default 5000), BRIDGE_BENCH_REPEATS (default 3;
//! interleaved, best run counts), BRIDGE_BENCH_ENVS (envs per process to compare, default "1,8"),
//! BRIDGE_BENCH_CASES (comma-separated `adapter:name`, default MPE simple_spread and the paper's three
//! MaMuJoCo tasks).
//!
//! Under `cargo test --all-targets` (no `--bench` argument) it is a smoke test: 200 steps, one run, one MPE
//! and one MaMuJoCo case and a counter env whose 7-step episodes end, so batched resets run; it asserts every
//! figure finite and positive and every copy's episodes ended and reset. Full length only under `cargo bench`.

use std::process::Command;
use std::time::Instant;

use marie::env::bridge::{BridgeOptions, PythonEnvPool};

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

/// (wall us/step, cpu us/step), per env step; the adapter mode without the global state.
fn python_alone(
    py: &str,
    adapter: &str,
    name: &str,
    mode: &str,
    envs: usize,
    steps: usize,
) -> (f64, f64) {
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
        .args(if mode == "adapter" {
            &["--no-state"][..]
        } else {
            &[]
        })
        .arg("--steps")
        .arg(steps.to_string())
        .arg("--envs")
        .arg(envs.to_string())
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

/// One process serving `envs` copies, stepped `steps / envs` times (ended episodes reset in one frame).
fn through_bridge(
    py: &str,
    adapter: &str,
    name: &str,
    args: &[&str],
    envs: usize,
    steps: usize,
    global_state: bool,
) -> (f64, f64, u64) {
    let mut o = BridgeOptions::new(adapter, name)
        .python(py)
        .envs_per_process(envs)
        .global_state(global_state);
    for a in args {
        o = o.arg(a);
    }
    let mut pool = PythonEnvPool::spawn(&o, envs).expect("spawn");
    let s = pool.spec().clone();
    let n = s.n_agents * s.action_dims * envs;
    let mut x = 0x9E37_79B9_7F4A_7C15u64;
    // the test env's action 4 is unavailable on odd steps
    let n_actions = s
        .n_actions
        .min(if adapter == "test" { 4 } else { usize::MAX }) as u64;
    let table: Vec<Vec<u32>> = (0..1024)
        .map(|_| {
            (0..n)
                .map(|_| {
                    x ^= x << 13;
                    x ^= x >> 7;
                    x ^= x << 17;
                    (x % n_actions) as u32
                })
                .collect()
        })
        .collect();
    let seeds: Vec<u64> = (0..envs as u64).map(|j| 100 * j).collect();
    pool.reset_all(&seeds).unwrap();
    let mut episodes = vec![0u64; envs];
    let rounds = (steps / envs).max(1);
    let (me, child) = (std::process::id(), pool.pids()[0]);
    let (c_me, c_child) = (cpu_ns(me), cpu_ns(child));
    let t0 = Instant::now();
    for i in 0..rounds {
        let st = pool.step_all(&table[i % 1024]).unwrap();
        let ended: Vec<usize> = (0..envs)
            .filter(|&j| st[j].terminated || st[j].truncated)
            .collect();
        if !ended.is_empty() {
            let seeds: Vec<u64> = ended
                .iter()
                .map(|&j| {
                    episodes[j] += 1;
                    100 * j as u64 + episodes[j]
                })
                .collect();
            pool.reset_envs(&ended, &seeds).unwrap();
        }
    }
    let env_steps = (rounds * envs) as f64;
    let wall = t0.elapsed().as_secs_f64() / env_steps * 1e6;
    let (rust, python) = (cpu_ns(me) - c_me, cpu_ns(child) - c_child);
    eprintln!(
        "  {adapter}:{name} x{envs} (state {global_state}): cpu us/env step: rust {:.1}, python child {:.1}",
        rust / env_steps / 1e3,
        python / env_steps / 1e3
    );
    let resets = episodes.iter().copied().min().unwrap_or(0);
    (wall, (rust + python) / env_steps / 1e3, resets)
}

/// `cargo bench` passes `--bench`; `cargo test` runs the binary without it.
fn smoke() -> bool {
    !std::env::args().any(|a| a == "--bench")
}

fn sane(what: &str, v: f64) -> f64 {
    assert!(
        v.is_finite() && v > 0.0,
        "{what}: {v} us/step is not a time"
    );
    v
}

fn main() {
    let smoke = smoke();
    let ci = std::env::var("CI").is_ok_and(|v| v == "true" || v == "1");
    let Some(py) = python() else {
        assert!(
            !ci,
            "CI=true but no .venv-bridge: run `bash python/install.sh ci` first"
        );
        eprintln!("bridge bench SKIPPED: no .venv-bridge; run `bash python/install.sh ci`");
        return;
    };
    let var = |k: &str, d: &str| std::env::var(k).unwrap_or_else(|_| d.to_string());
    let (default_steps, default_repeats, default_envs) = if smoke {
        ("200", "1", "1,4")
    } else {
        ("5000", "3", "1,8")
    };
    let steps: usize = var("BRIDGE_BENCH_STEPS", default_steps)
        .parse()
        .expect("BRIDGE_BENCH_STEPS");
    let repeats: usize = var("BRIDGE_BENCH_REPEATS", default_repeats)
        .parse()
        .expect("BRIDGE_BENCH_REPEATS");
    let per_process: Vec<usize> = var("BRIDGE_BENCH_ENVS", default_envs)
        .split(',')
        .map(|m| {
            m.trim()
                .parse()
                .expect("BRIDGE_BENCH_ENVS: comma-separated counts")
        })
        .collect();
    println!(
        "bridge overhead per env step, {steps} env steps per run, best of {repeats} interleaved runs; python {py}"
    );
    let cases = var(
        "BRIDGE_BENCH_CASES",
        if smoke {
            "pettingzoo:mpe2.simple_spread_v3,mamujoco:HalfCheetah-2x3"
        } else {
            "pettingzoo:mpe2.simple_spread_v3,mamujoco:HalfCheetah-2x3,mamujoco:HalfCheetah-3x2,mamujoco:Walker2d-2x3"
        },
    );
    let cases: Vec<(&str, &str)> = cases
        .split(',')
        .map(|c| {
            c.trim()
                .split_once(':')
                .expect("BRIDGE_BENCH_CASES: comma-separated adapter:name")
        })
        .collect();
    println!("| env | envs per process | measure | python alone (us/step) | adapter, no IPC (us/step) | through bridge (us/step) | overhead vs python alone | transport (bridge vs adapter) | bridge with state (us/step) | overhead with state |");
    println!("|---|---|---|---|---|---|---|---|---|---|");
    let min2 = |a: (f64, f64), b: (f64, f64)| (a.0.min(b.0), a.1.min(b.1));
    let times = |r: (f64, f64, u64)| (r.0, r.1);
    // Smoke runs end the counter env's episodes every 7 steps, so every copy resets several times.
    let limit = if smoke { "limit=7" } else { "limit=1000000000" };
    let inf = (f64::INFINITY, f64::INFINITY);
    for &m in &per_process {
        let mut null = inf;
        for _ in 0..repeats {
            let r = through_bridge(&py, "test", "counter", &[limit], m, steps, false);
            if smoke {
                assert!(
                    r.2 >= (steps / m / 7 / 2) as u64,
                    "counter x{m}: a copy reset only {} times in {steps} steps",
                    r.2
                );
            }
            null = min2(null, times(r));
        }
        for (measure, v) in [("wall", null.0), ("cpu", null.1)] {
            sane(&format!("counter x{m} {measure}"), v);
            println!("| python:test:counter (near-empty env: the round trip itself) | {m} | {measure} | - | - | {v:.1} | - | - | - | - |");
        }
    }
    for &(adapter, name) in &cases {
        for &m in &per_process {
            let (mut raw, mut ad, mut br, mut br_state) = (inf, inf, inf, inf);
            for _ in 0..repeats {
                raw = min2(raw, python_alone(&py, adapter, name, "raw", m, steps));
                ad = min2(ad, python_alone(&py, adapter, name, "adapter", m, steps));
                br = min2(
                    br,
                    times(through_bridge(&py, adapter, name, &[], m, steps, false)),
                );
                br_state = min2(
                    br_state,
                    times(through_bridge(&py, adapter, name, &[], m, steps, true)),
                );
            }
            for (measure, r, a, b, bs) in [
                ("wall", raw.0, ad.0, br.0, br_state.0),
                ("cpu", raw.1, ad.1, br.1, br_state.1),
            ] {
                for (what, v) in [
                    ("python alone", r),
                    ("adapter", a),
                    ("bridge", b),
                    ("bridge with state", bs),
                ] {
                    sane(&format!("{adapter}:{name} x{m} {measure} {what}"), v);
                }
                println!(
                    "| python:{adapter}:{name} | {m} | {measure} | {r:.1} | {a:.1} | {b:.1} | {:+.1}% | {:+.1}% | {bs:.1} | {:+.1}% |",
                    (b - r) / r * 100.0,
                    (b - a) / a * 100.0,
                    (bs - r) / r * 100.0
                );
            }
        }
    }
}
