//! A native CPU forward and backward pass of the [`ModelSpec`](squeezepose_model::ModelSpec)
//! network, for full-mode training (the default [`crate::TrainEngine::Native`]) and for
//! inference-mode feature caching and validation.
//!
//! The candle [`Net`] composes every layer from generic tensor ops and lets candle's autograd
//! differentiate them: dozens of allocating, single-purpose passes over large activations per
//! layer. This module runs the same network with hand-written kernels and one matrix product per
//! convolution and direction, reading the parameters straight from the [`Net`]'s variables and
//! returning gradients by parameter name, so [`crate::optim::Adam`], checkpoints, precise BN and the
//! ONNX export are shared by both engines.
//!
//! Layout: an activation is a row-major matrix `[C, N·H·W]` (the batch folded into the columns,
//! column `n·H·W + y·W + x`), so a 1×1 convolution is one product `W[O, C] · X[C, N·H·W]`, a k×k
//! convolution is im2col `[C·k·k, N·OH·OW]` and one product, a fire module writes its two expand
//! branches into the two row ranges of one buffer, and BatchNorm statistics are per-row reductions.
//! BatchNorm + LeakyReLU is one pass per row after a one-pass mean/variance; the backward pass keeps
//! the convolution's output `y`, the batch mean and `1/σ` (x̂ is recomputed), and max pooling keeps
//! its argmax.
//!
//! Backward: `dW = dY · colsᵀ`, `dcols = Wᵀ · dY` then col2im, BatchNorm's standard backward in
//! two passes per row, the LeakyReLU mask, max pooling scattered to the argmax, global pooling
//! broadcast, the FC products and the PoseNet loss's gradient.
//!
//! Matrix products: [`squeezepose_kernels`] (the `gemm` crate's AVX-512 or AVX2 kernels, chosen at
//! run time) into buffers of a reusable [`Workspace`] (no page faults for fresh multi-megabyte
//! allocations every step), parallel over output tiles, row blocks or a fixed four-way split of
//! long inner dimensions summed in a fixed order. The other kernels are parallel over rows with
//! rayon and every reduction runs sequentially inside one row (in f64): results do not depend on
//! scheduling, and the same inputs give bit-identical outputs.

use std::collections::BTreeMap;

use candle_core::{Device, Storage, Tensor, WithDType};
use rayon::prelude::*;
use squeezepose_kernels::{MatMut, MatRef, Threads, matmul, vectorized};
use squeezepose_model::{ConvLayer, FcLayer, Layer, MaxPoolLayer, RotationOutput};

use crate::TrainError;
use crate::loss::{LossWeights, NORM_EPSILON, columns_term_grad};
use crate::net::{BatchStat, BnMode, Net};

/// The element types the engine computes in: f32 (training) and f64 (gradient checks).
pub trait Real: WithDType + squeezepose_kernels::Element + std::ops::Neg<Output = Self> {}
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

/// Reusable buffers, matched by length: a training step asks for the same sizes every time, so
/// after the first step no large buffer is freshly allocated (and page-faulted) again.
#[derive(Debug, Default)]
pub struct Workspace<T> {
    free: BTreeMap<usize, Vec<Vec<T>>>,
}

impl<T: Real> Workspace<T> {
    /// An empty workspace.
    pub fn new() -> Self {
        Self {
            free: BTreeMap::new(),
        }
    }

    /// A buffer of `len` elements with unspecified (stale but initialized) contents: the caller
    /// overwrites all of it.
    fn take(&mut self, len: usize) -> Vec<T> {
        match self.free.get_mut(&len).and_then(Vec::pop) {
            Some(v) => v,
            None => vec![c::<T>(0.0); len],
        }
    }

    /// A buffer of `len` zeros.
    fn zeroed(&mut self, len: usize) -> Vec<T> {
        let mut v = self.take(len);
        v.fill(c(0.0));
        v
    }

    /// Returns a buffer for reuse.
    fn give(&mut self, v: Vec<T>) {
        if !v.is_empty() {
            self.free.entry(v.len()).or_default().push(v);
        }
    }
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

/// `(Σ f(x).0, Σ f(x).1)` over two slices of the same length, in f64 as [`sum_f64`].
#[inline]
fn sum2_f64<T: Real>(x: &[T], y: &[T], f: impl Fn(T, T) -> (f64, f64)) -> (f64, f64) {
    let mut a = [0f64; 8];
    let mut b = [0f64; 8];
    let n8 = x.len() / 8 * 8;
    for (p, q) in x[..n8].chunks_exact(8).zip(y[..n8].chunks_exact(8)) {
        for i in 0..8 {
            let (u, v) = f(p[i], q[i]);
            a[i] += u;
            b[i] += v;
        }
    }
    let fold = |a: [f64; 8]| ((a[0] + a[1]) + (a[2] + a[3])) + ((a[4] + a[5]) + (a[6] + a[7]));
    let (mut s, mut t) = (fold(a), fold(b));
    for (&p, &q) in x[n8..].iter().zip(&y[n8..]) {
        let (u, v) = f(p, q);
        s += u;
        t += v;
    }
    (s, t)
}

/// LeakyReLU as candle's `maximum(z, slope·z)`: `z · pos` for z > 0, `z · neg` below.
#[derive(Clone, Copy)]
struct Leaky<T> {
    pos: T,
    neg: T,
    /// The derivative at 0, where candle's `maximum` splits the gradient evenly.
    tie: T,
}

impl<T: Real> Leaky<T> {
    fn new(slope: f64) -> Self {
        Self {
            pos: c(slope.max(1.0)),
            neg: c(slope.min(1.0)),
            tie: c((1.0 + slope) / 2.0),
        }
    }

    #[inline(always)]
    fn apply(&self, z: T) -> T {
        z * if z > c(0.0) { self.pos } else { self.neg }
    }

    #[inline(always)]
    fn grad(&self, z: T) -> T {
        let zero = c(0.0);
        if z > zero {
            self.pos
        } else if z < zero {
            self.neg
        } else {
            self.tie
        }
    }
}

/// A row-major `[rows, cols]` matrix, used transposed when `t`.
#[derive(Clone, Copy)]
struct Mat<'a, T> {
    data: &'a [T],
    rows: usize,
    cols: usize,
    t: bool,
}

impl<'a, T: Real> Mat<'a, T> {
    fn new(data: &'a [T], rows: usize, cols: usize) -> Self {
        debug_assert_eq!(data.len(), rows * cols);
        Self {
            data,
            rows,
            cols,
            t: false,
        }
    }

    fn t(self) -> Self {
        Self { t: !self.t, ..self }
    }

    fn view(self) -> MatRef<'a, T> {
        let v = MatRef::row_major(self.data, self.rows, self.cols).expect("matrix shape");
        if self.t { v.t() } else { v }
    }
}

/// Products at least this large (multiply-adds) use the kernels' own threads when no split below
/// applies.
const THREADED_PRODUCT: usize = 1 << 18;

