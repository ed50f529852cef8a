//! The SqueezePoseNet architecture as data: the single source from which the ONNX graph (here) and the
//! candle training graph (`crates/train`) are both built, so the two cannot drift.
//!
//! A [`ModelSpec`] is an ordered list of [`Layer`]s (the trunk and the descriptor, applied in sequence)
//! followed by two [`FcLayer`] heads that both read the descriptor. Every convolution is followed by
//! BatchNorm (inference: `y = gamma * (x - mean) / sqrt(var + eps) + beta`) and then LeakyReLU.
//! [`ModelSpec::params`] lists every parameter with its canonical name and shape; [`crate::Weights`]
//! holds values under those names.
//!
//! Canonical names (PyTorch layouts: conv weights `[out, in, kh, kw]`, FC weights `[out, in]`):
//! `conv1.weight`, `conv1.bias`, `conv1.bn.gamma`, `conv1.bn.beta`, `conv1.bn.mean`, `conv1.bn.var`;
//! for each fire module `fireK.squeeze.*`, `fireK.expand1x1.*`, `fireK.expand3x3.*` with the same six
//! suffixes; `fc.weight` `[500, 512]`, `fc.bias`; `position.weight` `[3, 500]`, `position.bias`;
//! `rotation.weight` `[4, 500]` (`[6, 500]` with [`RotationOutput::Columns`]), `rotation.bias`.

use serde::{Deserialize, Serialize};

/// LeakyReLU negative slope used after every convolution and after the descriptor FC (DESIGN §4).
pub const LEAKY_SLOPE: f32 = 0.1;
/// Width of the descriptor FC layer.
pub const DESCRIPTOR_DIM: usize = 500;
/// BatchNorm epsilon (PyTorch's and ONNX's default).
pub const BN_EPSILON: f32 = 1e-5;
/// ImageNet channel means (RGB) applied to `rgb / 255` before the network.
pub const IMAGENET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet channel standard deviations (RGB).
pub const IMAGENET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// A convolution followed by BatchNorm and LeakyReLU.
///
/// Parameters: `{name}.weight` `[out, in, k, k]`, `{name}.bias` `[out]` and the BatchNorm statistics
/// `{name}.bn.{gamma,beta,mean,var}` `[out]`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ConvLayer {
    /// Parameter-name prefix, e.g. `conv1` or `fire2.squeeze`.
    pub name: String,
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel size.
    pub kernel: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding on every side.
    pub pad: usize,
}

impl ConvLayer {
    /// Output spatial size for an input of `size` pixels along one axis (floor mode).
    pub fn output_size(&self, size: usize) -> usize {
        (size + 2 * self.pad - self.kernel) / self.stride + 1
    }

    /// Fan-in of one output unit: `in * k * k` (used by Kaiming initialization).
    pub fn fan_in(&self) -> usize {
        self.in_channels * self.kernel * self.kernel
    }
}

/// Max pooling in PyTorch's `ceil_mode = true` (as in SqueezeNet), no padding at the start.
///
/// Builders without a ceil mode pad the end of each axis with `-inf` by [`MaxPoolLayer::pad_end`].
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MaxPoolLayer {
    /// Name used in graphs, e.g. `pool1`.
    pub name: String,
    /// Square window size.
    pub kernel: usize,
    /// Stride (both axes).
    pub stride: usize,
}

impl MaxPoolLayer {
    /// Output size along an axis of `size` pixels in ceil mode.
    pub fn output_size(&self, size: usize) -> usize {
        let out = (size - self.kernel).div_ceil(self.stride) + 1;
        // PyTorch rule: the last window must start inside the input.
        if (out - 1) * self.stride >= size {
            out - 1
        } else {
            out
        }
    }

    /// Extra `-inf` padding at the end of an axis of `size` pixels that makes a floor-mode pool give
    /// the ceil-mode output size.
    pub fn pad_end(&self, size: usize) -> usize {
        ((self.output_size(size) - 1) * self.stride + self.kernel).saturating_sub(size)
    }
}

