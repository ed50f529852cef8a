//! Adam / AdamW (decoupled weight decay) and the learning-rate schedule.
//!
//! Written here rather than taken from `candle-nn` so the moment estimates can be checkpointed and
//! restored exactly (resumed training gives the same weights as uninterrupted training).

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor, Var, WithDType};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Adam hyper-parameters.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AdamConfig {
    /// First-moment decay.
    pub beta1: f64,
    /// Second-moment decay.
    pub beta2: f64,
    /// Denominator epsilon.
    pub eps: f64,
    /// Decoupled weight decay (AdamW); 0 gives plain Adam.
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// The optimizer state: step count and per-parameter moments.
#[derive(Debug)]
pub struct Adam {
    /// Hyper-parameters.
    pub config: AdamConfig,
    /// Steps taken.
    pub t: u64,
    /// First moments by parameter name.
    pub m: BTreeMap<String, Tensor>,
    /// Second moments by parameter name.
    pub v: BTreeMap<String, Tensor>,
}

impl Adam {
    /// A fresh optimizer.
    pub fn new(config: AdamConfig) -> Self {
        Self {
            config,
            t: 0,
            m: BTreeMap::new(),
            v: BTreeMap::new(),
        }
    }

    /// One update of `vars` from candle autograd's `grads` at learning rate `lr` (see
    /// [`Adam::step_named`]).
    pub fn step(
        &mut self,
        vars: &[(String, Var)],
        grads: &GradStore,
        lr: f64,
    ) -> candle_core::Result<()> {
        let named: BTreeMap<String, Tensor> = vars
            .iter()
            .filter_map(|(name, var)| Some((name.clone(), grads.get(var.as_tensor())?.clone())))
            .collect();
        self.step_named(vars, &named, lr)
    }

    /// One update of `vars` from gradients by parameter name (either engine's) at learning rate
    /// `lr`. Variables without a gradient are left alone.
    pub fn step_named(
        &mut self,
        vars: &[(String, Var)],
        grads: &BTreeMap<String, Tensor>,
        lr: f64,
    ) -> candle_core::Result<()> {
        self.t += 1;
        let AdamConfig {
            beta1,
            beta2,
            eps,
            weight_decay,
        } = self.config;
        let bc1 = 1.0 - beta1.powi(self.t as i32);
        let bc2 = 1.0 - beta2.powi(self.t as i32);
        for (name, var) in vars {
            let Some(g) = grads.get(name) else {
                continue;
            };
            let w = var.as_tensor();
            let g = g.reshape(w.shape())?;
            if !w.device().is_cpu() {
                // GPU tensors: the same update in candle ops.
                let m = match self.m.get(name) {
                    Some(m) => (m.affine(beta1, 0.0)? + g.affine(1.0 - beta1, 0.0)?)?,
                    None => g.affine(1.0 - beta1, 0.0)?,
                };
                let g2 = g.sqr()?;
                let v = match self.v.get(name) {
                    Some(v) => (v.affine(beta2, 0.0)? + g2.affine(1.0 - beta2, 0.0)?)?,
                    None => g2.affine(1.0 - beta2, 0.0)?,
                };
                let denom = v.affine(1.0 / bc2, 0.0)?.sqrt()?.affine(1.0, eps)?;
                let update = m.affine(lr / bc1, 0.0)?.div(&denom)?;
                let mut next = (w - update)?;
                if weight_decay > 0.0 {
                    next = (next - w.affine(lr * weight_decay, 0.0)?)?;
                }
                var.set(&next)?;
                self.m.insert(name.clone(), m);
                self.v.insert(name.clone(), v);
                continue;
            }
            let h = Hyper {
                beta1,
                beta2,
                eps,
                step: lr / bc1,
                inv_bc2: 1.0 / bc2,
                decay: lr * weight_decay,
            };
            let (next, m, v) = match w.dtype() {
                DType::F32 => update::<f32>(w, &g, self.m.get(name), self.v.get(name), h)?,
                DType::F64 => update::<f64>(w, &g, self.m.get(name), self.v.get(name), h)?,
                other => {
                    return Err(candle_core::Error::Msg(format!(
                        "Adam: unsupported dtype {other:?}"
                    )));
                }
            };
            var.set(&next)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }
}

#[derive(Clone, Copy)]
struct Hyper {
    beta1: f64,
    beta2: f64,
    eps: f64,
    /// `lr / (1 − β1^t)`.
    step: f64,
    /// `1 / (1 − β2^t)`.
    inv_bc2: f64,
    /// `lr · weight_decay`.
    decay: f64,
}

/// One element-wise Adam update on the CPU, in `T`, as the candle-op formulation computes it:
/// `m = β1 m + (1 − β1) g`, `v = β2 v + (1 − β2) g²`, `w −= (lr / bc1) m / (sqrt(v / bc2) + ε)`,
/// then `w −= lr · wd · w_old`.
/// Elements of one parallel chunk of the Adam update.
const UPDATE_CHUNK: usize = 1 << 14;

fn update<T: WithDType>(
    w: &Tensor,
    g: &Tensor,
    m: Option<&Tensor>,
    v: Option<&Tensor>,
    h: Hyper,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let flat = |t: &Tensor| -> candle_core::Result<Vec<T>> { t.flatten_all()?.to_vec1::<T>() };
    let wv = flat(w)?;
    let gv = flat(g)?;
    let zeros = || vec![T::from_f64(0.0); wv.len()];
    let mv = match m {
        Some(m) => flat(m)?,
        None => zeros(),
    };
    let vv = match v {
        Some(v) => flat(v)?,
        None => zeros(),
    };
    let c = T::from_f64;
    let (b1, b1c, b2, b2c) = (c(h.beta1), c(1.0 - h.beta1), c(h.beta2), c(1.0 - h.beta2));
    let (step, inv_bc2, eps, decay) = (c(h.step), c(h.inv_bc2), c(h.eps), c(h.decay));
    // Element-wise, so the chunks (in parallel) give the same numbers as one pass whatever the
    // thread count.
    let mut next = vec![c(0.0); wv.len()];
    let mut m_out = vec![c(0.0); wv.len()];
    let mut v_out = vec![c(0.0); wv.len()];
    let update_chunk = |k: usize, (next, (m_out, v_out)): (&mut [T], (&mut [T], &mut [T]))| {
        let at = k * UPDATE_CHUNK;
        for (i, (x, (m, v))) in next
            .iter_mut()
            .zip(m_out.iter_mut().zip(v_out.iter_mut()))
            .enumerate()
        {
            let (w, g) = (wv[at + i], gv[at + i]);
            *m = mv[at + i] * b1 + g * b1c;
            *v = vv[at + i] * b2 + g * g * b2c;
            let denom = T::from_f64((*v * inv_bc2).to_f64().sqrt()) + eps;
            *x = w - *m * step / denom;
            if h.decay > 0.0 {
                *x -= w * decay;
            }
        }
    };
    next.par_chunks_mut(UPDATE_CHUNK)
        .zip(
            m_out
                .par_chunks_mut(UPDATE_CHUNK)
                .zip(v_out.par_chunks_mut(UPDATE_CHUNK)),
        )
        .enumerate()
        .for_each(|(k, c)| squeezepose_kernels::vectorized(|| update_chunk(k, c)));
    let shape = w.shape();
    Ok((
        Tensor::from_vec(next, shape, w.device())?,
        Tensor::from_vec(m_out, shape, w.device())?,
        Tensor::from_vec(v_out, shape, w.device())?,
    ))
}

/// How the learning rate changes over training.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum LrSchedule {
    /// The base rate throughout.
    Constant,
    /// Linear warm-up over `warmup_epochs`, then cosine decay to `final_fraction` of the base rate at
    /// the last epoch.
    Cosine {
        /// Epochs of linear warm-up from 0.
        warmup_epochs: f64,
        /// Final rate as a fraction of the base rate.
        final_fraction: f64,
    },
    /// Multiply by `gamma` every `every` epochs (PoseNet's original schedule).
    Step {
        /// Epochs between decays.
        every: usize,
        /// Factor per decay.
        gamma: f64,
    },
}

impl Default for LrSchedule {
    fn default() -> Self {
        Self::Cosine {
            warmup_epochs: 1.0,
            final_fraction: 0.05,
        }
    }
}

impl LrSchedule {
    /// The rate at fractional epoch `progress` (0 at the start) of `epochs`, for base rate `base`.
    pub fn rate(&self, base: f64, progress: f64, epochs: usize) -> f64 {
        match *self {
            Self::Constant => base,
            Self::Cosine {
                warmup_epochs,
                final_fraction,
            } => {
                if progress < warmup_epochs {
                    return base * (progress + 1e-3).min(warmup_epochs) / warmup_epochs;
                }
                let span = (epochs as f64 - warmup_epochs).max(1e-9);
                let t = ((progress - warmup_epochs) / span).clamp(0.0, 1.0);
                let cos = 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
                base * (final_fraction + (1.0 - final_fraction) * cos)
            }
            Self::Step { every, gamma } => {
                base * gamma.powi((progress as usize / every.max(1)) as i32)
            }
        }
    }
}