/// `C = A · B + beta · C` with `C` row-major `[m, n]` in `out`: a fixed four-way split of long
/// inner dimensions (partial products on rayon threads, summed in a fixed order), row blocks of
/// tall products on rayon threads, otherwise one call that the kernels thread themselves over
/// output tiles. No split changes the order of any element's sum with the thread count (the
/// inner split is fixed, the kernels' blocking depends on the shapes only), so the same inputs
/// give the same bits on any machine of the same CPU features.
fn gemm<T: Real>(a: Mat<'_, T>, b: Mat<'_, T>, beta: T, out: &mut [T]) {
    let (av, bv) = (a.view(), b.view());
    let ((m, k), (k2, n)) = (av.dim(), bv.dim());
    assert_eq!(k, k2, "inner dimensions");
    assert_eq!(out.len(), m * n, "output shape");
    let threads = rayon::current_num_threads();
    if m == 0 || n == 0 {
        return;
    }
    if k >= 4096 {
        const PARTS: usize = 4;
        let w = k.div_ceil(PARTS);
        let partial: Vec<Vec<T>> = (0..k.div_ceil(w))
            .into_par_iter()
            .map(|i| {
                let (k0, kw) = (i * w, w.min(k - i * w));
                let mut p = vec![c::<T>(0.0); m * n];
                matmul(
                    av.block(0, k0, m, kw),
                    bv.block(k0, 0, kw, n),
                    c(0.0),
                    MatMut::row_major(&mut p, m, n).expect("shape"),
                    Threads::One,
                );
                p
            })
            .collect();
        let zero = beta == c(0.0);
        for (i, v) in out.iter_mut().enumerate() {
            let mut s = if zero { c(0.0) } else { *v * beta };
            for p in &partial {
                s += p[i];
            }
            *v = s;
        }
    } else if m >= 128 && n < 1024 && threads > 1 {
        let h = m.div_ceil(2 * threads).div_ceil(16) * 16;
        let mut blocks = Vec::new();
        let mut rest = MatMut::row_major(out, m, n).expect("output shape");
        for r0 in (0..m).step_by(h) {
            let (top, bottom) = rest.split_rows(h.min(m - r0));
            blocks.push((r0, top));
            rest = bottom;
        }
        blocks.into_par_iter().for_each(|(r0, cc)| {
            let rows = cc.dim().0;
            matmul(av.block(r0, 0, rows, k), bv, beta, cc, Threads::One);
        });
    } else {
        let threads = if m * n * k >= THREADED_PRODUCT {
            Threads::Rayon(threads)
        } else {
            Threads::One
        };
        let cv = MatMut::row_major(out, m, n).expect("output shape");
        matmul(av, bv, beta, cv, threads);
    }
}

/// Gradients by canonical parameter name (shapes as the parameters').
pub type Grads = BTreeMap<String, Tensor>;

/// What a forward pass gives (row-major, batch first).
#[derive(Clone, Debug)]
pub struct NativeForward<T> {
    /// Normalized positions `[N, 3]`.
    pub position: Vec<T>,
    /// The rotation head's raw outputs: quaternions `[N, 4]` (w, x, y, z), or two matrix columns
    /// `[N, 6]` ([`RotationOutput::Columns`]).
    pub rotation: Vec<T>,
    /// BatchNorm batch statistics (train mode; empty in inference mode).
    pub batch_stats: Vec<BatchStat>,
}

/// What one training step's forward + backward pass gives.
#[derive(Clone, Debug)]
pub struct NativeStep {
    /// The PoseNet loss of the batch.
    pub loss: f64,
    /// Its unweighted mean terms `[position, rotation]`.
    pub terms: [f64; 2],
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
    /// im2col `[C·k·k, N·OH·OW]`; empty for a 1×1 stride-1 convolution (its input is the columns).
    cols: Vec<T>,
    /// The convolution's output without bias `[O, N·OH·OW]`.
    y: Vec<T>,
    /// Batch mean of `y` per output channel.
    mean: Vec<f64>,
    /// `1 / sqrt(var + eps)` per output channel.
    inv_std: Vec<f64>,
}

impl<T> ConvTape<T> {
    fn pointwise(&self) -> bool {
        let l = &self.layer;
        l.kernel == 1 && l.stride == 1 && l.pad == 0
    }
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
        /// Squeeze, expand 1×1, expand 3×3.
        convs: Box<[ConvTape<T>; 3]>,
        /// The squeeze output `[S, N·H·W]` (the expands' input).
        squeezed: Vec<T>,
    },
    Gap {
        channels: usize,
        hw: usize,
    },
    Flatten {
        channels: usize,
        hw: usize,
    },
}

struct FcTape<T> {
    layer: FcLayer,
    /// Input `[in, N]`.
    input: Vec<T>,
    /// Pre-activation `[out, N]` when LeakyReLU follows.
    z: Option<Vec<T>>,
}

/// The parameters of one convolution + BatchNorm, in f64.
struct ConvParams {
    gamma: Vec<f64>,
    beta: Vec<f64>,
    bias: Vec<f64>,
}

/// The engine bound to a network, a batch size and a workspace.
struct Engine<'a, T> {
    net: &'a Net,
    n: usize,
    mode: BnMode,
    /// Keep what the backward pass needs.
    keep: bool,
    ws: &'a mut Workspace<T>,
    leaky: Leaky<T>,
}

impl<'a, T: Real> Engine<'a, T> {
    fn new(net: &'a Net, n: usize, mode: BnMode, keep: bool, ws: &'a mut Workspace<T>) -> Self {
        Self {
            net,
            n,
            mode,
            keep,
            ws,
            leaky: Leaky::new(net.spec().leaky_slope as f64),
        }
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

    fn conv_params(&self, name: &str) -> Result<ConvParams, TrainError> {
        Ok(ConvParams {
            gamma: self.param_f64(&format!("{name}.bn.gamma"))?,
            beta: self.param_f64(&format!("{name}.bn.beta"))?,
            bias: self.param_f64(&format!("{name}.bias"))?,
        })
    }

    /// `out = W · cols + beta · out` for the weight `{name}.weight` seen as `[O, C·k·k]`
    /// (transposed when `t`).
    fn weight_gemm(
        &self,
        name: &str,
        (o, ck): (usize, usize),
        t: bool,
        b: Mat<'_, T>,
        beta: T,
        out: &mut [T],
    ) -> Result<(), TrainError> {
        let w = self.net.var(&format!("{name}.weight"))?.as_tensor();
        with_slice(w, |ws: &[T]| {
            let a = Mat::new(ws, o, ck);
            gemm(if t { a.t() } else { a }, b, beta, out)
        })
    }

    /// Convolution + BatchNorm + LeakyReLU of `x` `[C, N·H·W]`, written into `out` `[O, N·OH·OW]`.
    fn conv(
        &mut self,
        layer: &ConvLayer,
        x: &[T],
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
            Vec::new()
        } else {
            let mut cols = self.ws.take(ck * m);
            im2col(x, layer, self.n, in_hw, &mut cols);
            cols
        };
        let b = Mat::new(if pointwise { x } else { &cols }, ck, m);
        let name = &layer.name;
        let p = self.conv_params(name)?;
        let eps = self.net.spec().bn_epsilon as f64;
        let leaky = self.leaky;
        debug_assert_eq!(out.len(), o * m);
        match self.mode {
            BnMode::Inference => {
                // The product goes straight into `out`, then BatchNorm + LeakyReLU in place.
                self.weight_gemm(name, (o, ck), false, b, c(0.0), out)?;
                let mean = self.stat_f64(&format!("{name}.bn.mean"))?;
                let var = self.stat_f64(&format!("{name}.bn.var"))?;
                out.par_chunks_mut(m).enumerate().for_each(|(r, row)| {
                    let scale = p.gamma[r] / (var[r] + eps).sqrt();
                    let shift = p.beta[r] + (p.bias[r] - mean[r]) * scale;
                    let (a, s): (T, T) = (c(scale), c(shift));
                    vectorized(|| {
                        for v in row {
                            *v = leaky.apply(*v * a + s);
                        }
                    })
                });
                self.ws.give(cols);
                Ok(ConvTape {
                    layer: layer.clone(),
                    in_hw,
                    out_hw: (oh, ow),
                    cols: Vec::new(),
                    y: Vec::new(),
                    mean: Vec::new(),
                    inv_std: Vec::new(),
                })
            }
            BnMode::Train => {
                let mut y = self.ws.take(o * m);
                self.weight_gemm(name, (o, ck), false, b, c(0.0), &mut y)?;
                let moments: Vec<(f64, f64)> = out
                    .par_chunks_mut(m)
                    .zip(y.par_chunks(m))
                    .enumerate()
                    .map(|(r, (dst, src))| {
                        vectorized(|| {
                            let (s, q) = sum2_f64(src, src, |v, _| {
                                let v = v.to_f64();
                                (v, v * v)
                            });
                            let mean = s / m as f64;
                            let var = (q / m as f64 - mean * mean).max(0.0);
                            let inv = 1.0 / (var + eps).sqrt();
                            // leaky(γ (y − μ)/σ + β) = leaky(a y + b).
                            let (a, s): (T, T) =
                                (c(p.gamma[r] * inv), c(p.beta[r] - p.gamma[r] * inv * mean));
                            for (d, &v) in dst.iter_mut().zip(src) {
                                *d = leaky.apply(v * a + s);
                            }
                            (mean, var)
                        })
                    })
                    .collect();
                let unbiased = if m > 1 {
                    m as f64 / (m - 1) as f64
                } else {
                    1.0
                };
                let dtype = self.net.dtype();
                let batch_mean: Vec<f64> = moments
                    .iter()
                    .zip(&p.bias)
                    .map(|((mu, _), b)| mu + b)
                    .collect();
                let batch_var: Vec<f64> = moments.iter().map(|(_, v)| v * unbiased).collect();
                stats.push(BatchStat {
                    layer: name.clone(),
                    mean: Tensor::from_vec(batch_mean, o, &Device::Cpu)?.to_dtype(dtype)?,
                    var: Tensor::from_vec(batch_var, o, &Device::Cpu)?.to_dtype(dtype)?,
                });
                let mean = moments.iter().map(|(mu, _)| *mu).collect();
                let inv_std = moments
                    .iter()
                    .map(|(_, v)| 1.0 / (v + eps).sqrt())
                    .collect();
                let (cols, y) = if self.keep {
                    (cols, y)
                } else {
                    self.ws.give(cols);
                    self.ws.give(y);
                    (Vec::new(), Vec::new())
                };
                Ok(ConvTape {
                    layer: layer.clone(),
                    in_hw,
                    out_hw: (oh, ow),
                    cols,
                    y,
                    mean,
                    inv_std,
                })
            }
        }
    }

