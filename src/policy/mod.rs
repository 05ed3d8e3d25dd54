//! The GRIL policy: loads an ONNX model with tract-onnx, checks it against the model contract
//! (docs/architecture.md, "Model (ONNX)"), optimizes it once and runs it per frame.
//!
//! Contract, checked at load and refused with a [`PolicyError`] that says why:
//! - input `image`: uint8, NHWC `[1, H, W, 3]`, H and W fixed in the file;
//! - optional input `context`: float32 `[1, C]`, present exactly when the metadata declare
//!   `gril.context` (with `gril.context_threshold`); the policy feeds it itself from its own
//!   last outputs ([`context::TurnMemory`]); [`Policy::reset_context`] clears it on engage;
//! - output `action`: float32 `[1, 4]` (roll, pitch, yaw_rate, throttle, each in [-1, 1]);
//! - output `gaze`: float32 `[1, 2]`, present for `gril`/`agil`, absent for `bc`/`cgl`;
//! - `metadata_props`: `gril.method`, `gril.action_order`, `gril.input`, `gril.quantization`,
//!   `gril.dataset`, `gril.train_config` (see [`ModelMetadata`]);
//! - the file's sha256 equals the configured one (when one is configured).
//!
//! Per frame, [`Policy::infer`] copies the model-sized RGB bytes into a tensor it owns and runs
//! the one spawned tract state: no plan is rebuilt and the input buffer is reused.

pub mod context;
pub mod testmodel;

pub use context::{ContextKind, ContextSpec, TurnMemory};

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use prost::Message as _;
use sha2::{Digest, Sha256};
use tract_onnx::pb;
use tract_onnx::prelude::*;

/// Output order of `action`, as `gril.action_order` must spell it.
pub const ACTION_ORDER: &str = "roll,pitch,yaw_rate,throttle";
/// Name of the model's only input.
pub const INPUT_NAME: &str = "image";
/// Name of the action output.
pub const ACTION_OUTPUT: &str = "action";
/// Name of the optional gaze output.
pub const GAZE_OUTPUT: &str = "gaze";

/// Why a model was refused or a frame could not be run.
#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    /// The model file could not be read.
    #[error("cannot read model file {path}: {source}")]
    Io {
        /// File that was opened.
        path: PathBuf,
        /// Underlying error.
        source: std::io::Error,
    },
    /// The configured sha256 is not 64 hex digits.
    #[error("configured model sha256 {0:?} is not 64 hexadecimal digits")]
    BadExpectedHash(String),
    /// The file's sha256 differs from the configured one.
    #[error("model file {path} has sha256 {actual}, but the configuration expects {expected}; refusing to load it")]
    HashMismatch {
        /// File that was hashed.
        path: PathBuf,
        /// Hash from the configuration.
        expected: String,
        /// Hash of the file.
        actual: String,
    },
    /// The bytes are not a decodable ONNX protobuf (corrupt or truncated file).
    #[error("model is not a valid ONNX protobuf (corrupt or truncated file?): {0}")]
    Protobuf(String),
    /// A required `metadata_props` key is absent.
    #[error("model metadata_props lack `{0}` (required by the model contract)")]
    MissingMetadata(&'static str),
    /// A `metadata_props` value is not one the contract allows.
    #[error("model metadata `{key}` = {value:?}: expected {expected}")]
    BadMetadata {
        /// Metadata key.
        key: &'static str,
        /// Value found in the file.
        value: String,
        /// What the contract allows.
        expected: String,
    },
    /// The model's method is not the configured one.
    #[error("model is a `{found}` model, but the configuration expects `{expected}`")]
    MethodMismatch {
        /// Method from the configuration.
        expected: String,
        /// Method from the model's metadata.
        found: String,
    },
    /// The context input and the `gril.context` metadata do not agree, or either is malformed.
    #[error("model context does not match the contract: {0}")]
    Context(String),
    /// The input does not match `image`: uint8 `[1, H, W, 3]`.
    #[error("model input does not match the contract (`image`: uint8 [1, H, W, 3]): {0}")]
    Input(String),
    /// A required output is absent.
    #[error("model has no `{0}` output (required by the model contract)")]
    MissingOutput(&'static str),
    /// An output has the wrong type or shape, or is not part of the contract.
    #[error("model output `{name}` does not match the contract: {reason}")]
    Output {
        /// Output name.
        name: String,
        /// What is wrong with it.
        reason: String,
    },
    /// Gaze output presence does not match the method (gril/agil need it, bc/cgl must not have it).
    #[error("a `{method}` model {}", if *.has_gaze { "must not have a `gaze` output" } else { "must have a `gaze` output" })]
    GazeContract {
        /// Method from the metadata.
        method: Method,
        /// Whether the file has a gaze output.
        has_gaze: bool,
    },
    /// tract could not parse, type, optimize or run the model.
    #[error("tract failed to {stage} the model: {message}")]
    Tract {
        /// What tract was doing.
        stage: &'static str,
        /// tract's error chain.
        message: String,
    },
    /// The frame passed to [`Policy::infer`] is not `H * W * 3` bytes.
    #[error("frame has {got} bytes, the model needs {expected} (H x W x 3 RGB)")]
    FrameSize {
        /// Bytes the model needs.
        expected: usize,
        /// Bytes given.
        got: usize,
    },
}

fn tract_err(stage: &'static str) -> impl FnOnce(TractError) -> PolicyError {
    move |e| PolicyError::Tract {
        stage,
        message: format!("{e:#}"),
    }
}

/// Training method of a model (`gril.method`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// Gaze-Regularized Imitation Learning (action + gaze heads).
    Gril,
    /// Behaviour cloning (action only).
    Bc,
    /// Attention-guided imitation learning (action + gaze).
    Agil,
    /// Behaviour cloning with coverage-based gaze loss (action only).
    Cgl,
}