/// A SqueezeNet fire module: `squeeze` (1×1), then `expand1x1` (1×1) and `expand3x3` (3×3, pad 1)
/// on the squeeze output, concatenated along channels as `[expand1x1, expand3x3]`.
/// Each of the three convolutions carries BatchNorm and LeakyReLU.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FireLayer {
    /// Name prefix, e.g. `fire2`.
    pub name: String,
    /// Input channels.
    pub in_channels: usize,
    /// Squeeze (1×1) output channels.
    pub squeeze: usize,
    /// Output channels of each expand branch; the module outputs `2 * expand` channels.
    pub expand: usize,
}

impl FireLayer {
    /// The squeeze convolution.
    pub fn squeeze_conv(&self) -> ConvLayer {
        ConvLayer {
            name: format!("{}.squeeze", self.name),
            in_channels: self.in_channels,
            out_channels: self.squeeze,
            kernel: 1,
            stride: 1,
            pad: 0,
        }
    }

    /// The 1×1 expand convolution (first half of the output channels).
    pub fn expand1x1_conv(&self) -> ConvLayer {
        ConvLayer {
            name: format!("{}.expand1x1", self.name),
            in_channels: self.squeeze,
            out_channels: self.expand,
            kernel: 1,
            stride: 1,
            pad: 0,
        }
    }

    /// The 3×3 expand convolution (second half of the output channels).
    pub fn expand3x3_conv(&self) -> ConvLayer {
        ConvLayer {
            name: format!("{}.expand3x3", self.name),
            in_channels: self.squeeze,
            out_channels: self.expand,
            kernel: 3,
            stride: 1,
            pad: 1,
        }
    }

    /// The three convolutions in parameter order: squeeze, expand1x1, expand3x3.
    pub fn convs(&self) -> [ConvLayer; 3] {
        [
            self.squeeze_conv(),
            self.expand1x1_conv(),
            self.expand3x3_conv(),
        ]
    }

    /// Output channels (`2 * expand`).
    pub fn out_channels(&self) -> usize {
        2 * self.expand
    }
}

/// A fully connected layer `y = W x + b`, `W` `[out, in]`, optionally followed by LeakyReLU.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct FcLayer {
    /// Parameter-name prefix: `fc`, `position` or `rotation`.
    pub name: String,
    /// Input features.
    pub in_features: usize,
    /// Output features.
    pub out_features: usize,
    /// Whether LeakyReLU follows.
    pub leaky_relu: bool,
}

/// One step of the trunk + descriptor, applied in order.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Layer {
    /// Convolution + BatchNorm + LeakyReLU.
    Conv(ConvLayer),
    /// Max pooling (ceil mode).
    MaxPool(MaxPoolLayer),
    /// Fire module.
    Fire(FireLayer),
    /// Global average pooling over H×W, then flattening to `[N, C]`.
    GlobalAvgPool,
    /// Flattening `[N, C, H, W]` to `[N, C·H·W]` (channel-major, as ONNX `Flatten`): a descriptor
    /// that keeps where in the image each feature fired (see [`ModelSpec::with_spatial_descriptor`]).
    Flatten,
    /// Fully connected layer.
    Fc(FcLayer),
}

/// Which tensor a parameter is; decides its initialization and its role in BatchNorm.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ParamKind {
    /// Convolution kernel `[out, in, k, k]`.
    ConvWeight,
    /// Convolution bias `[out]`.
    ConvBias,
    /// BatchNorm scale `[C]` (starts at 1).
    BnGamma,
    /// BatchNorm shift `[C]` (starts at 0).
    BnBeta,
    /// BatchNorm running mean `[C]` (starts at 0; not trained by gradient).
    BnMean,
    /// BatchNorm running variance `[C]` (starts at 1; not trained by gradient).
    BnVar,
    /// FC weight `[out, in]`.
    FcWeight,
    /// FC bias `[out]`.
    FcBias,
}

/// One parameter tensor: canonical name, shape, kind and fan-in (for initialization).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ParamSpec {
    /// Canonical name, e.g. `fire2.expand3x3.bn.var`.
    pub name: String,
    /// Shape (PyTorch layout).
    pub shape: Vec<usize>,
    /// What the tensor is.
    pub kind: ParamKind,
    /// Fan-in of the layer the parameter belongs to.
    pub fan_in: usize,
}