    /// The trunk on `x` `[3, N·H·W]`: the global-average-pooled features `[C, N]`, the tape and
    /// the input of every layer (for the backward pass of 1×1 convolutions).
    #[allow(clippy::type_complexity)]
    fn trunk(
        &mut self,
        x: Vec<T>,
        stats: &mut Vec<BatchStat>,
    ) -> Result<(Vec<T>, Vec<Tape<T>>, Vec<Vec<T>>), TrainError> {
        let spec = self.net.spec();
        let n = self.n;
        let mut x = x;
        let mut hw = (spec.input_height, spec.input_width);
        let mut tapes = Vec::new();
        let mut inputs = Vec::new();
        for layer in &spec.layers {
            let (next, tape) = match layer {
                Layer::Conv(l) => {
                    let (oh, ow) = (l.output_size(hw.0), l.output_size(hw.1));
                    let mut out = self.ws.take(l.out_channels * n * oh * ow);
                    let t = self.conv(l, &x, hw, &mut out, stats)?;
                    hw = (oh, ow);
                    (out, Tape::Conv(t))
                }
                Layer::MaxPool(p) => {
                    let channels = x.len() / (n * hw.0 * hw.1);
                    let (oh, ow) = (p.output_size(hw.0), p.output_size(hw.1));
                    let mut y = self.ws.take(channels * n * oh * ow);
                    let mut argmax = vec![0u32; if self.keep { y.len() } else { 0 }];
                    max_pool(&x, channels, n, hw, p, &mut y, &mut argmax);
                    let t = Tape::Pool {
                        channels,
                        in_len: n * hw.0 * hw.1,
                        argmax,
                    };
                    hw = (oh, ow);
                    (y, t)
                }
                Layer::Fire(f) => {
                    let m = n * hw.0 * hw.1;
                    let [sq, e1, e3] = f.convs();
                    let mut s = self.ws.take(f.squeeze * m);
                    let ts = self.conv(&sq, &x, hw, &mut s, stats)?;
                    let mut out = self.ws.take(2 * f.expand * m);
                    let (lo, hi) = out.split_at_mut(f.expand * m);
                    let t1 = self.conv(&e1, &s, hw, lo, stats)?;
                    let t3 = self.conv(&e3, &s, hw, hi, stats)?;
                    let squeezed = if self.keep {
                        s
                    } else {
                        self.ws.give(s);
                        Vec::new()
                    };
                    (
                        out,
                        Tape::Fire {
                            expand: f.expand,
                            convs: Box::new([ts, t1, t3]),
                            squeezed,
                        },
                    )
                }
                Layer::GlobalAvgPool => {
                    let plane = hw.0 * hw.1;
                    let channels = x.len() / (n * plane);
                    let f: Vec<T> = x
                        .par_chunks(n * plane)
                        .flat_map_iter(|row| {
                            row.chunks(plane)
                                .map(|p| c::<T>(sum_f64(p, |v| v.to_f64()) / plane as f64))
                        })
                        .collect();
                    tapes.push(Tape::Gap {
                        channels,
                        hw: plane,
                    });
                    self.ws.give(x);
                    inputs.push(Vec::new());
                    return Ok((f, tapes, inputs));
                }
                Layer::Flatten => {
                    // `[C, N·HW]` → `[C·HW, N]`: feature `c·HW + p` of image `b` is
                    // `x[c][b·HW + p]` (ONNX Flatten's order on NCHW).
                    let plane = hw.0 * hw.1;
                    let channels = x.len() / (n * plane);
                    let mut f = self.ws.take(x.len());
                    f.par_chunks_mut(n * plane)
                        .zip(x.par_chunks(n * plane))
                        .for_each(|(out, row)| {
                            for (b, img) in row.chunks(plane).enumerate() {
                                for (p, &v) in img.iter().enumerate() {
                                    out[p * n + b] = v;
                                }
                            }
                        });
                    tapes.push(Tape::Flatten {
                        channels,
                        hw: plane,
                    });
                    self.ws.give(x);
                    inputs.push(Vec::new());
                    return Ok((f, tapes, inputs));
                }
                Layer::Fc(_) => unreachable!("validated specs pool before any FC layer"),
            };
            // Backward passes read the input of 1×1 convolutions (their columns): of fire
            // modules and pointwise conv layers.
            let needed = match &tape {
                Tape::Conv(t) => t.pointwise(),
                Tape::Fire { .. } => true,
                Tape::Pool { .. } | Tape::Gap { .. } | Tape::Flatten { .. } => false,
            };
            tapes.push(tape);
            let prev = std::mem::replace(&mut x, next);
            if self.keep && needed {
                inputs.push(prev);
            } else {
                self.ws.give(prev);
                inputs.push(Vec::new());
            }
        }
        Err(TrainError::Config(
            "the spec has no pooling (global average or flatten)".into(),
        ))
    }

