//! Every op: GPU forward and backward against the f64 reference on fresh random inputs (awkward shapes:
//! 1, primes, not multiples of the tile, above one workgroup), and the reference backward against
//! central finite differences.
//!
//! Tolerances: forward atol 1e-4 + rtol 1e-3 (f32 arithmetic on values of order 1, sums of up to a few
//! hundred terms: accumulated rounding ~ sqrt(n) * 6e-8 * |terms| stays well below); gradients the same,
//! looser (2e-3 / 2e-3) where an op's backward chains several f32 reductions (layer norm, softmax).

mod common;
use common::*;

use marie::graph::ops::elementwise::{BinaryKind, UnaryKind};

const GRAD_TOL: Tol = Tol {
    atol: 2e-4,
    rtol: 2e-3,
};
const LOOSE: Tol = Tol {
    atol: 2e-3,
    rtol: 2e-3,
};

#[test]
fn unary_ops() {
    use UnaryKind::*;
    let cases: Vec<(UnaryKind, Gen)> = vec![
        (Relu, Gen::AwayFromZero(0.05, 2.0)),
        (Gelu, Gen::Uniform(-3.0, 3.0)),
        (Sigmoid, Gen::Uniform(-4.0, 4.0)),
        (Tanh, Gen::Uniform(-3.0, 3.0)),
        (Exp, Gen::Uniform(-2.0, 2.0)),
        (Log, Gen::Uniform(0.2, 3.0)),
        (Neg, Gen::Uniform(-2.0, 2.0)),
        (Affine(-1.7, 0.3), Gen::Uniform(-2.0, 2.0)),
        (Square, Gen::Uniform(-2.0, 2.0)),
        (Sqrt, Gen::Uniform(0.2, 3.0)),
        (Abs, Gen::AwayFromZero(0.05, 2.0)),
        (Symlog, Gen::AwayFromZero(0.05, 5.0)),
    ];
    for (k, gen) in cases {
        for shape in [vec![1], vec![7, 13], vec![3, 1, 347]] {
            check_op(
                &format!("{k:?} {shape:?}"),
                &[f(&shape, gen.clone())],
                F32_TOL,
                GRAD_TOL,
                |g, x| g.unary(x[0], k),
            );
        }
    }
}

#[test]
fn clamp_op() {
    // Values kept away from the clamp edges, where the derivative jumps.
    check_op(
        "clamp",
        &[f(&[5, 41], Gen::AwayFromZero(0.1, 0.9))],
        F32_TOL,
        GRAD_TOL,
        |g, x| {
            let y = g.scale(x[0], 2.0)?;
            let y = g.affine(y, 1.0, 0.0)?;
            g.clamp(y, -1.0, 1.0)
        },
    );
}

#[test]
fn binary_ops_with_broadcasting() {
    use BinaryKind::*;
    let shapes: Vec<(Vec<usize>, Vec<usize>)> = vec![
        (vec![1], vec![1]),
        (vec![5, 7], vec![5, 7]),
        (vec![3, 5, 7], vec![7]),
        (vec![3, 1, 7], vec![1, 5, 1]),
        (vec![263], vec![1]),
        (vec![2, 300], vec![2, 1]),
        (vec![13], vec![2, 3, 13]),
        (vec![1, 300], vec![3, 300]),
    ];
    for k in [
        Add,
        Sub,
        Mul,
        Div,
        SquaredError,
        SmoothL1,
        BceWithLogits,
        Max,
        Min,
    ] {
        for (sa, sb) in &shapes {
            let gb = match k {
                Div => Gen::Uniform(0.5, 2.0),
                BceWithLogits => Gen::Uniform(0.0, 1.0),
                // Max/Min have a kink at a == b: with b broadcast over 300 elements of a, a finite
                // difference step could cross one (CI hit it once). |a| >= 0.05 > |b| keeps them apart.
                Max | Min => Gen::Uniform(-0.04, 0.04),
                _ => Gen::Uniform(-2.0, 2.0),
            };
            let ga = match k {
                Max | Min => Gen::AwayFromZero(0.05, 2.0),
                _ => Gen::Uniform(-2.0, 2.0),
            };
            check_op(
                &format!("{k:?} {sa:?} {sb:?}"),
                &[f(sa, ga), f(sb, gb)],
                F32_TOL,
                GRAD_TOL,
                |g, x| g.binary(x[0], x[1], k),
            );
        }
    }
}

