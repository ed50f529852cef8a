//! The SqueezePoseNet forward pass on candle, built by walking the shared
//! [`ModelSpec`](squeezepose_model::ModelSpec) — the same layer list the ONNX writer walks, so the
//! training graph and the exported graph cannot drift.
//!
//! Parameters live under their canonical names: everything trained by gradient (convolution and FC
//! weights and biases, BatchNorm gamma and beta) in a [`Var`], the BatchNorm running statistics
//! (`*.bn.mean`, `*.bn.var`) as plain tensors updated by [`Net::update_running_stats`].
//!
//! Max pooling runs in PyTorch's ceil mode as a separable maximum over strided views (candle's own
//! `max_pool2d` has no ceil mode and no backward pass for overlapping windows).

use std::collections::BTreeMap;

use candle_core::{DType, Device, Tensor, Var};
use squeezepose_model::{
    ConvLayer, FcLayer, Layer, MaxPoolLayer, ModelSpec, ParamKind, Tensor as ModelTensor, Weights,
};

use crate::TrainError;

/// Whether BatchNorm uses the running statistics or the batch's own.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BnMode {
    /// Running statistics (evaluation, export, head-mode feature extraction).
    Inference,
    /// Batch statistics (full training); the batch's mean and variance are returned for the running
    /// update.
    Train,
}

/// Statistics of one BatchNorm layer over one batch.
#[derive(Clone, Debug)]
pub struct BatchStat {
    /// Convolution name, e.g. `fire2.squeeze`.
    pub layer: String,
    /// Per-channel mean `[C]` (detached).
    pub mean: Tensor,
    /// Per-channel unbiased variance `[C]` (detached).
    pub var: Tensor,
}

/// What one forward pass gives.
#[derive(Clone, Debug)]
pub struct Forward {
    /// Normalized position `[N, 3]` (world = centre + scale · this).
    pub position: Tensor,
    /// Raw (unnormalized) quaternion `[N, 4]`, w, x, y, z.
    pub rotation: Tensor,
    /// BatchNorm batch statistics (empty in [`BnMode::Inference`]).
    pub batch_stats: Vec<BatchStat>,
}

/// The network: spec, device, trainable variables and BatchNorm running statistics.
pub struct Net {
    spec: ModelSpec,
    device: Device,
    dtype: DType,
    vars: BTreeMap<String, Var>,
    stats: BTreeMap<String, Tensor>,
}

impl std::fmt::Debug for Net {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Net")
            .field("input", &(self.spec.input_width, self.spec.input_height))
            .field("device", &self.device)
            .field("dtype", &self.dtype)
            .field("params", &(self.vars.len() + self.stats.len()))
            .finish()
    }
}

/// Whether a parameter is trained by gradient (everything but the BatchNorm running statistics).
pub fn is_trainable(kind: ParamKind) -> bool {
    !matches!(kind, ParamKind::BnMean | ParamKind::BnVar)
}

impl Net {
    /// Builds the network for `spec` with `weights` (validated against the spec) on `device`,
    /// computing in `dtype` (F32 for training; F64 for gradient checks).
    pub fn new(
        spec: &ModelSpec,
        weights: &Weights,
        device: &Device,
        dtype: DType,
    ) -> Result<Self, TrainError> {
        spec.validate().map_err(TrainError::Config)?;
        weights.validate(spec)?;
        let mut vars = BTreeMap::new();
        let mut stats = BTreeMap::new();
        for p in spec.params() {
            let t = weights.get(&p.name).expect("validated");
            let tensor =
                Tensor::from_slice(&t.data, t.shape.as_slice(), device)?.to_dtype(dtype)?;
            if is_trainable(p.kind) {
                vars.insert(p.name, Var::from_tensor(&tensor)?);
            } else {
                stats.insert(p.name, tensor);
            }
        }
        Ok(Self {
            spec: spec.clone(),
            device: device.clone(),
            dtype,
            vars,
            stats,
        })
    }

    /// The architecture.
    pub fn spec(&self) -> &ModelSpec {
        &self.spec
    }

