//! The ONNX file format of squeezepose models, in pure Rust (`tract_onnx::pb` + `prost`).
//!
//! [`write_onnx`] builds the graph from a [`ModelSpec`] (opset 13): input `image` `[N, 3, H, W]`
//! float32 (RGB, ImageNet-normalized), outputs `position` `[N, 3]` in world metres
//! (`centre + scale * raw`, computed in the graph) and `orientation` `[N, 4]` (w, x, y, z, unit
//! norm, computed in the graph; a six-output rotation head's two matrix columns are turned into it
//! in the graph too, by standard operators only). Every convolution is `Conv → BatchNormalization (inference) →
//! LeakyRelu`; initializers carry the canonical parameter names, so [`read_model`] gets the exact
//! weights back. `metadata_props` record the spec, input size, resize policy, normalization,
//! environment, version and training summary under the `squeezepose.*` keys.
//!
//! [`read_squeezenet_trunk`] takes the convolution weights out of a SqueezeNet 1.0/1.1
//! classification model (e.g. the ONNX model zoo's `squeezenet1.1-7.onnx`) for initialization.

use std::path::Path;

use prost::Message;
use tract_onnx::pb;
use tract_onnx::pb::attribute_proto::AttributeType;
use tract_onnx::pb::tensor_proto::DataType;

use crate::ModelError;
use crate::spec::{
    ConvLayer, FcLayer, IMAGENET_MEAN, IMAGENET_STD, Layer, ModelSpec, RotationOutput,
};
use crate::weights::{ModelMeta, ResizePolicy, Tensor, Weights};

/// ONNX opset the writer targets.
pub const OPSET: i64 = 13;
/// Name of the graph input.
pub const INPUT_NAME: &str = "image";
/// Name of the position output.
pub const POSITION_OUTPUT: &str = "position";
/// Name of the orientation output.
pub const ORIENTATION_OUTPUT: &str = "orientation";
/// Value of the `squeezepose.format` metadata key that marks our files.
pub const FORMAT: &str = "squeezepose-posenet";
/// Version of our file layout (`squeezepose.format_version`).
pub const FORMAT_VERSION: u32 = 1;

/// Metadata keys (`metadata_props`).
pub mod keys {
    /// Marks a squeezepose model: value [`super::FORMAT`].
    pub const FORMAT: &str = "squeezepose.format";
    /// Layout version: value [`super::FORMAT_VERSION`].
    pub const FORMAT_VERSION: &str = "squeezepose.format_version";
    /// The [`crate::ModelSpec`] as JSON.
    pub const SPEC: &str = "squeezepose.spec";
    /// Input size `WxH`, e.g. `224x224`.
    pub const INPUT_SIZE: &str = "squeezepose.input_size";
    /// Resize policy name ([`crate::ResizePolicy::as_str`]).
    pub const RESIZE_POLICY: &str = "squeezepose.resize_policy";
    /// JSON `{"position_centre":[x,y,z],"position_scale":s,"image_mean":[..],"image_std":[..],
    /// "color":"rgb"}`.
    pub const NORMALIZATION: &str = "squeezepose.normalization";
    /// Environment name.
    pub const ENVIRONMENT: &str = "squeezepose.environment";
    /// Model version label.
    pub const MODEL_VERSION: &str = "squeezepose.model_version";
    /// Training summary (JSON).
    pub const TRAINING_SUMMARY: &str = "squeezepose.training_summary";
}

