//! A native CPU forward and backward pass of the [`ModelSpec`] network, for full-mode training
//! (the default [`crate::train::Engine::Native`]) and for inference-mode feature caching and
//! validation.
//!
//! The candle [`Net`] composes every layer from generic tensor ops and lets candle's autograd
//! differentiate them: dozens of allocating, single-purpose passes over large activations per
//! layer. This module runs the same network with hand-written kernels and one matrix product per
//! convolution and direction, reading the parameters straight from the [`Net`]'s variables and
//! returning gradients by parameter name, so [`crate::optim::Adam`], checkpoints, precise BN and the
//! ONNX export are shared by both engines.
//!
//! Layout: an activation is a matrix `[C, N·H·W]` (the batch folded into the columns, column
//! `n·H·W + y·W + x`), so a 1×1 convolution is one product `W[O, C] · X[C, N·H·W]`, a k×k
//! convolution is im2col `[C·k·k, N·OH·OW]` and one product, a fire module writes its two expand
//! branches into the two row ranges of one buffer, and BatchNorm statistics are per-row reductions.
//! Convolution + BatchNorm + LeakyReLU is one pass per row that keeps what the backward pass needs
//! (the normalized `x̂` and `1/σ`); max pooling keeps its argmax.
//!
//! Backward: `dW = dY · colsᵀ`, `dcols = Wᵀ · dY` then col2im, BatchNorm's standard backward,
//! the LeakyReLU mask, max pooling scattered to the argmax, global pooling broadcast, the FC
//! products and the PoseNet loss's gradient.
//!
//! Matrix products go through candle's CPU `matmul` (the `gemm` crate, threaded with rayon) on
//! contiguous tensors that own or borrow these buffers without copies; the other kernels are
//! parallel over rows with rayon. Every reduction runs sequentially inside one row (in f64), so the
//! results do not depend on scheduling: the same inputs give bit-identical outputs for a fixed
//! thread count.

use std::collections::BTreeMap;

use candle_core::{Device, Storage, Tensor, WithDType};
use rayon::prelude::*;
use squeezepose_model::{ConvLayer, FcLayer, Layer, MaxPoolLayer};

use crate::TrainError;
use crate::loss::NORM_EPSILON;
use crate::net::{BatchStat, BnMode, Net};

/// The element types the engine computes in: f32 (training) and f64 (gradient checks).
pub trait Real: WithDType + std::ops::Neg<Output = Self> {}
impl Real for f32 {}
impl Real for f64 {}

#[inline(always)]
fn c<T: Real>(v: f64) -> T {
    T::from_f64(v)
}

/// Runs `f` on the contiguous data of a CPU tensor of element type `T`.
fn with_slice<T: Real, R>(t: &Tensor, f: impl FnOnce(&[T]) -> R) -> Result<R, TrainError> {
    let owned;
    let t = if t.is_contiguous() {
        t
    } else {
        owned = t.contiguous()?;
        &owned
    };
    let (storage, layout) = t.storage_and_layout();
    let Storage::Cpu(cpu) = &*storage else {
        return Err(TrainError::Config(
            "the native training engine runs on the CPU only".into(),
        ));
    };
    let data = cpu.as_slice::<T>()?;
    let start = layout.start_offset();
    Ok(f(&data[start..start + t.elem_count()]))
}

fn tensor<T: Real>(v: Vec<T>, shape: &[usize]) -> Result<Tensor, TrainError> {
    Ok(Tensor::from_vec(v, shape, &Device::Cpu)?)
}

fn to_vec<T: Real>(t: &Tensor) -> Result<Vec<T>, TrainError> {
    with_slice(t, |s: &[T]| s.to_vec())
}

/// Sum of `f(x)` over a slice in f64 with eight interleaved accumulators (a fixed order, so it is
/// deterministic, and one the compiler can vectorize).
#[inline]
fn sum_f64<T: Real>(x: &[T], f: impl Fn(T) -> f64) -> f64 {
    let mut acc = [0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for ch in chunks {
        for i in 0..8 {
            acc[i] += f(ch[i]);
        }
    }
    let mut s = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
    for &v in rest {
        s += f(v);
    }
    s
}

/// Like [`sum_f64`] over two slices of the same length.
#[inline]
fn sum2_f64<T: Real>(x: &[T], y: &[T], f: impl Fn(T, T) -> f64) -> f64 {
    let mut acc = [0f64; 8];
    let n8 = x.len() / 8 * 8;
    for (a, b) in x[..n8].chunks_exact(8).zip(y[..n8].chunks_exact(8)) {
        for i in 0..8 {
            acc[i] += f(a[i], b[i]);
        }
    }
    let mut s = ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]));
    for (&a, &b) in x[n8..].iter().zip(&y[n8..]) {
        s += f(a, b);
    }
    s
}

/// LeakyReLU as candle's `maximum(z, slope·z)`.
#[inline(always)]
fn leaky<T: Real>(z: T, slope: T) -> T {
    let a = z * slope;
    if z >= a { z } else { a }
}

/// The derivative of [`leaky`]; at a tie (z = 0) candle's `maximum` splits the gradient evenly.
#[inline(always)]
fn leaky_grad<T: Real>(z: T, slope: T, tie: T) -> T {
    let a = z * slope;
    if z > a {
        c(1.0)
    } else if z < a {
        slope
    } else {
        tie
    }
}

/// Gradients by canonical parameter name (shapes as the parameters').
pub type Grads = BTreeMap<String, Tensor>;

/// What a forward pass gives (row-major, batch first).
#[derive(Clone, Debug)]
pub struct NativeForward<T> {
    /// Normalized positions `[N, 3]`.
    pub position: Vec<T>,
    /// Raw quaternions `[N, 4]` (w, x, y, z).
    pub rotation: Vec<T>,
    /// BatchNorm batch statistics (train mode; empty in inference mode).
    pub batch_stats: Vec<BatchStat>,
}

