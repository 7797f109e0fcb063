//! One exported network under tract: hash-checked load, shapes fixed from the manifest, optimised
//! plan, and a single reusable state so that a run spawns nothing.

use std::sync::Arc;

use tract_onnx::prelude::*;

use crate::error::{Error, Result};
use crate::fastconv::{lower_convolutions, ConvPath};
use crate::manifest::Manifest;

/// How many threads a network may use: its lowered convolutions' team, or tract's pool where
/// none was lowered. Results are bit-identical for any count: the work is split by output
/// tiles, never the reduction, so no sum is reordered.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Threads(pub usize);

impl Threads {
    fn run_options(self) -> RunOptions {
        let executor =
            if self.0 <= 1 { multithread::Executor::SingleThread } else { multithread::Executor::multithread(self.0) };
        RunOptions { executor: Some(executor), ..Default::default() }
    }
}

/// How a network is computed: tract's threads, and how its convolutions are lowered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Compute {
    pub threads: Threads,
    pub conv: ConvPath,
}

impl From<Threads> for Compute {
    /// tract's own convolutions: the reference path.
    fn from(threads: Threads) -> Self {
        Compute { threads, conv: ConvPath::Tract }
    }
}

pub struct Network {
    pub file: String,
    state: TypedSimpleState,
    input_names: Vec<String>,
    output_names: Vec<String>,
}

impl Network {
    /// Load `file` from the manifest's folder: verify its sha256, check its tensor names and
    /// shapes against the manifest, optimise, and make the run state.
    pub fn load(manifest: &Manifest, file: &str, compute: impl Into<Compute>) -> Result<Self> {
        let Compute { threads, conv } = compute.into();
        let entry = manifest.entry(file)?;
        let bytes = manifest.read_verified(file)?;
        let mut model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).map_err(|e| Error::tract(file, e))?;
        let inputs = model.input_outlets().map_err(|e| Error::tract(file, e))?.to_vec();
        if inputs.len() != entry.inputs.len() {
            return Err(Error::tract(
                file,
                format!("has {} inputs, the manifest lists {}", inputs.len(), entry.inputs.len()),
            ));
        }
        let mut input_names = Vec::new();
        for (i, outlet) in inputs.iter().enumerate() {
            let name = model.node(outlet.node).name.clone();
            let spec = entry
                .inputs
                .iter()
                .find(|t| t.name == name)
                .ok_or_else(|| Error::MissingTensor { file: file.into(), name: name.clone() })?;
            // The ONNX file's own declared shape must agree with the manifest's.
            let declared = model
                .input_fact(i)
                .map_err(|e| Error::tract(file, e))?
                .shape
                .as_concrete_finite()
                .ok()
                .flatten()
                .map(|s| s.to_vec());
            if let Some(declared) = declared {
                if declared != spec.shape {
                    return Err(Error::ShapeMismatch {
                        file: file.into(),
                        tensor: name,
                        expected: spec.shape.clone(),
                        actual: declared,
                    });
                }
            }
            model = model.with_input_fact(i, f32::fact(&spec.shape).into()).map_err(|e| Error::tract(file, e))?;
            input_names.push(name);
        }
        let mut typed = model.into_typed().and_then(|m| m.into_decluttered()).map_err(|e| Error::tract(file, e))?;
        let scales = entry.int8.as_ref().map(|c| &c.activation_scales);
        let lowered = lower_convolutions(&mut typed, conv, threads.0, scales.unwrap_or(&Default::default()))
            .map_err(|e| Error::tract(file, e))?;
        // A network without convolutions (the heads) has nothing to calibrate.
        if conv == ConvPath::Int8 && scales.is_none() && lowered > 0 {
            log::warn!(
                "{file}: the manifest has no int8 calibration (export with --calibration-frames): \
                        its {lowered} convolutions run on the float path"
            );
        }
        if let (ConvPath::Int8, Some(c)) = (conv, &entry.int8) {
            if !c.float_convolutions.is_empty() {
                log::info!(
                    "{file}: int8 with {} of its convolutions in float, as the export chose to stay within the \
                     accuracy bound (manifest: int8.float_convolutions)",
                    c.float_convolutions.len()
                );
            }
        }
        if conv != ConvPath::Tract && lowered == 0 {
            log::debug!("{file}: no convolution lowered for {conv:?} (CPU without the kernels, or none eligible)");
        }
        let typed = typed.into_optimized().map_err(|e| Error::tract(file, e))?;
        let mut output_names = Vec::new();
        for (i, o) in typed.output_outlets().map_err(|e| Error::tract(file, e))?.iter().enumerate() {
            let name = typed.outlet_label(*o).map(str::to_owned).unwrap_or_else(|| typed.node(o.node).name.clone());
            let spec = entry
                .outputs
                .iter()
                .find(|t| t.name == name)
                .ok_or_else(|| Error::MissingTensor { file: file.into(), name: name.clone() })?;
            let fact = typed.output_fact(i).map_err(|e| Error::tract(file, e))?;
            let shape = fact.shape.as_concrete().map(|s| s.to_vec()).unwrap_or_default();
            if shape != spec.shape {
                return Err(Error::ShapeMismatch {
                    file: file.into(),
                    tensor: name,
                    expected: spec.shape.clone(),
                    actual: shape,
                });
            }
            output_names.push(name);
        }
        for spec in &entry.outputs {
            if !output_names.contains(&spec.name) {
                return Err(Error::MissingTensor { file: file.into(), name: spec.name.clone() });
            }
        }
        // Where our convolutions took the network, their team is its parallelism: tract's own pool
        // for the few ops left (pooling, adds, the heads' matmuls) would be a second set of
        // spinning threads on the same cores, and it costs the team a third of its speed-up.
        let tract_threads = if lowered > 0 { Threads(1) } else { threads };
        let plan = typed.into_runnable_with_options(&tract_threads.run_options()).map_err(|e| Error::tract(file, e))?;
        let state = plan.spawn().map_err(|e| Error::tract(file, e))?;
        Ok(Network { file: file.to_string(), state, input_names, output_names })
    }

    /// Position of input `name` in the argument list of `run`.
    pub fn input_index(&self, name: &str) -> Result<usize> {
        self.input_names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| Error::MissingTensor { file: self.file.clone(), name: name.into() })
    }

    /// Position of output `name` in the result of `run`.
    pub fn output_index(&self, name: &str) -> Result<usize> {
        self.output_names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| Error::MissingTensor { file: self.file.clone(), name: name.into() })
    }

    pub fn input_names(&self) -> &[String] {
        &self.input_names
    }

    /// Run once. Inputs in `input_names` order; outputs in `output_names` order.
    pub fn run(&mut self, inputs: TVec<TValue>) -> Result<TVec<TValue>> {
        self.state.run(inputs).map_err(|e| Error::tract(&self.file, e))
    }

    /// Run once, timing each node of the plan: (node name, op, ms) in plan order. For
    /// performance work (examples/profile.rs); the daemon never calls it.
    pub fn profile(&mut self, inputs: TVec<TValue>) -> Result<Vec<(String, String, f64)>> {
        let mut times = vec![];
        self.state
            .run_plan_with_eval(inputs, |ctx, state, node, input| {
                let t = std::time::Instant::now();
                let out = tract_onnx::tract_core::plan::eval(ctx, state, node, input);
                let info = node.op().info().ok().and_then(|i| i.into_iter().next()).unwrap_or_default();
                times.push((
                    node.name.clone(),
                    format!("{} {info}", node.op().name()),
                    t.elapsed().as_secs_f64() * 1e3,
                ));
                out
            })
            .map_err(|e| Error::tract(&self.file, e))?;
        Ok(times)
    }
}

