//! Adam / AdamW (decoupled weight decay) and the learning-rate schedule.
//!
//! Written here rather than taken from `candle-nn` so the moment estimates can be checkpointed and
//! restored exactly (resumed training gives the same weights as uninterrupted training).

use std::collections::BTreeMap;

use candle_core::backprop::GradStore;
use candle_core::{Tensor, Var};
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

    /// One update of `vars` from `grads` at learning rate `lr`. Variables without a gradient are
    /// left alone.
    pub fn step(
        &mut self,
        vars: &[(String, Var)],
        grads: &GradStore,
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
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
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
            let w = var.as_tensor();
            let mut next = (w - update)?;
            if weight_decay > 0.0 {
                next = (next - w.affine(lr * weight_decay, 0.0)?)?;
            }
            var.set(&next)?;
            self.m.insert(name.clone(), m);
            self.v.insert(name.clone(), v);
        }
        Ok(())
    }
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
