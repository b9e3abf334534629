//! The graph builder: values and nodes in build order.

use std::collections::HashMap;
use std::sync::Arc;

use super::op::Op;
use super::params::{ParamId, ParamStore};
use super::tensor::{DType, Meta};
use super::{GraphError, Result};

/// A value in a graph (an input, parameter, constant or op output).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Tensor(pub(crate) u32);

impl Tensor {
    pub fn index(self) -> usize {
        self.0 as usize
    }
    pub fn from_index(i: usize) -> Tensor {
        Tensor(i as u32)
    }
}

#[derive(Clone, Debug)]
pub enum Source {
    /// Written by the caller before each run.
    Input(String),
    /// Lives in the `ParamStore`, shared across graphs.
    Param(ParamId),
    /// Fixed data uploaded once at compile time (raw 32-bit words).
    Constant(Arc<Vec<u32>>),
    Node {
        node: usize,
        index: usize,
    },
}

#[derive(Clone, Debug)]
pub struct Value {
    pub meta: Meta,
    pub source: Source,
}

#[derive(Clone, Debug)]
pub struct Node {
    pub op: Arc<dyn Op>,
    pub inputs: Vec<Tensor>,
    pub outputs: Vec<Tensor>,
}

#[derive(Clone, Debug, Default)]
pub struct Graph {
    pub values: Vec<Value>,
    pub nodes: Vec<Node>,
    inputs: HashMap<String, Tensor>,
    params: HashMap<ParamId, Tensor>,
    /// Salt for ops that draw random numbers, so two dropout layers never share a mask.
    next_salt: u32,
}

impl Graph {
    pub fn new() -> Graph {
        Graph::default()
    }

    pub fn meta(&self, t: Tensor) -> &Meta {
        &self.values[t.index()].meta
    }

    pub fn shape(&self, t: Tensor) -> &[usize] {
        &self.values[t.index()].meta.shape
    }

    fn push_value(&mut self, meta: Meta, source: Source) -> Tensor {
        self.values.push(Value { meta, source });
        Tensor((self.values.len() - 1) as u32)
    }

    /// A value written by the caller before each run, by name.
    pub fn input(&mut self, name: &str, shape: &[usize], dtype: DType) -> Result<Tensor> {
        if self.inputs.contains_key(name) {
            return Err(GraphError::Input {
                name: name.into(),
                msg: "declared twice".into(),
            });
        }
        let t = self.push_value(
            Meta {
                shape: shape.to_vec(),
                dtype,
            },
            Source::Input(name.into()),
        );
        self.inputs.insert(name.into(), t);
        Ok(t)
    }

    pub fn input_f32(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.input(name, shape, DType::F32)
    }

    pub fn input_u32(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.input(name, shape, DType::U32)
    }

    pub fn input_named(&self, name: &str) -> Option<Tensor> {
        self.inputs.get(name).copied()
    }

    pub fn inputs(&self) -> impl Iterator<Item = (&String, &Tensor)> {
        self.inputs.iter()
    }

    /// The graph value of a stored parameter (one value per parameter, however often it is asked for).
    pub fn param(&mut self, store: &ParamStore, id: ParamId) -> Tensor {
        if let Some(&t) = self.params.get(&id) {
            return t;
        }
        let t = self.push_value(store.meta(id).clone(), Source::Param(id));
        self.params.insert(id, t);
        t
    }

    pub fn param_by_name(&mut self, store: &ParamStore, name: &str) -> Result<Tensor> {
        let id = store
            .id(name)
            .ok_or_else(|| GraphError::UnknownParam(name.into()))?;
        Ok(self.param(store, id))
    }

    /// The parameter a value stands for, if it is one.
    pub fn param_of(&self, t: Tensor) -> Option<ParamId> {
        match self.values[t.index()].source {
            Source::Param(id) => Some(id),
            _ => None,
        }
    }

    pub fn constant_f32(&mut self, shape: &[usize], data: &[f32]) -> Result<Tensor> {
        let meta = Meta::f32(shape);
        if meta.numel() != data.len() {
            return Err(GraphError::Shape(format!(
                "constant of shape {shape:?} given {} values",
                data.len()
            )));
        }
        Ok(self.push_value(
            meta,
            Source::Constant(Arc::new(bytemuck::cast_slice(data).to_vec())),
        ))
    }

    pub fn constant_u32(&mut self, shape: &[usize], data: &[u32]) -> Result<Tensor> {
        let meta = Meta::u32(shape);
        if meta.numel() != data.len() {
            return Err(GraphError::Shape(format!(
                "constant of shape {shape:?} given {} values",
                data.len()
            )));
        }
        Ok(self.push_value(meta, Source::Constant(Arc::new(data.to_vec()))))
    }

    pub fn scalar(&mut self, v: f32) -> Result<Tensor> {
        self.constant_f32(&[1], &[v])
    }

    pub fn fresh_salt(&mut self) -> u32 {
        self.next_salt += 1;
        self.next_salt.wrapping_mul(0x9E37_79B9)
    }

    /// Appends a node; checks shapes through the op's `infer`.
    pub fn apply(&mut self, op: impl Op + 'static, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        self.apply_arc(Arc::new(op), inputs)
    }

    pub fn apply_arc(&mut self, op: Arc<dyn Op>, inputs: &[Tensor]) -> Result<Vec<Tensor>> {
        let metas: Vec<&Meta> = inputs
            .iter()
            .map(|&t| &self.values[t.index()].meta)
            .collect();
        let outs = op.infer(&metas).map_err(|e| match e {
            GraphError::Shape(msg) => GraphError::Shape(format!("{}: {msg}", op.name())),
            other => other,
        })?;
        let node = self.nodes.len();
        let outputs: Vec<Tensor> = outs
            .into_iter()
            .enumerate()
            .map(|(index, meta)| self.push_value(meta, Source::Node { node, index }))
            .collect();
        self.nodes.push(Node {
            op,
            inputs: inputs.to_vec(),
            outputs: outputs.clone(),
        });
        Ok(outputs)
    }

    /// `apply` for single-output ops.
    /// Matrix-product FLOPs of every node (see [`Op::matmul_flops`]).
    pub fn matmul_flops(&self) -> u64 {
        self.nodes
            .iter()
            .map(|n| {
                let metas: Vec<Meta> = n.inputs.iter().map(|&t| self.meta(t).clone()).collect();
                n.op.matmul_flops(&metas)
            })
            .sum()
    }

    pub fn apply1(&mut self, op: impl Op + 'static, inputs: &[Tensor]) -> Result<Tensor> {
        Ok(self.apply(op, inputs)?[0])
    }

    pub fn producer(&self, t: Tensor) -> Option<usize> {
        match self.values[t.index()].source {
            Source::Node { node, .. } => Some(node),
            _ => None,
        }
    }
}