impl Method {
    /// Parses `gril|bc|agil|cgl`.
    pub fn parse(s: &str) -> Option<Method> {
        match s {
            "gril" => Some(Method::Gril),
            "bc" => Some(Method::Bc),
            "agil" => Some(Method::Agil),
            "cgl" => Some(Method::Cgl),
            _ => None,
        }
    }
    /// The metadata spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Method::Gril => "gril",
            Method::Bc => "bc",
            Method::Agil => "agil",
            Method::Cgl => "cgl",
        }
    }
    /// Whether models of this method carry a `gaze` output.
    pub fn has_gaze(self) -> bool {
        matches!(self, Method::Gril | Method::Agil)
    }
}

impl fmt::Display for Method {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Weight quantization of a model (`gril.quantization`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantization {
    /// float32 weights.
    None,
    /// int8 weights/activations (QDQ).
    Int8,
}

impl Quantization {
    /// Parses `none|int8`.
    pub fn parse(s: &str) -> Option<Quantization> {
        match s {
            "none" => Some(Quantization::None),
            "int8" => Some(Quantization::Int8),
            _ => None,
        }
    }
    /// The metadata spelling.
    pub fn as_str(self) -> &'static str {
        match self {
            Quantization::None => "none",
            Quantization::Int8 => "int8",
        }
    }
}

impl fmt::Display for Quantization {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// The contract's `metadata_props`, validated.
#[derive(Debug, Clone)]
pub struct ModelMetadata {
    /// `gril.method`.
    pub method: Method,
    /// `gril.action_order` (always [`ACTION_ORDER`] once loaded).
    pub action_order: String,
    /// `gril.input`, `rgb8_nhwc_<H>x<W>` matching the input shape.
    pub input: String,
    /// `gril.quantization`.
    pub quantization: Quantization,
    /// `gril.dataset` (dataset id + sha256), non-empty.
    pub dataset: String,
    /// `gril.train_config`, a JSON object.
    pub train_config: String,
    /// `gril.context` and `gril.context_threshold`, when the model has a context input.
    pub context: Option<ContextSpec>,
    /// Every `metadata_props` entry of the file, `gril.*` and others.
    pub all: BTreeMap<String, String>,
}

/// How to load a model.
#[derive(Debug, Clone)]
pub struct PolicyOptions {
    /// sha256 the file must have (64 hex digits, case-insensitive); `None` skips the check
    /// (the caller decides whether an unverified model is allowed).
    pub expected_sha256: Option<String>,
    /// `gril.method` the model must have (`gril|bc|agil|cgl`); `None` accepts any.
    pub expect_method: Option<String>,
    /// Threads for tract's matmul executor; 0 and 1 mean single-threaded.
    pub threads: usize,
    /// For an int8 model (`gril.quantization = int8`), rewrite its QDQ sandwiches into real int8
    /// kernels ([`crate::int8::optimize`]) instead of letting tract run them as float convs
    /// wrapped in quantize/dequantize. Default true.
    pub int8_rewrite: bool,
}

impl Default for PolicyOptions {
    fn default() -> Self {
        Self {
            expected_sha256: None,
            expect_method: None,
            threads: 1,
            int8_rewrite: true,
        }
    }
}

/// One inference result, straight from the model (not clamped: non-finite values are passed
/// through so that the failsafe can see them; see [`Inference::is_finite`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Inference {
    /// roll, pitch, yaw_rate, throttle, nominally in [-1, 1].
    pub action: [f32; 4],
    /// Gaze in normalized image coordinates (x = column, y = row, [0, 1], origin top-left),
    /// for models with a gaze head.
    pub gaze: Option<[f32; 2]>,
}

impl Inference {
    /// True when every output value is finite.
    pub fn is_finite(&self) -> bool {
        self.action.iter().all(|v| v.is_finite())
            && self.gaze.is_none_or(|g| g.iter().all(|v| v.is_finite()))
    }
}

/// The context input's state: where it goes, its reused tensor, the memory that fills it.
struct ContextState {
    ix: usize,
    tensor: Arc<Tensor>,
    memory: TurnMemory,
    /// Scaled body velocity for the next inference (`body_velocity` kinds).
    velocity: [f32; 2],
}

/// A loaded, checked and optimized model without a running state: cheap to clone and to share
/// between threads. [`PolicyPrototype::instantiate`] makes a [`Policy`] from it without reading,
/// verifying or optimizing the model again (an evaluation reuses one load over many rollouts).
#[derive(Clone)]
pub struct PolicyPrototype {
    plan: Arc<tract_onnx::prelude::TypedSimplePlan>,
    image_ix: usize,
    /// Context input: index, tensor shape, memory rule (reset).
    context: Option<(usize, Vec<usize>, TurnMemory)>,
    input_hw: (u32, u32),
    action_ix: usize,
    gaze_ix: Option<usize>,
    metadata: ModelMetadata,
    sha256: String,
    path: PathBuf,
}

impl std::fmt::Debug for PolicyPrototype {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyPrototype").field("path", &self.path).field("sha256", &self.sha256).finish()
    }
}