    /// The device tensors live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The compute dtype.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The trainable variable named `name`.
    pub fn var(&self, name: &str) -> Result<&Var, TrainError> {
        self.vars
            .get(name)
            .ok_or_else(|| TrainError::Config(format!("no trainable parameter {name}")))
    }

    /// The BatchNorm running statistic named `name` (`{layer}.bn.mean` or `{layer}.bn.var`).
    pub fn running_stat(&self, name: &str) -> Result<&Tensor, TrainError> {
        self.stats
            .get(name)
            .ok_or_else(|| TrainError::Config(format!("no running statistic {name}")))
    }

    /// Trainable variables as `(name, var)`; with `head_only`, only those of the FC layers after the
    /// trunk (descriptor FC and the two heads).
    pub fn trainable(&self, head_only: bool) -> Vec<(String, Var)> {
        let head: Vec<String> = self.head_layer_names();
        self.vars
            .iter()
            .filter(|(name, _)| {
                !head_only || head.iter().any(|h| name.starts_with(&format!("{h}.")))
            })
            .map(|(n, v)| (n.clone(), v.clone()))
            .collect()
    }

    /// Names of the FC layers that read the trunk features: descriptor FC(s) and heads.
    fn head_layer_names(&self) -> Vec<String> {
        self.spec.fcs().into_iter().map(|f| f.name).collect()
    }

    /// Copies all parameters (running statistics included) out as model-crate [`Weights`] (f32).
    pub fn to_weights(&self) -> Result<Weights, TrainError> {
        let mut w = Weights::new();
        for p in self.spec.params() {
            let t = match self.vars.get(&p.name) {
                Some(v) => v.as_tensor().clone(),
                None => self.stats[&p.name].clone(),
            };
            let data = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            w.insert(p.name.clone(), ModelTensor::new(p.shape.clone(), data)?);
        }
        Ok(w)
    }

    /// Overwrites every parameter from `weights` (same spec), keeping the variables' identity.
    pub fn load_weights(&mut self, weights: &Weights) -> Result<(), TrainError> {
        weights.validate(&self.spec)?;
        for p in self.spec.params() {
            let t = weights.get(&p.name).expect("validated");
            let tensor = Tensor::from_slice(&t.data, t.shape.as_slice(), &self.device)?
                .to_dtype(self.dtype)?;
            match self.vars.get(&p.name) {
                Some(v) => v.set(&tensor)?,
                None => {
                    self.stats.insert(p.name.clone(), tensor);
                }
            }
        }
        Ok(())
    }

    /// The full forward pass on a batch `[N, 3, H, W]`.
    pub fn forward(&self, x: &Tensor, mode: BnMode) -> Result<Forward, TrainError> {
        let mut batch_stats = Vec::new();
        let features = self.trunk(x, mode, &mut batch_stats)?;
        let (position, rotation) = self.head(&features)?;
        Ok(Forward {
            position,
            rotation,
            batch_stats,
        })
    }

    /// The trunk (every layer up to and including global average pooling) in inference mode,
    /// detached: the features `[N, C]` head-only training caches.
    pub fn trunk_features(&self, x: &Tensor) -> Result<Tensor, TrainError> {
        let mut unused = Vec::new();
        Ok(self.trunk(x, BnMode::Inference, &mut unused)?.detach())
    }

    /// The layers after global average pooling (descriptor FC) and the two heads, on trunk features
    /// `[N, C]`; returns the normalized position `[N, 3]` and raw quaternion `[N, 4]`.
    pub fn head(&self, features: &Tensor) -> Result<(Tensor, Tensor), TrainError> {
        let mut x = features.clone();
        let mut after_pool = false;
        for layer in &self.spec.layers {
            match layer {
                Layer::GlobalAvgPool | Layer::Flatten => after_pool = true,
                Layer::Fc(f) if after_pool => x = self.fc(f, &x)?,
                _ => {}
            }
        }
        let position = self.fc(&self.spec.position_head, &x)?;
        let rotation = self.fc(&self.spec.rotation_head, &x)?;
        Ok((position, rotation))
    }

