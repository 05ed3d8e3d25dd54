//! Test support: builds small ONNX models that follow the model contract, for tests and
//! benches that run before trained models exist. Nothing here is a shipped model.
//!
//! The graph is a real computation with a hand-checkable result:
//! `image` (uint8 `[1,H,W,3]`) -> Cast(float) -> Mul(1/255) -> ReduceMean over H, W (per-channel
//! mean `m`, `[1,3]`) -> `action = tanh(m · W_a + b_a)` (`[1,4]`) and, with a gaze head,
//! `gaze = sigmoid(m · W_g + b_g)` (`[1,2]`). See [`TestModelSpec::expected`].

use prost::Message as _;
use tract_onnx::pb;

use super::Method;

/// What [`build_test_model`] builds.
#[derive(Debug, Clone)]
pub struct TestModelSpec {
    /// Input height in pixels.
    pub height: u32,
    /// Input width in pixels.
    pub width: u32,
    /// `gril.method`.
    pub method: Method,
    /// Whether to add the `gaze` output (the contract wants it exactly for gril/agil; set it
    /// against the method to build a refused model).
    pub with_gaze: bool,
    /// `W_a`: row c maps channel mean c (R, G, B in [0, 1]) to the 4 pre-tanh actions.
    pub action_weights: [[f32; 4]; 3],
    /// `b_a`: pre-tanh action bias.
    pub action_bias: [f32; 4],
    /// `W_g`: channel means to the 2 pre-sigmoid gaze values.
    pub gaze_weights: [[f32; 2]; 3],
    /// `b_g`: pre-sigmoid gaze bias.
    pub gaze_bias: [f32; 2],
    /// Multiply the outputs by NaN after the activations: a model whose `action` (and `gaze`)
    /// are NaN, for failsafe tests.
    pub nan_output: bool,
    /// Multiply the pre-activation values by NaN instead. tract 0.23's Tanh and Sigmoid map NaN
    /// to their lower saturation (-1 and 0), so this model outputs *finite* values: a NaN
    /// inside a network does not necessarily reach its outputs.
    pub nan_before_activation: bool,
    /// `gril.quantization` value written to the metadata.
    pub quantization: String,
    /// With `Some(w)`: a `context` input (float32 `[1, w.len()]`, declared as `gril.context =
    /// turn_memory` for one row, `turn_memory+body_velocity` for three, with `context_threshold`)
    /// that adds `context · w` to the pre-tanh actions.
    pub context_weights: Option<Vec<[f32; 4]>>,
    /// `gril.context_threshold` written with a context input.
    pub context_threshold: f32,
}

impl TestModelSpec {
    /// A `height x width` model of `method`, with its contract's gaze head, zero weights and
    /// biases (so outputs are tanh(0) = 0 and sigmoid(0) = 0.5).
    pub fn new(method: Method, height: u32, width: u32) -> Self {
        Self {
            height,
            width,
            method,
            with_gaze: method.has_gaze(),
            action_weights: [[0.0; 4]; 3],
            action_bias: [0.0; 4],
            gaze_weights: [[0.0; 2]; 3],
            gaze_bias: [0.0; 2],
            nan_output: false,
            nan_before_activation: false,
            quantization: "none".into(),
            context_weights: None,
            context_threshold: 0.25,
        }
    }

    /// A model that always outputs `action = tanh(bias)` whatever the frame (zero weights):
    /// e.g. `[0, 0.3, 0, 0.5]` pre-tanh flies forward and climbs.
    pub fn constant_action(
        method: Method,
        height: u32,
        width: u32,
        action_pre_tanh: [f32; 4],
    ) -> Self {
        let mut s = Self::new(method, height, width);
        s.action_bias = action_pre_tanh;
        s
    }

    /// The outputs this model computes for `rgb` (`H * W * 3` bytes), in f64, by hand.
    pub fn expected(&self, rgb: &[u8]) -> ([f64; 4], Option<[f64; 2]>) {
        self.expected_with_context(rgb, 0.0)
    }

    /// The outputs for `rgb` with `context` fed to the context input (ignored without one).
    pub fn expected_with_context(&self, rgb: &[u8], context: f32) -> ([f64; 4], Option<[f64; 2]>) {
        self.expected_with_contexts(rgb, &[context])
    }

