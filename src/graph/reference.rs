//! The f64 reference interpreter: runs any graph on the host, op by op, with each op's `reference`.
//! It is the second backend of the same graph (tests compare the GPU against it) and stays simple on purpose.

use std::collections::HashMap;

use super::graph::{Graph, Source, Tensor};
use super::params::ParamStore;
use super::tensor::{DType, HostTensor};
use super::{GraphError, Result};

/// Parameter values in f64, indexed like the store.
#[derive(Clone, Debug)]
pub struct RefState {
    pub values: Vec<HostTensor>,
}

impl RefState {
    pub fn from_store(store: &ParamStore) -> RefState {
        let values = store
            .ids()
            .map(|id| {
                let e = store.entry(id);
                let data = match e.meta.dtype {
                    // scratch has no host copy; its GPU buffer starts zeroed, and so does this
                    _ if !store.is_persistent(id) => vec![0.0; e.meta.numel()],
                    DType::F32 => e.data.iter().map(|&w| f32::from_bits(w) as f64).collect(),
                    DType::U32 => e.data.iter().map(|&w| w as f64).collect(),
                };
                HostTensor::new(&e.meta.shape, data)
            })
            .collect();
        RefState { values }
    }
}

/// Nodes that must run to produce `wanted`, plus every node with side effects and its inputs.
pub(crate) fn live_nodes(graph: &Graph, wanted: &[Tensor]) -> Vec<bool> {
    let mut need_value = vec![false; graph.values.len()];
    for &t in wanted {
        need_value[t.index()] = true;
    }
    let mut live = vec![false; graph.nodes.len()];
    for (ni, node) in graph.nodes.iter().enumerate().rev() {
        if node.op.has_side_effects() || node.outputs.iter().any(|o| need_value[o.index()]) {
            live[ni] = true;
            for i in &node.inputs {
                need_value[i.index()] = true;
            }
        }
    }
    live
}

pub struct RefExecutor;

impl RefExecutor {
    /// Runs the graph and returns the `wanted` values; in-place updates land in `state`.
    pub fn run(
        graph: &Graph,
        state: &mut RefState,
        inputs: &HashMap<String, HostTensor>,
        wanted: &[Tensor],
    ) -> Result<Vec<HostTensor>> {
        let live = live_nodes(graph, wanted);
        let mut vals: HashMap<Tensor, HostTensor> = HashMap::new();
        let fetch = |t: Tensor,
                     vals: &HashMap<Tensor, HostTensor>,
                     state: &RefState|
         -> Result<HostTensor> {
            let meta = graph.meta(t);
            if let Some(v) = vals.get(&t) {
                assert_eq!(
                    v.shape, meta.shape,
                    "reference value {t:?} has the wrong shape"
                );
                return Ok(v.clone());
            }
            match &graph.values[t.index()].source {
                Source::Input(name) => {
                    let v = inputs.get(name).ok_or_else(|| GraphError::Input {
                        name: name.clone(),
                        msg: "not given".into(),
                    })?;
                    if v.shape != meta.shape {
                        return Err(GraphError::Input {
                            name: name.clone(),
                            msg: format!("given shape {:?}, graph wants {:?}", v.shape, meta.shape),
                        });
                    }
                    Ok(v.clone())
                }
                Source::Param(id) => Ok(state.values[id.0 as usize].clone()),
                Source::Constant(words) => Ok(HostTensor::new(
                    &meta.shape,
                    match meta.dtype {
                        DType::F32 => words.iter().map(|&w| f32::from_bits(w) as f64).collect(),
                        DType::U32 => words.iter().map(|&w| w as f64).collect(),
                    },
                )),
                Source::Node { .. } => Err(GraphError::Op {
                    op: "reference".into(),
                    msg: format!("value {t:?} used before it was computed"),
                }),
            }
        };
        for (ni, node) in graph.nodes.iter().enumerate() {
            if !live[ni] {
                continue;
            }
            let ins: Vec<HostTensor> = node
                .inputs
                .iter()
                .map(|&t| fetch(t, &vals, state))
                .collect::<Result<_>>()?;
            let refs: Vec<&HostTensor> = ins.iter().collect();
            let metas: Vec<_> = node
                .outputs
                .iter()
                .map(|&o| graph.meta(o).clone())
                .collect();
            let outs = node.op.reference(&refs, &metas);
            assert_eq!(
                outs.len(),
                node.outputs.len(),
                "{}: reference returned the wrong number of outputs",
                node.op.name()
            );
            // In-place updates of state land in the store copy; views need nothing (their output is a copy here).
            if node.op.has_side_effects() {
                for &(o, i) in &node.op.shares_buffer() {
                    let input = node.inputs[i];
                    if let Source::Param(id) = graph.values[input.index()].source {
                        state.values[id.0 as usize] = outs[o].clone();
                    }
                    vals.insert(input, outs[o].clone());
                }
            }
            for (t, v) in node.outputs.iter().zip(outs) {
                debug_assert_eq!(
                    v.shape,
                    graph.meta(*t).shape,
                    "{}: reference output shape",
                    node.op.name()
                );
                vals.insert(*t, v);
            }
        }
        wanted.iter().map(|&t| fetch(t, &vals, state)).collect()
    }
}