    fn trunk(
        &self,
        x: &Tensor,
        mode: BnMode,
        stats: &mut Vec<BatchStat>,
    ) -> Result<Tensor, TrainError> {
        let mut x = x.clone();
        for layer in &self.spec.layers {
            x = match layer {
                Layer::Conv(c) => self.conv_bn_act(c, &x, mode, stats)?,
                Layer::MaxPool(p) => max_pool_ceil(&x, p)?,
                Layer::Fire(f) => {
                    let s = self.conv_bn_act(&f.squeeze_conv(), &x, mode, stats)?;
                    let e1 = self.conv_bn_act(&f.expand1x1_conv(), &s, mode, stats)?;
                    let e3 = self.conv_bn_act(&f.expand3x3_conv(), &s, mode, stats)?;
                    Tensor::cat(&[&e1, &e3], 1)?
                }
                Layer::GlobalAvgPool => return Ok(x.mean((2, 3))?),
                Layer::Flatten => return Ok(x.flatten_from(1)?),
                Layer::Fc(_) => unreachable!("validated specs pool before any FC layer"),
            };
        }
        Err(TrainError::Config(
            "the spec has no pooling (global average or flatten)".into(),
        ))
    }

    fn leaky(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        x.maximum(&x.affine(self.spec.leaky_slope as f64, 0.0)?)
    }

    fn conv_bn_act(
        &self,
        c: &ConvLayer,
        x: &Tensor,
        mode: BnMode,
        stats: &mut Vec<BatchStat>,
    ) -> Result<Tensor, TrainError> {
        let n = &c.name;
        let channels = (1, c.out_channels, 1, 1);
        let w = self.var(&format!("{n}.weight"))?.as_tensor();
        let b = self
            .var(&format!("{n}.bias"))?
            .as_tensor()
            .reshape(channels)?;
        let gamma = self
            .var(&format!("{n}.bn.gamma"))?
            .as_tensor()
            .reshape(channels)?;
        let beta = self
            .var(&format!("{n}.bn.beta"))?
            .as_tensor()
            .reshape(channels)?;
        let eps = self.spec.bn_epsilon as f64;
        let y = conv2d_gemm(x, w, c)?.broadcast_add(&b)?;
        let y = match mode {
            BnMode::Inference => {
                let mean = self.stats[&format!("{n}.bn.mean")].reshape(channels)?;
                let var = self.stats[&format!("{n}.bn.var")].reshape(channels)?;
                let scale = gamma.broadcast_div(&var.affine(1.0, eps)?.sqrt()?)?;
                let shift = beta.broadcast_sub(&mean.broadcast_mul(&scale)?)?;
                y.broadcast_mul(&scale)?.broadcast_add(&shift)?
            }
            BnMode::Train => {
                let (bn, _, h, wd) = y.dims4()?;
                let count = (bn * h * wd) as f64;
                let mean = y.mean_keepdim((0, 2, 3))?;
                let centred = y.broadcast_sub(&mean)?;
                let var = centred.sqr()?.mean_keepdim((0, 2, 3))?;
                let inv = var.affine(1.0, eps)?.sqrt()?.recip()?;
                let unbiased = if count > 1.0 {
                    count / (count - 1.0)
                } else {
                    1.0
                };
                stats.push(BatchStat {
                    layer: n.clone(),
                    mean: mean.flatten_all()?.detach(),
                    var: var.flatten_all()?.affine(unbiased, 0.0)?.detach(),
                });
                centred
                    .broadcast_mul(&inv.broadcast_mul(&gamma)?)?
                    .broadcast_add(&beta)?
            }
        };
        Ok(self.leaky(&y)?)
    }

    fn fc(&self, f: &FcLayer, x: &Tensor) -> Result<Tensor, TrainError> {
        let w = self.var(&format!("{}.weight", f.name))?.as_tensor();
        let b = self.var(&format!("{}.bias", f.name))?.as_tensor();
        let y = x.matmul(&w.t()?)?.broadcast_add(b)?;
        Ok(if f.leaky_relu { self.leaky(&y)? } else { y })
    }