#[test]
fn abs_error_away_from_kink() {
    check_op(
        "abs_error",
        &[
            f(&[4, 9], Gen::AwayFromZero(0.2, 2.0)),
            f(&[4, 9], Gen::Uniform(-0.1, 0.1)),
        ],
        F32_TOL,
        GRAD_TOL,
        |g, x| g.abs_error(x[0], x[1]),
    );
}

#[test]
fn reductions() {
    for shape in [
        vec![1],
        vec![3, 5, 7],
        vec![2, 513],
        vec![1, 1031],
        vec![9000],
    ] {
        let s = shape.clone();
        check_op(
            &format!("sum_all {s:?}"),
            &[f(&s, Gen::Uniform(-1.0, 1.0))],
            Tol {
                atol: 1e-3,
                rtol: 1e-3,
            },
            GRAD_TOL,
            |g, x| g.sum_all(x[0]),
        );
        check_op(
            &format!("mean_all {s:?}"),
            &[f(&s, Gen::Uniform(-1.0, 1.0))],
            F32_TOL,
            GRAD_TOL,
            |g, x| g.mean_all(x[0]),
        );
        for axis in 0..shape.len() as isize {
            check_op(
                &format!("sum_axis {s:?} {axis}"),
                &[f(&s, Gen::Uniform(-1.0, 1.0))],
                Tol {
                    atol: 1e-3,
                    rtol: 1e-3,
                },
                GRAD_TOL,
                |g, x| g.sum_axis(x[0], axis, false),
            );
            check_op(
                &format!("mean_axis {s:?} {axis}"),
                &[f(&s, Gen::Uniform(-1.0, 1.0))],
                F32_TOL,
                GRAD_TOL,
                |g, x| g.mean_axis(x[0], axis, true),
            );
        }
    }
    // Long reductions to few outputs take the chunked two-pass path.
    check_op(
        "sum_axis chunked",
        &[f(&[3, 5000], Gen::Uniform(-1.0, 1.0))],
        Tol {
            atol: 2e-3,
            rtol: 1e-3,
        },
        GRAD_TOL,
        |g, x| g.sum_axis(x[0], 1, false),
    );
    check_op(
        "sum over leading axis",
        &[f(&[4097, 3], Gen::Uniform(-1.0, 1.0))],
        Tol {
            atol: 2e-3,
            rtol: 1e-3,
        },
        GRAD_TOL,
        |g, x| g.sum_axis(x[0], 0, false),
    );
}

#[test]
fn matmul_shapes_and_transposes() {
    let cases: Vec<(Vec<usize>, Vec<usize>, bool, bool)> = vec![
        (vec![1, 1], vec![1, 1], false, false),
        (vec![7, 13], vec![13, 5], false, false),
        (vec![67, 129], vec![129, 71], false, false),
        (vec![13, 7], vec![13, 5], true, false),
        (vec![7, 13], vec![5, 13], false, true),
        (vec![13, 7], vec![5, 13], true, true),
        (vec![3, 11, 17], vec![17, 19], false, false),
        (vec![3, 11, 17], vec![3, 17, 19], false, false),
        (vec![2, 17, 11], vec![2, 19, 17], true, true),
        (vec![2, 3, 5, 7], vec![2, 3, 7, 4], false, false),
        (vec![5, 7], vec![3, 7, 4], false, false),
        (vec![2, 17, 11], vec![17, 19], true, false),
    ];
    for (sa, sb, ta, tb) in cases {
        check_op(
            &format!(
                "matmul {sa:?}{} {sb:?}{}",
                if ta { "T" } else { "" },
                if tb { "T" } else { "" }
            ),
            &[
                f(&sa, Gen::Uniform(-1.0, 1.0)),
                f(&sb, Gen::Uniform(-1.0, 1.0)),
            ],
            F32_TOL,
            GRAD_TOL,
            |g, x| g.matmul_t(x[0], x[1], ta, tb),
        );
    }
}