/// What one training step's forward + backward pass gives.
#[derive(Clone, Debug)]
pub struct NativeStep {
    /// The PoseNet loss of the batch.
    pub loss: f64,
    /// Gradients of the loss by parameter name (every trainable parameter the step reached).
    pub grads: Grads,
    /// BatchNorm batch statistics (full step; empty for a head step).
    pub batch_stats: Vec<BatchStat>,
}

/// What a convolution keeps for its backward pass.
struct ConvTape<T> {
    layer: ConvLayer,
    in_hw: (usize, usize),
    out_hw: (usize, usize),
    /// `[C·k·k, N·OH·OW]`; the input itself for a 1×1 stride-1 convolution.
    cols: Tensor,
    /// Normalized pre-activation `[O, N·OH·OW]`.
    xhat: Vec<T>,
    /// `1 / sqrt(var + eps)` per output channel.
    inv_std: Vec<f64>,
}

enum Tape<T> {
    Conv(ConvTape<T>),
    Pool {
        channels: usize,
        in_len: usize,
        argmax: Vec<u32>,
    },
    Fire {
        expand: usize,
        convs: Box<[ConvTape<T>; 3]>,
    },
    Gap {
        channels: usize,
        hw: usize,
    },
}

struct FcTape<T> {
    layer: FcLayer,
    /// Input `[in, N]`.
    input: Tensor,
    /// Pre-activation `[out, N]` when LeakyReLU follows.
    z: Option<Vec<T>>,
}

/// The engine bound to a network and a batch size.
struct Engine<'a> {
    net: &'a Net,
    n: usize,
    mode: BnMode,
    /// Keep what the backward pass needs.
    keep: bool,
}