    /// Moves the running statistics towards a batch's: `running = (1 − m) · running + m · batch`
    /// (PyTorch's momentum convention, unbiased variance).
    pub fn update_running_stats(
        &mut self,
        batch: &[BatchStat],
        momentum: f64,
    ) -> Result<(), TrainError> {
        for s in batch {
            for (suffix, value) in [("bn.mean", &s.mean), ("bn.var", &s.var)] {
                let name = format!("{}.{suffix}", s.layer);
                let old = &self.stats[&name];
                let new = (old.affine(1.0 - momentum, 0.0)? + value.affine(momentum, 0.0)?)?;
                self.stats.insert(name, new);
            }
        }
        Ok(())
    }

    /// Sets the running statistics to given per-layer values (precise BatchNorm after training).
    pub fn set_running_stats(&mut self, stats: &[BatchStat]) -> Result<(), TrainError> {
        self.update_running_stats(stats, 1.0)
    }
}

/// A convolution as im2col + matrix product in candle ops, so that its backward pass is matrix
/// products too (candle's CPU `conv2d` backward goes through a direct, slow `conv_transpose2d`).
/// `x` `[N, C, H, W]`, `w` `[O, C, k, k]`; zero padding `c.pad`, stride `c.stride`.
pub fn conv2d_gemm(x: &Tensor, w: &Tensor, c: &ConvLayer) -> Result<Tensor, TrainError> {
    let (n, ch, h, wd) = x.dims4()?;
    let (k, s) = (c.kernel, c.stride);
    let (oh, ow) = (c.output_size(h), c.output_size(wd));
    let x = if c.pad > 0 {
        x.pad_with_zeros(2, c.pad, c.pad)?
            .pad_with_zeros(3, c.pad, c.pad)?
    } else {
        x.clone()
    };
    let cols = if k == 1 && s == 1 {
        x.reshape((n, ch, h * wd))?
    } else {
        let mut views = Vec::with_capacity(k * k);
        for ky in 0..k {
            let rows = take_strided(&x, 2, ky, s, oh)?;
            for kx in 0..k {
                views.push(take_strided(&rows, 3, kx, s, ow)?);
            }
        }
        // [N, C, k*k, Ho, Wo] -> [N, C*k*k, Ho*Wo], matching w's [O, C, ky, kx] order.
        Tensor::stack(&views, 2)?.reshape((n, ch * k * k, oh * ow))?
    };
    let w2 = w.reshape((c.out_channels, ch * k * k))?;
    Ok(w2
        .broadcast_matmul(&cols)?
        .reshape((n, c.out_channels, oh, ow))?)
}

/// Elements `offset, offset + s, …` (`count` of them) along `axis`.
fn take_strided(
    x: &Tensor,
    axis: usize,
    offset: usize,
    s: usize,
    count: usize,
) -> Result<Tensor, TrainError> {
    if s == 1 {
        return Ok(x.narrow(axis, offset, count)?);
    }
    let len = s * count;
    let avail = x.dim(axis)? - offset;
    let v = if avail >= len {
        x.narrow(axis, offset, len)?
    } else {
        x.narrow(axis, offset, avail)?
            .pad_with_zeros(axis, 0, len - avail)?
    };
    let mut dims = v.dims().to_vec();
    dims[axis] = count;
    dims.insert(axis + 1, s);
    Ok(v.reshape(dims)?.narrow(axis + 1, 0, 1)?.squeeze(axis + 1)?)
}

/// Max pooling in ceil mode (no start padding): a maximum over the `kernel` strided views along each
/// spatial axis, the end padded by replicating the last row/column (equivalent to `-inf` padding
/// because every window starts inside the input).
pub fn max_pool_ceil(x: &Tensor, p: &MaxPoolLayer) -> Result<Tensor, TrainError> {
    let x = pool_axis(x, 2, p.kernel, p.stride, p.output_size(x.dim(2)?))?;
    pool_axis(&x, 3, p.kernel, p.stride, p.output_size(x.dim(3)?))
}