#[test]
fn shape_ops() {
    check_op(
        "reshape",
        &[f(&[6, 35], Gen::Uniform(-1.0, 1.0))],
        F32_TOL,
        GRAD_TOL,
        |g, x| {
            let y = g.reshape(x[0], &[2, 3, 5, 7])?;
            g.square(y)
        },
    );
    check_op(
        "permute",
        &[f(&[2, 3, 5, 7], Gen::Uniform(-1.0, 1.0))],
        F32_TOL,
        GRAD_TOL,
        |g, x| g.permute(x[0], &[2, 0, 3, 1]),
    );
    check_op(
        "transpose",
        &[f(&[1, 17, 300], Gen::Uniform(-1.0, 1.0))],
        F32_TOL,
        GRAD_TOL,
        |g, x| g.transpose(x[0]),
    );
    check_op(
        "slice",
        &[f(&[4, 11, 6], Gen::Uniform(-1.0, 1.0))],
        F32_TOL,
        GRAD_TOL,
        |g, x| g.slice(x[0], 1, 3, 5),
    );
    check_op(
        "slice last",
        &[f(&[3, 263], Gen::Uniform(-1.0, 1.0))],
        F32_TOL,
        GRAD_TOL,
        |g, x| g.slice(x[0], -1, 262, 1),
    );
    check_op(
        "concat",
        &[
            f(&[3, 2, 5], Gen::Uniform(-1.0, 1.0)),
            f(&[3, 7, 5], Gen::Uniform(-1.0, 1.0)),
            f(&[3, 1, 5], Gen::Uniform(-1.0, 1.0)),
        ],
        F32_TOL,
        GRAD_TOL,
        |g, x| g.concat(x, 1),
    );
    check_op(
        "expand",
        &[f(&[3, 1, 5], Gen::Uniform(-1.0, 1.0))],
        F32_TOL,
        GRAD_TOL,
        |g, x| g.expand(x[0], &[2, 3, 4, 5]),
    );
    check_op(
        "stop_gradient",
        &[
            f(&[5], Gen::Uniform(-1.0, 1.0)),
            fixed(&[5], Gen::Uniform(-1.0, 1.0)),
        ],
        F32_TOL,
        GRAD_TOL,
        |g, x| {
            let s = g.stop_gradient(x[1])?;
            g.mul(x[0], s)
        },
    );
}

#[test]
fn stop_gradient_blocks_the_gradient() {
    let mut g = marie::graph::Graph::new();
    let x = g.input_f32("x", &[5]).unwrap();
    let s = g.stop_gradient(x).unwrap();
    let p = g.mul(x, s).unwrap();
    let loss = g.sum_all(p).unwrap();
    let dx = g.backward(loss, &[x]).unwrap()[0];
    let store = marie::graph::ParamStore::new();
    let exe = marie::graph::GpuExecutor::compile(&gpu(), &g, &store, &[dx]).unwrap();
    let xs = [0.5f32, -1.25, 2.0, 0.75, -0.125];
    exe.set_input_f32("x", &xs).unwrap();
    exe.run().unwrap();
    // d/dx (x * sg(x)) = sg(x) = x, not 2x.
    assert_eq!(exe.read_one(dx).unwrap(), xs.to_vec());
}

#[test]
fn softmax_family() {
    for shape in [vec![1, 2], vec![7, 5], vec![3, 2, 513], vec![300, 9]] {
        check_op(
            &format!("softmax {shape:?}"),
            &[f(&shape, Gen::Uniform(-3.0, 3.0))],
            F32_TOL,
            GRAD_TOL,
            |g, x| g.softmax(x[0]),
        );
        check_op(
            &format!("log_softmax {shape:?}"),
            &[f(&shape, Gen::Uniform(-3.0, 3.0))],
            F32_TOL,
            GRAD_TOL,
            |g, x| g.log_softmax(x[0]),
        );
    }
}

