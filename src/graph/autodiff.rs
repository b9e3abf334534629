//! Reverse-mode autodiff: walks the nodes backwards and appends gradient nodes to the same graph.
//! Gradients of a value used several times are summed with `add` nodes in a fixed order (deterministic).

use std::collections::HashMap;

use super::graph::{Graph, Tensor};
use super::tensor::DType;
use super::{GraphError, Result};

impl Graph {
    /// Gradients of the scalar `loss` (shape `[1]` or `[]`) with respect to each of `wrt`, in order.
    /// A value that `loss` does not depend on gets an all-zero gradient.
    pub fn backward(&mut self, loss: Tensor, wrt: &[Tensor]) -> Result<Vec<Tensor>> {
        if self.meta(loss).numel() != 1 {
            return Err(GraphError::Shape(format!(
                "backward needs a scalar loss, got shape {:?}",
                self.shape(loss)
            )));
        }
        let shape = self.shape(loss).to_vec();
        let seed = self.full(&shape, 1.0)?;
        self.backward_from(&[(loss, seed)], wrt)
    }

    /// Vector-Jacobian product from given output gradients.
    pub fn backward_from(
        &mut self,
        seeds: &[(Tensor, Tensor)],
        wrt: &[Tensor],
    ) -> Result<Vec<Tensor>> {
        let n_nodes = self.nodes.len();
        // Which values lie on a path from `wrt`.
        let mut requires = vec![false; self.values.len()];
        for &t in wrt {
            requires[t.index()] = true;
        }
        for node in &self.nodes[..n_nodes] {
            if node.inputs.iter().any(|t| requires[t.index()]) {
                for o in &node.outputs {
                    requires[o.index()] = true;
                }
            }
        }
        let mut grads: HashMap<Tensor, Tensor> = HashMap::new();
        for &(t, g) in seeds {
            self.accumulate(&mut grads, t, g)?;
        }
        for ni in (0..n_nodes).rev() {
            let node = self.nodes[ni].clone();
            let out_grads: Vec<Option<Tensor>> =
                node.outputs.iter().map(|o| grads.get(o).copied()).collect();
            if out_grads.iter().all(|g| g.is_none()) {
                continue;
            }
            let needs: Vec<bool> = node
                .inputs
                .iter()
                .map(|t| requires[t.index()] && self.meta(*t).dtype == DType::F32)
                .collect();
            if !needs.iter().any(|&b| b) {
                continue;
            }
            let in_grads =
                node.op
                    .backward(self, &node.inputs, &node.outputs, &out_grads, &needs)?;
            for (i, g) in in_grads.into_iter().enumerate() {
                if let (true, Some(g)) = (needs[i], g) {
                    if self.shape(g) != self.shape(node.inputs[i]) {
                        return Err(GraphError::Op {
                            op: node.op.name(),
                            msg: format!(
                                "backward produced gradient of shape {:?} for input {i} of shape {:?}",
                                self.shape(g),
                                self.shape(node.inputs[i])
                            ),
                        });
                    }
                    self.accumulate(&mut grads, node.inputs[i], g)?;
                }
            }
        }
        wrt.iter()
            .map(|&t| match grads.get(&t) {
                Some(&g) => Ok(g),
                None => {
                    let s = self.shape(t).to_vec();
                    self.full(&s, 0.0)
                }
            })
            .collect()
    }

    fn accumulate(
        &mut self,
        grads: &mut HashMap<Tensor, Tensor>,
        t: Tensor,
        g: Tensor,
    ) -> Result<()> {
        let total = match grads.get(&t) {
            Some(&prev) => self.add(prev, g)?,
            None => g,
        };
        grads.insert(t, total);
        Ok(())
    }
}