impl ParamSpec {
    /// Number of elements.
    pub fn numel(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the parameter belongs to the trunk (convolutions), as opposed to the FC layers.
    pub fn is_trunk(&self) -> bool {
        !matches!(self.kind, ParamKind::FcWeight | ParamKind::FcBias)
    }
}

/// The whole network: input size, activation slope, trunk + descriptor layers and the two heads.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelSpec {
    /// Input width in pixels.
    pub input_width: usize,
    /// Input height in pixels.
    pub input_height: usize,
    /// LeakyReLU slope.
    pub leaky_slope: f32,
    /// BatchNorm epsilon.
    pub bn_epsilon: f32,
    /// Trunk and descriptor layers, applied in order; the last one outputs the descriptor.
    pub layers: Vec<Layer>,
    /// Head regressing the normalized position (3 outputs) from the descriptor.
    pub position_head: FcLayer,
    /// Head regressing the rotation from the descriptor: an unnormalized quaternion w, x, y, z
    /// (4 outputs) or two columns of the rotation matrix (6); see [`RotationOutput`].
    pub rotation_head: FcLayer,
}

/// What the rotation head's outputs are; the ONNX graph turns either into the unit quaternion of
/// the `orientation` output.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum RotationOutput {
    /// Four outputs: the quaternion w, x, y, z, normalized (the paper's head).
    Quaternion,
    /// Six outputs: the first two columns of the camera-to-world rotation matrix, made orthonormal
    /// by Gram–Schmidt, the third their cross product (Zhou et al., CVPR 2019). Unlike a
    /// quaternion this is continuous over all rotations: a survey that turns through every
    /// heading has no label that flips sign (`q` and `−q` are one rotation, so labels kept in one
    /// hemisphere jump somewhere on a full turn).
    Columns,
}

impl RotationOutput {
    /// Outputs of the head.
    pub fn width(self) -> usize {
        match self {
            Self::Quaternion => 4,
            Self::Columns => 6,
        }
    }
}

/// Per-layer output shape `[C, H, W]` (`H = W = 1` after global pooling and FC layers).
pub type ActivationShape = [usize; 3];

impl ModelSpec {
    /// SqueezePoseNet on a SqueezeNet 1.1 trunk at the given input size (DESIGN §4).
    ///
    /// The input must be at least 32×32 pixels (smaller inputs pool away to nothing); callers that
    /// take sizes from users check this with [`ModelSpec::validate`].
    pub fn squeezenet11(input_width: usize, input_height: usize) -> Self {
        let conv = |name: &str, i, o, k, s, p| {
            Layer::Conv(ConvLayer {
                name: name.to_string(),
                in_channels: i,
                out_channels: o,
                kernel: k,
                stride: s,
                pad: p,
            })
        };
        let pool = |name: &str| {
            Layer::MaxPool(MaxPoolLayer {
                name: name.to_string(),
                kernel: 3,
                stride: 2,
            })
        };
        let fire = |k: usize, i, s, e| {
            Layer::Fire(FireLayer {
                name: format!("fire{k}"),
                in_channels: i,
                squeeze: s,
                expand: e,
            })
        };
        let layers = vec![
            conv("conv1", 3, 64, 3, 2, 0),
            pool("pool1"),
            fire(2, 64, 16, 64),
            fire(3, 128, 16, 64),
            pool("pool3"),
            fire(4, 128, 32, 128),
            fire(5, 256, 32, 128),
            pool("pool5"),
            fire(6, 256, 48, 192),
            fire(7, 384, 48, 192),
            fire(8, 384, 64, 256),
            fire(9, 512, 64, 256),
            Layer::GlobalAvgPool,
            Layer::Fc(FcLayer {
                name: "fc".into(),
                in_features: 512,
                out_features: DESCRIPTOR_DIM,
                leaky_relu: true,
            }),
        ];
        Self {
            input_width,
            input_height,
            leaky_slope: LEAKY_SLOPE,
            bn_epsilon: BN_EPSILON,
            layers,
            position_head: FcLayer {
                name: "position".into(),
                in_features: DESCRIPTOR_DIM,
                out_features: 3,
                leaky_relu: false,
            },
            rotation_head: FcLayer {
                name: "rotation".into(),
                in_features: DESCRIPTOR_DIM,
                out_features: 4,
                leaky_relu: false,
            },
        }
    }