#[test]
fn cross_entropy_with_mask() {
    for (rows, v) in [(1usize, 2usize), (13, 7), (300, 11), (5, 1024)] {
        check_op(
            &format!("cross_entropy {rows}x{v}"),
            &[
                f(&[rows, v], Gen::Uniform(-3.0, 3.0)),
                fixed(&[rows], Gen::Index(v)),
                fixed(&[rows], Gen::Mask(0.7)),
            ],
            F32_TOL,
            GRAD_TOL,
            |g, x| g.cross_entropy(x[0], x[1], x[2]),
        );
    }
}

#[test]
fn layer_norm() {
    for (rows, d) in [(1usize, 2usize), (7, 13), (300, 64), (3, 257)] {
        check_op(
            &format!("layer_norm {rows}x{d}"),
            &[
                f(&[rows, d], Gen::Uniform(-2.0, 2.0)),
                f(&[d], Gen::Uniform(0.5, 1.5)),
                f(&[d], Gen::Uniform(-0.5, 0.5)),
            ],
            F32_TOL,
            LOOSE,
            |g, x| g.layer_norm(x[0], x[1], x[2], 1e-5),
        );
    }
}

#[test]
fn embedding_gather_and_scatter() {
    for (v, d, idx) in [
        (1usize, 3usize, vec![4usize]),
        (17, 5, vec![3, 7]),
        (512, 33, vec![301]),
        (9, 64, vec![2, 3, 37]),
    ] {
        check_op(
            &format!("gather_rows V={v} D={d} idx={idx:?}"),
            &[
                f(&[v, d], Gen::Uniform(-1.0, 1.0)),
                fixed(&idx, Gen::Index(v)),
            ],
            F32_TOL,
            GRAD_TOL,
            |g, x| g.gather_rows(x[0], x[1]),
        );
    }
}

#[test]
fn dropout_mask_matches_reference_and_is_unbiased() {
    use marie::graph::reference::RefState;
    use marie::graph::{Graph, ParamStore, RefExecutor};
    use std::collections::HashMap;
    let n = 20_011;
    let mut g = Graph::new();
    let x = g.input_f32("x", &[n]).unwrap();
    let seed = g.input_u32("seed", &[1]).unwrap();
    let y = g.dropout(x, 0.3, seed).unwrap();
    let loss = g.sum_all(y).unwrap();
    let dx = g.backward(loss, &[x]).unwrap()[0];
    let gpu = gpu();
    let store = ParamStore::new();
    let exe = marie::graph::GpuExecutor::compile(&gpu, &g, &store, &[y, dx]).unwrap();
    let mut rng = marie::rng::Rng::new(common::seed("dropout"));
    let xs: Vec<f32> = (0..n).map(|_| rng.uniform_range(0.5, 1.5) as f32).collect();
    let mut masks = vec![];
    for s in [11u32, 12] {
        exe.set_input_f32("x", &xs).unwrap();
        exe.set_input_u32("seed", &[s]).unwrap();
        exe.run().unwrap();
        let out = exe.read(&[y, dx]).unwrap();
        let mut inputs = HashMap::new();
        inputs.insert(
            "x".to_string(),
            marie::graph::HostTensor::from_f32(&[n], &xs),
        );
        inputs.insert(
            "seed".to_string(),
            marie::graph::HostTensor::new(&[1], vec![s as f64]),
        );
        let r = RefExecutor::run(&g, &mut RefState::from_store(&store), &inputs, &[y, dx]).unwrap();
        assert_close("dropout y", &out[0], &r[0].data, F32_TOL);
        assert_close("dropout dx", &out[1], &r[1].data, F32_TOL);
        let kept = out[0].iter().filter(|&&v| v != 0.0).count() as f64 / n as f64;
        assert!((kept - 0.7).abs() < 0.02, "keep rate {kept}, want 0.7");
        masks.push(out[0].iter().map(|&v| v != 0.0).collect::<Vec<_>>());
    }
    assert_ne!(
        masks[0], masks[1],
        "different seeds must give different masks"
    );
}

