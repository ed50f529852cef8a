//! Parameter values under the canonical names of [`crate::spec`], their initialization, and the
//! metadata an ONNX file carries beside them.

use std::collections::BTreeMap;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::ModelError;
use crate::spec::{ModelSpec, ParamKind, ParamSpec};

/// A dense float32 tensor in row-major (C) order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Tensor {
    /// Dimensions.
    pub shape: Vec<usize>,
    /// `shape.iter().product()` values.
    pub data: Vec<f32>,
}

impl Tensor {
    /// A tensor from its shape and values; fails when their sizes disagree.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Result<Self, ModelError> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(ModelError::Shape(format!(
                "shape {shape:?} needs {n} values, got {}",
                data.len()
            )));
        }
        Ok(Self { shape, data })
    }

    /// A tensor filled with one value.
    pub fn full(shape: Vec<usize>, value: f32) -> Self {
        let n = shape.iter().product();
        Self {
            shape,
            data: vec![value; n],
        }
    }
}

/// All parameters of a model, by canonical name (see [`ModelSpec::params`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Weights {
    tensors: BTreeMap<String, Tensor>,
}

impl Weights {
    /// An empty set (fill it with [`Weights::insert`], then [`Weights::validate`]).
    pub fn new() -> Self {
        Self::default()
    }

    /// Fresh weights for `spec` from `seed` (reproducible on every platform):
    /// convolution and FC weights Kaiming-normal for LeakyReLU (`std = gain / sqrt(fan_in)`,
    /// `gain = sqrt(2 / (1 + slope²))`; the two heads use `gain = 1`), biases 0 except
    /// `rotation.bias = [1, 0, 0, 0]` so an untrained quaternion model starts near the identity
    /// rotation (a columns head, [`crate::RotationOutput::Columns`], gets `[1, 0, 0, 0, 0, 0]`:
    /// its first column starts along x, its second comes from the random weights), BatchNorm as
    /// identity (gamma 1, beta 0, mean 0, var 1).
    pub fn kaiming(spec: &ModelSpec, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let leaky_gain = (2.0 / (1.0 + spec.leaky_slope * spec.leaky_slope)).sqrt();
        let heads = [&spec.position_head.name, &spec.rotation_head.name];
        let mut tensors = BTreeMap::new();
        for p in spec.params() {
            let tensor = match p.kind {
                ParamKind::ConvWeight | ParamKind::FcWeight => {
                    let is_head = heads.iter().any(|h| p.name == format!("{h}.weight"));
                    let gain = if is_head { 1.0 } else { leaky_gain };
                    let std = gain / (p.fan_in as f32).sqrt();
                    let data = (0..p.numel())
                        .map(|_| std * standard_normal(&mut rng))
                        .collect();
                    Tensor {
                        shape: p.shape.clone(),
                        data,
                    }
                }
                ParamKind::FcBias if p.name == format!("{}.bias", spec.rotation_head.name) => {
                    let mut t = Tensor::full(p.shape.clone(), 0.0);
                    t.data[0] = 1.0;
                    t
                }
                ParamKind::ConvBias | ParamKind::FcBias | ParamKind::BnBeta | ParamKind::BnMean => {
                    Tensor::full(p.shape.clone(), 0.0)
                }
                ParamKind::BnGamma | ParamKind::BnVar => Tensor::full(p.shape.clone(), 1.0),
            };
            tensors.insert(p.name, tensor);
        }
        Self { tensors }
    }

    /// The tensor named `name`.
    pub fn get(&self, name: &str) -> Option<&Tensor> {
        self.tensors.get(name)
    }

    /// The tensor named `name`, mutably.
    pub fn get_mut(&mut self, name: &str) -> Option<&mut Tensor> {
        self.tensors.get_mut(name)
    }

    /// Sets (or replaces) a tensor.
    pub fn insert(&mut self, name: impl Into<String>, tensor: Tensor) {
        self.tensors.insert(name.into(), tensor);
    }

    /// Iterates over `(name, tensor)` in name order.
    pub fn iter(&self) -> impl Iterator<Item = (&str, &Tensor)> {
        self.tensors.iter().map(|(k, v)| (k.as_str(), v))
    }

    /// Number of tensors.
    pub fn len(&self) -> usize {
        self.tensors.len()
    }

    /// Whether there are no tensors.
    pub fn is_empty(&self) -> bool {
        self.tensors.is_empty()
    }

    /// Checks that every parameter of `spec` is present with its shape and finite values, and that
    /// there is nothing else.
    pub fn validate(&self, spec: &ModelSpec) -> Result<(), ModelError> {
        let params = spec.params();
        for p in &params {
            self.check_param(p)?;
        }
        if let Some(extra) = self
            .tensors
            .keys()
            .find(|k| !params.iter().any(|p| &p.name == *k))
        {
            return Err(ModelError::Shape(format!(
                "unexpected tensor {extra} (not a parameter of the spec)"
            )));
        }
        Ok(())
    }

    fn check_param(&self, p: &ParamSpec) -> Result<(), ModelError> {
        let t = self
            .tensors
            .get(&p.name)
            .ok_or_else(|| ModelError::Shape(format!("missing parameter {}", p.name)))?;
        if t.shape != p.shape || t.data.len() != p.numel() {
            return Err(ModelError::Shape(format!(
                "{} has shape {:?}, the spec says {:?}",
                p.name, t.shape, p.shape
            )));
        }
        if let Some(i) = t.data.iter().position(|v| !v.is_finite()) {
            return Err(ModelError::Shape(format!(
                "{} has a non-finite value at index {i}",
                p.name
            )));
        }
        if p.kind == ParamKind::BnVar && t.data.iter().any(|v| *v < 0.0) {
            return Err(ModelError::Shape(format!(
                "{} has a negative variance",
                p.name
            )));
        }
        Ok(())
    }
}