/// A model read back from one of our files.
#[derive(Clone, Debug, PartialEq)]
pub struct LoadedModel {
    /// The architecture.
    pub spec: ModelSpec,
    /// All parameters under their canonical names.
    pub weights: Weights,
    /// Normalization, resize policy and labels.
    pub meta: ModelMeta,
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Normalization {
    position_centre: [f32; 3],
    position_scale: f32,
    image_mean: [f32; 3],
    image_std: [f32; 3],
    color: String,
}

/// Builds the ONNX file of a model. Fails when the spec is inconsistent, the weights do not match it
/// or the metadata is invalid.
pub fn write_onnx(
    spec: &ModelSpec,
    weights: &Weights,
    meta: &ModelMeta,
) -> Result<Vec<u8>, ModelError> {
    Ok(build_model_proto(spec, weights, meta)?.encode_to_vec())
}

/// [`write_onnx`] into a file (written to a temporary sibling, then renamed).
pub fn write_onnx_file(
    path: impl AsRef<Path>,
    spec: &ModelSpec,
    weights: &Weights,
    meta: &ModelMeta,
) -> Result<(), ModelError> {
    let path = path.as_ref();
    let bytes = write_onnx(spec, weights, meta)?;
    let io = |source| ModelError::Io {
        path: path.display().to_string(),
        source,
    };
    let tmp = path.with_extension("onnx.tmp");
    std::fs::write(&tmp, &bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Builds the `ModelProto` (for callers that want to inspect or extend it before encoding).
pub fn build_model_proto(
    spec: &ModelSpec,
    weights: &Weights,
    meta: &ModelMeta,
) -> Result<pb::ModelProto, ModelError> {
    spec.validate().map_err(ModelError::Spec)?;
    weights.validate(spec)?;
    meta.validate()?;
    let mut g = GraphBuilder::default();
    for p in spec.params() {
        let t = weights.get(&p.name).expect("validated");
        g.initializer(&p.name, &t.shape, &t.data);
    }
    let shapes = spec.activation_shapes();
    let mut x = INPUT_NAME.to_string();
    let mut hw = [spec.input_height, spec.input_width];
    for (layer, shape) in spec.layers.iter().zip(&shapes) {
        x = match layer {
            Layer::Conv(c) => g.conv_bn_leaky(c, &x, spec),
            Layer::MaxPool(p) => {
                let pads = [0, 0, p.pad_end(hw[0]) as i64, p.pad_end(hw[1]) as i64];
                g.node(
                    "MaxPool",
                    &p.name,
                    &[&x],
                    vec![
                        ints("kernel_shape", &[p.kernel as i64; 2]),
                        ints("strides", &[p.stride as i64; 2]),
                        ints("pads", &pads),
                    ],
                )
            }
            Layer::Fire(f) => {
                let s = g.conv_bn_leaky(&f.squeeze_conv(), &x, spec);
                let e1 = g.conv_bn_leaky(&f.expand1x1_conv(), &s, spec);
                let e3 = g.conv_bn_leaky(&f.expand3x3_conv(), &s, spec);
                g.node(
                    "Concat",
                    &format!("{}.concat", f.name),
                    &[&e1, &e3],
                    vec![int("axis", 1)],
                )
            }
            Layer::GlobalAvgPool => {
                let p = g.node("GlobalAveragePool", "gap", &[&x], vec![]);
                g.node("Flatten", "gap.flatten", &[&p], vec![int("axis", 1)])
            }
            Layer::Flatten => g.node("Flatten", "flatten", &[&x], vec![int("axis", 1)]),
            Layer::Fc(f) => g.fc(f, &x, spec),
        };
        hw = [shape[1], shape[2]];
    }
    // Position: centre + scale * raw.
    let raw = g.fc(&spec.position_head, &x, spec);
    g.initializer("normalization.position_scale", &[1], &[meta.position_scale]);
    g.initializer("normalization.position_centre", &[3], &meta.position_centre);
    let scaled = g.node(
        "Mul",
        "position.denormalize_scale",
        &[&raw, "normalization.position_scale"],
        vec![],
    );
    g.node_named_output(
        "Add",
        "position.denormalize_centre",
        &[&scaled, "normalization.position_centre"],
        POSITION_OUTPUT,
        vec![],
    );
    // Orientation: q / max(|q|, eps), q the head's quaternion or the one its two columns give.
    let raw = g.fc(&spec.rotation_head, &x, spec);
    let q = match spec.rotation_output() {
        RotationOutput::Quaternion => raw,
        RotationOutput::Columns => g.columns_to_quaternion(&raw),
    };
    let norm = g.node(
        "ReduceL2",
        "rotation.norm",
        &[&q],
        vec![ints("axes", &[1]), int("keepdims", 1)],
    );
    g.initializer("normalization.rotation_eps", &[1], &[1e-12]);
    let norm = g.node(
        "Max",
        "rotation.norm_clamp",
        &[&norm, "normalization.rotation_eps"],
        vec![],
    );
    g.node_named_output(
        "Div",
        "rotation.normalize",
        &[&q, &norm],
        ORIENTATION_OUTPUT,
        vec![],
    );

    let batch = || dim_param("N");
    let graph = pb::GraphProto {
        name: "squeezeposenet".into(),
        node: g.nodes,
        initializer: g.initializers,
        input: vec![value_info(
            INPUT_NAME,
            vec![
                batch(),
                dim(3),
                dim(spec.input_height as i64),
                dim(spec.input_width as i64),
            ],
        )],
        output: vec![
            value_info(POSITION_OUTPUT, vec![batch(), dim(3)]),
            value_info(ORIENTATION_OUTPUT, vec![batch(), dim(4)]),
        ],
        doc_string: "SqueezePoseNet: camera-to-world position (m) and orientation (w, x, y, z)"
            .into(),
        ..Default::default()
    };
    let normalization = Normalization {
        position_centre: meta.position_centre,
        position_scale: meta.position_scale,
        image_mean: IMAGENET_MEAN,
        image_std: IMAGENET_STD,
        color: "rgb".into(),
    };
    let props = [
        (keys::FORMAT, FORMAT.to_string()),
        (keys::FORMAT_VERSION, FORMAT_VERSION.to_string()),
        (
            keys::SPEC,
            serde_json::to_string(spec).expect("spec serializes"),
        ),
        (
            keys::INPUT_SIZE,
            format!("{}x{}", spec.input_width, spec.input_height),
        ),
        (keys::RESIZE_POLICY, meta.resize.as_str().to_string()),
        (
            keys::NORMALIZATION,
            serde_json::to_string(&normalization).expect("serializes"),
        ),
        (keys::ENVIRONMENT, meta.environment.clone()),
        (keys::MODEL_VERSION, meta.version.clone()),
        (keys::TRAINING_SUMMARY, meta.training_summary.clone()),
    ];
    Ok(pb::ModelProto {
        ir_version: 7,
        opset_import: vec![pb::OperatorSetIdProto {
            domain: String::new(),
            version: OPSET,
        }],
        producer_name: "squeezepose".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        metadata_props: props
            .into_iter()
            .map(|(key, value)| pb::StringStringEntryProto {
                key: key.into(),
                value,
            })
            .collect(),
        ..Default::default()
    })
}

/// Reads one of our files back: spec, weights and metadata. A file that is not ONNX, or an ONNX file
/// that squeezepose did not write, is a clear error.
pub fn read_model(bytes: &[u8]) -> Result<LoadedModel, ModelError> {
    let proto = decode(bytes)?;
    let prop = |k: &str| {
        proto
            .metadata_props
            .iter()
            .find(|p| p.key == k)
            .map(|p| p.value.as_str())
    };
    match prop(keys::FORMAT) {
        Some(FORMAT) => {}
        Some(other) => return Err(ModelError::NotOurs(format!("format is {other:?}"))),
        None => {
            return Err(ModelError::NotOurs(format!(
                "ONNX file without the {} metadata (producer {:?})",
                keys::FORMAT,
                proto.producer_name
            )));
        }
    }
    let required = |k: &str| prop(k).ok_or_else(|| ModelError::Metadata(format!("missing {k}")));
    let version: u32 = required(keys::FORMAT_VERSION)?
        .parse()
        .map_err(|_| ModelError::Metadata("format version is not a number".into()))?;
    if version != FORMAT_VERSION {
        return Err(ModelError::Metadata(format!(
            "format version {version} is not supported (this build reads {FORMAT_VERSION})"
        )));
    }
    let spec: ModelSpec = serde_json::from_str(required(keys::SPEC)?)
        .map_err(|e| ModelError::Metadata(format!("spec: {e}")))?;
    spec.validate().map_err(ModelError::Spec)?;
    let norm: Normalization = serde_json::from_str(required(keys::NORMALIZATION)?)
        .map_err(|e| ModelError::Metadata(format!("normalization: {e}")))?;
    if norm.image_mean != IMAGENET_MEAN || norm.image_std != IMAGENET_STD || norm.color != "rgb" {
        return Err(ModelError::Metadata(
            "image normalization other than ImageNet RGB mean/std is not supported".into(),
        ));
    }
    let resize = required(keys::RESIZE_POLICY)?;
    let resize = ResizePolicy::parse(resize)
        .ok_or_else(|| ModelError::Metadata(format!("unknown resize policy {resize:?}")))?;
    let meta = ModelMeta {
        resize,
        position_centre: norm.position_centre,
        position_scale: norm.position_scale,
        environment: prop(keys::ENVIRONMENT).unwrap_or_default().to_string(),
        version: prop(keys::MODEL_VERSION).unwrap_or_default().to_string(),
        training_summary: prop(keys::TRAINING_SUMMARY).unwrap_or("{}").to_string(),
    };
    meta.validate()?;
    let graph = proto.graph.as_ref().expect("decode checks the graph");
    let input_ok = graph.input.iter().any(|i| i.name == INPUT_NAME);
    let outputs: Vec<&str> = graph.output.iter().map(|o| o.name.as_str()).collect();
    if !input_ok || outputs != [POSITION_OUTPUT, ORIENTATION_OUTPUT] {
        return Err(ModelError::NotOurs(format!(
            "graph must take {INPUT_NAME:?} and give {POSITION_OUTPUT:?}, {ORIENTATION_OUTPUT:?}; gives {outputs:?}"
        )));
    }
    let mut weights = Weights::new();
    for p in spec.params() {
        let init = graph
            .initializer
            .iter()
            .find(|t| t.name == p.name)
            .ok_or_else(|| ModelError::Shape(format!("missing initializer {}", p.name)))?;
        weights.insert(p.name.clone(), tensor_from_proto(init)?);
    }
    weights.validate(&spec)?;
    for (name, expect) in [
        ("normalization.position_scale", vec![meta.position_scale]),
        (
            "normalization.position_centre",
            meta.position_centre.to_vec(),
        ),
    ] {
        let t = graph.initializer.iter().find(|t| t.name == name);
        let t = t.map(tensor_from_proto).transpose()?;
        if t.map(|t| t.data) != Some(expect) {
            return Err(ModelError::Metadata(format!(
                "{name} in the graph disagrees with the normalization metadata"
            )));
        }
    }
    Ok(LoadedModel {
        spec,
        weights,
        meta,
    })
}

/// [`read_model`] from a file.
pub fn read_model_file(path: impl AsRef<Path>) -> Result<LoadedModel, ModelError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.display().to_string(),
        source,
    })?;
    read_model(&bytes)
}