impl Engine<'_> {
    fn param(&self, name: &str) -> Result<Tensor, TrainError> {
        Ok(self.net.var(name)?.as_tensor().detach())
    }

    fn param_f64(&self, name: &str) -> Result<Vec<f64>, TrainError> {
        let t = self.net.var(name)?.as_tensor();
        Ok(t.to_dtype(candle_core::DType::F64)?.to_vec1::<f64>()?)
    }

    fn stat_f64(&self, name: &str) -> Result<Vec<f64>, TrainError> {
        Ok(self
            .net
            .running_stat(name)?
            .to_dtype(candle_core::DType::F64)?
            .to_vec1::<f64>()?)
    }

    fn slope(&self) -> f64 {
        self.net.spec().leaky_slope as f64
    }

    /// Convolution + BatchNorm + LeakyReLU of `x` `[C, N·H·W]`, written into `out` `[O, N·OH·OW]`.
    fn conv<T: Real>(
        &self,
        layer: &ConvLayer,
        x: &Tensor,
        in_hw: (usize, usize),
        out: &mut [T],
        stats: &mut Vec<BatchStat>,
    ) -> Result<ConvTape<T>, TrainError> {
        let (h, w) = in_hw;
        let (oh, ow) = (layer.output_size(h), layer.output_size(w));
        let m = self.n * oh * ow;
        let o = layer.out_channels;
        let ck = layer.fan_in();
        let pointwise = layer.kernel == 1 && layer.stride == 1 && layer.pad == 0;
        let cols = if pointwise {
            x.clone()
        } else {
            let cols = with_slice(x, |xs: &[T]| im2col(xs, layer, self.n, in_hw))?;
            tensor(cols, &[ck, m])?
        };
        let w2 = self
            .param(&format!("{}.weight", layer.name))?
            .reshape((o, ck))?;
        let y = w2.matmul(&cols)?;
        let name = &layer.name;
        let gamma = self.param_f64(&format!("{name}.bn.gamma"))?;
        let beta = self.param_f64(&format!("{name}.bn.beta"))?;
        let bias = self.param_f64(&format!("{name}.bias"))?;
        let eps = self.net.spec().bn_epsilon as f64;
        let slope: T = c(self.slope());
        debug_assert_eq!(out.len(), o * m);
        let (xhat, inv_std) = match self.mode {
            BnMode::Inference => {
                let mean = self.stat_f64(&format!("{name}.bn.mean"))?;
                let var = self.stat_f64(&format!("{name}.bn.var"))?;
                with_slice(&y, |ys: &[T]| {
                    out.par_chunks_mut(m)
                        .zip(ys.par_chunks(m))
                        .enumerate()
                        .for_each(|(r, (dst, src))| {
                            let scale = gamma[r] / (var[r] + eps).sqrt();
                            let shift = beta[r] + (bias[r] - mean[r]) * scale;
                            let (a, b): (T, T) = (c(scale), c(shift));
                            for (d, &v) in dst.iter_mut().zip(src) {
                                *d = leaky(v * a + b, slope);
                            }
                        })
                })?;
                (Vec::new(), Vec::new())
            }
            BnMode::Train => {
                let mut xhat = vec![c::<T>(0.0); o * m];
                let moments: Vec<(f64, f64)> = with_slice(&y, |ys: &[T]| {
                    out.par_chunks_mut(m)
                        .zip(xhat.par_chunks_mut(m))
                        .zip(ys.par_chunks(m))
                        .enumerate()
                        .map(|(r, ((dst, xh), src))| {
                            let mean = sum_f64(src, |v| v.to_f64()) / m as f64;
                            let var = sum_f64(src, |v| (v.to_f64() - mean).powi(2)) / m as f64;
                            let inv = 1.0 / (var + eps).sqrt();
                            let (mean_t, inv_t): (T, T) = (c(mean), c(inv));
                            let (g, b): (T, T) = (c(gamma[r]), c(beta[r]));
                            for ((d, x), &v) in dst.iter_mut().zip(xh.iter_mut()).zip(src) {
                                let xn = (v - mean_t) * inv_t;
                                *x = xn;
                                *d = leaky(g * xn + b, slope);
                            }
                            (mean, var)
                        })
                        .collect()
                })?;
                let unbiased = if m > 1 {
                    m as f64 / (m - 1) as f64
                } else {
                    1.0
                };
                let dtype = self.net.dtype();
                let mean: Vec<f64> = moments
                    .iter()
                    .zip(&bias)
                    .map(|((mu, _), b)| mu + b)
                    .collect();
                let var: Vec<f64> = moments.iter().map(|(_, v)| v * unbiased).collect();
                stats.push(BatchStat {
                    layer: name.clone(),
                    mean: Tensor::from_vec(mean, o, &Device::Cpu)?.to_dtype(dtype)?,
                    var: Tensor::from_vec(var, o, &Device::Cpu)?.to_dtype(dtype)?,
                });
                let inv = moments
                    .iter()
                    .map(|(_, v)| 1.0 / (v + eps).sqrt())
                    .collect();
                (xhat, inv)
            }
        };
        Ok(ConvTape {
            layer: layer.clone(),
            in_hw,
            out_hw: (oh, ow),
            cols: if self.keep {
                cols
            } else {
                Tensor::zeros(0, self.net.dtype(), &Device::Cpu)?
            },
            xhat: if self.keep { xhat } else { Vec::new() },
            inv_std,
        })
    }

    /// The trunk on `x` `[3, N·H·W]`: the global-average-pooled features `[C, N]` and the tape.
    fn trunk<T: Real>(
        &self,
        x: Tensor,
        stats: &mut Vec<BatchStat>,
    ) -> Result<(Tensor, Vec<Tape<T>>), TrainError> {
        let spec = self.net.spec();
        let mut x = x;
        let mut hw = (spec.input_height, spec.input_width);
        let mut tapes = Vec::new();
        for layer in &spec.layers {
            match layer {
                Layer::Conv(l) => {
                    let (oh, ow) = (l.output_size(hw.0), l.output_size(hw.1));
                    let mut out = vec![c::<T>(0.0); l.out_channels * self.n * oh * ow];
                    let t = self.conv(l, &x, hw, &mut out, stats)?;
                    x = tensor(out, &[l.out_channels, self.n * oh * ow])?;
                    hw = (oh, ow);
                    tapes.push(Tape::Conv(t));
                }
                Layer::MaxPool(p) => {
                    let channels = x.dim(0)?;
                    let (oh, ow) = (p.output_size(hw.0), p.output_size(hw.1));
                    let (y, argmax) =
                        with_slice(&x, |xs: &[T]| max_pool(xs, channels, self.n, hw, p))?;
                    tapes.push(Tape::Pool {
                        channels,
                        in_len: self.n * hw.0 * hw.1,
                        argmax: if self.keep { argmax } else { Vec::new() },
                    });
                    x = tensor(y, &[channels, self.n * oh * ow])?;
                    hw = (oh, ow);
                }
                Layer::Fire(f) => {
                    let m = self.n * hw.0 * hw.1;
                    let [sq, e1, e3] = f.convs();
                    let mut s = vec![c::<T>(0.0); f.squeeze * m];
                    let ts = self.conv(&sq, &x, hw, &mut s, stats)?;
                    let s = tensor(s, &[f.squeeze, m])?;
                    let mut out = vec![c::<T>(0.0); 2 * f.expand * m];
                    let (lo, hi) = out.split_at_mut(f.expand * m);
                    let t1 = self.conv(&e1, &s, hw, lo, stats)?;
                    let t3 = self.conv(&e3, &s, hw, hi, stats)?;
                    x = tensor(out, &[2 * f.expand, m])?;
                    tapes.push(Tape::Fire {
                        expand: f.expand,
                        convs: Box::new([ts, t1, t3]),
                    });
                }
                Layer::GlobalAvgPool => {
                    let channels = x.dim(0)?;
                    let plane = hw.0 * hw.1;
                    let n = self.n;
                    let f = with_slice(&x, |xs: &[T]| {
                        xs.par_chunks(n * plane)
                            .flat_map_iter(|row| {
                                row.chunks(plane)
                                    .map(|p| c::<T>(sum_f64(p, |v| v.to_f64()) / plane as f64))
                            })
                            .collect::<Vec<T>>()
                    })?;
                    tapes.push(Tape::Gap {
                        channels,
                        hw: plane,
                    });
                    return Ok((tensor(f, &[channels, n])?, tapes));
                }
                Layer::Fc(_) => unreachable!("validated specs pool before any FC layer"),
            }
        }
        Err(TrainError::Config(
            "the spec has no global average pooling".into(),
        ))
    }

    fn fc<T: Real>(&self, f: &FcLayer, x: &Tensor) -> Result<(Tensor, FcTape<T>), TrainError> {
        let w = self.param(&format!("{}.weight", f.name))?;
        let b = self.param_f64(&format!("{}.bias", f.name))?;
        let y = w.matmul(x)?;
        let n = self.n;
        let mut z = to_vec::<T>(&y)?;
        for (row, &bv) in z.chunks_mut(n).zip(&b) {
            let bv: T = c(bv);
            for v in row {
                *v += bv;
            }
        }
        let (out, z) = if f.leaky_relu {
            let slope: T = c(self.slope());
            let a: Vec<T> = z.iter().map(|&v| leaky(v, slope)).collect();
            (a, Some(z))
        } else {
            (z, None)
        };
        Ok((
            tensor(out, &[f.out_features, n])?,
            FcTape {
                layer: f.clone(),
                input: x.clone(),
                z,
            },
        ))
    }

    /// The layers after global pooling and the two heads, on features `[C, N]`: positions `[3, N]`,
    /// quaternions `[4, N]` and the tapes (descriptor FCs, then position, then rotation).
    fn head<T: Real>(
        &self,
        features: &Tensor,
    ) -> Result<(Vec<T>, Vec<T>, Vec<FcTape<T>>), TrainError> {
        let spec = self.net.spec();
        let mut x = features.clone();
        let mut tapes = Vec::new();
        let mut after_pool = false;
        for layer in &spec.layers {
            match layer {
                Layer::GlobalAvgPool => after_pool = true,
                Layer::Fc(f) if after_pool => {
                    let (y, t) = self.fc(f, &x)?;
                    tapes.push(t);
                    x = y;
                }
                _ => {}
            }
        }
        let (p, tp) = self.fc(&spec.position_head, &x)?;
        let (r, tr) = self.fc(&spec.rotation_head, &x)?;
        tapes.push(tp);
        tapes.push(tr);
        Ok((to_vec(&p)?, to_vec(&r)?, tapes))
    }

    /// FC backward: `dy` `[out, N]` → input gradient `[in, N]`; weight and bias gradients into
    /// `grads`.
    fn fc_backward<T: Real>(
        &self,
        t: &FcTape<T>,
        mut dy: Vec<T>,
        grads: &mut Grads,
    ) -> Result<Vec<T>, TrainError> {
        let f = &t.layer;
        let n = self.n;
        if let Some(z) = &t.z {
            let slope: T = c(self.slope());
            let tie: T = c((1.0 + self.slope()) / 2.0);
            for (d, &zv) in dy.iter_mut().zip(z) {
                *d *= leaky_grad(zv, slope, tie);
            }
        }
        let db: Vec<T> = dy
            .chunks(n)
            .map(|row| c(sum_f64(row, |v| v.to_f64())))
            .collect();
        let dz = tensor(dy, &[f.out_features, n])?;
        let dw = dz.matmul(&t.input.t()?)?;
        let w = self.param(&format!("{}.weight", f.name))?;
        let dx = w.t()?.matmul(&dz)?;
        grads.insert(format!("{}.weight", f.name), dw);
        grads.insert(format!("{}.bias", f.name), tensor(db, &[f.out_features])?);
        to_vec(&dx)
    }

    /// Backward of the head tapes from the loss gradients `[3, N]`, `[4, N]`: the gradient of the
    /// features `[C, N]`.
    fn head_backward<T: Real>(
        &self,
        tapes: &[FcTape<T>],
        dpos: Vec<T>,
        drot: Vec<T>,
        grads: &mut Grads,
    ) -> Result<Vec<T>, TrainError> {
        let k = tapes.len();
        let dp = self.fc_backward(&tapes[k - 2], dpos, grads)?;
        let dr = self.fc_backward(&tapes[k - 1], drot, grads)?;
        let mut d: Vec<T> = dp.iter().zip(&dr).map(|(&a, &b)| a + b).collect();
        for t in tapes[..k - 2].iter().rev() {
            d = self.fc_backward(t, d, grads)?;
        }
        Ok(d)
    }

    /// Convolution + BatchNorm + LeakyReLU backward from `da` `[O, M]`: parameter gradients into
    /// `grads`, and the input gradient `[C, N·H·W]` when `need_dx`.
    fn conv_backward<T: Real>(
        &self,
        t: &ConvTape<T>,
        da: &[T],
        need_dx: bool,
        grads: &mut Grads,
    ) -> Result<Option<Tensor>, TrainError> {
        let l = &t.layer;
        let name = &l.name;
        let (o, ck) = (l.out_channels, l.fan_in());
        let m = self.n * t.out_hw.0 * t.out_hw.1;
        let gamma = self.param_f64(&format!("{name}.bn.gamma"))?;
        let beta = self.param_f64(&format!("{name}.bn.beta"))?;
        let slope: T = c(self.slope());
        let tie: T = c((1.0 + self.slope()) / 2.0);
        let mut dy = vec![c::<T>(0.0); o * m];
        let sums: Vec<(f64, f64, f64)> = dy
            .par_chunks_mut(m)
            .zip(t.xhat.par_chunks(m))
            .zip(da.par_chunks(m))
            .enumerate()
            .map(|(r, ((dyr, xh), dar))| {
                let (g, b): (T, T) = (c(gamma[r]), c(beta[r]));
                // dz = da · leaky'(γ x̂ + β); Σ dz and Σ dz · x̂.
                let dz = |a: T, x: T| a * leaky_grad(g * x + b, slope, tie);
                let s1 = sum2_f64(dar, xh, |a, x| dz(a, x).to_f64());
                let s2 = sum2_f64(dar, xh, |a, x| (dz(a, x) * x).to_f64());
                let k: T = c(gamma[r] * t.inv_std[r]);
                let (mean_dz, mean_dzx): (T, T) = (c(s1 / m as f64), c(s2 / m as f64));
                for ((d, &a), &x) in dyr.iter_mut().zip(dar).zip(xh) {
                    *d = k * (dz(a, x) - mean_dz - x * mean_dzx);
                }
                let s3 = sum_f64(dyr, |v| v.to_f64());
                (s1, s2, s3)
            })
            .collect();
        let dtype_vec = |v: Vec<f64>| -> Result<Tensor, TrainError> {
            Ok(Tensor::from_vec(v, o, &Device::Cpu)?.to_dtype(self.net.dtype())?)
        };
        grads.insert(
            format!("{name}.bn.beta"),
            dtype_vec(sums.iter().map(|s| s.0).collect())?,
        );
        grads.insert(
            format!("{name}.bn.gamma"),
            dtype_vec(sums.iter().map(|s| s.1).collect())?,
        );
        grads.insert(
            format!("{name}.bias"),
            dtype_vec(sums.iter().map(|s| s.2).collect())?,
        );
        let dy = tensor(dy, &[o, m])?;
        let dw = dy.matmul(&t.cols.t()?)?;
        grads.insert(
            format!("{name}.weight"),
            dw.reshape((o, l.in_channels, l.kernel, l.kernel))?,
        );
        if !need_dx {
            return Ok(None);
        }
        let w2 = self.param(&format!("{name}.weight"))?.reshape((o, ck))?;
        let dcols = w2.t()?.matmul(&dy)?;
        if l.kernel == 1 && l.stride == 1 && l.pad == 0 {
            return Ok(Some(dcols));
        }
        let (h, w) = t.in_hw;
        let len = l.in_channels * self.n * h * w;
        let mut dx = vec![c::<T>(0.0); len];
        with_slice(&dcols, |dc: &[T]| {
            col2im(dc, l, self.n, t.in_hw, t.out_hw, &mut dx)
        })?;
        Ok(Some(tensor(dx, &[l.in_channels, self.n * h * w])?))
    }

    /// Trunk backward from the feature gradient `[C, N]`.
    fn trunk_backward<T: Real>(
        &self,
        tapes: &[Tape<T>],
        dfeatures: Vec<T>,
        grads: &mut Grads,
    ) -> Result<(), TrainError> {
        let n = self.n;
        let mut d: Option<Tensor> = None;
        for (i, tape) in tapes.iter().enumerate().rev() {
            let need_dx = i > 0;
            d = match tape {
                Tape::Gap { channels, hw } => {
                    let inv: T = c(1.0 / *hw as f64);
                    let mut dx = vec![c::<T>(0.0); channels * n * hw];
                    dx.par_chunks_mut(n * hw)
                        .zip(dfeatures.par_chunks(n))
                        .for_each(|(row, df)| {
                            for (plane, &g) in row.chunks_mut(*hw).zip(df) {
                                plane.fill(g * inv);
                            }
                        });
                    Some(tensor(dx, &[*channels, n * hw])?)
                }
                Tape::Pool {
                    channels,
                    in_len,
                    argmax,
                } => {
                    let dy = d.take().expect("a gradient flows into every pool");
                    let mut dx = vec![c::<T>(0.0); channels * in_len];
                    let out_len = argmax.len() / channels;
                    with_slice(&dy, |dys: &[T]| {
                        dx.par_chunks_mut(*in_len)
                            .zip(dys.par_chunks(out_len))
                            .zip(argmax.par_chunks(out_len))
                            .for_each(|((dxr, dyr), ar)| {
                                for (&g, &a) in dyr.iter().zip(ar) {
                                    dxr[a as usize] += g;
                                }
                            })
                    })?;
                    Some(tensor(dx, &[*channels, *in_len])?)
                }
                Tape::Conv(t) => {
                    let dy = d.take().expect("a gradient flows into every conv");
                    with_slice(&dy, |s: &[T]| self.conv_backward(t, s, need_dx, grads))??
                }
                Tape::Fire { expand, convs } => {
                    let dy = d.take().expect("a gradient flows into every fire");
                    let m = n * convs[1].out_hw.0 * convs[1].out_hw.1;
                    let (ds1, ds3) = with_slice(&dy, |s: &[T]| {
                        let (lo, hi) = s.split_at(expand * m);
                        let a = self.conv_backward(&convs[1], lo, true, grads)?;
                        let b = self.conv_backward(&convs[2], hi, true, grads)?;
                        Ok::<_, TrainError>((a.expect("need_dx"), b.expect("need_dx")))
                    })??;
                    let ds = (ds1 + ds3)?;
                    with_slice(&ds, |s: &[T]| {
                        self.conv_backward(&convs[0], s, need_dx, grads)
                    })??
                }
            };
        }
        Ok(())
    }
}

