//! Parameters and other persistent state (optimizer moments, step counters, codebook statistics),
//! shared by every graph that reads or trains them.

use std::collections::HashMap;
use std::sync::Arc;

use super::device::Device;
use super::tensor::{DType, Meta};
use super::{GraphError, Result};
use crate::cpu::CpuBuffer;
use crate::gpu::Gpu;
use crate::rng::Rng;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct ParamId(pub(crate) u32);

impl ParamId {
    pub fn index(self) -> usize {
        self.0 as usize
    }
}

/// How a parameter starts.
#[derive(Clone, Debug)]
pub enum Init {
    Zeros,
    Constant(f32),
    Normal {
        std: f32,
    },
    Uniform {
        bound: f32,
    },
    /// PyTorch's Linear default: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
    KaimingUniform {
        fan_in: usize,
    },
    /// Orthogonal rows/columns over the last two axes, times `gain` (Gram-Schmidt on a Gaussian matrix).
    Orthogonal {
        gain: f32,
    },
    Data(Vec<f32>),
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ParamKind {
    /// Trained by an optimizer.
    Weight,
    /// Persistent model state that is not a weight: the VQ codebook and its EMA statistics, the value
    /// normalizer. Part of a trained model.
    State,
    /// Persistent state of training itself: optimizer moments and step counts, the random streams'
    /// counters. In checkpoints, so a resume continues exactly, but not part of a trained model: a new run
    /// started from another run's weights (`train --init-from`) keeps its own.
    TrainingState,
    /// GPU working memory that every use writes before it reads (imagination's KV caches and rollout
    /// arrays): no host copy, never read back by `pull`, not checkpointed. At the paper's sizes the KV
    /// caches alone are about 10 GB, which a checkpoint or a host mirror must not carry.
    Scratch,
}

#[derive(Clone, Debug)]
pub struct ParamEntry {
    pub name: String,
    pub meta: Meta,
    pub kind: ParamKind,
    /// AdamW applies decoupled weight decay only where this is set (Linear weights, not biases or norms).
    pub weight_decay: bool,
    /// Host copy as raw 32-bit words; authoritative until a GPU is attached, then refreshed by `pull`.
    /// Empty for `Scratch`.
    pub data: Vec<u32>,
}

#[derive(Default)]
pub struct ParamStore {
    entries: Vec<ParamEntry>,
    by_name: HashMap<String, ParamId>,
    device: Option<Device>,
    buffers: Vec<Option<Storage>>,
}

/// Where an entry's device copy lives.
enum Storage {
    /// Counted in `Gpu::memory` while the store holds it.
    Gpu(crate::gpu::Buffer),
    Cpu(CpuBuffer),
}

impl ParamStore {
    pub fn new() -> ParamStore {
        ParamStore::default()
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn ids(&self) -> impl Iterator<Item = ParamId> {
        (0..self.entries.len() as u32).map(ParamId)
    }
    pub fn entry(&self, id: ParamId) -> &ParamEntry {
        &self.entries[id.0 as usize]
    }
    pub fn meta(&self, id: ParamId) -> &Meta {
        &self.entries[id.0 as usize].meta
    }
    pub fn name(&self, id: ParamId) -> &str {
        &self.entries[id.0 as usize].name
    }
    pub fn id(&self, name: &str) -> Option<ParamId> {
        self.by_name.get(name).copied()
    }
    pub fn weights(&self) -> Vec<ParamId> {
        self.ids()
            .filter(|&id| self.entry(id).kind == ParamKind::Weight)
            .collect()
    }
    /// Weights whose name starts with `prefix` (a module's parameters).
    pub fn weights_under(&self, prefix: &str) -> Vec<ParamId> {
        self.ids()
            .filter(|&id| {
                self.entry(id).kind == ParamKind::Weight && self.name(id).starts_with(prefix)
            })
            .collect()
    }
    /// Total number of weight scalars under a prefix.
    pub fn count_under(&self, prefix: &str) -> usize {
        self.weights_under(prefix)
            .iter()
            .map(|&id| self.meta(id).numel())
            .sum()
    }

    /// Adds a trainable f32 parameter.
    pub fn add(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        weight_decay: bool,
        rng: &mut Rng,
    ) -> Result<ParamId> {
        let data = init_values(shape, &init, rng)?;
        self.insert(ParamEntry {
            name: name.into(),
            meta: Meta::f32(shape),
            kind: ParamKind::Weight,
            weight_decay,
            data: bytemuck::cast_slice(&data).to_vec(),
        })
    }

    /// Adds persistent non-trainable state (f32 or u32), zero-initialised unless `data` is given.
    pub fn add_state(&mut self, name: &str, meta: Meta, data: Option<Vec<u32>>) -> Result<ParamId> {
        let data = data.unwrap_or_else(|| vec![0; meta.numel()]);
        if data.len() != meta.numel() {
            return Err(GraphError::Shape(format!(
                "state '{name}' of shape {:?} given {} words",
                meta.shape,
                data.len()
            )));
        }
        self.insert(ParamEntry {
            name: name.into(),
            meta,
            kind: ParamKind::State,
            weight_decay: false,
            data,
        })
    }

    /// The model state with this name, created zeroed if it does not exist yet.
    pub fn state_or_zeros(&mut self, name: &str, meta: Meta) -> Result<ParamId> {
        self.persistent_or_zeros(name, meta, ParamKind::State)
    }

    /// The training state with this name (optimizer moments, step and seed counters; see
    /// [`ParamKind::TrainingState`]), created zeroed if it does not exist yet.
    pub fn training_state_or_zeros(&mut self, name: &str, meta: Meta) -> Result<ParamId> {
        self.persistent_or_zeros(name, meta, ParamKind::TrainingState)
    }

    fn persistent_or_zeros(&mut self, name: &str, meta: Meta, kind: ParamKind) -> Result<ParamId> {
        if let Some(id) = self.id(name) {
            let e = self.entry(id);
            if e.meta != meta || e.kind != kind {
                return Err(GraphError::Shape(format!(
                    "state '{name}' exists as {:?} {:?}, wanted {kind:?} {meta:?}",
                    e.kind, e.meta
                )));
            }
            return Ok(id);
        }
        self.add_state(name, meta, None)?;
        let id = self.id(name).expect("just added");
        self.entries[id.index()].kind = kind;
        Ok(id)
    }

    /// GPU scratch memory with this name (zeroed when created), created if it does not exist yet;
    /// see [`ParamKind::Scratch`].
    pub fn scratch(&mut self, name: &str, meta: Meta) -> Result<ParamId> {
        if let Some(id) = self.id(name) {
            let e = self.entry(id);
            if e.meta != meta || e.kind != ParamKind::Scratch {
                return Err(GraphError::Shape(format!(
                    "'{name}' exists as {:?} {:?}, wanted scratch {:?}",
                    e.kind, e.meta, meta
                )));
            }
            return Ok(id);
        }
        self.insert(ParamEntry {
            name: name.into(),
            meta,
            kind: ParamKind::Scratch,
            weight_decay: false,
            data: Vec::new(),
        })
    }

    /// Whether checkpoints and `pull` carry this entry (everything but scratch).
    pub fn is_persistent(&self, id: ParamId) -> bool {
        self.entry(id).kind != ParamKind::Scratch
    }

    fn insert(&mut self, e: ParamEntry) -> Result<ParamId> {
        if self.by_name.contains_key(&e.name) {
            return Err(GraphError::DuplicateParam(e.name));
        }
        let id = ParamId(self.entries.len() as u32);
        self.by_name.insert(e.name.clone(), id);
        let buffer = match &self.device {
            Some(d) => Some(upload(d, &e)?),
            None => None,
        };
        self.entries.push(e);
        self.buffers.push(buffer);
        Ok(id)
    }

    /// Gives every entry (present and future) a buffer on `device` holding its current value.
    pub fn attach(&mut self, device: impl Into<Device>) -> Result<()> {
        let device = device.into();
        for (i, e) in self.entries.iter().enumerate() {
            self.buffers[i] = Some(upload(&device, e)?);
        }
        self.device = Some(device);
        Ok(())
    }

    pub fn device(&self) -> Option<&Device> {
        self.device.as_ref()
    }

    pub fn gpu(&self) -> Option<&Arc<Gpu>> {
        self.device.as_ref().and_then(|d| d.as_gpu())
    }

    /// The entry's GPU buffer (when attached to a GPU).
    pub fn buffer(&self, id: ParamId) -> Option<&wgpu::Buffer> {
        match &self.buffers[id.0 as usize] {
            Some(Storage::Gpu(b)) => Some(b.raw()),
            _ => None,
        }
    }

    /// The entry's host buffer (when attached to the CPU backend).
    pub fn cpu_buffer(&self, id: ParamId) -> Option<&CpuBuffer> {
        match &self.buffers[id.0 as usize] {
            Some(Storage::Cpu(b)) => Some(b),
            _ => None,
        }
    }

    /// Refreshes every host copy (all but scratch) from the device (one readback on a GPU).
    pub fn pull(&mut self) -> Result<()> {
        let kept = |e: &ParamEntry| e.kind != ParamKind::Scratch;
        match self.device.clone() {
            None => Ok(()),
            Some(Device::Cpu(_) | Device::Reference) => {
                for (e, b) in self.entries.iter_mut().zip(&self.buffers) {
                    if let (true, Some(Storage::Cpu(b))) = (kept(e), b) {
                        e.data = b.read(e.meta.numel());
                    }
                }
                Ok(())
            }
            Some(Device::Gpu(gpu)) => {
                let parts: Vec<(&wgpu::Buffer, u64)> = self
                    .entries
                    .iter()
                    .zip(&self.buffers)
                    .filter(|(e, _)| kept(e))
                    .map(|(e, b)| match b {
                        Some(Storage::Gpu(b)) => (b.raw(), e.meta.bytes()),
                        _ => unreachable!("every entry has a buffer once attached"),
                    })
                    .collect();
                let mut bytes = gpu.read_buffers(&parts)?.into_iter();
                for e in self.entries.iter_mut().filter(|e| kept(e)) {
                    e.data = bytemuck::pod_collect_to_vec(&bytes.next().unwrap());
                }
                Ok(())
            }
        }
    }

    /// Sets an entry's value (host copy and GPU buffer).
    pub fn set_words(&mut self, id: ParamId, words: &[u32]) -> Result<()> {
        let e = &mut self.entries[id.0 as usize];
        if words.len() != e.meta.numel() {
            return Err(GraphError::Shape(format!(
                "'{}' has {} elements, given {}",
                e.name,
                e.meta.numel(),
                words.len()
            )));
        }
        if e.kind != ParamKind::Scratch {
            e.data = words.to_vec();
        }
        match (&self.device, &self.buffers[id.0 as usize]) {
            (Some(Device::Gpu(gpu)), Some(Storage::Gpu(buf))) => {
                gpu.queue.write_buffer(buf, 0, bytemuck::cast_slice(words))
            }
            (_, Some(Storage::Cpu(buf))) => buf.write(words),
            _ => {}
        }
        Ok(())
    }

    pub fn set_f32(&mut self, id: ParamId, values: &[f32]) -> Result<()> {
        self.set_words(id, bytemuck::cast_slice(values))
    }

    /// Host copy as f32 (call `pull` first if a GPU has trained it; empty for scratch: use `read_f32`).
    pub fn host_f32(&self, id: ParamId) -> Vec<f32> {
        let e = self.entry(id);
        match e.meta.dtype {
            DType::F32 => bytemuck::cast_slice(&e.data).to_vec(),
            DType::U32 => e.data.iter().map(|&w| w as f32).collect(),
        }
    }

    pub fn host_words(&self, id: ParamId) -> &[u32] {
        &self.entries[id.0 as usize].data
    }

    /// Reads one entry from its device if attached, else the host copy.
    pub fn read_f32(&self, id: ParamId) -> Result<Vec<f32>> {
        let words: Vec<u32> = match (&self.device, &self.buffers[id.0 as usize]) {
            (Some(Device::Gpu(gpu)), Some(Storage::Gpu(buf))) => {
                let b = gpu.read_buffers(&[(buf, self.meta(id).bytes())])?.remove(0);
                bytemuck::pod_collect_to_vec(&b)
            }
            (_, Some(Storage::Cpu(buf))) => buf.read(self.meta(id).numel()),
            _ => return Ok(self.host_f32(id)),
        };
        Ok(match self.meta(id).dtype {
            DType::F32 => bytemuck::cast_slice(&words).to_vec(),
            DType::U32 => words.iter().map(|&w| w as f32).collect(),
        })
    }

    pub fn entries(&self) -> &[ParamEntry] {
        &self.entries
    }
}

fn upload(device: &Device, e: &ParamEntry) -> Result<Storage> {
    match device {
        Device::Gpu(gpu) => {
            let buf = gpu.storage_buffer(&e.name, e.meta.bytes())?;
            if !e.data.is_empty() {
                gpu.queue
                    .write_buffer(&buf, 0, bytemuck::cast_slice(&e.data));
            }
            Ok(Storage::Gpu(buf))
        }
        Device::Cpu(_) | Device::Reference => {
            let buf = CpuBuffer::zeroed(e.meta.numel());
            if !e.data.is_empty() {
                buf.write(&e.data);
            }
            Ok(Storage::Cpu(buf))
        }
    }
}

fn init_values(shape: &[usize], init: &Init, rng: &mut Rng) -> Result<Vec<f32>> {
    let n: usize = shape.iter().product();
    Ok(match init {
        Init::Zeros => vec![0.0; n],
        Init::Constant(c) => vec![*c; n],
        Init::Normal { std } => (0..n)
            .map(|_| (rng.normal() * *std as f64) as f32)
            .collect(),
        Init::Uniform { bound } => (0..n)
            .map(|_| rng.uniform_range(-*bound as f64, *bound as f64) as f32)
            .collect(),
        Init::KaimingUniform { fan_in } => {
            let b = 1.0 / (*fan_in.max(&1) as f64).sqrt();
            (0..n).map(|_| rng.uniform_range(-b, b) as f32).collect()
        }
        Init::Orthogonal { gain } => orthogonal(shape, *gain as f64, rng),
        Init::Data(d) => {
            if d.len() != n {
                return Err(GraphError::Shape(format!(
                    "init data of {} values for shape {shape:?}",
                    d.len()
                )));
            }
            d.clone()
        }
    })
}

/// Orthogonal init over the last two axes: the smaller side gets orthonormal vectors.
fn orthogonal(shape: &[usize], gain: f64, rng: &mut Rng) -> Vec<f32> {
    let (rows, cols) = match shape.len() {
        0 => (1, 1),
        1 => (1, shape[0]),
        _ => (
            shape[..shape.len() - 1].iter().product(),
            shape[shape.len() - 1],
        ),
    };
    let (k, len, transpose) = if rows <= cols {
        (rows, cols, false)
    } else {
        (cols, rows, true)
    };
    let mut vecs: Vec<Vec<f64>> = Vec::with_capacity(k);
    while vecs.len() < k {
        let mut v: Vec<f64> = (0..len).map(|_| rng.normal()).collect();
        for u in &vecs {
            let d: f64 = v.iter().zip(u).map(|(a, b)| a * b).sum();
            v.iter_mut().zip(u).for_each(|(a, b)| *a -= d * b);
        }
        let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm > 1e-8 {
            v.iter_mut().for_each(|x| *x /= norm);
            vecs.push(v);
        }
    }
    let mut out = vec![0f32; rows * cols];
    for (i, v) in vecs.iter().enumerate() {
        for (j, &x) in v.iter().enumerate() {
            let (r, c) = if transpose { (j, i) } else { (i, j) };
            out[r * cols + c] = (x * gain) as f32;
        }
    }
    out
}