/// Convolution weights taken out of a SqueezeNet classification model, under our trunk names.
#[derive(Clone, Debug, PartialEq)]
pub struct TrunkImport {
    /// `{conv}.weight` and `{conv}.bias` of every mapped convolution.
    pub weights: Weights,
    /// Our convolutions that received weights, e.g. `fire2.squeeze`.
    pub mapped: Vec<String>,
    /// Our convolutions with no matching convolution in the file (left to their initialization;
    /// `conv1` and `fire2.squeeze` for a SqueezeNet 1.0).
    pub unmapped: Vec<String>,
    /// Convolutions of the file that were not used (the classifier at least).
    pub unused: Vec<String>,
}

impl TrunkImport {
    /// Copies the imported convolution weights into `weights` and sets the BatchNorm of each mapped
    /// convolution to identity (gamma 1, beta 0, mean 0, var 1), so the trunk computes what the
    /// classification network computed (up to the activation's negative slope).
    pub fn apply(&self, spec: &ModelSpec, weights: &mut Weights) -> Result<(), ModelError> {
        for conv in &self.mapped {
            for (suffix, value) in [
                ("bn.gamma", 1.0),
                ("bn.beta", 0.0),
                ("bn.mean", 0.0),
                ("bn.var", 1.0),
            ] {
                let name = format!("{conv}.{suffix}");
                let t = weights
                    .get_mut(&name)
                    .ok_or_else(|| ModelError::Shape(format!("missing parameter {name}")))?;
                t.data.fill(value);
            }
        }
        for (name, t) in self.weights.iter() {
            weights.insert(name, t.clone());
        }
        weights.validate(spec)
    }
}