/// im2col of `x` `[C, N·H·W]` for convolution `l`: `[C·k·k, N·OH·OW]`, rows in the weight's
/// `(c, ky, kx)` order, zero outside the input.
fn im2col<T: Real>(x: &[T], l: &ConvLayer, n: usize, (h, w): (usize, usize)) -> Vec<T> {
    let (k, s, p) = (l.kernel, l.stride, l.pad);
    let (oh, ow) = (l.output_size(h), l.output_size(w));
    let m = n * oh * ow;
    let mut cols = vec![c::<T>(0.0); l.in_channels * k * k * m];
    cols.par_chunks_mut(m).enumerate().for_each(|(r, row)| {
        let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
        let plane = &x[ci * n * h * w..(ci + 1) * n * h * w];
        // Output columns whose input column ox·s + kx − p lies inside [0, w).
        let lo = p.saturating_sub(kx).div_ceil(s);
        let hi = if w + p > kx {
            ((w + p - kx - 1) / s + 1).min(ow)
        } else {
            0
        };
        for b in 0..n {
            for oy in 0..oh {
                let iy = oy * s + ky;
                if iy < p || iy - p >= h || lo >= hi {
                    continue;
                }
                let src = &plane[(b * h + iy - p) * w..][..w];
                let dst = &mut row[(b * oh + oy) * ow..][..ow];
                if s == 1 {
                    let off = lo + kx - p;
                    dst[lo..hi].copy_from_slice(&src[off..off + hi - lo]);
                } else {
                    for (ox, d) in dst[lo..hi].iter_mut().enumerate() {
                        *d = src[(ox + lo) * s + kx - p];
                    }
                }
            }
        }
    });
    cols
}