/// A reusable f32 input tensor: filled in place each tick, passed to tract as a shared handle.
pub struct InputTensor(Arc<Tensor>);

impl InputTensor {
    pub fn zeros(shape: &[usize]) -> Self {
        InputTensor(Arc::new(Tensor::zero::<f32>(shape).expect("f32 zeros")))
    }

    /// Mutable view of the data. tract lets go of an input when its run ends, except where the
    /// optimised graph no longer reads it (a head whose output was folded to a constant): tract
    /// then keeps that value, and the tensor is copied once so that it can be written.
    pub fn as_mut_slice(&mut self) -> &mut [f32] {
        if Arc::get_mut(&mut self.0).is_none() {
            self.0 = Arc::new(self.0.as_ref().clone());
        }
        let t = Arc::get_mut(&mut self.0).expect("a fresh Arc has one owner");
        // Safety of the expect: a fresh Tensor::zero::<f32> is plain f32 memory.
        unsafe { t.as_slice_mut_unchecked::<f32>() }
    }

    pub fn as_slice(&self) -> &[f32] {
        unsafe { self.0.as_slice_unchecked::<f32>() }
    }

    pub fn value(&self) -> TValue {
        TValue::from_const(self.0.clone())
    }
}

/// Read an output as f32.
pub fn as_f32<'a>(file: &str, v: &'a TValue) -> Result<&'a [f32]> {
    v.try_as_plain_ram().and_then(|p| p.as_slice::<f32>()).map_err(|e| Error::tract(file, e))
}