/// Maps the convolutions of a SqueezeNet 1.0/1.1 classification ONNX model onto the trunk of `spec`.
///
/// Convolution nodes are taken in graph order and matched to ours in order by weight shape (the
/// first unused convolution of the file with exactly our shape), so the mapping does not depend on
/// the file's tensor names (the zoo's `squeezenet1.1-7.onnx` uses `squeezenet0_conv{i}_weight`,
/// Caffe2 exports `fire2/squeeze1x1_w`) nor on the order of the two expand branches. Fails when the
/// bytes are not ONNX or when fewer than half of our convolutions find a match.
pub fn read_squeezenet_trunk(bytes: &[u8], spec: &ModelSpec) -> Result<TrunkImport, ModelError> {
    let proto = decode(bytes)?;
    let graph = proto.graph.as_ref().expect("decode checks the graph");
    let find_init = |name: &str| graph.initializer.iter().find(|t| t.name == name);
    // (node name, weight, bias) of each Conv whose weight is an initializer.
    let mut convs: Vec<(String, Tensor, Option<Tensor>)> = Vec::new();
    for node in graph.node.iter().filter(|n| n.op_type == "Conv") {
        let Some(w) = node.input.get(1).and_then(|n| find_init(n)) else {
            continue;
        };
        let w = tensor_from_proto(w)?;
        if w.shape.len() != 4 {
            continue;
        }
        let b = match node.input.get(2).filter(|n| !n.is_empty()) {
            Some(n) => Some(tensor_from_proto(find_init(n).ok_or_else(|| {
                ModelError::NotOurs(format!(
                    "conv {:?} bias {n:?} is not an initializer",
                    node.name
                ))
            })?)?),
            None => None,
        };
        let label = if node.name.is_empty() {
            node.input[1].clone()
        } else {
            node.name.clone()
        };
        convs.push((label, w, b));
    }
    let mut used = vec![false; convs.len()];
    let mut out = TrunkImport {
        weights: Weights::new(),
        mapped: Vec::new(),
        unmapped: Vec::new(),
        unused: Vec::new(),
    };
    let ours = spec.convs();
    for c in &ours {
        let shape = vec![c.out_channels, c.in_channels, c.kernel, c.kernel];
        let hit = convs
            .iter()
            .enumerate()
            .position(|(i, (_, w, _))| !used[i] && w.shape == shape);
        match hit {
            Some(i) => {
                used[i] = true;
                let (_, w, b) = &convs[i];
                let b = match b {
                    Some(b) if b.shape == [c.out_channels] => b.clone(),
                    Some(b) => {
                        return Err(ModelError::Shape(format!(
                            "bias of the conv mapped to {} has shape {:?}",
                            c.name, b.shape
                        )));
                    }
                    None => Tensor::full(vec![c.out_channels], 0.0),
                };
                out.weights.insert(format!("{}.weight", c.name), w.clone());
                out.weights.insert(format!("{}.bias", c.name), b);
                out.mapped.push(c.name.clone());
            }
            None => out.unmapped.push(c.name.clone()),
        }
    }
    out.unused = convs
        .iter()
        .zip(&used)
        .filter(|(_, u)| !**u)
        .map(|((n, _, _), _)| n.clone())
        .collect();
    if out.mapped.len() * 2 < ours.len() {
        return Err(ModelError::NotOurs(format!(
            "not a SqueezeNet 1.0/1.1: only {} of {} convolutions match by shape",
            out.mapped.len(),
            ours.len()
        )));
    }
    Ok(out)
}