/// The adjoint of [`im2col`]: adds `dcols` `[C·k·k, N·OH·OW]` into `dx` `[C, N·H·W]`.
fn col2im<T: Real>(
    dcols: &[T],
    l: &ConvLayer,
    n: usize,
    (h, w): (usize, usize),
    (oh, ow): (usize, usize),
    dx: &mut [T],
) {
    let (k, s, p) = (l.kernel, l.stride, l.pad);
    let m = n * oh * ow;
    dx.par_chunks_mut(n * h * w)
        .enumerate()
        .for_each(|(ci, plane)| {
            for ky in 0..k {
                for kx in 0..k {
                    let row = &dcols[((ci * k + ky) * k + kx) * m..][..m];
                    let lo = p.saturating_sub(kx).div_ceil(s);
                    let hi = if w + p > kx {
                        ((w + p - kx - 1) / s + 1).min(ow)
                    } else {
                        0
                    };
                    if lo >= hi {
                        continue;
                    }
                    for b in 0..n {
                        for oy in 0..oh {
                            let iy = oy * s + ky;
                            if iy < p || iy - p >= h {
                                continue;
                            }
                            let src = &row[(b * oh + oy) * ow..][..ow];
                            let dst = &mut plane[(b * h + iy - p) * w..][..w];
                            if s == 1 {
                                let off = lo + kx - p;
                                for (d, &g) in dst[off..off + hi - lo].iter_mut().zip(&src[lo..hi])
                                {
                                    *d += g;
                                }
                            } else {
                                for ox in lo..hi {
                                    dst[ox * s + kx - p] += src[ox];
                                }
                            }
                        }
                    }
                }
            }
        });
}

