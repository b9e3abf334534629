//! World-model structure: parameter counts at the paper's dims, and the training losses on the GPU
//! against the f64 reference at a tiny size.

mod common;

use marie::agent::AgentDims;
use marie::world_model::{count_params, WorldModelDims};

#[test]
fn parameter_counts_match_the_reference_code_on_3s_vs_5z() {
    // 3s_vs_5z: obs 48, 11 actions, 3 agents. Reference counts from the MARIE code (marie-code-facts.md).
    let pc = count_params(
        &WorldModelDims::smac(3, 48, 11),
        &AgentDims::smac(3, 48, 11),
    )
    .unwrap();
    let want = [
        ("tokenizer", pc.tokenizer, 1_207_344usize),
        ("embeddings", pc.embeddings, 203_008),
        ("transformer", pc.transformer, 7_898_112),
        ("perceiver", pc.perceiver, 3_948_800),
        ("heads", pc.heads, 598_296),
        ("actor", pc.actor, 130_315),
        ("critic", pc.critic, 523_521),
        ("total", pc.total_params, 14_509_396),
    ];
    for (name, got, want) in want {
        let rel = (got as f64 - want as f64).abs() / want as f64;
        assert!(
            rel <= 0.01,
            "{name}: {got} vs reference {want} ({:.3}% off)",
            rel * 100.0
        );
    }
    assert_eq!(pc.transformer, 7_898_112);
    assert_eq!(pc.tokenizer, 1_207_344);
    assert_eq!(pc.heads, 598_296);
    assert_eq!(pc.actor, 130_315);
    assert_eq!(pc.critic, 523_521);
}

use common::*;
use marie::graph::reference::RefState;
use marie::graph::{DType, GpuExecutor, Graph, HostTensor, ParamStore, RefExecutor};
use marie::nn::blocks::Dropout;
use marie::rng::Rng;
use marie::world_model::dynamics::{token_segments, WindowInputs};
use marie::world_model::{Aggregation, Dynamics};
use std::collections::HashMap;

fn tiny_dims(aggregation: Aggregation) -> WorldModelDims {
    let mut d = WorldModelDims::smac(3, 10, 5);
    d.tokens = 3;
    d.codes = 11;
    d.code_dim = 4;
    d.width = 16;
    d.layers = 2;
    d.heads = 2;
    d.context_steps = 4;
    d.perceiver_heads = 2;
    d.perceiver_head_dim = 8;
    d.perceiver_self_blocks = 1;
    d.perceiver_ff_hidden = 24;
    d.head_hidden = 16;
    d.aggregation = aggregation;
    d
}

