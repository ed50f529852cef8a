//! The PoseNet loss (Kendall et al. 2015): `L = ‖x − x̂‖ + β · ‖q − q̂ / ‖q̂‖‖`, averaged over the
//! batch.
//!
//! Positions are regressed normalized (`x_n = (x − centre) / scale`); the loss is evaluated as
//! `‖x_n − x̂_n‖ + (β / scale) · ‖q − q̂/‖q̂‖‖`, which is the metre-unit loss divided by `scale`: the
//! same minimizer and the same meaning of β (metres per unit of quaternion distance) as the paper,
//! whatever the size of the scene. Labels are in the canonical hemisphere (w ≥ 0). Both norms carry a
//! tiny epsilon under the square root so the gradient stays finite at zero error.
//!
//! With the six-output rotation head ([`RotationOutput::Columns`], the recipe's) the rotation term
//! is `κ ‖R̂ − R‖_F` instead ([`columns_term_grad`]): the same for `q` and `−q`, and equal to the
//! quaternion distance to first order, so β keeps its meaning.

use candle_core::{DType, Tensor};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};
use squeezepose_model::RotationOutput;

/// Added under each square root (squared norms), keeping gradients finite at zero.
pub const NORM_EPSILON: f64 = 1e-12;

/// The PoseNet loss of a batch: `mean_i(‖p_i − p̂_i‖ + beta · ‖q_i − q̂_i/‖q̂_i‖‖)`.
///
/// `position`, `position_gt` are `[N, 3]`, `rotation` (raw network output) and `rotation_gt`
/// (unit, w ≥ 0) are `[N, 4]`; `beta` is the weight in the units of `position` (see the module
/// docs for the normalized form). Returns a scalar tensor.
pub fn posenet_loss(
    position: &Tensor,
    rotation: &Tensor,
    position_gt: &Tensor,
    rotation_gt: &Tensor,
    beta: f64,
) -> candle_core::Result<Tensor> {
    let (lp, lq) = posenet_terms(position, rotation, position_gt, rotation_gt)?;
    lp + lq.affine(beta, 0.0)?
}

/// [`posenet_loss`] for one sample in plain f64 (an independent implementation for tests and for
/// the validation score).
pub fn posenet_loss_one(
    position: [f64; 3],
    rotation: [f64; 4],
    position_gt: [f64; 3],
    rotation_gt: [f64; 4],
    beta: f64,
) -> f64 {
    let dp: f64 = (0..3).map(|i| (position[i] - position_gt[i]).powi(2)).sum();
    let qn = rotation
        .iter()
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt()
        .max(1e-12);
    let dq: f64 = (0..4)
        .map(|i| (rotation_gt[i] - rotation[i] / qn).powi(2))
        .sum();
    dp.sqrt() + beta * dq.sqrt()
}

/// Weights of the two terms: `L = position · ‖x − x̂‖ + rotation · ‖q − q̂/‖q̂‖‖`. A fixed β is
/// `{position: 1, rotation: β}` (`From<f64>`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossWeights {
    /// Weight of the position term.
    pub position: f64,
    /// Weight of the rotation term.
    pub rotation: f64,
}

impl From<f64> for LossWeights {
    fn from(beta: f64) -> Self {
        Self {
            position: 1.0,
            rotation: beta,
        }
    }
}

/// Kendall & Cipolla's (2017) learned homoscedastic weighting:
/// `L = Lx · exp(−s_x) + s_x + Lq · exp(−s_q) + s_q`, with the log-variances `s_x`, `s_q` trained
/// beside the network (Adam). At its optimum `exp(s) = L` for each term, so the balance between
/// position and rotation follows the data: positions are regressed normalized by the training
/// split's scale, which makes the whole loss independent of the scene's size.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LearnedWeighting {
    /// `s_x`, the position term's log-variance.
    pub s_position: f64,
    /// `s_q`, the rotation term's log-variance.
    pub s_rotation: f64,
    /// Adam first moments of `(s_x, s_q)`.
    m: [f64; 2],
    /// Adam second moments.
    v: [f64; 2],
    /// Adam steps taken.
    t: u64,
}

impl Default for LearnedWeighting {
    /// Kendall & Cipolla's initialization: `s_x = 0`, `s_q = −3`.
    fn default() -> Self {
        Self::new(0.0, -3.0)
    }
}

impl LearnedWeighting {
    /// Starts from the given log-variances.
    pub fn new(s_position: f64, s_rotation: f64) -> Self {
        Self {
            s_position,
            s_rotation,
            m: [0.0; 2],
            v: [0.0; 2],
            t: 0,
        }
    }