/// Ceil-mode max pooling of `x` `[C, N·H·W]`: the output `[C, N·OH·OW]` and, per output, the index
/// of its maximum within the input row (the first one on ties).
fn max_pool<T: Real>(
    x: &[T],
    channels: usize,
    n: usize,
    (h, w): (usize, usize),
    p: &MaxPoolLayer,
) -> (Vec<T>, Vec<u32>) {
    let (oh, ow) = (p.output_size(h), p.output_size(w));
    let (k, s) = (p.kernel, p.stride);
    let out_len = n * oh * ow;
    let mut y = vec![c::<T>(0.0); channels * out_len];
    let mut arg = vec![0u32; channels * out_len];
    y.par_chunks_mut(out_len)
        .zip(arg.par_chunks_mut(out_len))
        .zip(x.par_chunks(n * h * w))
        .for_each(|((yr, ar), xr)| {
            for b in 0..n {
                for oy in 0..oh {
                    let (y0, y1) = (oy * s, (oy * s + k).min(h));
                    for ox in 0..ow {
                        let (x0, x1) = (ox * s, (ox * s + k).min(w));
                        let mut best = b * h * w + y0 * w + x0;
                        let mut bv = xr[best];
                        for iy in y0..y1 {
                            for ix in x0..x1 {
                                let i = b * h * w + iy * w + ix;
                                if xr[i] > bv {
                                    bv = xr[i];
                                    best = i;
                                }
                            }
                        }
                        let o = (b * oh + oy) * ow + ox;
                        yr[o] = bv;
                        ar[o] = best as u32;
                    }
                }
            }
        });
    (y, arg)
}

/// `[N, C, H·W]` (batch first, as images are stored) → `[C, N·H·W]`.
fn channel_major<T: Real>(x: &[T], n: usize, channels: usize, plane: usize) -> Vec<T> {
    let mut out = vec![c::<T>(0.0); x.len()];
    out.par_chunks_mut(n * plane)
        .enumerate()
        .for_each(|(ci, row)| {
            for b in 0..n {
                row[b * plane..(b + 1) * plane]
                    .copy_from_slice(&x[(b * channels + ci) * plane..][..plane]);
            }
        });
    out
}

/// `[R, N]` → `[N, R]`.
fn transpose<T: Real>(x: &[T], rows: usize, n: usize) -> Vec<T> {
    let mut out = vec![c::<T>(0.0); x.len()];
    for r in 0..rows {
        for b in 0..n {
            out[b * rows + r] = x[r * n + b];
        }
    }
    out
}

/// The PoseNet loss of [`crate::loss::posenet_loss`] and its gradient, in f64: `position` `[3, N]`
/// and `rotation` `[4, N]` (the engine's layout), labels row-major `[N, 3]` and `[N, 4]`. Returns
/// the loss and its gradients in the engine's layout.
pub fn posenet_loss_grad<T: Real>(
    position: &[T],
    rotation: &[T],
    position_gt: &[T],
    rotation_gt: &[T],
    n: usize,
    beta: f64,
) -> (f64, Vec<T>, Vec<T>) {
    let mut loss = 0.0;
    let mut dpos = vec![c::<T>(0.0); 3 * n];
    let mut drot = vec![c::<T>(0.0); 4 * n];
    let inv_n = 1.0 / n as f64;
    for b in 0..n {
        let d: [f64; 3] =
            std::array::from_fn(|i| position[i * n + b].to_f64() - position_gt[b * 3 + i].to_f64());
        let lp = (d.iter().map(|v| v * v).sum::<f64>() + NORM_EPSILON).sqrt();
        let q: [f64; 4] = std::array::from_fn(|i| rotation[i * n + b].to_f64());
        let s = (q.iter().map(|v| v * v).sum::<f64>() + NORM_EPSILON).sqrt();
        let e: [f64; 4] = std::array::from_fn(|i| rotation_gt[b * 4 + i].to_f64() - q[i] / s);
        let lq = (e.iter().map(|v| v * v).sum::<f64>() + NORM_EPSILON).sqrt();
        loss += (lp + beta * lq) * inv_n;
        for i in 0..3 {
            dpos[i * n + b] = c(d[i] / lp * inv_n);
        }
        // ∂L/∂(q/s) = −β e / lq / N; ∂(q/s)_j/∂q_k = δ_jk / s − q_j q_k / s³.
        let g: [f64; 4] = std::array::from_fn(|i| -beta * e[i] / lq * inv_n);
        let qg: f64 = (0..4).map(|i| q[i] * g[i]).sum();
        for k in 0..4 {
            drot[k * n + b] = c(g[k] / s - qg * q[k] / (s * s * s));
        }
    }
    (loss, dpos, drot)
}

