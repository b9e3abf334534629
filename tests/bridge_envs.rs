//! The bridge against real Python environments (PettingZoo MPE, MaMuJoCo): handshake sizes, and a
//! 1000-step random rollout through the bridge that must equal, bit for bit, the same seeds and actions
//! replayed directly on the raw env in Python (`python -m marie_bridge.replay`).

mod bridge_common;

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::Command;

use bridge_common::{opts, random_actions, SplitMix};
use marie::env::bridge::{BridgeOptions, PythonEnv};
use marie::env::{ActionSpace, MultiAgentEnv};
use serde_json::Value;

struct Rec {
    obs: Vec<f32>,
    state: Vec<f32>,
    reward: f32,
    terminated: bool,
    truncated: bool,
}

fn scratch(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("bridge-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `steps` random steps through the bridge, replays them in Python, compares every record.
fn rollout_equals_python(test: &str, adapter: &str, name: &str, steps: usize) {
    let Some(o) = opts(test, adapter, name) else {
        return;
    };
    let mut env = PythonEnv::spawn(&o).unwrap();
    let spec = env.spec().clone();
    let obs_dims = env.hello().obs_dims.clone();
    let mut rng = SplitMix(0xC0FFEE);
    let mut script = String::new();
    let mut recs = Vec::new();
    let mut episode = 0u64;
    let mut avail = Vec::new();
    let mut need_reset = true;
    let mut episodes_done = 0;
    for _ in 0..steps {
        if need_reset {
            let seed = 1000 + episode;
            episode += 1;
            let ob = env.reset(seed).unwrap();
            writeln!(script, "reset {seed}").unwrap();
            avail = ob.avail_actions.clone();
            recs.push(Rec {
                obs: ob.obs,
                state: ob.state,
                reward: 0.0,
                terminated: false,
                truncated: false,
            });
        }
        let a = random_actions(&spec, &avail, &mut rng);
        writeln!(
            script,
            "step {}",
            a.iter()
                .map(|t| t.to_string())
                .collect::<Vec<_>>()
                .join(" ")
        )
        .unwrap();
        let st = env.step(&a).unwrap();
        need_reset = st.terminated || st.truncated;
        episodes_done += need_reset as usize;
        avail = st.observation.avail_actions.clone();
        recs.push(Rec {
            obs: st.observation.obs,
            state: st.observation.state,
            reward: st.reward,
            terminated: st.terminated,
            truncated: st.truncated,
        });
    }
    env.close();

    let dir = scratch(test);
    let (actions, out) = (dir.join("actions.txt"), dir.join("replay.jsonl"));
    std::fs::write(&actions, &script).unwrap();
    let py = bridge_common::python(test).unwrap();
    let status = Command::new(&py)
        .args([
            "-m",
            "marie_bridge.replay",
            "--adapter",
            adapter,
            "--name",
            name,
        ])
        .arg("--actions")
        .arg(&actions)
        .arg("--out")
        .arg(&out)
        .env("PYTHONPATH", concat!(env!("CARGO_MANIFEST_DIR"), "/python"))
        .status()
        .unwrap();
    assert!(status.success(), "replay failed");
    let text = std::fs::read_to_string(&out).unwrap();
    let lines: Vec<&str> = text.lines().collect();
    assert_eq!(lines.len(), recs.len(), "record count");
    let f32s = |v: &Value| -> Vec<f32> {
        v.as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap() as f32)
            .collect()
    };
    for (i, (line, r)) in lines.iter().zip(&recs).enumerate() {
        let v: Value = serde_json::from_str(line).unwrap();
        let per_agent = v["obs"].as_array().unwrap();
        assert_eq!(per_agent.len(), spec.n_agents);
        for (agent, ob) in per_agent.iter().enumerate() {
            let want = f32s(ob);
            let got = &r.obs[agent * spec.obs_dim..(agent + 1) * spec.obs_dim];
            assert_eq!(
                want.len(),
                obs_dims[agent],
                "record {i} agent {agent}: unpadded size"
            );
            assert_eq!(
                &got[..want.len()],
                &want[..],
                "record {i} agent {agent}: obs"
            );
            assert!(
                got[want.len()..].iter().all(|&x| x == 0.0),
                "record {i} agent {agent}: padding"
            );
        }
        assert_eq!(r.state, f32s(&v["state"]), "record {i}: state");
        assert_eq!(
            r.reward,
            v["reward"].as_f64().unwrap() as f32,
            "record {i}: reward"
        );
        assert_eq!(
            r.terminated,
            v["terminated"].as_bool().unwrap(),
            "record {i}: terminated"
        );
        assert_eq!(
            r.truncated,
            v["truncated"].as_bool().unwrap(),
            "record {i}: truncated"
        );
    }
    assert!(
        episodes_done >= 1 || steps < spec.episode_limit,
        "{test}: no episode finished"
    );
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn mpe_handshake_sizes() {
    let Some(o) = opts("mpe_handshake_sizes", "pettingzoo", "mpe2.simple_spread_v3") else {
        return;
    };
    let mut env = PythonEnv::spawn(&o).unwrap();
    let s = env.spec().clone();
    assert_eq!(s.name, "python:pettingzoo:mpe2.simple_spread_v3");
    assert_eq!(
        (
            s.n_agents,
            s.obs_dim,
            s.state_dim,
            s.n_actions,
            s.action_dims,
            s.episode_limit
        ),
        (3, 18, 54, 5, 1, 25)
    );
    assert_eq!(s.action_space, ActionSpace::Discrete);
    assert_eq!(env.hello().agents, vec!["agent_0", "agent_1", "agent_2"]);
    let ob = env.reset(0).unwrap();
    assert_eq!(
        (ob.obs.len(), ob.state.len(), ob.avail_actions.len()),
        (54, 54, 15)
    );
    assert!(ob.avail_actions.iter().all(|&a| a == 1.0));
    // env args reach the constructor
    let env2 = PythonEnv::spawn(&o.clone().arg("N=4").arg("max_cycles=50")).unwrap();
    assert_eq!((env2.spec().n_agents, env2.spec().episode_limit), (4, 50));
}

#[test]
fn mamujoco_handshake_sizes() {
    for (name, n_agents, obs_dim, obs_dims, dims) in [
        ("HalfCheetah-2x3", 2, 12, vec![12, 12], 3),
        ("HalfCheetah-3x2", 3, 12, vec![11, 12, 10], 2),
        ("Walker2d-2x3", 2, 12, vec![12, 12], 3),
    ] {
        let Some(o) = opts("mamujoco_handshake_sizes", "mamujoco", name) else {
            return;
        };
        let mut env = PythonEnv::spawn(&o).unwrap();
        let s = env.spec().clone();
        assert_eq!(
            (
                s.n_agents,
                s.obs_dim,
                s.state_dim,
                s.n_actions,
                s.action_dims,
                s.episode_limit
            ),
            (n_agents, obs_dim, 17, 256, dims, 1000),
            "{name}"
        );
        assert_eq!(env.hello().obs_dims, obs_dims, "{name}");
        assert_eq!(
            s.action_space,
            ActionSpace::BinnedContinuous {
                low: vec![-1.0; dims],
                high: vec![1.0; dims]
            },
            "{name}"
        );
        let ob = env.reset(0).unwrap();
        assert_eq!(ob.avail_actions.len(), n_agents * 256);
        assert!(ob.avail_actions.iter().all(|&a| a == 1.0));
    }
    let o = opts("mamujoco_handshake_sizes", "mamujoco", "HalfCheetah-2x3").unwrap();
    let env = PythonEnv::spawn(&o.arg("bins=64")).unwrap();
    assert_eq!(env.spec().n_actions, 64);
}

#[test]
fn mpe_1000_steps_equal_python() {
    rollout_equals_python(
        "mpe_1000_steps_equal_python",
        "pettingzoo",
        "mpe2.simple_spread_v3",
        1000,
    );
}

#[test]
fn halfcheetah_2x3_1000_steps_equal_python() {
    rollout_equals_python(
        "halfcheetah_2x3_1000_steps_equal_python",
        "mamujoco",
        "HalfCheetah-2x3",
        1000,
    );
}

#[test]
fn halfcheetah_3x2_1000_steps_equal_python() {
    rollout_equals_python(
        "halfcheetah_3x2_1000_steps_equal_python",
        "mamujoco",
        "HalfCheetah-3x2",
        1000,
    );
}

#[test]
fn walker2d_2x3_1000_steps_equal_python() {
    // random actions make the walker fall: several terminated episodes within 1000 steps
    rollout_equals_python(
        "walker2d_2x3_1000_steps_equal_python",
        "mamujoco",
        "Walker2d-2x3",
        1000,
    );
}

#[test]
fn smax_without_jax_names_pip_command() {
    // CI does not install JaxMARL (about 1 GB); then the error must say how to install it.
    let Some(o) = opts("smax_without_jax_names_pip_command", "smax", "3m") else {
        return;
    };
    match PythonEnv::spawn(&o) {
        Err(marie::env::EnvError::MissingPackage { pip_command, .. }) => {
            assert!(
                pip_command.contains("requirements-smax.txt"),
                "{pip_command}"
            );
        }
        Err(e) => panic!("unexpected error: {e}"),
        Ok(mut env) => {
            // JaxMARL is installed here (MARIE_PYTHON=<venv with requirements-smax.txt>): check SMAC-style
            // sizes and masks: 6 + n_enemies actions, no-op (0) available exactly for dead allies.
            let s = env.spec().clone();
            assert_eq!(
                (
                    s.n_agents,
                    s.n_actions,
                    s.action_dims,
                    s.obs_dim,
                    s.state_dim,
                    s.episode_limit
                ),
                (3, 9, 1, 75, 72, 100)
            );
            let mut rng = SplitMix(3);
            for ep in 0..3 {
                let mut avail = env.reset(ep).unwrap().avail_actions;
                loop {
                    for agent in 0..3 {
                        let row = &avail[agent * 9..agent * 9 + 9];
                        let noop = row[0] == 1.0;
                        assert_eq!(noop, row[1..].iter().all(|&a| a == 0.0), "mask {row:?}");
                    }
                    let st = env.step(&random_actions(&s, &avail, &mut rng)).unwrap();
                    avail = st.observation.avail_actions;
                    if st.terminated || st.truncated {
                        assert!(st.info.dead_allies <= 3 && st.info.dead_enemies <= 3);
                        break;
                    }
                }
            }
        }
    }
    let _ = BridgeOptions::new("smax", "3m");
}