impl PolicyPrototype {
    /// The model file it was loaded from.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// sha256 of the model file (verified when it was loaded).
    pub fn sha256(&self) -> &str {
        &self.sha256
    }

    /// The model's `gril.method`.
    pub fn method(&self) -> Method {
        self.metadata.method
    }

    /// A policy on this plan: a fresh tract state, zeroed inputs, a reset context, warmed by one
    /// run (as at load). Its outputs are bit for bit those of a newly loaded copy.
    pub fn instantiate(&self) -> Result<Policy, PolicyError> {
        let t0 = Instant::now();
        let state = self.plan.spawn().map_err(tract_err("spawn a state for"))?;
        let (h, w) = self.input_hw;
        let input = Tensor::zero::<u8>(&[1, h as usize, w as usize, 3]).map_err(tract_err("allocate the input of"))?;
        let context = match &self.context {
            Some((ix, shape, memory)) => {
                let tensor = Tensor::zero::<f32>(shape).map_err(tract_err("allocate the context of"))?;
                Some(ContextState { ix: *ix, tensor: Arc::new(tensor), memory: *memory, velocity: [0.0; 2] })
            }
            None => None,
        };
        let mut p = Policy { proto: self.clone(), state, input: Arc::new(input), context, load_time_s: 0.0 };
        let zeros = vec![0u8; h as usize * w as usize * 3];
        p.infer(&zeros)?;
        p.reset_context();
        p.load_time_s = t0.elapsed().as_secs_f64();
        Ok(p)
    }
}

/// A loaded, checked and optimized policy with one spawned tract state.
pub struct Policy {
    /// The model's identity, contract indices and plan (shared by every copy).
    proto: PolicyPrototype,
    state: TypedSimpleState,
    input: Arc<Tensor>,
    context: Option<ContextState>,
    load_time_s: f64,
}

impl fmt::Debug for Policy {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Policy")
            .field("path", &self.proto.path)
            .field("input_hw", &self.proto.input_hw)
            .field("method", &self.proto.metadata.method)
            .field("quantization", &self.proto.metadata.quantization)
            .field("sha256", &self.proto.sha256)
            .finish()
    }
}

/// Lower-case hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let digest = Sha256::digest(bytes);
    let mut s = String::with_capacity(64);
    for b in digest {
        use std::fmt::Write as _;
        let _ = write!(s, "{b:02x}");
    }
    s
}

impl Policy {
    /// Reads, verifies, checks and optimizes the model at `path`.
    pub fn load(path: impl AsRef<Path>, options: PolicyOptions) -> Result<Policy, PolicyError> {
        let path = path.as_ref();
        let t0 = Instant::now();
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let mut policy = Self::from_bytes_inner(&bytes, path, &options)?;
        policy.load_time_s = t0.elapsed().as_secs_f64();
        Ok(policy)
    }