    /// This spec with the six-output rotation head ([`RotationOutput::Columns`]).
    pub fn with_rotation_columns(mut self) -> Self {
        self.rotation_head.out_features = RotationOutput::Columns.width();
        self
    }

    /// What the rotation head outputs (by its width; [`ModelSpec::validate`] allows 4 and 6).
    pub fn rotation_output(&self) -> RotationOutput {
        if self.rotation_head.out_features == RotationOutput::Columns.width() {
            RotationOutput::Columns
        } else {
            RotationOutput::Quaternion
        }
    }

    /// The default 224×224 model.
    pub fn default_224() -> Self {
        Self::squeezenet11(224, 224)
    }

    /// All convolutions in order (fire modules expanded into their three convolutions).
    pub fn convs(&self) -> Vec<ConvLayer> {
        let mut out = Vec::new();
        for layer in &self.layers {
            match layer {
                Layer::Conv(c) => out.push(c.clone()),
                Layer::Fire(f) => out.extend(f.convs()),
                Layer::MaxPool(_) | Layer::GlobalAvgPool | Layer::Flatten | Layer::Fc(_) => {}
            }
        }
        out
    }

    /// All FC layers in order: the descriptor FC(s), then the position and rotation heads.
    pub fn fcs(&self) -> Vec<FcLayer> {
        let mut out: Vec<FcLayer> = self
            .layers
            .iter()
            .filter_map(|l| match l {
                Layer::Fc(f) => Some(f.clone()),
                _ => None,
            })
            .collect();
        out.push(self.position_head.clone());
        out.push(self.rotation_head.clone());
        out
    }

    /// Every parameter with its canonical name and shape, trunk first, in a stable order.
    pub fn params(&self) -> Vec<ParamSpec> {
        let mut out = Vec::new();
        for c in self.convs() {
            let fan_in = c.fan_in();
            let p = |suffix: &str, shape: Vec<usize>, kind| ParamSpec {
                name: format!("{}.{suffix}", c.name),
                shape,
                kind,
                fan_in,
            };
            let o = c.out_channels;
            out.push(p(
                "weight",
                vec![o, c.in_channels, c.kernel, c.kernel],
                ParamKind::ConvWeight,
            ));
            out.push(p("bias", vec![o], ParamKind::ConvBias));
            out.push(p("bn.gamma", vec![o], ParamKind::BnGamma));
            out.push(p("bn.beta", vec![o], ParamKind::BnBeta));
            out.push(p("bn.mean", vec![o], ParamKind::BnMean));
            out.push(p("bn.var", vec![o], ParamKind::BnVar));
        }
        for f in self.fcs() {
            out.push(ParamSpec {
                name: format!("{}.weight", f.name),
                shape: vec![f.out_features, f.in_features],
                kind: ParamKind::FcWeight,
                fan_in: f.in_features,
            });
            out.push(ParamSpec {
                name: format!("{}.bias", f.name),
                shape: vec![f.out_features],
                kind: ParamKind::FcBias,
                fan_in: f.in_features,
            });
        }
        out
    }