#[test]
fn shape_errors_are_clear() {
    let mut g = marie::graph::Graph::new();
    let a = g.input_f32("a", &[3, 4]).unwrap();
    let b = g.input_f32("b", &[5, 6]).unwrap();
    let e = g.matmul(a, b).unwrap_err().to_string();
    assert!(
        e.contains("matmul") && e.contains("[3, 4]") && e.contains("[5, 6]"),
        "{e}"
    );
    let e = g.add(a, b).unwrap_err().to_string();
    assert!(e.contains("broadcast"), "{e}");
}

#[test]
fn state_writes_at_a_gpu_counter_across_runs() {
    use marie::graph::ops::state::Slot;
    use marie::graph::{reference::RefState, Graph, Meta, ParamStore, RefExecutor};
    let mut store = ParamStore::new();
    let buf = store
        .add_state("rollout", Meta::f32(&[5, 3]), None)
        .unwrap();
    let ctr = store.add_state("step", Meta::u32(&[1]), None).unwrap();
    let mut g = Graph::new();
    let x = g.input_f32("x", &[3]).unwrap();
    let (b, c) = (g.param(&store, buf), g.param(&store, ctr));
    let read_prev = g
        .read_at(
            b,
            c,
            Slot {
                scale: 1,
                offset: 4,
            },
        )
        .unwrap(); // the slot written last run
    let y = g.scale(x, 2.0).unwrap();
    g.write_at(
        b,
        y,
        c,
        Slot {
            scale: 1,
            offset: 0,
        },
    )
    .unwrap();
    g.increment(c, 1).unwrap();
    let mut ref_state = RefState::from_store(&store);
    store.attach(&gpu()).unwrap();
    let exe = marie::graph::GpuExecutor::compile(&gpu(), &g, &store, &[read_prev]).unwrap();
    for run in 0..7u32 {
        let xs = [run as f32, 1.5, -(run as f32)];
        exe.set_input_f32("x", &xs).unwrap();
        exe.run().unwrap();
        let got = exe.read_one(read_prev).unwrap();
        let mut inputs = std::collections::HashMap::new();
        inputs.insert(
            "x".to_string(),
            marie::graph::HostTensor::from_f32(&[3], &xs),
        );
        let want = RefExecutor::run(&g, &mut ref_state, &inputs, &[read_prev]).unwrap();
        assert_close("read_at", &got, &want[0].data, F32_TOL);
        if run > 0 {
            assert_eq!(
                got,
                vec![2.0 * (run - 1) as f32, 3.0, -2.0 * (run - 1) as f32],
                "run {run} reads the previous run's block"
            );
        }
    }
    store.pull().unwrap();
    assert_eq!(store.host_words(ctr), &[7]);
    assert_close(
        "state",
        &store.host_f32(buf),
        &ref_state.values[buf.index()].data,
        F32_TOL,
    );
}

#[test]
fn gather_rows_at_a_counter_slot() {
    use marie::graph::ops::state::Slot;
    // Ids past the table read its last row, like gather_rows; the slot wraps modulo the block count.
    for (v, d, slots, n) in [
        (1usize, 4usize, 1usize, 1usize),
        (13, 7, 5, 37),
        (64, 33, 3, 300),
    ] {
        check_op(
            &format!("gather_rows_at V={v} D={d} slots={slots} n={n}"),
            &[
                fixed(&[v, d], Gen::Uniform(-2.0, 2.0)),
                fixed(&[slots, n], Gen::Index(v + 2)),
                fixed(&[1], Gen::Index(50)),
            ],
            F32_TOL,
            GRAD_TOL,
            |g, x| {
                g.gather_rows_at(
                    x[0],
                    x[1],
                    x[2],
                    Slot {
                        scale: 3,
                        offset: 1,
                    },
                )
            },
        );
    }
}