    /// What [`Policy::load`] checks before it builds anything: the file's hash against
    /// `options`, the ONNX contract (inputs, outputs, `gril.*` metadata, the expected method);
    /// returns the sha256, the metadata and whether the model has a gaze output. No tract model
    /// is built (an evaluation shard reads the models it does not fly this way).
    pub fn inspect(path: impl AsRef<Path>, options: &PolicyOptions) -> Result<(String, ModelMetadata, bool), PolicyError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| PolicyError::Io { path: path.to_path_buf(), source })?;
        let (sha256, _, _, outputs, metadata) = checked_model(&bytes, path, options)?;
        Ok((sha256, metadata, outputs.gaze.is_some()))
    }

    /// Like [`Policy::load`] for a model already in memory (`origin` names it in errors).
    pub fn from_bytes(
        bytes: &[u8],
        origin: &str,
        options: PolicyOptions,
    ) -> Result<Policy, PolicyError> {
        let t0 = Instant::now();
        let mut policy = Self::from_bytes_inner(bytes, Path::new(origin), &options)?;
        policy.load_time_s = t0.elapsed().as_secs_f64();
        Ok(policy)
    }

    fn from_bytes_inner(
        bytes: &[u8],
        path: &Path,
        options: &PolicyOptions,
    ) -> Result<Policy, PolicyError> {
        let (sha256, proto, inputs, outputs, metadata) = checked_model(bytes, path, options)?;
        let (h, w) = (inputs.h, inputs.w);
        let context = metadata.context;
        // tract is a third-party importer of untrusted bytes: a panic inside it is a refusal
        // with a clear error, not a crash of the pilot.
        let typed = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            optimized_model(&proto, &inputs, context, metadata.quantization, options, path)
        }))
        .map_err(|p| {
            let what = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "a panic".into());
            PolicyError::Protobuf(format!("the ONNX importer failed on this model: {what}"))
        })??;
        check_inferred_outputs(&typed, &outputs)?;
        let mut run_options = RunOptions::default();
        if options.threads > 1 {
            run_options.executor = Some(tract_linalg::multithread::Executor::multithread(
                options.threads,
            ));
        }
        let plan = typed
            .into_runnable_with_options(&run_options)
            .map_err(tract_err("plan"))?;
        let proto = PolicyPrototype {
            plan,
            image_ix: inputs.image,
            context: match (inputs.context, context) {
                (Some(ix), Some(spec)) => Some((ix, vec![1, spec.kind.width()], TurnMemory::new(spec.threshold))),
                _ => None,
            },
            input_hw: (h, w),
            action_ix: outputs.action,
            gaze_ix: outputs.gaze,
            metadata,
            sha256,
            path: path.to_path_buf(),
        };
        // One run at load (in `instantiate`): surfaces run-time failures now rather than in
        // flight, and warms tract's scratch buffers.
        proto.instantiate()
    }

    /// Writes the memory's value into the reused context tensor (no allocation, as for the image).
    fn load_context(&mut self) -> Result<(), PolicyError> {
        let Some(c) = self.context.as_mut() else {
            return Ok(());
        };
        let (memory, velocity) = (c.memory.value(), c.velocity);
        let t = Arc::make_mut(&mut c.tensor);
        let mut view = t
            .try_as_plain_ram_mut()
            .map_err(tract_err("write the context of"))?;
        let slice = view
            .as_slice_mut::<f32>()
            .map_err(tract_err("write the context of"))?;
        // [memory] or [memory, forward, right] (the width was checked at load).
        if let Some((m, rest)) = slice.split_first_mut() {
            *m = memory;
            for (dst, v) in rest.iter_mut().zip(velocity) {
                *dst = v;
            }
        }
        Ok(())
    }

    /// The graph's inputs in order: the image and, for a context model, the context.
    fn run_inputs(&self) -> TVec<TValue> {
        let image = TValue::from_const(Arc::clone(&self.input));
        match &self.context {
            None => tvec![image],
            Some(c) => {
                let ctx = TValue::from_const(Arc::clone(&c.tensor));
                if c.ix < self.proto.image_ix {
                    tvec![ctx, image]
                } else {
                    tvec![image, ctx]
                }
            }
        }
    }

    /// The context the model declares (`None` for an image-only model).
    pub fn context_spec(&self) -> Option<ContextSpec> {
        self.proto.metadata.context
    }

    /// The value the next inference feeds the context input (`None`: no context input).
    pub fn context_value(&self) -> Option<f32> {
        self.context.as_ref().map(|c| c.memory.value())
    }

    /// Sets the vehicle's horizontal velocity for the next inference of a `body_velocity` model:
    /// NED `(vn, ve)` in m/s and the heading, or `None` when the flight controller's estimate is
    /// missing or stale (the model then gets zeros, as at rest). No-op for other models.
    pub fn set_velocity(&mut self, ned_and_yaw: Option<(f32, f32, f32)>) {
        if let Some(c) = self.context.as_mut() {
            c.velocity = match ned_and_yaw {
                Some((vn, ve, yaw)) => context::body_velocity(vn, ve, yaw),
                None => [0.0; 2],
            };
        }
    }

    /// A second policy on the same optimized plan (see [`PolicyPrototype`]).
    pub fn fresh_copy(&self) -> Result<Policy, PolicyError> {
        self.prototype().instantiate()
    }

    /// What it takes to make more policies like this one without loading the model again.
    pub fn prototype(&self) -> PolicyPrototype {
        self.proto.clone()
    }

    /// Clears the context memory: the pilot calls it when the policy engages, so a flight starts
    /// from the state the training episodes start from. No-op for image-only models.
    pub fn reset_context(&mut self) {
        if let Some(c) = self.context.as_mut() {
            c.memory.reset();
        }
    }

    /// Copies one model-sized RGB frame into the reused input tensor (no allocation: the state
    /// dropped its reference at the end of the previous run, so `make_mut` does not copy).
    fn load_input(&mut self, rgb_hwc: &[u8]) -> Result<(), PolicyError> {
        let expected = self.frame_len();
        if rgb_hwc.len() != expected {
            return Err(PolicyError::FrameSize {
                expected,
                got: rgb_hwc.len(),
            });
        }
        let input = Arc::make_mut(&mut self.input);
        let mut view = input
            .try_as_plain_ram_mut()
            .map_err(tract_err("write the input of"))?;
        view.as_slice_mut::<u8>()
            .map_err(tract_err("write the input of"))?
            .copy_from_slice(rgb_hwc);
        Ok(())
    }

    /// Runs the model on one model-sized RGB frame (`H * W * 3` bytes, row-major, top row first).
    ///
    /// A context model gets its memory as the context input, and the memory then takes this
    /// run's yaw output.
    pub fn infer(&mut self, rgb_hwc: &[u8]) -> Result<Inference, PolicyError> {
        self.load_input(rgb_hwc)?;
        self.load_context()?;
        let inputs = self.run_inputs();
        let outputs = self.state.run(inputs).map_err(tract_err("run"))?;
        let mut action = [0f32; 4];
        read_output(&outputs, self.proto.action_ix, ACTION_OUTPUT, &mut action)?;
        let gaze = match self.proto.gaze_ix {
            Some(ix) => {
                let mut g = [0f32; 2];
                read_output(&outputs, ix, GAZE_OUTPUT, &mut g)?;
                Some(g)
            }
            None => None,
        };
        if let Some(c) = self.context.as_mut() {
            c.memory.update(action[2]);
        }
        Ok(Inference { action, gaze })
    }

    /// Model input size `(height, width)` in pixels.
    pub fn input_hw(&self) -> (u32, u32) {
        self.proto.input_hw
    }
    /// Bytes one frame must have (`H * W * 3`).
    pub fn frame_len(&self) -> usize {
        self.proto.input_hw.0 as usize * self.proto.input_hw.1 as usize * 3
    }
    /// Training method.
    pub fn method(&self) -> Method {
        self.proto.metadata.method
    }
    /// Quantization of the weights.
    pub fn quantization(&self) -> Quantization {
        self.proto.metadata.quantization
    }
    /// Whether the model has a gaze output.
    pub fn has_gaze(&self) -> bool {
        self.proto.gaze_ix.is_some()
    }
    /// The validated metadata.
    pub fn metadata(&self) -> &ModelMetadata {
        &self.proto.metadata
    }
    /// sha256 of the loaded file (lower-case hex).
    pub fn sha256(&self) -> &str {
        &self.proto.sha256
    }
    /// Path (or origin name) of the loaded model.
    pub fn path(&self) -> &Path {
        &self.proto.path
    }
    /// Seconds spent reading, checking, optimizing and warming up the model.
    pub fn load_time_s(&self) -> f64 {
        self.load_time_s
    }
    /// Number of nodes in the optimized plan.
    pub fn node_count(&self) -> usize {
        self.state.model().nodes().len()
    }

    /// Per-node time of the optimized plan, averaged over `runs` runs on `rgb_hwc` (to find
    /// where inference time goes; adds timing overhead, not for flight). Slowest first.
    pub fn profile(&mut self, rgb_hwc: &[u8], runs: usize) -> Result<Vec<NodeTime>, PolicyError> {
        self.load_input(rgb_hwc)?;
        self.load_context()?;
        let n = self.state.model().nodes().len();
        let mut total_s = vec![0f64; n];
        let runs = runs.max(1);
        for _ in 0..runs {
            let inputs = self.run_inputs();
            self.state
                .run_plan_with_eval(inputs, |ctx, op_state, node, inputs| {
                    let t0 = Instant::now();
                    let r = tract_onnx::tract_core::plan::eval(ctx, op_state, node, inputs);
                    if let Some(t) = total_s.get_mut(node.id) {
                        *t += t0.elapsed().as_secs_f64();
                    }
                    r
                })
                .map_err(tract_err("run"))?;
        }
        let model = self.state.model();
        let mut out: Vec<NodeTime> = model
            .nodes()
            .iter()
            .map(|node| NodeTime {
                id: node.id,
                name: node.name.clone(),
                op: node.op().name().to_string(),
                detail: format!("{}", node.op),
                mean_ms: total_s[node.id] / runs as f64 * 1e3,
            })
            .collect();
        out.sort_by(|a, b| b.mean_ms.total_cmp(&a.mean_ms));
        Ok(out)
    }
}