/// [`read_squeezenet_trunk`] from a file.
pub fn read_squeezenet_trunk_file(
    path: impl AsRef<Path>,
    spec: &ModelSpec,
) -> Result<TrunkImport, ModelError> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.display().to_string(),
        source,
    })?;
    read_squeezenet_trunk(&bytes, spec)
}

fn decode(bytes: &[u8]) -> Result<pb::ModelProto, ModelError> {
    if bytes.is_empty() {
        return Err(ModelError::NotOnnx("the file is empty".into()));
    }
    let proto = pb::ModelProto::decode(bytes).map_err(|e| ModelError::NotOnnx(e.to_string()))?;
    let has_graph = proto.graph.as_ref().is_some_and(|g| !g.node.is_empty());
    if !has_graph || proto.ir_version <= 0 {
        return Err(ModelError::NotOnnx("no ONNX graph in the bytes".into()));
    }
    Ok(proto)
}

/// Reads a float32 initializer (raw little-endian bytes or `float_data`).
fn tensor_from_proto(t: &pb::TensorProto) -> Result<Tensor, ModelError> {
    if t.data_type != DataType::Float as i32 {
        return Err(ModelError::Shape(format!("{} is not float32", t.name)));
    }
    if !t.external_data.is_empty() {
        return Err(ModelError::Shape(format!(
            "{} uses external data, which is not supported",
            t.name
        )));
    }
    let shape = t
        .dims
        .iter()
        .map(|&d| {
            usize::try_from(d)
                .map_err(|_| ModelError::Shape(format!("{} has a negative dim", t.name)))
        })
        .collect::<Result<Vec<_>, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or_else(|| ModelError::Shape(format!("{} is too large", t.name)))?;
    let data: Vec<f32> = if !t.raw_data.is_empty() {
        if t.raw_data.len() != n * 4 {
            return Err(ModelError::Shape(format!(
                "{}: {} raw bytes for {n} floats",
                t.name,
                t.raw_data.len()
            )));
        }
        t.raw_data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    } else {
        t.float_data.clone()
    };
    Tensor::new(shape, data).map_err(|e| ModelError::Shape(format!("{}: {e}", t.name)))
}