#[test]
fn world_model_losses_match_reference_for_every_aggregation() {
    for agg in [
        Aggregation::Perceiver,
        Aggregation::SelfAttention,
        Aggregation::None,
    ] {
        let d = tiny_dims(agg);
        let (b, n, l, k, a) = (2usize, d.n_agents, 4usize, d.tokens, d.n_actions);
        let mut rng = Rng::new(seed("wm-losses"));
        let mut store = ParamStore::new();
        let dynm = Dynamics::new(&mut store, &mut rng, &d).unwrap();
        let mut g = Graph::new();
        let t = l * d.step_tokens();
        let inp = WindowInputs {
            tokens: g.input("tokens", &[b, n, l, k], DType::U32).unwrap(),
            actions: g.input("actions", &[b, n, l], DType::U32).unwrap(),
            rewards: g.input_f32("rewards", &[b, l]).unwrap(),
            dones: g.input_f32("dones", &[b, l]).unwrap(),
            avail_next: g.input_f32("avail_next", &[b, n, l, a]).unwrap(),
            valid: g.input_f32("valid", &[b, l]).unwrap(),
            next_valid: g.input_f32("next_valid", &[b, l]).unwrap(),
            segments: g.input("segments", &[b * n, t], DType::U32).unwrap(),
        };
        let losses = dynm.losses(&mut g, &store, &inp, Dropout::OFF).unwrap();
        let params = marie::nn::param_values(&mut g, &store, &store.weights());
        let grads = g.backward(losses.total, &params).unwrap();
        // Episode 0 ends at step 1 in the first window; the second window is one episode with a padded last step.
        let segments = [0u32, 0, 1, 1, 5, 5, 5, 5];
        let dones = [0f32, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0];
        let valid = [1f32, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.0];
        let next_valid = [1f32, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 0.0];
        let mut vals: HashMap<String, (Vec<usize>, Vec<f64>)> = HashMap::new();
        let r = |rng: &mut Rng, n: usize, k: usize| {
            (0..n).map(|_| rng.below(k) as f64).collect::<Vec<_>>()
        };
        vals.insert(
            "tokens".into(),
            (vec![b, n, l, k], r(&mut rng, b * n * l * k, d.codes)),
        );
        vals.insert("actions".into(), (vec![b, n, l], r(&mut rng, b * n * l, a)));
        vals.insert(
            "rewards".into(),
            (
                vec![b, l],
                (0..b * l).map(|_| rng.uniform_range(0.0, 2.0)).collect(),
            ),
        );
        vals.insert(
            "dones".into(),
            (vec![b, l], dones.iter().map(|&x| x as f64).collect()),
        );
        vals.insert(
            "avail_next".into(),
            (vec![b, n, l, a], r(&mut rng, b * n * l * a, 2)),
        );
        vals.insert(
            "valid".into(),
            (vec![b, l], valid.iter().map(|&x| x as f64).collect()),
        );
        vals.insert(
            "next_valid".into(),
            (vec![b, l], next_valid.iter().map(|&x| x as f64).collect()),
        );
        let bias = token_segments(&segments, b, n, l, d.step_tokens());
        vals.insert(
            "segments".into(),
            (vec![b * n, t], bias.iter().map(|&x| x as f64).collect()),
        );
        let inputs: HashMap<String, HostTensor> = vals
            .iter()
            .map(|(k, (s, v))| (k.clone(), HostTensor::new(s, v.clone())))
            .collect();
        let mut wanted = vec![
            losses.obs,
            losses.reward,
            losses.discount,
            losses.avail,
            losses.total,
        ];
        wanted.extend(&grads);
        let reference =
            RefExecutor::run(&g, &mut RefState::from_store(&store), &inputs, &wanted).unwrap();
        store.attach(&gpu()).unwrap();
        let exe = GpuExecutor::compile(&gpu(), &g, &store, &wanted).unwrap();
        for (name, (_, v)) in &vals {
            if name == "tokens" || name == "actions" || name == "segments" {
                exe.set_input_u32(name, &v.iter().map(|&x| x as u32).collect::<Vec<_>>())
                    .unwrap();
            } else {
                exe.set_input_f32(name, &v.iter().map(|&x| x as f32).collect::<Vec<_>>())
                    .unwrap();
            }
        }
        exe.run().unwrap();
        let got = exe.read(&wanted).unwrap();
        for (i, name) in ["obs", "reward", "discount", "avail", "total"]
            .iter()
            .enumerate()
        {
            assert_close(
                &format!("{agg:?} loss {name}"),
                &got[i],
                &reference[i].data,
                Tol {
                    atol: 1e-4,
                    rtol: 1e-4,
                },
            );
        }
        // The obs loss starts near ln(codes) for a fresh model.
        assert!(
            (reference[0].data[0] - (d.codes as f64).ln()).abs() < 0.5,
            "obs loss {}",
            reference[0].data[0]
        );
        for (j, &p) in params.iter().enumerate() {
            let name = store.name(g.param_of(p).unwrap()).to_string();
            assert_close(
                &format!("{agg:?} grad {name}"),
                &got[5 + j],
                &reference[5 + j].data,
                Tol {
                    atol: 1e-4,
                    rtol: 2e-3,
                },
            );
        }
    }
}