    /// The current weights `exp(−s)` of the two terms.
    pub fn weights(&self) -> LossWeights {
        LossWeights {
            position: (-self.s_position).exp(),
            rotation: (-self.s_rotation).exp(),
        }
    }

    /// The loss for mean term values `lx`, `lq`.
    pub fn loss(&self, lx: f64, lq: f64) -> f64 {
        let w = self.weights();
        lx * w.position + self.s_position + lq * w.rotation + self.s_rotation
    }

    /// `(∂L/∂s_x, ∂L/∂s_q)` at mean term values `lx`, `lq`.
    pub fn gradient(&self, lx: f64, lq: f64) -> [f64; 2] {
        let w = self.weights();
        [1.0 - lx * w.position, 1.0 - lq * w.rotation]
    }

    /// One Adam step (β₁ 0.9, β₂ 0.999) of the log-variances at rate `lr`.
    pub fn step(&mut self, lx: f64, lq: f64, lr: f64) {
        let g = self.gradient(lx, lq);
        self.t += 1;
        let t = self.t as i32;
        let mut s = [self.s_position, self.s_rotation];
        for i in 0..2 {
            self.m[i] = 0.9 * self.m[i] + 0.1 * g[i];
            self.v[i] = 0.999 * self.v[i] + 0.001 * g[i] * g[i];
            let m = self.m[i] / (1.0 - 0.9f64.powi(t));
            let v = self.v[i] / (1.0 - 0.999f64.powi(t));
            s[i] -= lr * m / (v.sqrt() + 1e-8);
        }
        [self.s_position, self.s_rotation] = s;
    }
}

/// The two mean terms of a batch, `(mean ‖x − x̂‖, mean ‖q − q̂/‖q̂‖‖)`, as scalar tensors (candle
/// path; see [`posenet_loss`] for the shapes). A `rotation` of six columns `[N, 6]` is the columns
/// head's: its term is [`columns_term_grad`]'s.
pub fn posenet_terms(
    position: &Tensor,
    rotation: &Tensor,
    position_gt: &Tensor,
    rotation_gt: &Tensor,
) -> candle_core::Result<(Tensor, Tensor)> {
    let dp = (position - position_gt)?.sqr()?.sum(1)?;
    let lp = dp.affine(1.0, NORM_EPSILON)?.sqrt()?.mean_all()?;
    if rotation.dim(1)? == RotationOutput::Columns.width() {
        return Ok((lp, columns_term(rotation, rotation_gt)?));
    }
    let qnorm = rotation
        .sqr()?
        .sum_keepdim(1)?
        .affine(1.0, NORM_EPSILON)?
        .sqrt()?;
    let qn = rotation.broadcast_div(&qnorm)?;
    let lq = (rotation_gt - qn)?
        .sqr()?
        .sum(1)?
        .affine(1.0, NORM_EPSILON)?
        .sqrt()?
        .mean_all()?;
    Ok((lp, lq))
}

/// `κ = 1 / (2√2)`. For rotations `θ` apart `κ ‖R̂ − R‖_F = sin(θ/2)`, which is the quaternion
/// distance `2 sin(θ/4)` to first order: β means the same with either rotation head.
pub const COLUMNS_SCALE: f64 = 0.353_553_390_593_273_8;

/// The columns of the rotation matrix of a unit quaternion `(w, x, y, z)`.
pub fn quaternion_columns(q: [f64; 4]) -> [Vector3<f64>; 3] {
    let [w, x, y, z] = q;
    [
        Vector3::new(
            1.0 - 2.0 * (y * y + z * z),
            2.0 * (x * y + w * z),
            2.0 * (x * z - w * y),
        ),
        Vector3::new(
            2.0 * (x * y - w * z),
            1.0 - 2.0 * (x * x + z * z),
            2.0 * (y * z + w * x),
        ),
        Vector3::new(
            2.0 * (x * z + w * y),
            2.0 * (y * z - w * x),
            1.0 - 2.0 * (x * x + y * y),
        ),
    ]
}