#[derive(Default)]
struct GraphBuilder {
    nodes: Vec<pb::NodeProto>,
    initializers: Vec<pb::TensorProto>,
}

impl GraphBuilder {
    fn initializer(&mut self, name: &str, shape: &[usize], data: &[f32]) {
        let mut raw = Vec::with_capacity(data.len() * 4);
        for v in data {
            raw.extend_from_slice(&v.to_le_bytes());
        }
        self.initializers.push(pb::TensorProto {
            name: name.into(),
            dims: shape.iter().map(|&d| d as i64).collect(),
            data_type: DataType::Float as i32,
            raw_data: raw,
            ..Default::default()
        });
    }

    /// Adds a node whose single output is named after the node; returns the output name.
    fn node(
        &mut self,
        op: &str,
        name: &str,
        inputs: &[&str],
        attrs: Vec<pb::AttributeProto>,
    ) -> String {
        self.node_named_output(op, name, inputs, name, attrs)
    }

    fn node_named_output(
        &mut self,
        op: &str,
        name: &str,
        inputs: &[&str],
        output: &str,
        attrs: Vec<pb::AttributeProto>,
    ) -> String {
        self.nodes.push(pb::NodeProto {
            op_type: op.into(),
            name: name.into(),
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: vec![output.into()],
            attribute: attrs,
            ..Default::default()
        });
        output.into()
    }

    fn conv_bn_leaky(&mut self, c: &ConvLayer, x: &str, spec: &ModelSpec) -> String {
        let n = &c.name;
        let y = self.node(
            "Conv",
            &format!("{n}.conv"),
            &[x, &format!("{n}.weight"), &format!("{n}.bias")],
            vec![
                ints("kernel_shape", &[c.kernel as i64; 2]),
                ints("strides", &[c.stride as i64; 2]),
                ints("pads", &[c.pad as i64; 4]),
            ],
        );
        let bn = |s: &str| format!("{n}.bn.{s}");
        let y = self.node(
            "BatchNormalization",
            &format!("{n}.bn"),
            &[&y, &bn("gamma"), &bn("beta"), &bn("mean"), &bn("var")],
            vec![float("epsilon", spec.bn_epsilon)],
        );
        self.node(
            "LeakyRelu",
            &format!("{n}.act"),
            &[&y],
            vec![float("alpha", spec.leaky_slope)],
        )
    }