    fn fc(&self, f: &FcLayer, x: Vec<T>) -> Result<(Vec<T>, FcTape<T>), TrainError> {
        let n = self.n;
        let b = self.param_f64(&format!("{}.bias", f.name))?;
        let mut z = vec![c::<T>(0.0); f.out_features * n];
        self.weight_gemm(
            &f.name,
            (f.out_features, f.in_features),
            false,
            Mat::new(&x, f.in_features, n),
            c(0.0),
            &mut z,
        )?;
        for (row, &bv) in z.chunks_mut(n).zip(&b) {
            let bv: T = c(bv);
            for v in row {
                *v += bv;
            }
        }
        let (out, z) = if f.leaky_relu {
            let a: Vec<T> = z.iter().map(|&v| self.leaky.apply(v)).collect();
            (a, Some(z))
        } else {
            (z, None)
        };
        Ok((
            out,
            FcTape {
                layer: f.clone(),
                input: x,
                z,
            },
        ))
    }

    /// The layers after global pooling and the two heads, on features `[C, N]`: positions `[3, N]`,
    /// quaternions `[4, N]` and the tapes (descriptor FCs, then position, then rotation).
    #[allow(clippy::type_complexity)]
    fn head(&self, features: Vec<T>) -> Result<(Vec<T>, Vec<T>, Vec<FcTape<T>>), TrainError> {
        let spec = self.net.spec();
        let mut x = features;
        let mut tapes = Vec::new();
        let mut after_pool = false;
        for layer in &spec.layers {
            match layer {
                Layer::GlobalAvgPool | Layer::Flatten => after_pool = true,
                Layer::Fc(f) if after_pool => {
                    let (y, t) = self.fc(f, x)?;
                    tapes.push(t);
                    x = y;
                }
                _ => {}
            }
        }
        let (p, tp) = self.fc(&spec.position_head, x.clone())?;
        let (r, tr) = self.fc(&spec.rotation_head, x)?;
        tapes.push(tp);
        tapes.push(tr);
        Ok((p, r, tapes))
    }

    /// FC backward: `dy` `[out, N]` → input gradient `[in, N]`; weight and bias gradients into
    /// `grads`.
    fn fc_backward(
        &self,
        t: &FcTape<T>,
        mut dy: Vec<T>,
        grads: &mut Grads,
    ) -> Result<Vec<T>, TrainError> {
        let f = &t.layer;
        let n = self.n;
        if let Some(z) = &t.z {
            for (d, &zv) in dy.iter_mut().zip(z) {
                *d *= self.leaky.grad(zv);
            }
        }
        let db: Vec<T> = dy
            .chunks(n)
            .map(|row| c(sum_f64(row, |v| v.to_f64())))
            .collect();
        let (o, i) = (f.out_features, f.in_features);
        let mut dw = vec![c::<T>(0.0); o * i];
        gemm(
            Mat::new(&dy, o, n),
            Mat::new(&t.input, i, n).t(),
            c(0.0),
            &mut dw,
        );
        let mut dx = vec![c::<T>(0.0); i * n];
        self.weight_gemm(&f.name, (o, i), true, Mat::new(&dy, o, n), c(0.0), &mut dx)?;
        grads.insert(format!("{}.weight", f.name), tensor(dw, &[o, i])?);
        grads.insert(format!("{}.bias", f.name), tensor(db, &[o])?);
        Ok(dx)
    }