/// A standard normal sample (Box–Muller), independent of `rand_distr`'s algorithm choices.
fn standard_normal(rng: &mut impl Rng) -> f32 {
    let u1: f64 = 1.0 - rng.random::<f64>(); // (0, 1]
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// How an image is brought to the network's input size (recorded in the model file).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ResizePolicy {
    /// Scale (keeping the aspect ratio) so the image covers the input, then crop the centre.
    #[default]
    CoverCenterCrop,
    /// Scale each axis independently to the input size (aspect ratio not kept).
    Stretch,
}

impl ResizePolicy {
    /// The name used in metadata and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::CoverCenterCrop => "cover_center_crop",
            Self::Stretch => "stretch",
        }
    }

    /// Parses [`ResizePolicy::as_str`]'s names.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "cover_center_crop" => Some(Self::CoverCenterCrop),
            "stretch" => Some(Self::Stretch),
            _ => None,
        }
    }
}

/// Everything an ONNX file records besides the graph and weights (ONNX `metadata_props`), so that
/// the file alone is enough to serve it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelMeta {
    /// How images are resized to the input size.
    pub resize: ResizePolicy,
    /// Training-set position centre (world metres): `position = centre + scale * raw`.
    pub position_centre: [f32; 3],
    /// Training-set position scale (metres per unit of the raw regression output), > 0.
    pub position_scale: f32,
    /// Environment name (empty when untied to one).
    pub environment: String,
    /// Model version label (free text, e.g. `"3"` or a job id).
    pub version: String,
    /// Training summary as a JSON document (`"{}"` when untrained).
    pub training_summary: String,
}

impl Default for ModelMeta {
    fn default() -> Self {
        Self {
            resize: ResizePolicy::default(),
            position_centre: [0.0; 3],
            position_scale: 1.0,
            environment: String::new(),
            version: "0".into(),
            training_summary: "{}".into(),
        }
    }
}

impl ModelMeta {
    /// Checks the values are usable (finite centre, positive scale, summary is JSON).
    pub fn validate(&self) -> Result<(), ModelError> {
        if !self.position_centre.iter().all(|v| v.is_finite()) {
            return Err(ModelError::Metadata("position centre is not finite".into()));
        }
        if !(self.position_scale.is_finite() && self.position_scale > 0.0) {
            return Err(ModelError::Metadata(format!(
                "position scale must be positive, is {}",
                self.position_scale
            )));
        }
        serde_json::from_str::<serde_json::Value>(&self.training_summary)
            .map_err(|e| ModelError::Metadata(format!("training summary is not JSON: {e}")))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kaiming_init_is_reproducible_and_has_the_right_scale() {
        let spec = ModelSpec::default_224();
        let a = Weights::kaiming(&spec, 7);
        let b = Weights::kaiming(&spec, 7);
        let c = Weights::kaiming(&spec, 8);
        assert_eq!(a, b);
        assert_ne!(a.get("conv1.weight"), c.get("conv1.weight"));
        a.validate(&spec).unwrap();
        // fire9.expand3x3: fan_in 64 * 9 = 576; std = sqrt(2 / 1.01) / 24.
        let w = &a.get("fire9.expand3x3.weight").unwrap().data;
        let n = w.len() as f64;
        let mean = w.iter().map(|&v| v as f64).sum::<f64>() / n;
        let std = (w.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        let expect = (2.0f64 / 1.01).sqrt() / 24.0;
        assert!(mean.abs() < 0.01 * expect * 10.0, "{mean}");
        assert!((std / expect - 1.0).abs() < 0.02, "{std} vs {expect}");
        assert_eq!(
            a.get("rotation.bias").unwrap().data,
            vec![1.0, 0.0, 0.0, 0.0]
        );
        assert!(
            a.get("conv1.bn.var")
                .unwrap()
                .data
                .iter()
                .all(|&v| v == 1.0)
        );
    }

    #[test]
    fn validate_reports_missing_misshapen_and_extra_tensors() {
        let spec = ModelSpec::default_224();
        let good = Weights::kaiming(&spec, 1);
        let mut w = good.clone();
        w.tensors.remove("fc.bias");
        assert!(
            w.validate(&spec)
                .unwrap_err()
                .to_string()
                .contains("fc.bias")
        );
        let mut w = good.clone();
        w.insert("fc.bias", Tensor::full(vec![499], 0.0));
        assert!(w.validate(&spec).is_err());
        let mut w = good.clone();
        w.insert("extra", Tensor::full(vec![1], 0.0));
        assert!(w.validate(&spec).is_err());
        let mut w = good;
        w.get_mut("conv1.bias").unwrap().data[3] = f32::NAN;
        assert!(w.validate(&spec).is_err());
    }

    #[test]
    fn tensor_new_checks_sizes() {
        assert!(Tensor::new(vec![2, 3], vec![0.0; 6]).is_ok());
        assert!(Tensor::new(vec![2, 3], vec![0.0; 5]).is_err());
    }
}
