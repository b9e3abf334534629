//! Kill -9 in the middle of a run, resume it, and the metrics after resuming equal the uninterrupted
//! run's (same adapter, same seed). Wall-clock metrics (SPS) and the wall_time column are left out.

use std::path::Path;
use std::process::Command;
use std::time::{Duration, Instant};

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_marie-gpu"));
    c.env("MARIE_AUTOTUNE", "off");
    c
}

const ARGS: [&str; 7] = [
    "train",
    "--config",
    "small/tiny",
    "--set",
    "budget.total_env_steps=1200",
    "--checkpoint-every",
    "300",
];

fn metrics(dir: &Path) -> Vec<(u64, String, String)> {
    let text = std::fs::read_to_string(dir.join("metrics.csv")).unwrap();
    let mut rows: Vec<(u64, String, String)> = text
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            if f.len() < 3 || f[1].contains("SPS") {
                return None;
            }
            Some((f[0].parse().ok()?, f[1].to_string(), f[2].to_string()))
        })
        .collect();
    rows.sort();
    rows
}

#[test]
fn killed_and_resumed_run_matches_the_uninterrupted_run() {
    killed_and_resumed_matches("plain", &[]);
}

#[test]
fn killed_and_resumed_run_with_value_norm_matches() {
    // The value normaliser's running moments are state the resumed run must restore exactly.
    killed_and_resumed_matches("value-norm", &["--set", "critic.value_norm=true"]);
}

#[test]
fn killed_and_resumed_mappo_run_matches() {
    // MAPPO keeps the acting log-probs and truncated episodes' bootstrap observations between training
    // iterations: the checkpoint must carry them. On MPE every episode (25 steps) is truncated, and with
    // 160 steps per iteration the checkpoint at step 300 falls 125 steps (5 truncations) into one.
    killed_and_resumed_matches(
        "mappo",
        &[
            "--algo",
            "mappo",
            "--set",
            "env.name=\"mpe:simple_spread\"",
            "--set",
            "env.map=simple_spread",
            "--set",
            "env.family=mpe",
            "--set",
            "env.time_limit_as_done=false",
            "--set",
            "loop.train_every=160",
        ],
    );
}

fn killed_and_resumed_matches(tag: &str, extra: &[&str]) {
    let root = std::env::temp_dir().join(format!("marie-resume-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (a, b) = (root.join("a"), root.join("b"));
    let st = bin()
        .args(ARGS)
        .args(extra)
        .arg("--out")
        .arg(&a)
        .status()
        .unwrap();
    assert!(st.success(), "uninterrupted run failed");

    let mut child = bin()
        .args(ARGS)
        .args(extra)
        .arg("--out")
        .arg(&b)
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !b.join("checkpoint/state.json").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "no checkpoint appeared"
        );
        if let Some(s) = child.try_wait().unwrap() {
            panic!("run ended ({s}) before it could be interrupted");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let state = std::fs::read_to_string(b.join("checkpoint/state.json")).unwrap();
    assert!(state.contains("env_steps"), "{state}");
    let st = bin().arg("train").arg("--resume").arg(&b).status().unwrap();
    assert!(st.success(), "resumed run failed");

    let (ma, mb) = (metrics(&a), metrics(&b));
    assert!(ma.len() > 100, "too few metrics: {}", ma.len());
    assert_eq!(ma.len(), mb.len(), "row counts differ");
    for (x, y) in ma.iter().zip(&mb) {
        assert_eq!(x, y, "metrics differ after resume");
    }
    let _ = std::fs::remove_dir_all(&root);
}