    /// Backward of the head tapes from the loss gradients `[3, N]`, `[4, N]`: the gradient of the
    /// features `[C, N]`.
    fn head_backward(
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

    /// Convolution + BatchNorm + LeakyReLU backward from `da` `[O, M]` for the convolution whose
    /// input was `x`: parameter gradients into `grads`, and the input gradient `[C, N·H·W]` added
    /// into `dx` when given (which holds zeros or another branch's contribution).
    fn conv_backward(
        &mut self,
        t: &ConvTape<T>,
        x: &[T],
        da: &[T],
        dx: Option<&mut [T]>,
        grads: &mut Grads,
    ) -> Result<(), TrainError> {
        let l = &t.layer;
        let name = &l.name;
        let (o, ck) = (l.out_channels, l.fan_in());
        let m = self.n * t.out_hw.0 * t.out_hw.1;
        let p = self.conv_params(name)?;
        let leaky = self.leaky;
        let mut dy = self.ws.take(o * m);
        let sums: Vec<(f64, f64, f64)> = dy
            .par_chunks_mut(m)
            .zip(t.y.par_chunks(m))
            .zip(da.par_chunks(m))
            .enumerate()
            .map(|(r, ((dyr, yr), dar))| {
                vectorized(|| {
                    let inv = t.inv_std[r];
                    // x̂ = (y − μ)/σ; z = γ x̂ + β = a y + b; dz = da · leaky'(z).
                    let (xa, xb): (T, T) = (c(inv), c(-t.mean[r] * inv));
                    let (za, zb): (T, T) = (
                        c(p.gamma[r] * inv),
                        c(p.beta[r] - p.gamma[r] * inv * t.mean[r]),
                    );
                    let (s1, s2) = sum2_f64(dar, yr, |a, y| {
                        let dz = a * leaky.grad(y * za + zb);
                        (dz.to_f64(), (dz * (y * xa + xb)).to_f64())
                    });
                    // dy = γ/σ · (dz − mean(dz) − x̂ · mean(dz · x̂)).
                    let k: T = c(p.gamma[r] * inv);
                    let (m1, m2): (T, T) = (c(s1 / m as f64), c(s2 / m as f64));
                    for ((d, &a), &y) in dyr.iter_mut().zip(dar).zip(yr) {
                        let dz = a * leaky.grad(y * za + zb);
                        *d = k * (dz - m1 - (y * xa + xb) * m2);
                    }
                    let s3 = sum_f64(dyr, |v| v.to_f64());
                    (s1, s2, s3)
                })
            })
            .collect();
        let dtype = self.net.dtype();
        let channel = |v: Vec<f64>| -> Result<Tensor, TrainError> {
            Ok(Tensor::from_vec(v, o, &Device::Cpu)?.to_dtype(dtype)?)
        };
        grads.insert(
            format!("{name}.bn.beta"),
            channel(sums.iter().map(|s| s.0).collect())?,
        );
        grads.insert(
            format!("{name}.bn.gamma"),
            channel(sums.iter().map(|s| s.1).collect())?,
        );
        grads.insert(
            format!("{name}.bias"),
            channel(sums.iter().map(|s| s.2).collect())?,
        );
        // dW = dY · colsᵀ, with both operands stored k-major ([M, O] and [M, C·k·k]): the layout
        // matrixmultiply needed for speed. The gemm kernels pack either layout, but taking the
        // row-major buffers directly measured no faster (docs/training.md), so the transposes stay.
        let mut dyt = self.ws.take(o * m);
        transpose_into(&dy, o, m, &mut dyt);
        let mut colst = self.ws.take(ck * m);
        transpose_into(if t.pointwise() { x } else { &t.cols }, ck, m, &mut colst);
        let mut dw = vec![c::<T>(0.0); o * ck];
        gemm(
            Mat::new(&dyt, m, o).t(),
            Mat::new(&colst, m, ck),
            c(0.0),
            &mut dw,
        );
        self.ws.give(dyt);
        self.ws.give(colst);
        grads.insert(
            format!("{name}.weight"),
            tensor(dw, &[o, l.in_channels, l.kernel, l.kernel])?,
        );
        if let Some(dx) = dx {
            let dyv = Mat::new(&dy, o, m);
            if t.pointwise() {
                self.weight_gemm(name, (o, ck), true, dyv, c(1.0), dx)?;
            } else {
                let mut dcols = self.ws.take(ck * m);
                self.weight_gemm(name, (o, ck), true, dyv, c(0.0), &mut dcols)?;
                col2im(&dcols, l, self.n, t.in_hw, t.out_hw, dx);
                self.ws.give(dcols);
            }
        }
        self.ws.give(dy);
        Ok(())
    }

    /// Trunk backward from the feature gradient `[C, N]`; `inputs[i]` is layer `i`'s input.
    fn trunk_backward(
        &mut self,
        tapes: &[Tape<T>],
        inputs: &[Vec<T>],
        dfeatures: Vec<T>,
        grads: &mut Grads,
    ) -> Result<(), TrainError> {
        let n = self.n;
        let mut d: Vec<T> = Vec::new();
        for (i, tape) in tapes.iter().enumerate().rev() {
            let need_dx = i > 0;
            let x = &inputs[i];
            let next = match tape {
                Tape::Gap { channels, hw } => {
                    let inv: T = c(1.0 / *hw as f64);
                    let mut dx = self.ws.take(channels * n * hw);
                    dx.par_chunks_mut(n * hw)
                        .zip(dfeatures.par_chunks(n))
                        .for_each(|(row, df)| {
                            for (plane, &g) in row.chunks_mut(*hw).zip(df) {
                                plane.fill(g * inv);
                            }
                        });
                    dx
                }
                Tape::Flatten { channels, hw } => {
                    let mut dx = self.ws.take(channels * n * hw);
                    dx.par_chunks_mut(n * hw)
                        .zip(dfeatures.par_chunks(n * hw))
                        .for_each(|(row, df)| {
                            for (b, img) in row.chunks_mut(*hw).enumerate() {
                                for (p, v) in img.iter_mut().enumerate() {
                                    *v = df[p * n + b];
                                }
                            }
                        });
                    dx
                }
                Tape::Pool {
                    channels,
                    in_len,
                    argmax,
                } => {
                    let mut dx = self.ws.zeroed(channels * in_len);
                    let out_len = argmax.len() / channels;
                    dx.par_chunks_mut(*in_len)
                        .zip(d.par_chunks(out_len))
                        .zip(argmax.par_chunks(out_len))
                        .for_each(|((dxr, dyr), ar)| {
                            for (&g, &a) in dyr.iter().zip(ar) {
                                dxr[a as usize] += g;
                            }
                        });
                    dx
                }
                Tape::Conv(t) => {
                    let mut dx = if need_dx {
                        self.ws.zeroed(x.len())
                    } else {
                        Vec::new()
                    };
                    self.conv_backward(t, x, &d, need_dx.then_some(dx.as_mut_slice()), grads)?;
                    dx
                }
                Tape::Fire {
                    expand,
                    convs,
                    squeezed,
                } => {
                    let m = n * convs[1].out_hw.0 * convs[1].out_hw.1;
                    let (lo, hi) = d.split_at(expand * m);
                    let mut ds = self.ws.zeroed(squeezed.len());
                    self.conv_backward(&convs[1], squeezed, lo, Some(&mut ds), grads)?;
                    self.conv_backward(&convs[2], squeezed, hi, Some(&mut ds), grads)?;
                    let mut dx = if need_dx {
                        self.ws.zeroed(x.len())
                    } else {
                        Vec::new()
                    };
                    self.conv_backward(
                        &convs[0],
                        x,
                        &ds,
                        need_dx.then_some(dx.as_mut_slice()),
                        grads,
                    )?;
                    self.ws.give(ds);
                    dx
                }
            };
            let done = std::mem::replace(&mut d, next);
            self.ws.give(done);
        }
        self.ws.give(d);
        Ok(())
    }

    /// Returns the tape's buffers to the workspace.
    fn recycle(&mut self, tapes: Vec<Tape<T>>, inputs: Vec<Vec<T>>) {
        for v in inputs {
            self.ws.give(v);
        }
        for t in tapes {
            match t {
                Tape::Conv(ct) => self.recycle_conv(ct),
                Tape::Fire {
                    convs, squeezed, ..
                } => {
                    self.ws.give(squeezed);
                    let [a, b, c] = *convs;
                    for ct in [a, b, c] {
                        self.recycle_conv(ct);
                    }
                }
                Tape::Pool { .. } | Tape::Gap { .. } | Tape::Flatten { .. } => {}
            }
        }
    }

    fn recycle_conv(&mut self, t: ConvTape<T>) {
        self.ws.give(t.cols);
        self.ws.give(t.y);
    }
}

/// The output columns `[lo, hi)` of a row whose input column `ox·s + kx − p` lies in `[0, w)`.
fn valid_columns(w: usize, ow: usize, kx: usize, s: usize, p: usize) -> (usize, usize) {
    let lo = p.saturating_sub(kx).div_ceil(s).min(ow);
    let hi = if w + p > kx {
        ((w + p - kx - 1) / s + 1).min(ow)
    } else {
        0
    };
    (lo, hi.max(lo))
}

/// im2col of `x` `[C, N·H·W]` for convolution `l` into `cols` `[C·k·k, N·OH·OW]` (every element
/// written), rows in the weight's `(c, ky, kx)` order, zero outside the input.
fn im2col<T: Real>(x: &[T], l: &ConvLayer, n: usize, (h, w): (usize, usize), cols: &mut [T]) {
    let (k, s, p) = (l.kernel, l.stride, l.pad);
    let (oh, ow) = (l.output_size(h), l.output_size(w));
    let m = n * oh * ow;
    debug_assert_eq!(cols.len(), l.in_channels * k * k * m);
    let zero: T = c(0.0);
    cols.par_chunks_mut(m).enumerate().for_each(|(r, row)| {
        vectorized(|| {
            let (ci, ky, kx) = (r / (k * k), (r / k) % k, r % k);
            let plane = &x[ci * n * h * w..(ci + 1) * n * h * w];
            let (lo, hi) = valid_columns(w, ow, kx, s, p);
            for b in 0..n {
                for oy in 0..oh {
                    let iy = oy * s + ky;
                    let dst = &mut row[(b * oh + oy) * ow..][..ow];
                    if iy < p || iy - p >= h {
                        dst.fill(zero);
                        continue;
                    }
                    let src = &plane[(b * h + iy - p) * w..][..w];
                    dst[..lo].fill(zero);
                    dst[hi..].fill(zero);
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
        })
    });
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
            vectorized(|| {
                for ky in 0..k {
                    for kx in 0..k {
                        let row = &dcols[((ci * k + ky) * k + kx) * m..][..m];
                        let (lo, hi) = valid_columns(w, ow, kx, s, p);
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
                                    for (d, &g) in
                                        dst[off..off + hi - lo].iter_mut().zip(&src[lo..hi])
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
            })
        });
}

/// Ceil-mode max pooling of `x` `[C, N·H·W]` into `y` `[C, N·OH·OW]` and, when `arg` is not
/// empty, the index of each maximum within its input row (the first one in row-major window order
/// on ties).
fn max_pool<T: Real>(
    x: &[T],
    channels: usize,
    n: usize,
    (h, w): (usize, usize),
    p: &MaxPoolLayer,
    y: &mut [T],
    arg: &mut [u32],
) {
    let (oh, ow) = (p.output_size(h), p.output_size(w));
    let out_len = n * oh * ow;
    debug_assert_eq!(y.len(), channels * out_len);
    let geometry = PoolGeometry {
        n,
        h,
        w,
        oh,
        ow,
        k: p.kernel,
        s: p.stride,
    };
    if arg.is_empty() {
        y.par_chunks_mut(out_len)
            .zip(x.par_chunks(n * h * w))
            .for_each(|(yr, xr)| vectorized(|| pool_plane::<T, false>(&geometry, xr, yr, &mut [])));
    } else {
        y.par_chunks_mut(out_len)
            .zip(arg.par_chunks_mut(out_len))
            .zip(x.par_chunks(n * h * w))
            .for_each(|((yr, ar), xr)| vectorized(|| pool_plane::<T, true>(&geometry, xr, yr, ar)));
    }
}

/// The shape of one max pooling: batch, input and output size, window and stride.
struct PoolGeometry {
    n: usize,
    h: usize,
    w: usize,
    oh: usize,
    ow: usize,
    k: usize,
    s: usize,
}

/// Max pooling of one channel's planes `xr` `[N·H·W]` into `yr` `[N·OH·OW]` (and the argmax into
/// `ar` when `KEEP`). Per output row, a vertical pass over the window's input rows keeps each
/// column's maximum and the first row holding it (contiguous, so it vectorizes), then each output
/// takes the best of its window's columns, preferring the lower row on equal values: the first
/// maximum in row-major window order, as visiting the window element by element would find.
fn pool_plane<T: Real, const KEEP: bool>(g: &PoolGeometry, xr: &[T], yr: &mut [T], ar: &mut [u32]) {
    let (h, w, k, s) = (g.h, g.w, g.k, g.s);
    let mut vmax: Vec<T> = vec![c(0.0); w];
    let mut vrow = vec![0u32; if KEEP { w } else { 0 }];
    for b in 0..g.n {
        for oy in 0..g.oh {
            let (y0, y1) = (oy * s, (oy * s + k).min(h));
            vmax.copy_from_slice(&xr[(b * h + y0) * w..][..w]);
            if KEEP {
                vrow.fill(y0 as u32);
            }
            for iy in y0 + 1..y1 {
                let row = &xr[(b * h + iy) * w..][..w];
                if KEEP {
                    for ((m, r), &v) in vmax.iter_mut().zip(vrow.iter_mut()).zip(row) {
                        let gt = v > *m;
                        *m = if gt { v } else { *m };
                        *r = if gt { iy as u32 } else { *r };
                    }
                } else {
                    for (m, &v) in vmax.iter_mut().zip(row) {
                        *m = if v > *m { v } else { *m };
                    }
                }
            }
            let o = (b * g.oh + oy) * g.ow;
            for (ox, out) in yr[o..o + g.ow].iter_mut().enumerate() {
                let (x0, x1) = (ox * s, (ox * s + k).min(w));
                let mut best = vmax[x0];
                if KEEP {
                    let (mut row, mut col) = (vrow[x0], x0);
                    for ix in x0 + 1..x1 {
                        let (v, r) = (vmax[ix], vrow[ix]);
                        let better = v > best || (v == best && r < row);
                        best = if better { v } else { best };
                        row = if better { r } else { row };
                        col = if better { ix } else { col };
                    }
                    ar[o + ox] = ((b * h + row as usize) * w + col) as u32;
                } else {
                    for &v in &vmax[x0 + 1..x1] {
                        best = if v > best { v } else { best };
                    }
                }
                *out = best;
            }
        }
    }
}

/// `[N, C, H·W]` (batch first, as images are stored) → `[C, N·H·W]` into `out`.
fn channel_major<T: Real>(x: &[T], n: usize, channels: usize, plane: usize, out: &mut [T]) {
    out.par_chunks_mut(n * plane)
        .enumerate()
        .for_each(|(ci, row)| {
            for b in 0..n {
                row[b * plane..(b + 1) * plane]
                    .copy_from_slice(&x[(b * channels + ci) * plane..][..plane]);
            }
        });
}

/// `src` `[r, cols]` → `dst` `[cols, r]`, in blocks of 64 destination rows (parallel).
fn transpose_into<T: Real>(src: &[T], r: usize, cols: usize, dst: &mut [T]) {
    const B: usize = 64;
    debug_assert_eq!(src.len(), r * cols);
    debug_assert_eq!(dst.len(), r * cols);
    dst.par_chunks_mut(B * r.max(1))
        .enumerate()
        .for_each(|(blk, out)| {
            let j0 = blk * B;
            let width = out.len() / r.max(1);
            vectorized(|| {
                for i in 0..r {
                    let row = &src[i * cols + j0..i * cols + j0 + width];
                    for (jj, &v) in row.iter().enumerate() {
                        out[jj * r + i] = v;
                    }
                }
            })
        });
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
    weights: impl Into<LossWeights>,
) -> (f64, Vec<T>, Vec<T>) {
    let (loss, dpos, drot, _) = posenet_loss_terms_grad(
        position,
        rotation,
        position_gt,
        rotation_gt,
        n,
        weights.into(),
    );
    (loss, dpos, drot)
}

/// [`posenet_loss_grad`] with per-term weights; also returns the two unweighted mean terms
/// `[mean ‖x − x̂‖, mean ‖q − q̂/‖q̂‖‖]`. A `rotation` of `6 · N` values is the columns head's
/// `[6, N]`: its term is [`columns_term_grad`]'s (labels stay quaternions).
pub fn posenet_loss_terms_grad<T: Real>(
    position: &[T],
    rotation: &[T],
    position_gt: &[T],
    rotation_gt: &[T],
    n: usize,
    weights: LossWeights,
) -> (f64, Vec<T>, Vec<T>, [f64; 2]) {
    let (wx, beta) = (weights.position, weights.rotation);
    let mut terms = [0.0; 2];
    let mut loss = 0.0;
    let mut dpos = vec![c::<T>(0.0); 3 * n];
    let width = rotation.len() / n.max(1);
    let mut drot = vec![c::<T>(0.0); width * n];
    let inv_n = 1.0 / n as f64;
    for b in 0..n {
        let d: [f64; 3] =
            std::array::from_fn(|i| position[i * n + b].to_f64() - position_gt[b * 3 + i].to_f64());
        let lp = (d.iter().map(|v| v * v).sum::<f64>() + NORM_EPSILON).sqrt();
        for i in 0..3 {
            dpos[i * n + b] = c(wx * d[i] / lp * inv_n);
        }
        terms[0] += lp * inv_n;
        if width == RotationOutput::Columns.width() {
            let r: [f64; 6] = std::array::from_fn(|i| rotation[i * n + b].to_f64());
            let gt: [f64; 4] = std::array::from_fn(|i| rotation_gt[b * 4 + i].to_f64());
            let (lq, g) = columns_term_grad(r, gt);
            loss += (wx * lp + beta * lq) * inv_n;
            terms[1] += lq * inv_n;
            for k in 0..6 {
                drot[k * n + b] = c(beta * g[k] * inv_n);
            }
            continue;
        }
        let q: [f64; 4] = std::array::from_fn(|i| rotation[i * n + b].to_f64());
        let s = (q.iter().map(|v| v * v).sum::<f64>() + NORM_EPSILON).sqrt();
        let e: [f64; 4] = std::array::from_fn(|i| rotation_gt[b * 4 + i].to_f64() - q[i] / s);
        let lq = (e.iter().map(|v| v * v).sum::<f64>() + NORM_EPSILON).sqrt();
        loss += (wx * lp + beta * lq) * inv_n;
        terms[1] += lq * inv_n;
        // ∂L/∂(q/s) = −β e / lq / N; ∂(q/s)_j/∂q_k = δ_jk / s − q_j q_k / s³.
        let g: [f64; 4] = std::array::from_fn(|i| -beta * e[i] / lq * inv_n);
        let qg: f64 = (0..4).map(|i| q[i] * g[i]).sum();
        for k in 0..4 {
            drot[k * n + b] = c(g[k] / s - qg * q[k] / (s * s * s));
        }
    }
    (loss, dpos, drot, terms)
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

fn check_features<T: Real>(net: &Net, features: usize, n: usize) -> Result<(), TrainError> {
    if net.dtype() != T::DTYPE || n == 0 || features != n * net.spec().pooled_features() {
        return Err(TrainError::Config(format!(
            "{features} {:?} values are not {n} feature vectors of {} for a {:?} network",
            T::DTYPE,
            net.spec().pooled_features(),
            net.dtype()
        )));
    }
    Ok(())
}

fn input<T: Real>(net: &Net, images: &[T], n: usize, ws: &mut Workspace<T>) -> Vec<T> {
    let s = net.spec();
    let plane = s.input_width * s.input_height;
    let mut x = ws.take(images.len());
    channel_major(images, n, 3, plane, &mut x);
    x
}

/// The forward pass on `n` images `[N, 3, H, W]` (row-major) with BatchNorm in `mode`.
pub fn forward<T: Real>(
    net: &Net,
    images: &[T],
    n: usize,
    mode: BnMode,
) -> Result<NativeForward<T>, TrainError> {
    forward_with(&mut Workspace::new(), net, images, n, mode)
}

/// [`forward`] with buffers from `ws`.
pub fn forward_with<T: Real>(
    ws: &mut Workspace<T>,
    net: &Net,
    images: &[T],
    n: usize,
    mode: BnMode,
) -> Result<NativeForward<T>, TrainError> {
    check::<T>(net, images.len(), n)?;
    let x = input(net, images, n, ws);
    let mut e = Engine::new(net, n, mode, false, ws);
    let mut batch_stats = Vec::new();
    let (features, tapes, inputs) = e.trunk(x, &mut batch_stats)?;
    e.recycle(tapes, inputs);
    let (p, r, _) = e.head(features)?;
    Ok(NativeForward {
        position: transpose(&p, 3, n),
        rotation: transpose(&r, r.len() / n, n),
        batch_stats,
    })
}

/// The trunk in inference mode on `n` images: the features `[N, C]` head-only training caches.
pub fn trunk_features<T: Real>(net: &Net, images: &[T], n: usize) -> Result<Tensor, TrainError> {
    trunk_features_with(&mut Workspace::new(), net, images, n)
}

/// [`trunk_features`] with buffers from `ws`.
pub fn trunk_features_with<T: Real>(
    ws: &mut Workspace<T>,
    net: &Net,
    images: &[T],
    n: usize,
) -> Result<Tensor, TrainError> {
    check::<T>(net, images.len(), n)?;
    let x = input(net, images, n, ws);
    let mut e = Engine::new(net, n, BnMode::Inference, false, ws);
    let (f, tapes, inputs) = e.trunk(x, &mut Vec::new())?;
    e.recycle(tapes, inputs);
    let channels = f.len() / n;
    tensor(transpose(&f, channels, n), &[n, channels])
}

/// The head layers on cached features `[N, C]` (row-major): positions `[N, 3]`, quaternions
/// `[N, 4]`.
pub fn head_forward<T: Real>(
    net: &Net,
    features: &[T],
    n: usize,
) -> Result<(Vec<T>, Vec<T>), TrainError> {
    check_features::<T>(net, features.len(), n)?;
    let mut ws = Workspace::new();
    let e = Engine::new(net, n, BnMode::Inference, false, &mut ws);
    let channels = features.len() / n;
    let (p, r, _) = e.head(transpose(features, n, channels))?;
    Ok((transpose(&p, 3, n), transpose(&r, r.len() / n, n)))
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
    weights: impl Into<LossWeights>,
) -> Result<NativeStep, TrainError> {
    train_step_with(
        &mut Workspace::new(),
        net,
        images,
        n,
        position_gt,
        rotation_gt,
        weights,
    )
}

/// [`train_step`] with buffers from `ws` (keep one workspace for a whole run).
pub fn train_step_with<T: Real>(
    ws: &mut Workspace<T>,
    net: &Net,
    images: &[T],
    n: usize,
    position_gt: &[T],
    rotation_gt: &[T],
    weights: impl Into<LossWeights>,
) -> Result<NativeStep, TrainError> {
    check::<T>(net, images.len(), n)?;
    if position_gt.len() != 3 * n || rotation_gt.len() != 4 * n {
        return Err(TrainError::Config(format!(
            "labels for {n} images must be [{n}, 3] and [{n}, 4]"
        )));
    }
    let x = input(net, images, n, ws);
    let mut e = Engine::new(net, n, BnMode::Train, true, ws);
    let mut batch_stats = Vec::new();
    let (features, tapes, inputs) = e.trunk(x, &mut batch_stats)?;
    let (p, r, heads) = e.head(features)?;
    let (loss, dp, dr, terms) =
        posenet_loss_terms_grad(&p, &r, position_gt, rotation_gt, n, weights.into());
    let mut grads = Grads::new();
    let df = e.head_backward(&heads, dp, dr, &mut grads)?;
    e.trunk_backward(&tapes, &inputs, df, &mut grads)?;
    e.recycle(tapes, inputs);
    Ok(NativeStep {
        loss,
        terms,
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
    weights: impl Into<LossWeights>,
) -> Result<NativeStep, TrainError> {
    check_features::<T>(net, features.len(), n)?;
    let mut ws = Workspace::new();
    let e = Engine::new(net, n, BnMode::Inference, true, &mut ws);
    let channels = features.len() / n;
    let (p, r, heads) = e.head(transpose(features, n, channels))?;
    let (loss, dp, dr, terms) =
        posenet_loss_terms_grad(&p, &r, position_gt, rotation_gt, n, weights.into());
    let mut grads = Grads::new();
    e.head_backward(&heads, dp, dr, &mut grads)?;
    Ok(NativeStep {
        loss,
        terms,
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
            (1, 3, 1, 2, 2, 3),
        ] {
            let l = layer(ch, k, s, p);
            let n = 2;
            let x: Vec<f64> = (0..ch * n * h * w)
                .map(|i| ((i * 37) % 19) as f64 - 9.0)
                .collect();
            let reference = reference_im2col(&x, &l, n, h, w);
            // A stale buffer: every element must be written.
            let mut cols = vec![f64::NAN; reference.len()];
            im2col(&x, &l, n, (h, w), &mut cols);
            assert_eq!(cols, reference, "{ch} {k} {s} {p}");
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
        // Windows of 3 with stride 2 and 2 with stride 2, on sizes that leave a short last
        // window (ceil mode); values from a few levels, so most windows hold ties.
        for (kernel, stride, h, w, levels) in [(3, 2, 6, 8, 101), (3, 2, 7, 9, 3), (2, 2, 5, 5, 2)]
        {
            let p = MaxPoolLayer {
                name: "p".into(),
                kernel,
                stride,
            };
            let n = 2;
            let x: Vec<f32> = (0..2 * n * h * w)
                .map(|i| ((i * 7919) % levels) as f32)
                .collect();
            let (oh, ow) = (p.output_size(h), p.output_size(w));
            assert_eq!(oh, (h - kernel).div_ceil(stride) + 1);
            let mut y = vec![f32::NAN; 2 * n * oh * ow];
            let mut arg = vec![u32::MAX; y.len()];
            max_pool(&x, 2, n, (h, w), &p, &mut y, &mut arg);
            let mut y2 = vec![f32::NAN; y.len()];
            max_pool(&x, 2, n, (h, w), &p, &mut y2, &mut []);
            assert_eq!(y, y2);
            for ci in 0..2 {
                for b in 0..n {
                    for oy in 0..oh {
                        for ox in 0..ow {
                            // The window element by element in row-major order: the first maximum.
                            let (mut m, mut at) = (f32::NEG_INFINITY, usize::MAX);
                            for iy in oy * stride..(oy * stride + kernel).min(h) {
                                for ix in ox * stride..(ox * stride + kernel).min(w) {
                                    let i = (b * h + iy) * w + ix;
                                    if x[ci * n * h * w + i] > m {
                                        (m, at) = (x[ci * n * h * w + i], i);
                                    }
                                }
                            }
                            let o = ci * n * oh * ow + (b * oh + oy) * ow + ox;
                            assert_eq!(y[o], m);
                            assert_eq!(
                                arg[o] as usize, at,
                                "{kernel}/{stride} {h}x{w} ({oy}, {ox})"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn transpose_into_transposes() {
        for (r, cols) in [(3, 200), (64, 65), (1, 7), (130, 3)] {
            let src: Vec<f32> = (0..r * cols).map(|i| i as f32).collect();
            let mut dst = vec![f32::NAN; r * cols];
            transpose_into(&src, r, cols, &mut dst);
            for i in 0..r {
                for j in 0..cols {
                    assert_eq!(dst[j * r + i], src[i * cols + j]);
                }
            }
        }
    }

    #[test]
    fn the_threaded_products_match_a_direct_product() {
        // Shapes that take each path of `gemm`: one threaded call, the split inner dimension, row
        // blocks and a single call; with transposed operands and beta = 0 and 1.
        for (m, k, n, ta, tb) in [
            (5, 70, 3000, false, false),
            (6, 9000, 5, false, true),
            (300, 20, 40, true, false),
            (4, 5, 6, true, true),
        ] {
            let a: Vec<f64> = (0..m * k).map(|i| ((i * 13) % 17) as f64 - 8.0).collect();
            let b: Vec<f64> = (0..k * n).map(|i| ((i * 7) % 11) as f64 - 5.0).collect();
            let am = if ta {
                Mat::new(&a, k, m).t()
            } else {
                Mat::new(&a, m, k)
            };
            let bm = if tb {
                Mat::new(&b, n, k).t()
            } else {
                Mat::new(&b, k, n)
            };
            let at = |i: usize, j: usize| if ta { a[j * m + i] } else { a[i * k + j] };
            let bt = |i: usize, j: usize| if tb { b[j * k + i] } else { b[i * n + j] };
            for beta in [0.0, 1.0] {
                let init: Vec<f64> = (0..m * n).map(|i| (i % 5) as f64).collect();
                let mut out = if beta == 0.0 {
                    vec![f64::NAN; m * n]
                } else {
                    init.clone()
                };
                gemm(am, bm, beta, &mut out);
                for i in 0..m {
                    for j in 0..n {
                        let direct: f64 = (0..k).map(|l| at(i, l) * bt(l, j)).sum::<f64>()
                            + beta * init[i * n + j];
                        assert_eq!(out[i * n + j], direct, "{m}x{k}x{n} ({i}, {j})");
                    }
                }
            }
        }
    }

    /// Checks `grad`, the gradient of `loss` at `x`, against central differences (`what` names
    /// the outputs in the message).
    fn gradient_matches_finite_differences(
        what: &str,
        x: &[f64],
        grad: &[f64],
        loss: impl Fn(&[f64]) -> f64,
    ) {
        let h = 1e-6;
        for (i, &g) in grad.iter().enumerate() {
            let (mut a, mut b) = (x.to_vec(), x.to_vec());
            a[i] += h;
            b[i] -= h;
            let fd = (loss(&a) - loss(&b)) / (2.0 * h);
            assert!((fd - g).abs() < 1e-6, "{what} {i}: {g} vs {fd}");
        }
    }

    #[test]
    fn the_columns_loss_gradient_matches_finite_differences_and_its_value_the_angle() {
        let n = 3;
        let p = [0.3, -0.2, 0.5, -1.0, 0.4, 0.1, 0.0, 0.2, -0.3]; // [3, N]
        #[rustfmt::skip]
        let r = [ // [6, N]
            0.9, -0.1, 0.3,
            0.2, 0.8, -0.6,
            0.1, 0.3, 0.2,
            -0.5, 0.2, 0.7,
            -0.3, 0.1, 0.5,
            0.7, -0.9, 0.1,
        ];
        let pg = [0.1, 0.2, 0.3, -0.4, 0.0, 0.5, 0.2, 0.2, 0.2]; // [N, 3]
        // The second label is a half turn (w = 0), where a hemisphere cuts quaternion labels.
        let rg = [0.5, 0.5, 0.5, 0.5, 0.0, 0.6, 0.0, 0.8, 1.0, 0.0, 0.0, 0.0]; // [N, 4]
        let beta = 3.0;
        let (l, _, dr) = posenet_loss_grad(&p, &r, &pg, &rg, n, beta);
        assert_eq!(dr.len(), 6 * n);
        gradient_matches_finite_differences("rotation", &r, &dr, |r| {
            posenet_loss_grad(&p, r, &pg, &rg, n, beta).0
        });
        // The rotation term is sin(θ/2) of the angle θ between the label and the rotation the
        // columns give (an independent route: geom's Gram–Schmidt and quaternion angle).
        let (_, _, _, terms) = posenet_loss_terms_grad(&p, &r, &pg, &rg, n, LossWeights::from(1.0));
        let mut mean = 0.0;
        for b in 0..n {
            let col = |k: usize| [0, 1, 2].map(|i| r[(3 * k + i) * n + b]);
            let est = squeezepose_geom::rotation_from_columns(col(0), col(1)).unwrap();
            let gt = nalgebra::UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
                rg[4 * b],
                rg[4 * b + 1],
                rg[4 * b + 2],
                rg[4 * b + 3],
            ));
            mean += (est.angle_to(&gt) / 2.0).sin() / n as f64;
        }
        assert!((terms[1] - mean).abs() < 1e-6, "{} vs {mean}", terms[1]);
        // −q is the same rotation, so the same loss.
        let flipped: Vec<f64> = rg.iter().map(|v| -v).collect();
        let (lf, _, _) = posenet_loss_grad(&p, &r, &pg, &flipped, n, beta);
        assert!((lf - l).abs() < 1e-12);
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
        gradient_matches_finite_differences("position", &p, &dp, |p| {
            posenet_loss_grad(p, &r, &pg, &rg, n, beta).0
        });
        gradient_matches_finite_differences("rotation", &r, &dr, |r| {
            posenet_loss_grad(&p, r, &pg, &rg, n, beta).0
        });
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
        // Per-term weights (the learned weighting's): position scaled, terms unweighted.
        let w = LossWeights {
            position: 0.7,
            rotation: 3.0,
        };
        let (lw, dpw, _, terms) = posenet_loss_terms_grad(&p, &r, &pg, &rg, n, w);
        let (_, dp1, _, _) = posenet_loss_terms_grad(&p, &r, &pg, &rg, n, LossWeights::from(0.0));
        for (a, b) in dpw.iter().zip(&dp1) {
            assert!((a - 0.7 * b).abs() < 1e-12);
        }
        assert!((lw - (0.7 * terms[0] + 3.0 * terms[1])).abs() < 1e-12);
        let lx = |b: usize| {
            crate::loss::posenet_loss_one(
                [p[b], p[n + b], p[2 * n + b]],
                [1.0, 0.0, 0.0, 0.0],
                [pg[3 * b], pg[3 * b + 1], pg[3 * b + 2]],
                [1.0, 0.0, 0.0, 0.0],
                0.0,
            )
        };
        assert!((terms[0] - (lx(0) + lx(1)) / 2.0).abs() < 1e-5);
    }
}
