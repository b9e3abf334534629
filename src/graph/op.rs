//! The `Op` trait: one op = output shapes + f64 reference + backward rule + GPU plan.

use super::graph::{Graph, Tensor};
use super::tensor::{HostTensor, Meta};
use super::Result;
use crate::gpu::AdapterProfile;

/// What an op's GPU plan may look at when choosing kernel variants.
pub struct PlanCtx<'a> {
    pub profile: &'a AdapterProfile,
}

/// A binding of a launch: the op's inputs, outputs, its own scratch buffers, or its textures.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bind {
    In(usize),
    Out(usize),
    Scratch(usize),
    /// The texture filled by the plan's i-th `PlanStep::FillTexture`, bound as a `texture_2d<f32>`
    /// (only at an explicit binding, `Launch::at`).
    Texture(usize),
}

/// Texels per row of a plan texture. Values are laid out flat (texel `i` at `(i % W, i / W)`), so a
/// buffer of any length copies in whole rows plus one partial row and no row padding is needed.
/// Shaders hard-code it as `TEX_ROW_SHIFT` (2^12).
pub const TEXTURE_ROW_TEXELS: u32 = 4096;

/// An rgba32float texture holding `texels` vec4s of a buffer in the flat layout above.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct FlatTexture {
    pub texels: u64,
}

impl FlatTexture {
    /// The texture's (width, height) in texels.
    pub fn size(&self) -> (u32, u32) {
        let w = TEXTURE_ROW_TEXELS as u64;
        (
            self.texels.clamp(1, w) as u32,
            self.texels.div_ceil(w).max(1) as u32,
        )
    }
}

/// One compute dispatch. Binding 0 of the shader is a uniform with `params` (at most 64 words);
/// read-only buffers sit at bindings 1.. (`reads`) and written ones at 8.. (`writes`), so an input bound
/// twice (`x * x`) stays a legal read-only alias.
#[derive(Clone, Debug)]
pub struct Launch {
    pub shader: &'static str,
    pub entry: &'static str,
    pub constants: Vec<(&'static str, f64)>,
    pub params: Vec<u32>,
    pub reads: Vec<Bind>,
    pub writes: Vec<Bind>,
    /// Buffers at explicit binding numbers, for shaders whose entries share one file's bindings.
    pub at: Vec<(u32, Bind)>,
    /// Immediate (push-constant) words, set before the dispatch; empty for most shaders.
    pub immediates: Vec<u32>,
    pub workgroups: [u32; 3],
}

/// First binding number of written buffers.
pub const WRITE_BINDING_BASE: u32 = 8;

impl Launch {
    pub fn new(shader: &'static str, entry: &'static str) -> Launch {
        Launch {
            shader,
            entry,
            constants: vec![],
            params: vec![],
            reads: vec![],
            writes: vec![],
            at: vec![],
            immediates: vec![],
            workgroups: [1, 1, 1],
        }
    }
    pub fn constant(mut self, name: &'static str, v: f64) -> Launch {
        self.constants.push((name, v));
        self
    }
    pub fn params(mut self, p: Vec<u32>) -> Launch {
        self.params = p;
        self
    }
    pub fn reads(mut self, b: &[Bind]) -> Launch {
        self.reads = b.to_vec();
        self
    }
    pub fn writes(mut self, b: &[Bind]) -> Launch {
        self.writes = b.to_vec();
        self
    }
    pub fn at(mut self, binding: u32, b: Bind) -> Launch {
        self.at.push((binding, b));
        self
    }
    pub fn immediates(mut self, words: Vec<u32>) -> Launch {
        self.immediates = words;
        self
    }
    pub fn grid(mut self, wg: [u32; 3]) -> Launch {
        self.workgroups = wg;
        self
    }
    /// A 1-D launch over `threads` invocations of 256-wide workgroups.
    pub fn threads(self, threads: usize) -> Launch {
        self.grid(crate::gpu::grid_1d(threads as u64, 256))
    }
}

#[derive(Clone, Debug)]
pub enum PlanStep {
    Dispatch(Launch),
    /// Zero a buffer (outside a compute pass).
    Clear(Bind),
    /// Copy a buffer's first `texels * 16` bytes into a fresh scratch texture in the flat layout
    /// (outside a pass); the plan's i-th fill is `Bind::Texture(i)`. Lives while the node runs.
    FillTexture {
        src: Bind,
        texture: FlatTexture,
    },
}

/// The GPU work of one node: its scratch buffers (bytes) and steps in order.
#[derive(Clone, Debug, Default)]
pub struct Plan {
    pub scratch: Vec<u64>,
    pub steps: Vec<PlanStep>,
}

impl Plan {
    pub fn one(launch: Launch) -> Plan {
        Plan {
            scratch: vec![],
            steps: vec![PlanStep::Dispatch(launch)],
        }
    }
    pub fn empty() -> Plan {
        Plan::default()
    }
}

pub trait Op: std::fmt::Debug + Send + Sync {
    fn name(&self) -> String;

    /// Output metadata from input metadata; shape errors name the op and the shapes.
    fn infer(&self, inputs: &[&Meta]) -> Result<Vec<Meta>>;

    /// The f64 reference. Outputs listed in `shares_buffer` must also be returned here (their new value).
    fn reference(&self, inputs: &[&HostTensor], outputs: &[Meta]) -> Vec<HostTensor>;

    /// Gradients of the inputs given the gradients of the outputs (None where an output got none).
    /// `needs[i]` says whether input i needs a gradient; return None for the others.
    fn backward(
        &self,
        g: &mut Graph,
        inputs: &[Tensor],
        outputs: &[Tensor],
        grads: &[Option<Tensor>],
        needs: &[bool],
    ) -> Result<Vec<Option<Tensor>>> {
        let _ = (g, inputs, outputs, grads, needs);
        Err(super::GraphError::NotDifferentiable(self.name()))
    }

    /// GPU launches for this node.
    fn plan(&self, cx: &PlanCtx, inputs: &[Meta], outputs: &[Meta]) -> Result<Plan>;

    /// `(output, input)` pairs where the output lives in the input's buffer: views (reshape) and
    /// in-place updates of persistent state (optimizer steps). An in-place input must be a parameter.
    fn shares_buffer(&self) -> Vec<(usize, usize)> {
        vec![]
    }

    /// True for ops that write persistent state and must run even if no output is read.
    fn has_side_effects(&self) -> bool {
        false
    }

    /// Floating-point operations of the op's matrix products (2 per multiply-add), for model FLOPs
    /// counts; 0 for ops whose cost is memory traffic (elementwise, reductions, copies).
    fn matmul_flops(&self, inputs: &[Meta]) -> u64 {
        let _ = inputs;
        0
    }
}
