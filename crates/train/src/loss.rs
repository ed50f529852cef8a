//! The PoseNet loss (Kendall et al. 2015): `L = ‖x − x̂‖ + β · ‖q − q̂ / ‖q̂‖‖`, averaged over the
//! batch.
//!
//! Positions are regressed normalized (`x_n = (x − centre) / scale`); the loss is evaluated as
//! `‖x_n − x̂_n‖ + (β / scale) · ‖q − q̂/‖q̂‖‖`, which is the metre-unit loss divided by `scale`: the
//! same minimizer and the same meaning of β (metres per unit of quaternion distance) as the paper,
//! whatever the size of the scene. Labels are in the canonical hemisphere (w ≥ 0). Both norms carry a
//! tiny epsilon under the square root so the gradient stays finite at zero error.

use candle_core::Tensor;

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
    let dp = (position - position_gt)?.sqr()?.sum(1)?;
    let lp = dp.affine(1.0, NORM_EPSILON)?.sqrt()?;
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
        .sqrt()?;
    (lp + lq.affine(beta, 0.0)?)?.mean_all()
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