fn check<T: Real>(net: &Net, images: usize, n: usize) -> Result<(), TrainError> {
    if net.dtype() != T::DTYPE {
        return Err(TrainError::Config(format!(
            "the native engine was asked for {:?} on a {:?} network",
            T::DTYPE,
            net.dtype()
        )));
    }
    if !net.device().is_cpu() {
        return Err(TrainError::Config(
            "the native training engine runs on the CPU only".into(),
        ));
    }
    let s = net.spec();
    if n == 0 || images != n * 3 * s.input_width * s.input_height {
        return Err(TrainError::Config(format!(
            "{images} values are not {n} images [3, {}, {}]",
            s.input_height, s.input_width
        )));
    }
    Ok(())
}

fn input_tensor<T: Real>(net: &Net, images: &[T], n: usize) -> Result<Tensor, TrainError> {
    let s = net.spec();
    let plane = s.input_width * s.input_height;
    tensor(channel_major(images, n, 3, plane), &[3, n * plane])
}

/// The forward pass on `n` images `[N, 3, H, W]` (row-major) with BatchNorm in `mode`.
pub fn forward<T: Real>(
    net: &Net,
    images: &[T],
    n: usize,
    mode: BnMode,
) -> Result<NativeForward<T>, TrainError> {
    check::<T>(net, images.len(), n)?;
    let e = Engine {
        net,
        n,
        mode,
        keep: false,
    };
    let mut batch_stats = Vec::new();
    let (features, _) = e.trunk::<T>(input_tensor(net, images, n)?, &mut batch_stats)?;
    let (p, r, _) = e.head::<T>(&features)?;
    Ok(NativeForward {
        position: transpose(&p, 3, n),
        rotation: transpose(&r, 4, n),
        batch_stats,
    })
}

/// The trunk in inference mode on `n` images: the features `[N, C]` head-only training caches.
pub fn trunk_features<T: Real>(net: &Net, images: &[T], n: usize) -> Result<Tensor, TrainError> {
    check::<T>(net, images.len(), n)?;
    let e = Engine {
        net,
        n,
        mode: BnMode::Inference,
        keep: false,
    };
    let (f, _) = e.trunk::<T>(input_tensor(net, images, n)?, &mut Vec::new())?;
    Ok(f.t()?.contiguous()?)
}

/// The head layers on cached features `[N, C]` (row-major): positions `[N, 3]`, quaternions
/// `[N, 4]`.
pub fn head_forward<T: Real>(
    net: &Net,
    features: &[T],
    n: usize,
) -> Result<(Vec<T>, Vec<T>), TrainError> {
    let e = Engine {
        net,
        n,
        mode: BnMode::Inference,
        keep: false,
    };
    let channels = features.len() / n.max(1);
    let f = tensor(transpose(features, n, channels), &[channels, n])?;
    let (p, r, _) = e.head::<T>(&f)?;
    Ok((transpose(&p, 3, n), transpose(&r, 4, n)))
}

/// One full training step's forward (BatchNorm in training mode) and backward pass: the PoseNet
/// loss (weight `beta`) of `n` images `[N, 3, H, W]` against labels `[N, 3]`, `[N, 4]`, the
/// gradient of every trainable parameter and the batch statistics.
pub fn train_step<T: Real>(
    net: &Net,
    images: &[T],
    n: usize,
    position_gt: &[T],
    rotation_gt: &[T],
    beta: f64,
) -> Result<NativeStep, TrainError> {
    check::<T>(net, images.len(), n)?;
    let e = Engine {
        net,
        n,
        mode: BnMode::Train,
        keep: true,
    };
    let mut batch_stats = Vec::new();
    let (features, trunk) = e.trunk::<T>(input_tensor(net, images, n)?, &mut batch_stats)?;
    let (p, r, heads) = e.head::<T>(&features)?;
    let (loss, dp, dr) = posenet_loss_grad(&p, &r, position_gt, rotation_gt, n, beta);
    let mut grads = Grads::new();
    let df = e.head_backward(&heads, dp, dr, &mut grads)?;
    drop(heads);
    e.trunk_backward(&trunk, df, &mut grads)?;
    Ok(NativeStep {
        loss,
        grads,
        batch_stats,
    })
}