    fn fc(&mut self, f: &FcLayer, x: &str, spec: &ModelSpec) -> String {
        let n = &f.name;
        let y = self.node(
            "Gemm",
            &format!("{n}.gemm"),
            &[x, &format!("{n}.weight"), &format!("{n}.bias")],
            vec![int("transB", 1)],
        );
        if f.leaky_relu {
            self.node(
                "LeakyRelu",
                &format!("{n}.act"),
                &[&y],
                vec![float("alpha", spec.leaky_slope)],
            )
        } else {
            y
        }
    }
    /// The unit quaternion (up to sign) of the rotation the head's six outputs `r` `[N, 6]`
    /// encode ([`RotationOutput::Columns`]): Gram–Schmidt on the two columns, their cross product,
    /// then `q qᵀ` (linear in the matrix) and the sum of its rows, each signed to agree with the
    /// sum so far (so no row that vanishes, nor one whose sign is lost in rounding, can cancel the
    /// others). Returns `[N, 4]`, not yet normalized.
    fn columns_to_quaternion(&mut self, r: &str) -> String {
        let k = "rotation.columns";
        let name = |s: &str| format!("{k}.{s}");
        let select = |from: usize| -> Vec<f32> {
            let mut m = vec![0.0; 18];
            for i in 0..3 {
                m[(from + i) * 3 + i] = 1.0;
            }
            m
        };
        self.initializer(&name("select_a"), &[6, 3], &select(0));
        self.initializer(&name("select_b"), &[6, 3], &select(3));
        // (v P)_j = v_(j+s) mod 3: s = 1 gives (y, z, x), s = 2 gives (z, x, y).
        let shift = |s: usize| -> Vec<f32> {
            let mut m = vec![0.0; 9];
            for j in 0..3 {
                m[((j + s) % 3) * 3 + j] = 1.0;
            }
            m
        };
        self.initializer(&name("yzx"), &[3, 3], &shift(1));
        self.initializer(&name("zxy"), &[3, 3], &shift(2));
        self.initializer(&name("ones3"), &[3, 1], &[1.0; 3]);
        self.initializer(&name("ones4"), &[4, 1], &[1.0; 4]);
        self.initializer(&name("one"), &[1], &[1.0]);
        self.initializer(&name("eps"), &[1], &[1e-12]);
        let (ones3, ones4, one, eps) = (name("ones3"), name("ones4"), name("one"), name("eps"));
        let unit = |g: &mut Self, v: &str, label: &str| -> String {
            let n = g.node(
                "ReduceL2",
                &name(&format!("{label}_norm")),
                &[v],
                vec![ints("axes", &[1]), int("keepdims", 1)],
            );
            let n = g.node("Max", &name(&format!("{label}_clamp")), &[&n, &eps], vec![]);
            g.node("Div", &name(label), &[v, &n], vec![])
        };
        let a = self.node("MatMul", &name("a"), &[r, &name("select_a")], vec![]);
        let b = self.node("MatMul", &name("b"), &[r, &name("select_b")], vec![]);
        let c1 = unit(self, &a, "c1");
        let c1b = self.node("Mul", &name("c1b"), &[&c1, &b], vec![]);
        let dot = self.node("MatMul", &name("c1_dot_b"), &[&c1b, &ones3], vec![]);
        let along = self.node("Mul", &name("b_along_c1"), &[&c1, &dot], vec![]);
        let u = self.node("Sub", &name("u"), &[&b, &along], vec![]);
        let c2 = unit(self, &u, "c2");
        let perm = |g: &mut Self, v: &str, p: &str| {
            g.node("MatMul", &name(&format!("{v}_{p}")), &[v, &name(p)], vec![])
        };
        let (c1_yzx, c1_zxy) = (perm(self, &c1, "yzx"), perm(self, &c1, "zxy"));
        let (c2_yzx, c2_zxy) = (perm(self, &c2, "yzx"), perm(self, &c2, "zxy"));
        let l = self.node("Mul", &name("cross_l"), &[&c1_yzx, &c2_zxy], vec![]);
        let rr = self.node("Mul", &name("cross_r"), &[&c1_zxy, &c2_yzx], vec![]);
        let c3 = self.node("Sub", &name("c3"), &[&l, &rr], vec![]);
        let m = self.node(
            "Concat",
            &name("matrix"),
            &[&c1, &c2, &c3],
            vec![int("axis", 1)],
        );
        // 4 q qᵀ from R (R_ij at 3j + i): each row is a linear map of the 9 entries plus 1 on
        // the diagonal.
        let mut s = String::new();
        for (row, (w, bias)) in quaternion_outer_rows().into_iter().enumerate() {
            self.initializer(&name(&format!("row{row}_weight")), &[9, 4], &w);
            self.initializer(&name(&format!("row{row}_bias")), &[4], &bias);
            let v = self.node(
                "MatMul",
                &name(&format!("row{row}_linear")),
                &[&m, &name(&format!("row{row}_weight"))],
                vec![],
            );
            let v = self.node(
                "Add",
                &name(&format!("row{row}")),
                &[&v, &name(&format!("row{row}_bias"))],
                vec![],
            );
            if row == 0 {
                s = v;
                continue;
            }
            let sv = self.node(
                "Mul",
                &name(&format!("agree{row}_product")),
                &[&s, &v],
                vec![],
            );
            let t = self.node(
                "MatMul",
                &name(&format!("agree{row}_dot")),
                &[&sv, &ones4],
                vec![],
            );
            // sign(t), with 0 taken as +1.
            let sg = self.node("Sign", &name(&format!("agree{row}_sign")), &[&t], vec![]);
            let ab = self.node("Abs", &name(&format!("agree{row}_abs")), &[&sg], vec![]);
            let up = self.node(
                "Add",
                &name(&format!("agree{row}_up")),
                &[&sg, &one],
                vec![],
            );
            let sigma = self.node("Sub", &name(&format!("agree{row}")), &[&up, &ab], vec![]);
            let signed = self.node(
                "Mul",
                &name(&format!("row{row}_signed")),
                &[&v, &sigma],
                vec![],
            );
            s = self.node("Add", &name(&format!("sum{row}")), &[&s, &signed], vec![]);
        }
        s
    }
}