/// Time one plan node took (see [`Policy::profile`]).
#[derive(Debug, Clone)]
pub struct NodeTime {
    /// Node id in the optimized plan.
    pub id: usize,
    /// Node name (from the ONNX graph, as tract renamed it).
    pub name: String,
    /// Operator name (e.g. `OptMatMul`, `Conv`, `DepthWise`).
    pub op: String,
    /// Operator with its parameters.
    pub detail: String,
    /// Mean time per run, ms.
    pub mean_ms: f64,
}

fn read_output(
    outputs: &[TValue],
    ix: usize,
    name: &'static str,
    out: &mut [f32],
) -> Result<(), PolicyError> {
    let t = outputs.get(ix).ok_or(PolicyError::MissingOutput(name))?;
    let err = |e: TractError| PolicyError::Output {
        name: name.into(),
        reason: format!("{e:#}"),
    };
    let view = t.try_as_plain_ram().map_err(err)?;
    let s = view.as_slice::<f32>().map_err(err)?;
    if s.len() != out.len() {
        return Err(PolicyError::Output {
            name: name.into(),
            reason: format!("has {} values, not {}", s.len(), out.len()),
        });
    }
    out.copy_from_slice(s);
    Ok(())
}

/// ONNX element type name, for messages.
fn elem_type_name(t: i32) -> String {
    pb::tensor_proto::DataType::try_from(t)
        .map(|d| d.as_str_name().to_ascii_lowercase())
        .unwrap_or_else(|_| format!("type #{t}"))
}

/// `(elem_type, dims)` of a value info; dims are `None` where symbolic or absent.
fn tensor_type(v: &pb::ValueInfoProto) -> Option<(i32, Option<Vec<Option<i64>>>)> {
    let pb::type_proto::Value::TensorType(t) = v.r#type.as_ref()?.value.as_ref()?;
    let dims = t.shape.as_ref().map(|s| {
        s.dim
            .iter()
            .map(|d| match d.value {
                Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)) => Some(v),
                _ => None,
            })
            .collect()
    });
    Some((t.elem_type, dims))
}

