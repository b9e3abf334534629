//! MARIE end to end with several action tokens per agent: the bridge's `python:test:box` env (2 agents,
//! 2 binned continuous action dimensions each; the next observation is the decoded action) trained at the
//! tiny preset's sizes through every phase, then resumed from a checkpoint. Needs the bridge's Python
//! (numpy only), gated like the other bridge tests.

mod bridge_common;

use std::path::Path;
use std::process::Command;

const SETS: [&str; 7] = [
    "env.name=python:test:box",
    "env.map=box",
    "env.family=test",
    "env.action_bins=8",
    "actor.policy=binned",
    "world_model.predict_avail=false",
    "tokenizer.clamp_recon=false",
];

fn train(python: &str, out: &Path, extra: &[&str]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_marie-gpu"));
    c.env("MARIE_AUTOTUNE", "off").env("MARIE_PYTHON", python);
    c.args(["train", "--config", "small/tiny", "--out"])
        .arg(out);
    for s in SETS {
        c.args(["--set", s]);
    }
    c.args(extra);
    c.output().unwrap()
}

fn metric_rows(dir: &Path) -> Vec<(u64, String, f64)> {
    std::fs::read_to_string(dir.join("metrics.csv"))
        .unwrap()
        .lines()
        .skip(1)
        .filter_map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            Some((f[0].parse().ok()?, f[1].to_string(), f[2].parse().ok()?))
        })
        .collect()
}

#[test]
fn two_action_tokens_per_agent_train_through_every_phase_and_resume() {
    let Some(py) = bridge_common::python("two_action_tokens_per_agent_train") else {
        return;
    };
    let root = std::env::temp_dir().join(format!("marie-continuous-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    let (a, b) = (root.join("a"), root.join("b"));
    let out = train(&py, &a, &[]);
    assert!(
        out.status.success(),
        "training on python:test:box failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rows = metric_rows(&a);
    let has = |name: &str| rows.iter().any(|r| r.1 == name && r.2.is_finite());
    for name in [
        "losses/world_model_obs",
        "losses/world_model_reward",
        "losses/policy_loss",
        "losses/entropy",
        "losses/value_loss",
        "charts/eval_return",
    ] {
        assert!(has(name), "no finite {name} in metrics.csv");
    }
    // Without the avail head its loss is exactly zero; the world model still learns the observations.
    assert!(rows
        .iter()
        .filter(|r| r.1 == "losses/world_model_avail")
        .all(|r| r.2 == 0.0));
    // An agent's entropy sums its two tokens' (each at most ln 8): above one token's maximum, below two.
    for r in rows.iter().filter(|r| r.1 == "losses/entropy") {
        assert!(
            r.2 > 8f64.ln() && r.2 <= 2.0 * 8f64.ln() + 1e-4,
            "policy entropy {} at step {} is not a sum over two 8-way tokens",
            r.2,
            r.0
        );
    }

    // The same run stopped at 300 steps and resumed gives the same metrics (wall-clock ones aside).
    let out = train(
        &py,
        &b,
        &["--checkpoint-every", "300", "--stop-after", "300"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut c = Command::new(env!("CARGO_BIN_EXE_marie-gpu"));
    c.env("MARIE_AUTOTUNE", "off").env("MARIE_PYTHON", &py);
    let out = c.args(["train", "--resume"]).arg(&b).output().unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let keep = |rows: Vec<(u64, String, f64)>| {
        let mut v: Vec<_> = rows
            .into_iter()
            .filter(|r| !r.1.contains("SPS") && !r.1.contains("time_"))
            .map(|r| (r.0, r.1, r.2.to_bits()))
            .collect();
        v.sort();
        v
    };
    assert_eq!(keep(metric_rows(&a)), keep(metric_rows(&b)));
    let _ = std::fs::remove_dir_all(&root);
}