/// The rotation term of the columns head ([`RotationOutput::Columns`]) for one sample, and its
/// gradient by the six outputs: `κ ‖R̂ − R‖_F`, where `R̂`'s columns are Gram–Schmidt on the
/// outputs (`c1 = a/‖a‖`, `c2` = `b` less its part along `c1`, normalized, `c3 = c1 × c2`) and
/// `R` is the label's matrix (the same for `q` and `−q`: no hemisphere cuts the labels).
pub fn columns_term_grad(r: [f64; 6], q_gt: [f64; 4]) -> (f64, [f64; 6]) {
    let a = Vector3::new(r[0], r[1], r[2]);
    let b = Vector3::new(r[3], r[4], r[5]);
    let na = (a.norm_squared() + NORM_EPSILON).sqrt();
    let c1 = a / na;
    let along = c1.dot(&b);
    let u = b - c1 * along;
    let nu = (u.norm_squared() + NORM_EPSILON).sqrt();
    let c2 = u / nu;
    let c3 = c1.cross(&c2);
    let t = quaternion_columns(q_gt);
    let e = [c1 - t[0], c2 - t[1], c3 - t[2]];
    let s = (e.iter().map(|v| v.norm_squared()).sum::<f64>() + NORM_EPSILON).sqrt();
    let g = e.map(|v| v * (COLUMNS_SCALE / s));
    // Back through c3 = c1 × c2, c2 = u/‖u‖, u = b − (c1·b) c1, c1 = a/‖a‖.
    let g1 = g[0] + c2.cross(&g[2]);
    let g2 = g[1] + g[2].cross(&c1);
    let gu = (g2 - c2 * c2.dot(&g2)) / nu;
    let gb = gu - c1 * c1.dot(&gu);
    let g1 = g1 - gu * along - b * c1.dot(&gu);
    let ga = (g1 - c1 * c1.dot(&g1)) / na;
    (COLUMNS_SCALE * s, [ga.x, ga.y, ga.z, gb.x, gb.y, gb.z])
}

/// The mean rotation term of the columns head on a batch (candle path): `rotation` `[N, 6]`,
/// `rotation_gt` `[N, 4]` unit quaternions; see [`columns_term_grad`].
fn columns_term(rotation: &Tensor, rotation_gt: &Tensor) -> candle_core::Result<Tensor> {
    let unit = |v: &Tensor| -> candle_core::Result<Tensor> {
        let n = v.sqr()?.sum_keepdim(1)?.affine(1.0, NORM_EPSILON)?.sqrt()?;
        v.broadcast_div(&n)
    };
    let a = rotation.narrow(1, 0, 3)?;
    let b = rotation.narrow(1, 3, 3)?;
    let c1 = unit(&a)?;
    let along = (&c1 * &b)?.sum_keepdim(1)?;
    let c2 = unit(&(&b - c1.broadcast_mul(&along)?)?)?;
    let part = |v: &Tensor, i: usize| v.narrow(1, i, 1);
    let cross = |i: usize, j: usize| -> candle_core::Result<Tensor> {
        let l = (part(&c1, i)? * part(&c2, j)?)?;
        let r = (part(&c1, j)? * part(&c2, i)?)?;
        l - r
    };
    let c3 = Tensor::cat(&[cross(1, 2)?, cross(2, 0)?, cross(0, 1)?], 1)?;
    let estimate = Tensor::cat(&[&c1, &c2, &c3], 1)?;
    let labels: Vec<f64> = rotation_gt
        .to_dtype(DType::F64)?
        .to_vec2::<f64>()?
        .into_iter()
        .flat_map(|q| {
            let c = quaternion_columns([q[0], q[1], q[2], q[3]]);
            c.into_iter().flat_map(|v| [v.x, v.y, v.z])
        })
        .collect();
    let labels =
        Tensor::from_vec(labels, estimate.dims(), rotation.device())?.to_dtype(rotation.dtype())?;
    (estimate - labels)?
        .sqr()?
        .sum(1)?
        .affine(1.0, NORM_EPSILON)?
        .sqrt()?
        .affine(COLUMNS_SCALE, 0.0)?
        .mean_all()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn learned_weighting_gradient_matches_finite_differences() {
        let w = LearnedWeighting::new(0.3, -1.7);
        let (lx, lq) = (0.8, 0.05);
        let g = w.gradient(lx, lq);
        let h = 1e-6;
        let fd = |dx: f64, dq: f64| {
            let a = LearnedWeighting::new(0.3 + dx, -1.7 + dq).loss(lx, lq);
            let b = LearnedWeighting::new(0.3 - dx, -1.7 - dq).loss(lx, lq);
            (a - b) / (2.0 * h)
        };
        assert!((g[0] - fd(h, 0.0)).abs() < 1e-6, "{g:?}");
        assert!((g[1] - fd(0.0, h)).abs() < 1e-6, "{g:?}");
    }

    #[test]
    fn learned_weighting_converges_to_the_log_of_each_term() {
        // With constant terms the optimum is s = ln L for each.
        let mut w = LearnedWeighting::default();
        for _ in 0..20_000 {
            w.step(0.5, 0.02, 1e-2);
        }
        assert!((w.s_position - 0.5f64.ln()).abs() < 0.02, "{w:?}");
        assert!((w.s_rotation - 0.02f64.ln()).abs() < 0.02, "{w:?}");
    }
}