    /// Output shape `[C, H, W]` after each layer of [`ModelSpec::layers`], for the configured input.
    pub fn activation_shapes(&self) -> Vec<ActivationShape> {
        let mut shape = [3, self.input_height, self.input_width];
        let mut out = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            shape = match layer {
                Layer::Conv(c) => [
                    c.out_channels,
                    c.output_size(shape[1]),
                    c.output_size(shape[2]),
                ],
                Layer::MaxPool(p) => [shape[0], p.output_size(shape[1]), p.output_size(shape[2])],
                Layer::Fire(f) => [f.out_channels(), shape[1], shape[2]],
                Layer::GlobalAvgPool => [shape[0], 1, 1],
                Layer::Flatten => [shape[0] * shape[1] * shape[2], 1, 1],
                Layer::Fc(f) => [f.out_features, 1, 1],
            };
            out.push(shape);
        }
        out
    }

    /// Channels of the trunk output (512 for SqueezeNet 1.1): the input of the descriptor FC.
    pub fn trunk_channels(&self) -> usize {
        self.layers
            .iter()
            .rev()
            .find_map(|l| match l {
                Layer::Fire(f) => Some(f.out_channels()),
                Layer::Conv(c) => Some(c.out_channels),
                _ => None,
            })
            .unwrap_or(3)
    }

    /// Width of the pooled trunk output (the input of the descriptor FC): the trunk's channels
    /// after global average pooling, channels × H × W after [`Layer::Flatten`].
    pub fn pooled_features(&self) -> usize {
        self.layers
            .iter()
            .zip(self.activation_shapes())
            .find(|(l, _)| matches!(l, Layer::GlobalAvgPool | Layer::Flatten))
            .map_or_else(|| self.trunk_channels(), |(_, shape)| shape[0])
    }

    /// Whether the trunk output is flattened (a spatial descriptor) rather than averaged.
    pub fn spatial_descriptor(&self) -> bool {
        self.layers.iter().any(|l| matches!(l, Layer::Flatten))
    }

    /// The same network with the global average pooling replaced by [`Layer::Flatten`]: the
    /// descriptor FC reads every position of the last feature map (`C·H·W` inputs, e.g. 512 × 4 × 3
    /// at 80 × 60) instead of their mean, so the pose regression sees where in the image the
    /// features are (perspective, the horizon's place) rather than only which are present. The FC
    /// then depends on the input size.
    pub fn with_spatial_descriptor(mut self) -> Self {
        let Some(at) = self
            .layers
            .iter()
            .position(|l| matches!(l, Layer::GlobalAvgPool))
        else {
            return self;
        };
        let before = if at == 0 {
            [3, self.input_height, self.input_width]
        } else {
            self.activation_shapes()[at - 1]
        };
        self.layers[at] = Layer::Flatten;
        if let Some(Layer::Fc(f)) = self.layers.get_mut(at + 1) {
            f.in_features = before[0] * before[1] * before[2];
        }
        self
    }

    /// Total number of scalar parameters (BatchNorm statistics included).
    pub fn num_params(&self) -> usize {
        self.params().iter().map(ParamSpec::numel).sum()
    }

    /// Multiply-adds of one forward pass at the configured input size (convolutions and FC layers).
    pub fn multiply_adds(&self) -> u64 {
        let mut total = 0u64;
        let mut hw = [self.input_height, self.input_width];
        let conv_macs = |c: &ConvLayer, h: usize, w: usize| {
            (c.out_channels * c.output_size(h) * c.output_size(w) * c.fan_in()) as u64
        };
        for layer in &self.layers {
            match layer {
                Layer::Conv(c) => {
                    total += conv_macs(c, hw[0], hw[1]);
                    hw = [c.output_size(hw[0]), c.output_size(hw[1])];
                }
                Layer::MaxPool(p) => hw = [p.output_size(hw[0]), p.output_size(hw[1])],
                Layer::Fire(f) => {
                    for c in f.convs() {
                        total += conv_macs(&c, hw[0], hw[1]);
                    }
                }
                Layer::GlobalAvgPool | Layer::Flatten => hw = [1, 1],
                Layer::Fc(f) => total += (f.in_features * f.out_features) as u64,
            }
        }
        for f in [&self.position_head, &self.rotation_head] {
            total += (f.in_features * f.out_features) as u64;
        }
        total
    }

    /// Checks that the layer list is consistent (channel counts chain, the heads read the descriptor,
    /// the input is large enough) and returns a description of the first problem found.
    pub fn validate(&self) -> Result<(), String> {
        if self.input_width < 32 || self.input_height < 32 {
            return Err(format!(
                "input {}x{} is too small (at least 32x32)",
                self.input_width, self.input_height
            ));
        }
        if self.input_width > 4096 || self.input_height > 4096 {
            return Err(format!(
                "input {}x{} is too large (at most 4096x4096)",
                self.input_width, self.input_height
            ));
        }
        let mut channels = 3usize;
        let mut hw = [self.input_height, self.input_width];
        let mut flat = false;
        for layer in &self.layers {
            match layer {
                Layer::Conv(c) => {
                    if flat || c.in_channels != channels {
                        return Err(format!(
                            "{}: expects {} channels, gets {channels}",
                            c.name, c.in_channels
                        ));
                    }
                    if hw[0] + 2 * c.pad < c.kernel || hw[1] + 2 * c.pad < c.kernel || c.stride == 0
                    {
                        return Err(format!("{}: input too small", c.name));
                    }
                    channels = c.out_channels;
                    hw = [c.output_size(hw[0]), c.output_size(hw[1])];
                }
                Layer::MaxPool(p) => {
                    if flat || hw[0] < p.kernel || hw[1] < p.kernel || p.stride == 0 {
                        return Err(format!("{}: input too small", p.name));
                    }
                    hw = [p.output_size(hw[0]), p.output_size(hw[1])];
                }
                Layer::Fire(f) => {
                    if flat || f.in_channels != channels {
                        return Err(format!(
                            "{}: expects {} channels, gets {channels}",
                            f.name, f.in_channels
                        ));
                    }
                    channels = f.out_channels();
                }
                Layer::GlobalAvgPool => {
                    if flat {
                        return Err("the trunk output is pooled twice".into());
                    }
                    flat = true;
                }
                Layer::Flatten => {
                    if flat {
                        return Err("the trunk output is pooled twice".into());
                    }
                    flat = true;
                    channels *= hw[0] * hw[1];
                }
                Layer::Fc(f) => {
                    if !flat || f.in_features != channels {
                        return Err(format!(
                            "{}: expects {} features, gets {channels}",
                            f.name, f.in_features
                        ));
                    }
                    channels = f.out_features;
                }
            }
        }
        if !flat {
            return Err("the layer list has no pooling (global average or flatten)".into());
        }
        let rotation = self.rotation_output().width();
        for (head, outs) in [(&self.position_head, 3), (&self.rotation_head, rotation)] {
            if head.in_features != channels || head.out_features != outs {
                return Err(format!(
                    "{} head must map {channels} to {outs} features, maps {} to {}",
                    head.name, head.in_features, head.out_features
                ));
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn squeezenet11_has_the_design_shapes_at_224() {
        let spec = ModelSpec::default_224();
        spec.validate().unwrap();
        let shapes = spec.activation_shapes();
        // conv1: (224 - 3) / 2 + 1 = 111; pools (ceil): 55, 27, 13.
        assert_eq!(shapes[0], [64, 111, 111]);
        assert_eq!(shapes[1], [64, 55, 55]);
        assert_eq!(shapes[4], [128, 27, 27]);
        assert_eq!(shapes[7], [256, 13, 13]);
        assert_eq!(shapes[11], [512, 13, 13]);
        assert_eq!(shapes[12], [512, 1, 1]);
        assert_eq!(shapes[13], [500, 1, 1]);
        assert_eq!(spec.trunk_channels(), 512);
    }

    #[test]
    fn the_spatial_descriptor_reads_every_position_of_the_last_feature_map() {
        // 80 x 60: conv1 39 x 29, pools 19 x 14, 9 x 7, 4 x 3.
        let spec = ModelSpec::squeezenet11(80, 60).with_spatial_descriptor();
        spec.validate().unwrap();
        assert!(spec.spatial_descriptor());
        assert_eq!(spec.activation_shapes()[11], [512, 3, 4]);
        assert_eq!(spec.pooled_features(), 512 * 3 * 4);
        assert_eq!(ModelSpec::squeezenet11(80, 60).pooled_features(), 512);
        let fc = spec.params().into_iter().find(|p| p.name == "fc.weight");
        assert_eq!(fc.unwrap().shape, vec![500, 512 * 12]);
        // The FC's width is tied to the input size: another size is another network.
        let mut other = spec.clone();
        other.input_width = 96;
        assert!(other.validate().unwrap_err().contains("fc"));
        // Applying it twice changes nothing; the conv trunk is the same as the global one's.
        assert_eq!(spec.clone().with_spatial_descriptor(), spec);
        assert_eq!(spec.convs(), ModelSpec::squeezenet11(80, 60).convs());
    }

    #[test]
    fn parameter_names_and_shapes_are_canonical() {
        let spec = ModelSpec::default_224();
        let params = spec.params();
        let find = |n: &str| params.iter().find(|p| p.name == n).unwrap().shape.clone();
        assert_eq!(find("conv1.weight"), vec![64, 3, 3, 3]);
        assert_eq!(find("conv1.bn.var"), vec![64]);
        assert_eq!(find("fire2.squeeze.weight"), vec![16, 64, 1, 1]);
        assert_eq!(find("fire2.expand3x3.weight"), vec![64, 16, 3, 3]);
        assert_eq!(find("fire9.expand1x1.bias"), vec![256]);
        assert_eq!(find("fc.weight"), vec![500, 512]);
        assert_eq!(find("position.weight"), vec![3, 500]);
        assert_eq!(find("rotation.bias"), vec![4]);
        // 1 + 8 * 3 convolutions with 6 tensors each, 3 FC layers with 2 each.
        assert_eq!(params.len(), 25 * 6 + 3 * 2);
        let mut names: Vec<_> = params.iter().map(|p| &p.name).collect();
        names.sort();
        names.dedup();
        assert_eq!(names.len(), params.len(), "names are unique");
    }

    #[test]
    fn size_and_cost_match_the_design() {
        let spec = ModelSpec::default_224();
        // SqueezeNet 1.1 has 1 235 496 parameters with its 1000-class classifier (512 * 1000 + 1000
        // of them); our heads and BN replace that.
        let trunk: usize = spec
            .params()
            .iter()
            .filter(|p| p.is_trunk())
            .map(|p| p.numel())
            .sum();
        let conv_only: usize = spec
            .params()
            .iter()
            .filter(|p| matches!(p.kind, ParamKind::ConvWeight | ParamKind::ConvBias))
            .map(|p| p.numel())
            .sum();
        assert_eq!(conv_only, 1_235_496 - 513_000);
        assert!(trunk > conv_only);
        // DESIGN §4: ~263 M multiply-adds at 224x224.
        let macs = spec.multiply_adds();
        assert!((250_000_000..280_000_000).contains(&macs), "{macs}");
    }

    #[test]
    fn ceil_mode_pooling_matches_pytorch() {
        let p = MaxPoolLayer {
            name: "p".into(),
            kernel: 3,
            stride: 2,
        };
        // PyTorch: floor((L - 3 + 1) / 2) + 1 with ceil -> ceil((L - 3) / 2) + 1.
        assert_eq!(p.output_size(111), 55);
        assert_eq!(p.pad_end(111), 0);
        assert_eq!(p.output_size(56), 28);
        assert_eq!(p.pad_end(56), 1);
        assert_eq!(p.output_size(59), 29);
        assert_eq!(p.output_size(4), 2);
        assert_eq!(p.pad_end(4), 1);
        let spec = ModelSpec::squeezenet11(160, 120);
        spec.validate().unwrap();
        // 160 -> conv 79 -> 39 -> 19 -> 9 ; 120 -> 59 -> 29 -> 14 -> 7
        assert_eq!(spec.activation_shapes()[11], [512, 7, 9]);
    }

    #[test]
    fn validate_rejects_inconsistent_specs() {
        assert!(ModelSpec::squeezenet11(16, 224).validate().is_err());
        let mut spec = ModelSpec::default_224();
        spec.rotation_head.out_features = 3;
        assert!(spec.validate().is_err());
        spec.rotation_head.out_features = 5;
        assert!(spec.validate().is_err());
        let columns = ModelSpec::default_224().with_rotation_columns();
        columns.validate().unwrap();
        assert_eq!(columns.rotation_output(), RotationOutput::Columns);
        assert_eq!(
            ModelSpec::default_224().rotation_output(),
            RotationOutput::Quaternion
        );
        let mut spec = ModelSpec::default_224();
        spec.layers.remove(2);
        assert!(spec.validate().is_err());
    }

    #[test]
    fn spec_round_trips_through_json() {
        let spec = ModelSpec::squeezenet11(160, 120);
        let json = serde_json::to_string(&spec).unwrap();
        let back: ModelSpec = serde_json::from_str(&json).unwrap();
        assert_eq!(spec, back);
    }
}
