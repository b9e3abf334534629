//! Environment throughput: `cargo bench --bench env` (release). Plain timing loop, random policy
//! (policy time included, it is small), episodes reset as they end.
//!
//! Under `cargo test --all-targets` (no `--bench` argument) every env runs for 0.05 s instead of 2 s, as a
//! smoke test: each must step, end and reset episodes, and report a finite, positive rate.

use marie::env::policy::{Policy, RandomPolicy};
use marie::env::registry::make_env;
use marie::env::vec_env::VecEnv;
use std::time::Instant;

/// `cargo bench` passes `--bench`; `cargo test` runs the binary without it.
fn seconds() -> f64 {
    if std::env::args().any(|a| a == "--bench") {
        2.0
    } else {
        0.05
    }
}

/// (steps per second, agents, episodes ended: at least one).
fn single(map: &str) -> (f64, usize, u64) {
    let mut env = make_env(map).unwrap();
    let n = env.spec().n_agents;
    let mut pol = RandomPolicy::new(1);
    let mut obs = env.reset(0).unwrap();
    let mut steps = 0usize;
    let mut ep = 0;
    let t0 = Instant::now();
    let secs = seconds();
    // Until one episode has ended too, so the smoke run covers a reset on every env.
    while t0.elapsed().as_secs_f64() < secs || ep == 0 {
        assert!(
            steps < 1_000_000,
            "{map}: no episode ended in {steps} steps"
        );
        for _ in 0..64 {
            let a = pol.act(&obs, env.spec()).unwrap();
            let st = env.step(&a).unwrap();
            steps += 1;
            obs = if st.terminated || st.truncated {
                ep += 1;
                env.reset(ep).unwrap()
            } else {
                st.observation
            };
        }
    }
    (steps as f64 / t0.elapsed().as_secs_f64(), n, ep)
}

fn vectorized(map: &str, n_envs: usize, threads: usize) -> f64 {
    let mut v = VecEnv::from_fn(n_envs, threads, true, || make_env(map)).unwrap();
    let mut pols: Vec<RandomPolicy> = (0..n_envs as u64).map(RandomPolicy::new).collect();
    let mut obs = v.reset(0).unwrap();
    let mut steps = 0usize;
    let t0 = Instant::now();
    let secs = seconds();
    while t0.elapsed().as_secs_f64() < secs {
        let acts: Vec<Vec<u32>> = (0..n_envs)
            .map(|i| pols[i].act(&obs[i], v.spec()).unwrap())
            .collect();
        obs = v
            .step(&acts)
            .unwrap()
            .into_iter()
            .map(|s| s.reset_obs.unwrap_or(s.step.observation))
            .collect();
        steps += n_envs;
    }
    steps as f64 / t0.elapsed().as_secs_f64()
}

fn main() {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let args: Vec<String> = std::env::args()
        .skip(1)
        .filter(|a| !a.starts_with("--"))
        .collect();
    let all = [
        "3m",
        "8m",
        "2s3z",
        "1c3s5z",
        "MMM",
        "2m_vs_1z",
        "2s_vs_1sc",
        "3s_vs_3z",
        "3s_vs_4z",
        "3s_vs_5z",
        "so_many_baneling",
        "2c_vs_64zg",
        "corridor",
        "smacv2:protoss_5_vs_5",
        "mpe:simple_spread",
    ];
    let maps: Vec<&str> = if args.is_empty() {
        all.to_vec()
    } else {
        args.iter().map(|s| s.as_str()).collect()
    };
    println!("| env | agents | 1 core steps/s | 1 core agent-steps/s | vec env (16 envs, {threads} threads) steps/s | vec agent-steps/s |");
    println!("|---|---|---|---|---|---|");
    for map in maps {
        let (sps, n, _) = single(map);
        assert!(sps.is_finite() && sps > 0.0, "{map}: {sps} steps/s");
        let vec_cell = if ["3m", "8m", "corridor", "2c_vs_64zg"].contains(&map) {
            let v = vectorized(map, 16, threads);
            assert!(v.is_finite() && v > 0.0, "{map} vectorized: {v} steps/s");
            format!("{v:.0} | {:.0}", v * n as f64)
        } else {
            "- | -".into()
        };
        println!(
            "| {map} | {n} | {sps:.0} | {:.0} | {vec_cell} |",
            sps * n as f64
        );
    }
}