fn fmt_dims(dims: &[Option<i64>]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .map(|d| d.map_or("?".to_string(), |v| v.to_string()))
        .collect();
    format!("[{}]", parts.join(", "))
}

/// The model's sha256, checked against the expected one when the config pins it.
/// The checks every load makes before tract sees the model, in order: the hash against
/// `options`, the protobuf decode, the contract. (Both [`Policy::load`] and [`Policy::inspect`].)
fn checked_model(
    bytes: &[u8],
    path: &Path,
    options: &PolicyOptions,
) -> Result<(String, pb::ModelProto, InputSlots, OutputSlots, ModelMetadata), PolicyError> {
    let sha256 = verify_hash(bytes, path, options)?;
    let proto = pb::ModelProto::decode(bytes).map_err(|e| PolicyError::Protobuf(e.to_string()))?;
    let (inputs, outputs, metadata) = check_contract(&proto, options)?;
    Ok((sha256, proto, inputs, outputs, metadata))
}

fn verify_hash(bytes: &[u8], path: &Path, options: &PolicyOptions) -> Result<String, PolicyError> {
    let sha256 = sha256_hex(bytes);
    if let Some(expected) = &options.expected_sha256 {
        let expected = expected.trim().to_ascii_lowercase();
        if expected.len() != 64 || !expected.bytes().all(|b| b.is_ascii_hexdigit()) {
            return Err(PolicyError::BadExpectedHash(expected));
        }
        if expected != sha256 {
            return Err(PolicyError::HashMismatch {
                path: path.to_path_buf(),
                expected,
                actual: sha256,
            });
        }
    }
    Ok(sha256)
}

/// What the file declares, checked against the model contract: its graph's inputs (image,
/// optional context) and outputs (action, optional gaze), the `gril.*` metadata, the method
/// the config expects, and the gaze output that the method implies.
fn check_contract(
    proto: &pb::ModelProto,
    options: &PolicyOptions,
) -> Result<(InputSlots, OutputSlots, ModelMetadata), PolicyError> {
    let graph = proto
        .graph
        .as_ref()
        .ok_or_else(|| PolicyError::Protobuf("the model has no graph".into()))?;
    let context = parse_context(proto)?;
    let inputs = check_inputs(graph, context)?;
    let (h, w) = (inputs.h, inputs.w);
    let outputs = check_outputs(graph)?;
    let mut metadata = check_metadata(proto, (h, w))?;
    metadata.context = context;
    if let Some(expect) = &options.expect_method {
        let expect = expect.trim();
        if Method::parse(expect).is_none() {
            return Err(PolicyError::BadMetadata {
                key: "gril.method",
                value: expect.to_string(),
                expected: "the configured expect_method to be one of gril|bc|agil|cgl".into(),
            });
        }
        if expect != metadata.method.as_str() {
            return Err(PolicyError::MethodMismatch {
                expected: expect.to_string(),
                found: metadata.method.as_str().to_string(),
            });
        }
    }
    let has_gaze = outputs.gaze.is_some();
    if has_gaze != metadata.method.has_gaze() {
        return Err(PolicyError::GazeContract {
            method: metadata.method,
            has_gaze,
        });
    }
    Ok((inputs, outputs, metadata))
}

/// The tract model with the input shapes fixed, typed and optimized: the int8 rewrite for an
/// int8 model (unless switched off), tract's own optimization with the input table otherwise.
fn optimized_model(
    proto: &pb::ModelProto,
    inputs: &InputSlots,
    context: Option<ContextSpec>,
    quantization: Quantization,
    options: &PolicyOptions,
    path: &Path,
) -> Result<TypedModel, PolicyError> {
    let (h, w) = (inputs.h, inputs.w);
    let model = tract_onnx::onnx()
        .model_for_proto_model(proto)
        .map_err(tract_err("parse"))?;
    let mut model = model
        .with_input_fact(
            inputs.image,
            u8::fact([1usize, h as usize, w as usize, 3]).into(),
        )
        .map_err(tract_err("fix the input shape of"))?;
    if let (Some(ix), Some(spec)) = (inputs.context, context) {
        model = model
            .with_input_fact(ix, f32::fact([1usize, spec.kind.width()]).into())
            .map_err(tract_err("fix the context shape of"))?;
    }
    let typed = model.into_typed().map_err(tract_err("type"))?;
    let typed = if options.int8_rewrite && quantization == Quantization::Int8 {
        // tract's AMX int8 kernels are slower than its VNNI ones on these shapes.
        if let Err(e) = crate::int8::prefer_vnni_over_amx() {
            log::debug!("could not prefer VNNI over AMX: {e}");
        }
        let (typed, report) =
            crate::int8::optimize(typed, &crate::int8::RewriteOptions::default())
                .map_err(tract_err("rewrite to int8"))?;
        log::info!("int8 rewrite of {}: {report}", path.display());
        typed
    } else {
        // The input normalization as one table lookup (outputs unchanged, see
        // crate::int8::fold_input_lut), then tract's own optimization.
        let (typed, folded) =
            crate::int8::optimize_float(typed).map_err(tract_err("optimize"))?;
        log::debug!("{}: {folded} input ops folded into a table", path.display());
        typed
    };
    Ok(typed)
}