/// One head-only training step on cached features `[N, C]`: the loss and the gradients of the
/// layers after global pooling.
pub fn head_step<T: Real>(
    net: &Net,
    features: &[T],
    n: usize,
    position_gt: &[T],
    rotation_gt: &[T],
    beta: f64,
) -> Result<NativeStep, TrainError> {
    let e = Engine {
        net,
        n,
        mode: BnMode::Inference,
        keep: true,
    };
    let channels = features.len() / n.max(1);
    let f = tensor(transpose(features, n, channels), &[channels, n])?;
    let (p, r, heads) = e.head::<T>(&f)?;
    let (loss, dp, dr) = posenet_loss_grad(&p, &r, position_gt, rotation_gt, n, beta);
    let mut grads = Grads::new();
    e.head_backward(&heads, dp, dr, &mut grads)?;
    Ok(NativeStep {
        loss,
        grads,
        batch_stats: Vec::new(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn layer(ch: usize, k: usize, s: usize, p: usize) -> ConvLayer {
        ConvLayer {
            name: "c".into(),
            in_channels: ch,
            out_channels: 1,
            kernel: k,
            stride: s,
            pad: p,
        }
    }

    /// Direct im2col by the definition.
    fn reference_im2col(x: &[f64], l: &ConvLayer, n: usize, h: usize, w: usize) -> Vec<f64> {
        let (k, s, p) = (l.kernel, l.stride, l.pad);
        let (oh, ow) = (l.output_size(h), l.output_size(w));
        let mut out = Vec::new();
        for ci in 0..l.in_channels {
            for ky in 0..k {
                for kx in 0..k {
                    for b in 0..n {
                        for oy in 0..oh {
                            for ox in 0..ow {
                                let iy = (oy * s + ky) as isize - p as isize;
                                let ix = (ox * s + kx) as isize - p as isize;
                                let inside =
                                    iy >= 0 && ix >= 0 && (iy as usize) < h && (ix as usize) < w;
                                out.push(if inside {
                                    x[((ci * n + b) * h + iy as usize) * w + ix as usize]
                                } else {
                                    0.0
                                });
                            }
                        }
                    }
                }
            }
        }
        out
    }

    #[test]
    fn im2col_matches_the_definition_and_col2im_is_its_adjoint() {
        for (ch, k, s, p, h, w) in [
            (2, 3, 1, 1, 5, 7),
            (3, 3, 2, 0, 9, 8),
            (2, 3, 2, 1, 6, 7),
            (1, 1, 1, 0, 3, 4),
            (2, 3, 1, 0, 4, 4),
        ] {
            let l = layer(ch, k, s, p);
            let n = 2;
            let x: Vec<f64> = (0..ch * n * h * w)
                .map(|i| ((i * 37) % 19) as f64 - 9.0)
                .collect();
            let cols = im2col(&x, &l, n, (h, w));
            assert_eq!(cols, reference_im2col(&x, &l, n, h, w), "{ch} {k} {s} {p}");
            // <im2col(x), g> = <x, col2im(g)> for a random g.
            let g: Vec<f64> = (0..cols.len())
                .map(|i| ((i * 11) % 13) as f64 - 6.0)
                .collect();
            let mut back = vec![0.0; x.len()];
            let (oh, ow) = (l.output_size(h), l.output_size(w));
            col2im(&g, &l, n, (h, w), (oh, ow), &mut back);
            let lhs: f64 = cols.iter().zip(&g).map(|(a, b)| a * b).sum();
            let rhs: f64 = x.iter().zip(&back).map(|(a, b)| a * b).sum();
            assert_eq!(lhs, rhs);
        }
    }

    #[test]
    fn max_pool_picks_the_window_maximum_in_ceil_mode() {
        let p = MaxPoolLayer {
            name: "p".into(),
            kernel: 3,
            stride: 2,
        };
        let (h, w, n) = (6, 8, 2);
        let x: Vec<f32> = (0..2 * n * h * w)
            .map(|i| ((i * 7919) % 101) as f32)
            .collect();
        let (y, arg) = max_pool(&x, 2, n, (h, w), &p);
        let (oh, ow) = (p.output_size(h), p.output_size(w));
        assert_eq!((oh, ow), (3, 4));
        for ci in 0..2 {
            for b in 0..n {
                for oy in 0..oh {
                    for ox in 0..ow {
                        let mut m = f32::NEG_INFINITY;
                        for iy in oy * 2..(oy * 2 + 3).min(h) {
                            for ix in ox * 2..(ox * 2 + 3).min(w) {
                                m = m.max(x[((ci * n + b) * h + iy) * w + ix]);
                            }
                        }
                        let o = ci * n * oh * ow + (b * oh + oy) * ow + ox;
                        assert_eq!(y[o], m);
                        assert_eq!(x[ci * n * h * w + arg[o] as usize], m);
                    }
                }
            }
        }
    }

    #[test]
    fn the_loss_gradient_matches_finite_differences() {
        let n = 2;
        let p = [0.3, -0.2, 0.5, -1.0, 0.4, 0.1]; // [3, N]
        let r = [0.9, 0.2, 0.1, -0.5, -0.3, 0.7, 0.2, 0.4]; // [4, N]
        let pg = [0.1, 0.2, 0.3, -0.4, 0.0, 0.5]; // [N, 3]
        let rg = [0.5, 0.5, 0.5, 0.5, 1.0, 0.0, 0.0, 0.0]; // [N, 4]
        let beta = 3.0;
        let (l, dp, dr) = posenet_loss_grad(&p, &r, &pg, &rg, n, beta);
        let h = 1e-6;
        for (i, &g) in dp.iter().enumerate() {
            let (mut a, mut b) = (p, p);
            a[i] += h;
            b[i] -= h;
            let fd = (posenet_loss_grad(&a, &r, &pg, &rg, n, beta).0
                - posenet_loss_grad(&b, &r, &pg, &rg, n, beta).0)
                / (2.0 * h);
            assert!((fd - g).abs() < 1e-6, "position {i}: {g} vs {fd}");
        }
        for (i, &g) in dr.iter().enumerate() {
            let (mut a, mut b) = (r, r);
            a[i] += h;
            b[i] -= h;
            let fd = (posenet_loss_grad(&p, &a, &pg, &rg, n, beta).0
                - posenet_loss_grad(&p, &b, &pg, &rg, n, beta).0)
                / (2.0 * h);
            assert!((fd - g).abs() < 1e-6, "rotation {i}: {g} vs {fd}");
        }
        // The value is the f64 reference's mean.
        let one = |b: usize| {
            crate::loss::posenet_loss_one(
                [p[b], p[n + b], p[2 * n + b]],
                [r[b], r[n + b], r[2 * n + b], r[3 * n + b]],
                [pg[3 * b], pg[3 * b + 1], pg[3 * b + 2]],
                [rg[4 * b], rg[4 * b + 1], rg[4 * b + 2], rg[4 * b + 3]],
                beta,
            )
        };
        assert!((l - (one(0) + one(1)) / 2.0).abs() < 1e-5);
    }
}