/// The rows of `4 q qᵀ` as linear maps of a rotation matrix's entries (`R_ij` at index `3j + i`,
/// column-major as the columns head concatenates them): `(weight [9, 4] row-major, bias [4])`
/// per row, for `q = (w, x, y, z)`. Row 0 is `4w · q`: `(1 + R00 + R11 + R22, R21 − R12,
/// R02 − R20, R10 − R01)`; rows 1–3 likewise for `x`, `y`, `z`.
fn quaternion_outer_rows() -> [(Vec<f32>, [f32; 4]); 4] {
    // Each entry: (coefficient, i, j) terms of R_ij, and a constant.
    type Term = (f32, usize, usize);
    let entry = |terms: &[Term], constant: f32| (terms.to_vec(), constant);
    let diag = |s: [f32; 3]| entry(&[(s[0], 0, 0), (s[1], 1, 1), (s[2], 2, 2)], 1.0);
    let pair = |s: f32, (i, j): (usize, usize), (k, l): (usize, usize)| {
        entry(&[(1.0, i, j), (s, k, l)], 0.0)
    };
    let wx = pair(-1.0, (2, 1), (1, 2));
    let wy = pair(-1.0, (0, 2), (2, 0));
    let wz = pair(-1.0, (1, 0), (0, 1));
    let xy = pair(1.0, (0, 1), (1, 0));
    let xz = pair(1.0, (0, 2), (2, 0));
    let yz = pair(1.0, (1, 2), (2, 1));
    let rows: [[(Vec<Term>, f32); 4]; 4] = [
        [diag([1.0, 1.0, 1.0]), wx.clone(), wy.clone(), wz.clone()],
        [wx, diag([1.0, -1.0, -1.0]), xy.clone(), xz.clone()],
        [wy, xy, diag([-1.0, 1.0, -1.0]), yz.clone()],
        [wz, xz, yz, diag([-1.0, -1.0, 1.0])],
    ];
    rows.map(|row| {
        let mut w = vec![0.0; 36];
        let mut bias = [0.0; 4];
        for (col, (terms, constant)) in row.into_iter().enumerate() {
            for (coef, i, j) in terms {
                w[(3 * j + i) * 4 + col] += coef;
            }
            bias[col] = constant;
        }
        (w, bias)
    })
}

fn int(name: &str, v: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: AttributeType::Int as i32,
        i: v,
        ..Default::default()
    }
}

fn ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

fn float(name: &str, v: f32) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: AttributeType::Float as i32,
        f: v,
        ..Default::default()
    }
}

fn dim(v: i64) -> pb::tensor_shape_proto::Dimension {
    pb::tensor_shape_proto::Dimension {
        value: Some(pb::tensor_shape_proto::dimension::Value::DimValue(v)),
        ..Default::default()
    }
}

fn dim_param(p: &str) -> pb::tensor_shape_proto::Dimension {
    pb::tensor_shape_proto::Dimension {
        value: Some(pb::tensor_shape_proto::dimension::Value::DimParam(p.into())),
        ..Default::default()
    }
}

fn value_info(name: &str, dims: Vec<pb::tensor_shape_proto::Dimension>) -> pb::ValueInfoProto {
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: DataType::Float as i32,
                shape: Some(pb::TensorShapeProto { dim: dims }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}