/// Checks what tract inferred for the outputs, not only what the file declares: f32 [1, 4]
/// action, f32 [1, 2] gaze.
fn check_inferred_outputs(typed: &TypedModel, outputs: &OutputSlots) -> Result<(), PolicyError> {
    for (ix, (name, len)) in [(ACTION_OUTPUT, 4usize), (GAZE_OUTPUT, 2usize)]
        .into_iter()
        .enumerate()
    {
        let slot = if ix == 0 {
            Some(outputs.action)
        } else {
            outputs.gaze
        };
        let Some(slot) = slot else { continue };
        let fact = typed.output_fact(slot).map_err(tract_err("inspect"))?;
        if fact.datum_type != f32::datum_type() {
            return Err(PolicyError::Output {
                name: name.into(),
                reason: format!("tract computes it as {:?}, not f32", fact.datum_type),
            });
        }
        if fact.shape.as_concrete() != Some(&[1, len][..]) {
            return Err(PolicyError::Output {
                name: name.into(),
                reason: format!("tract computes shape {:?}, not [1, {len}]", fact.shape),
            });
        }
    }
    Ok(())
}

/// Where the inputs are and the image size.
struct InputSlots {
    image: usize,
    context: Option<usize>,
    h: u32,
    w: u32,
}

/// The `gril.context` / `gril.context_threshold` metadata, validated (`None`: image-only model).
fn parse_context(proto: &pb::ModelProto) -> Result<Option<ContextSpec>, PolicyError> {
    let get = |k: &str| {
        proto
            .metadata_props
            .iter()
            .find(|e| e.key == k)
            .map(|e| e.value.trim().to_string())
    };
    let Some(kind_s) = get(context::CONTEXT_KEY) else {
        return Ok(None);
    };
    let kind = ContextKind::parse(&kind_s).ok_or_else(|| PolicyError::BadMetadata {
        key: context::CONTEXT_KEY,
        value: kind_s.clone(),
        expected: "turn_memory or turn_memory+body_velocity".into(),
    })?;
    let thr_s =
        get(context::THRESHOLD_KEY).ok_or(PolicyError::MissingMetadata(context::THRESHOLD_KEY))?;
    let threshold = thr_s
        .parse::<f32>()
        .ok()
        .filter(|t| t.is_finite() && *t > 0.0 && *t < 1.0)
        .ok_or_else(|| PolicyError::BadMetadata {
            key: context::THRESHOLD_KEY,
            value: thr_s.clone(),
            expected: "a number in (0, 1)".into(),
        })?;
    Ok(Some(ContextSpec { kind, threshold }))
}

fn check_inputs(
    graph: &pb::GraphProto,
    spec: Option<ContextSpec>,
) -> Result<InputSlots, PolicyError> {
    let with_context = spec.is_some();
    let width = spec.map_or(1, |s| s.kind.width()) as i64;
    // Old exporters list initializers among the inputs; those are not inputs to feed.
    let inits: std::collections::HashSet<&str> =
        graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|i| !inits.contains(i.name.as_str()))
        .collect();
    let names: Vec<&str> = inputs.iter().map(|i| i.name.as_str()).collect();
    let image_ix = names.iter().position(|n| *n == INPUT_NAME);
    let ctx_ix = names.iter().position(|n| *n == context::CONTEXT_INPUT);
    let context = match (with_context, ctx_ix) {
        (false, None) => None,
        (false, Some(_)) => {
            return Err(PolicyError::Context(format!(
                "the model has a `context` input but its metadata lack `{}` (inputs {names:?})",
                context::CONTEXT_KEY
            )))
        }
        (true, None) => {
            return Err(PolicyError::Context(format!(
                "`{}` is declared but the model has no `context` input (inputs {names:?})",
                context::CONTEXT_KEY
            )))
        }
        (true, Some(ix)) => {
            let (elem, dims) = tensor_type(inputs[ix])
                .ok_or_else(|| PolicyError::Context("`context` is not a tensor".into()))?;
            if elem != pb::tensor_proto::DataType::Float as i32 {
                return Err(PolicyError::Context(format!(
                    "`context` is {}, not float32",
                    elem_type_name(elem)
                )));
            }
            match dims.as_deref() {
                Some([Some(1), Some(w)]) if *w == width => {}
                other => {
                    return Err(PolicyError::Context(format!(
                        "`context` has shape {}, not [1, {width}] (`{}`)",
                        other.map_or("(none)".to_string(), fmt_dims),
                        spec.map_or("", |s| s.kind.as_str())
                    )))
                }
            }
            Some(ix)
        }
    };
    let expected = if with_context { 2 } else { 1 };
    let Some(image_ix) = image_ix.filter(|_| inputs.len() == expected) else {
        return Err(PolicyError::Input(format!(
            "expected exactly {} named {}, found {names:?}",
            if with_context {
                "two inputs"
            } else {
                "one input"
            },
            if with_context {
                "`image` and `context`"
            } else {
                "`image`"
            }
        )));
    };
    let (elem, dims) = tensor_type(inputs[image_ix])
        .ok_or_else(|| PolicyError::Input("`image` is not a tensor".into()))?;
    if elem != pb::tensor_proto::DataType::Uint8 as i32 {
        return Err(PolicyError::Input(format!(
            "`image` is {}, not uint8",
            elem_type_name(elem)
        )));
    }
    let dims = dims.ok_or_else(|| PolicyError::Input("`image` has no shape in the file".into()))?;
    match dims.as_slice() {
        [Some(1), Some(h), Some(w), Some(3)] if *h > 0 && *w > 0 && *h <= 8192 && *w <= 8192 => {
            Ok(InputSlots {
                image: image_ix,
                context,
                h: *h as u32,
                w: *w as u32,
            })
        }
        _ => Err(PolicyError::Input(format!(
            "`image` has shape {}, not [1, H, W, 3] with fixed H, W",
            fmt_dims(&dims)
        ))),
    }
}