    /// The outputs for `rgb` with the context vector `context` (missing values count as 0).
    pub fn expected_with_contexts(
        &self,
        rgb: &[u8],
        context: &[f32],
    ) -> ([f64; 4], Option<[f64; 2]>) {
        let rows = self.context_weights.clone().unwrap_or_default();
        let mut ctx_add = [0f64; 4];
        for (k, row) in rows.iter().enumerate() {
            let c = f64::from(context.get(k).copied().unwrap_or(0.0));
            for j in 0..4 {
                ctx_add[j] += c * f64::from(row[j]);
            }
        }
        let mut mean = [0f64; 3];
        for px in rgb.chunks_exact(3) {
            for c in 0..3 {
                mean[c] += px[c] as f64 / 255.0;
            }
        }
        let n = (rgb.len() / 3).max(1) as f64;
        for m in &mut mean {
            *m /= n;
        }
        let nan_out = if self.nan_output { f64::NAN } else { 1.0 };
        // tract's activations map NaN to their lower saturation value (see the field's doc).
        let tanh = |z: f64| if z.is_nan() { -1.0 } else { z.tanh() };
        let sigmoid = |z: f64| {
            if z.is_nan() {
                0.0
            } else {
                1.0 / (1.0 + (-z).exp())
            }
        };
        let nan = if self.nan_before_activation {
            f64::NAN
        } else {
            1.0
        };
        let mut action = [0f64; 4];
        for (j, a) in action.iter_mut().enumerate() {
            let z: f64 = (0..3)
                .map(|c| mean[c] * self.action_weights[c][j] as f64)
                .sum::<f64>()
                + self.action_bias[j] as f64
                + ctx_add[j];
            *a = tanh(z * nan) * nan_out;
        }
        let gaze = self.with_gaze.then(|| {
            let mut g = [0f64; 2];
            for (j, v) in g.iter_mut().enumerate() {
                let z: f64 = (0..3)
                    .map(|c| mean[c] * self.gaze_weights[c][j] as f64)
                    .sum::<f64>()
                    + self.gaze_bias[j] as f64;
                *v = sigmoid(z * nan) * nan_out;
            }
            g
        });
        (action, gaze)
    }
}

impl Default for TestModelSpec {
    fn default() -> Self {
        Self::new(Method::Gril, 64, 64)
    }
}

fn attr_int(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn attr_ints(name: &str, ints: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: ints.to_vec(),
        ..Default::default()
    }
}

fn node(
    op: &str,
    name: &str,
    inputs: &[&str],
    outputs: &[&str],
    attribute: Vec<pb::AttributeProto>,
) -> pb::NodeProto {
    pb::NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        name: name.into(),
        op_type: op.into(),
        attribute,
        ..Default::default()
    }
}

fn float_tensor(name: &str, dims: &[i64], data: Vec<f32>) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: dims.to_vec(),
        data_type: pb::tensor_proto::DataType::Float as i32,
        float_data: data,
        ..Default::default()
    }
}

/// A tensor value info of `elem_type` (an ONNX `DataType`) and fixed `dims`.
pub fn value_info(
    name: &str,
    elem_type: pb::tensor_proto::DataType,
    dims: &[i64],
) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{dimension::Value, Dimension};
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            denotation: String::new(),
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: elem_type as i32,
                shape: Some(pb::TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|d| Dimension {
                            denotation: String::new(),
                            value: Some(Value::DimValue(*d)),
                        })
                        .collect(),
                }),
            })),
        }),
        doc_string: String::new(),
    }
}

/// Sets (or adds) a `metadata_props` entry.
pub fn set_metadata(proto: &mut pb::ModelProto, key: &str, value: &str) {
    if let Some(e) = proto.metadata_props.iter_mut().find(|e| e.key == key) {
        e.value = value.into();
    } else {
        proto.metadata_props.push(pb::StringStringEntryProto {
            key: key.into(),
            value: value.into(),
        });
    }
}

/// The model as a protobuf message, for tests that tamper with it before encoding.
pub fn build_test_model_proto(spec: &TestModelSpec) -> pb::ModelProto {
    use pb::tensor_proto::DataType;
    let mut g = GraphParts::trunk(spec);
    if let Some(cw) = &spec.context_weights {
        g.context_term(cw);
    }
    if spec.nan_output || spec.nan_before_activation {
        g.initializer.push(float_tensor("nan", &[], vec![f32::NAN]));
    }
    g.activation(spec, "action", "Tanh");
    g.outputs.push(value_info("action", DataType::Float, &[1, 4]));
    if spec.with_gaze {
        g.nodes.push(node("MatMul", "gaze_mm", &["mean", "gaze_w"], &["gaze_mm"], vec![]));
        g.nodes.push(node("Add", "gaze_bias", &["gaze_mm", "gaze_b"], &["gaze_z"], vec![]));
        g.initializer.push(float_tensor("gaze_w", &[3, 2], spec.gaze_weights.iter().flatten().copied().collect()));
        g.initializer.push(float_tensor("gaze_b", &[2], spec.gaze_bias.to_vec()));
        g.activation(spec, "gaze", "Sigmoid");
        g.outputs.push(value_info("gaze", DataType::Float, &[1, 2]));
    }
    let graph = pb::GraphProto {
        node: g.nodes,
        name: "gril_test_model".into(),
        initializer: g.initializer,
        input: g.inputs,
        output: g.outputs,
        ..Default::default()
    };
    let mut proto = pb::ModelProto {
        ir_version: 8,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: 17 }],
        producer_name: "gril-pilot testmodel".into(),
        graph: Some(graph),
        ..Default::default()
    };
    set_contract_metadata(&mut proto, spec);
    proto
}