fn pool_axis(
    x: &Tensor,
    axis: usize,
    k: usize,
    s: usize,
    out: usize,
) -> Result<Tensor, TrainError> {
    let len = x.dim(axis)?;
    // Rows used: 0 ..= s·(out − 1) + k − 1, rounded up to a multiple of s for the reshape.
    let needed = (s * (out - 1) + k).div_ceil(s) * s;
    let padded = if needed > len {
        x.pad_with_same(axis, 0, needed - len)?
    } else {
        x.narrow(axis, 0, needed)?
    };
    let mut dims = padded.dims().to_vec();
    dims[axis] = needed / s;
    dims.insert(axis + 1, s);
    let blocks = padded.reshape(dims)?;
    let mut acc: Option<Tensor> = None;
    for j in 0..k {
        let view = blocks
            .narrow(axis, j / s, out)?
            .narrow(axis + 1, j % s, 1)?
            .squeeze(axis + 1)?;
        acc = Some(match acc {
            None => view,
            Some(a) => a.maximum(&view)?,
        });
    }
    Ok(acc.expect("kernel >= 1").contiguous()?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Brute-force ceil-mode max pooling on one plane.
    fn reference_pool(plane: &[f32], h: usize, w: usize, p: &MaxPoolLayer) -> Vec<f32> {
        let (oh, ow) = (p.output_size(h), p.output_size(w));
        let mut out = Vec::new();
        for i in 0..oh {
            for j in 0..ow {
                let mut m = f32::NEG_INFINITY;
                for di in 0..p.kernel {
                    for dj in 0..p.kernel {
                        let (r, c) = (i * p.stride + di, j * p.stride + dj);
                        if r < h && c < w {
                            m = m.max(plane[r * w + c]);
                        }
                    }
                }
                out.push(m);
            }
        }
        out
    }

    #[test]
    fn gemm_convolution_matches_candle_conv2d() {
        let dev = Device::Cpu;
        for (ch, o, k, s, p, h, w) in [
            (3, 5, 3, 2, 0, 9, 12),
            (4, 6, 3, 1, 1, 7, 5),
            (6, 3, 1, 1, 0, 4, 6),
            (2, 3, 3, 2, 1, 8, 8),
        ] {
            let c = ConvLayer {
                name: "c".into(),
                in_channels: ch,
                out_channels: o,
                kernel: k,
                stride: s,
                pad: p,
            };
            let x: Vec<f32> = (0..2 * ch * h * w)
                .map(|i| ((i * 31) % 23) as f32 / 7.0 - 1.5)
                .collect();
            let x = Tensor::from_vec(x, (2, ch, h, w), &dev).unwrap();
            let wt: Vec<f32> = (0..o * ch * k * k)
                .map(|i| ((i * 17) % 13) as f32 / 6.0 - 1.0)
                .collect();
            let wt = Tensor::from_vec(wt, (o, ch, k, k), &dev).unwrap();
            let ours = conv2d_gemm(&x, &wt, &c).unwrap();
            let theirs = x.conv2d(&wt, p, s, 1, 1).unwrap();
            assert_eq!(ours.dims(), theirs.dims());
            let d = (ours - theirs)
                .unwrap()
                .abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap();
            assert!(d < 1e-4, "{d}");
        }
    }

    #[test]
    fn ceil_mode_max_pool_matches_brute_force() {
        let p = MaxPoolLayer {
            name: "p".into(),
            kernel: 3,
            stride: 2,
        };
        for (h, w) in [(7, 8), (111, 111), (56, 59), (4, 5), (3, 3)] {
            let data: Vec<f32> = (0..h * w)
                .map(|i| ((i * 7919) % 101) as f32 - 50.0)
                .collect();
            let x = Tensor::from_slice(&data, (1, 1, h, w), &Device::Cpu).unwrap();
            let y = max_pool_ceil(&x, &p).unwrap();
            assert_eq!(y.dims(), &[1, 1, p.output_size(h), p.output_size(w)]);
            let got = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(got, reference_pool(&data, h, w, &p), "{h}x{w}");
        }
    }
}