struct OutputSlots {
    action: usize,
    gaze: Option<usize>,
}

fn check_outputs(graph: &pb::GraphProto) -> Result<OutputSlots, PolicyError> {
    // Every graph output must be produced by something: tract's importer indexes its name
    // table with them and panics on a dangling name (found by fuzz/ model_onnx).
    for o in &graph.output {
        let produced = graph.node.iter().any(|n| n.output.iter().any(|x| *x == o.name))
            || graph.input.iter().any(|i| i.name == o.name)
            || graph.initializer.iter().any(|t| t.name == o.name);
        if !produced {
            return Err(PolicyError::Protobuf(format!(
                "graph output {:?} is produced by no node, input or initializer",
                o.name
            )));
        }
    }
    let mut action = None;
    let mut gaze = None;
    for (ix, o) in graph.output.iter().enumerate() {
        let len = match o.name.as_str() {
            ACTION_OUTPUT => {
                action = Some(ix);
                4
            }
            GAZE_OUTPUT => {
                gaze = Some(ix);
                2
            }
            other => {
                return Err(PolicyError::Output {
                    name: other.into(),
                    reason: "not part of the contract (only `action` and `gaze`)".into(),
                })
            }
        };
        let (elem, dims) = tensor_type(o).ok_or_else(|| PolicyError::Output {
            name: o.name.clone(),
            reason: "not a tensor".into(),
        })?;
        if elem != pb::tensor_proto::DataType::Float as i32 {
            return Err(PolicyError::Output {
                name: o.name.clone(),
                reason: format!("is {}, not float32", elem_type_name(elem)),
            });
        }
        // A declared shape must be [1, len] (a symbolic batch dimension is tolerated; tract's
        // inferred shape is checked after optimization).
        if let Some(dims) = dims {
            let ok = dims.len() == 2 && matches!(dims[0], None | Some(1)) && dims[1] == Some(len);
            if !ok {
                return Err(PolicyError::Output {
                    name: o.name.clone(),
                    reason: format!("has shape {}, not [1, {len}]", fmt_dims(&dims)),
                });
            }
        }
    }
    let action = action.ok_or(PolicyError::MissingOutput(ACTION_OUTPUT))?;
    Ok(OutputSlots { action, gaze })
}

fn check_metadata(
    proto: &pb::ModelProto,
    (h, w): (u32, u32),
) -> Result<ModelMetadata, PolicyError> {
    let all: BTreeMap<String, String> = proto
        .metadata_props
        .iter()
        .map(|e| (e.key.clone(), e.value.clone()))
        .collect();
    let get = |key: &'static str| -> Result<String, PolicyError> {
        all.get(key)
            .map(|v| v.trim().to_string())
            .ok_or(PolicyError::MissingMetadata(key))
    };
    let method_s = get("gril.method")?;
    let method = Method::parse(&method_s).ok_or_else(|| PolicyError::BadMetadata {
        key: "gril.method",
        value: method_s.clone(),
        expected: "one of gril|bc|agil|cgl".into(),
    })?;
    let action_order = get("gril.action_order")?;
    if action_order.replace(' ', "") != ACTION_ORDER {
        return Err(PolicyError::BadMetadata {
            key: "gril.action_order",
            value: action_order,
            expected: format!("{ACTION_ORDER:?}"),
        });
    }
    let input = get("gril.input")?;
    let expected_input = format!("rgb8_nhwc_{h}x{w}");
    if input != expected_input {
        return Err(PolicyError::BadMetadata {
            key: "gril.input",
            value: input,
            expected: format!("{expected_input:?} (rgb8_nhwc_<H>x<W> of the `image` input)"),
        });
    }
    let q = get("gril.quantization")?;
    let quantization = Quantization::parse(&q).ok_or_else(|| PolicyError::BadMetadata {
        key: "gril.quantization",
        value: q.clone(),
        expected: "none or int8".into(),
    })?;
    let dataset = get("gril.dataset")?;
    if dataset.is_empty() {
        return Err(PolicyError::BadMetadata {
            key: "gril.dataset",
            value: dataset,
            expected: "a dataset id and sha256".into(),
        });
    }
    let train_config = get("gril.train_config")?;
    match serde_json::from_str::<serde_json::Value>(&train_config) {
        Ok(serde_json::Value::Object(_)) => {}
        _ => {
            return Err(PolicyError::BadMetadata {
                key: "gril.train_config",
                value: train_config.chars().take(80).collect(),
                expected: "a JSON object".into(),
            })
        }
    }
    Ok(ModelMetadata {
        method,
        action_order: ACTION_ORDER.into(),
        input,
        quantization,
        dataset,
        train_config,
        context: None,
        all,
    })
}

#[cfg(test)]
mod tests;