/// The test graph as it is built: nodes, initializers, inputs, outputs.
struct GraphParts {
    nodes: Vec<pb::NodeProto>,
    initializer: Vec<pb::TensorProto>,
    inputs: Vec<pb::ValueInfoProto>,
    outputs: Vec<pb::ValueInfoProto>,
}

impl GraphParts {
    /// image (uint8 NHWC) -> /255 -> mean over H and W -> `mean` [1, 3] -> `action_z` =
    /// mean . W_a + b_a.
    fn trunk(spec: &TestModelSpec) -> GraphParts {
        use pb::tensor_proto::DataType;
        let (h, w) = (spec.height as i64, spec.width as i64);
        GraphParts {
            nodes: vec![
                node("Cast", "cast", &["image"], &["image_f"], vec![attr_int("to", DataType::Float as i64)]),
                node("Mul", "scale", &["image_f", "inv255"], &["image_n"], vec![]),
                node(
                    "ReduceMean",
                    "mean_hw",
                    &["image_n"],
                    &["mean"],
                    vec![attr_ints("axes", &[1, 2]), attr_int("keepdims", 0)],
                ),
                node("MatMul", "action_mm", &["mean", "action_w"], &["action_mm"], vec![]),
                node("Add", "action_bias", &["action_mm", "action_b"], &["action_z"], vec![]),
            ],
            initializer: vec![
                float_tensor("inv255", &[], vec![1.0 / 255.0]),
                float_tensor("action_w", &[3, 4], spec.action_weights.iter().flatten().copied().collect()),
                float_tensor("action_b", &[4], spec.action_bias.to_vec()),
            ],
            inputs: vec![value_info("image", DataType::Uint8, &[1, h, w, 3])],
            outputs: Vec::new(),
        }
    }

    /// The context input: action_z = (mean . W_a + b_a) + context . W_c.
    fn context_term(&mut self, cw: &[[f32; 4]]) {
        use pb::tensor_proto::DataType;
        self.nodes.last_mut().expect("bias node").output = vec!["action_z0".into()];
        self.nodes.push(node("MatMul", "context_mm", &["context", "context_w"], &["context_mm"], vec![]));
        self.nodes.push(node("Add", "context_add", &["action_z0", "context_mm"], &["action_z"], vec![]));
        let n = cw.len() as i64;
        self.initializer.push(float_tensor("context_w", &[n, 4], cw.iter().flatten().copied().collect()));
        self.inputs.push(value_info("context", DataType::Float, &[1, n]));
    }

    /// `{name}_z` [-> * NaN] -> `op` [-> * NaN] -> `name` (the spec's NaN faults).
    fn activation(&mut self, spec: &TestModelSpec, name: &str, op: &str) {
        let mut cur = format!("{name}_z");
        if spec.nan_before_activation {
            let zn = format!("{name}_zn");
            self.nodes.push(node("Mul", &format!("{name}_nan_pre"), &[&cur, "nan"], &[&zn], vec![]));
            cur = zn;
        }
        let act = if spec.nan_output { format!("{name}_{}", &op[..1].to_lowercase()) } else { name.to_string() };
        self.nodes.push(node(op, &format!("{name}_{}", op.to_lowercase()), &[&cur], &[&act], vec![]));
        if spec.nan_output {
            self.nodes.push(node("Mul", &format!("{name}_nan_post"), &[&act, "nan"], &[name], vec![]));
        }
    }
}

/// The `gril.*` metadata of the model contract for `spec`.
fn set_contract_metadata(proto: &mut pb::ModelProto, spec: &TestModelSpec) {
    set_metadata(proto, "gril.method", spec.method.as_str());
    set_metadata(proto, "gril.action_order", super::ACTION_ORDER);
    set_metadata(proto, "gril.input", &format!("rgb8_nhwc_{}x{}", spec.height, spec.width));
    set_metadata(proto, "gril.quantization", &spec.quantization);
    set_metadata(proto, "gril.dataset", "testmodel (no data)");
    set_metadata(proto, "gril.train_config", "{\"test_model\": true}");
    if let Some(cw) = &spec.context_weights {
        let kind = if cw.len() == 3 { "turn_memory+body_velocity" } else { "turn_memory" };
        set_metadata(proto, super::context::CONTEXT_KEY, kind);
        set_metadata(proto, super::context::THRESHOLD_KEY, &spec.context_threshold.to_string());
    }
}

/// Encodes `proto` as ONNX file bytes.
pub fn encode(proto: &pb::ModelProto) -> Vec<u8> {
    proto.encode_to_vec()
}

/// A contract-conforming ONNX file (bytes) for `spec`.
pub fn build_test_model(spec: &TestModelSpec) -> Vec<u8> {
    encode(&build_test_model_proto(spec))
}
