//! `squeezepose-jobs`: the contracts of the job queue's payloads, in one place below the services.
//!
//! The API validates a job's parameters with these types before it enqueues the job, and the
//! workers parse the same types when they claim it; neither needs the other (nor the renderer or
//! the trainer) to agree on the JSON. A job's payload is stored in its full, defaulted form
//! (`serde_json::to_value` of the parsed parameters).
//!
//! - `render` ([`RenderParams`], [`SamplerKind`]) — the render worker.
//! - `train` ([`TrainParams`], [`TrainMode`]), `evaluate` ([`EvaluateParams`]) and `retrain`
//!   ([`RetrainParams`], enqueued as the pipeline [`retrain_chain`]) — the trainer worker.
//!
//! [`isolation`] runs a job's heavy part in a child process with limits, for both workers.

pub mod isolation;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use squeezepose_model::ModelSpec;
use squeezepose_store::jobs::{JobKind, NewJob};

/// How render poses are drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum SamplerKind {
    /// Where the training images have no coverage: closer, higher and oblique views in an
    /// envelope derived from the training poses and the mesh (the default, as for `squeezepose
    /// train --scene --render N`).
    #[default]
    Envelope,
    /// Around the training poses.
    Perturb,
    /// Above the mesh, in its bounding volume.
    Volume,
    /// The training poses themselves.
    Trajectory,
}

/// The payload of a `render` job (every field optional).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RenderParams {
    /// Views to render (1–10000).
    pub count: usize,
    /// Pose sampler.
    pub sampler: SamplerKind,
    /// Seed of the sampler.
    pub seed: u64,
    /// Largest rendered width, pixels (the camera is scaled down to it; 16–8192).
    pub max_width: u32,
    /// JPEG quality of the stored views (1–100).
    pub jpeg_quality: u8,
}

impl Default for RenderParams {
    fn default() -> Self {
        Self {
            count: 50,
            sampler: SamplerKind::Envelope,
            seed: 0,
            max_width: 640,
            jpeg_quality: 92,
        }
    }
}

impl RenderParams {
    /// Checks the ranges; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=10_000).contains(&self.count) {
            return Err(format!("count must be 1–10000 (got {})", self.count));
        }
        if !(16..=8192).contains(&self.max_width) {
            return Err(format!(
                "max_width must be 16–8192 (got {})",
                self.max_width
            ));
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return Err(format!(
                "jpeg_quality must be 1–100 (got {})",
                self.jpeg_quality
            ));
        }
        Ok(())
    }
}

/// Training mode of a job.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainMode {
    /// Train the FC heads on cached trunk features (fast).
    Head,
    /// Train every layer.
    #[default]
    Full,
}

/// The payload of a `train` job (every field optional; a missing one takes the default recipe's
/// value, `squeezepose_train::Recipe::default`, the same that `squeezepose train` uses; the trainer
/// worker resolves it).
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainParams {
    /// `head` or `full`.
    pub mode: TrainMode,
    /// Number of epochs instead of the recipe's step budget (1–10000).
    pub epochs: Option<usize>,
    /// Budget of optimizer steps (1–1000000; default: the recipe's).
    pub steps: Option<usize>,
    /// Network input `WxH` (at least 32x32; default: the recipe's).
    pub input: Option<String>,
    /// Images per mini-batch (default: the recipe's).
    pub batch_size: Option<usize>,
    /// Base learning rate (default: the recipe's).
    pub lr: Option<f64>,
    /// The paper's fixed β of the PoseNet loss; without it the balance is learned.
    pub beta: Option<f64>,
    /// Seed of initialization, split and batch order.
    pub seed: Option<u64>,
    /// Early-stopping patience in epochs (0: none; default: the recipe's).
    pub patience: Option<usize>,
    /// Share of real training images held out for validation when there is no val split, from
    /// sets of at least 100 real images (default: none; every image trains, the last epoch kept).
    pub val_fraction: Option<f64>,
    /// Least share of real images in each epoch when rendered views are mixed in (0–1).
    pub real_share: Option<f64>,
    /// Photometric augmentation of the training batches (default: the recipe's).
    pub photometric: Option<bool>,
    /// Add the environment's rendered views to the training split (default true).
    pub rendered: Option<bool>,
    /// Continue from this model version of the environment instead of from scratch.
    pub init_version: Option<i64>,
}

impl TrainParams {
    /// The input size `input` asks for (`None` when unset: the recipe's), or a message naming the
    /// field.
    pub fn input_size(&self) -> Result<Option<(usize, usize)>, String> {
        let Some(input) = &self.input else {
            return Ok(None);
        };
        let bad = || format!("input must be WxH, e.g. 160x120 (got {input:?})");
        let (w, h) = input.split_once(['x', 'X']).ok_or_else(bad)?;
        let w: usize = w.trim().parse().map_err(|_| bad())?;
        let h: usize = h.trim().parse().map_err(|_| bad())?;
        ModelSpec::squeezenet11(w, h)
            .validate()
            .map_err(|e| format!("input: {e}"))?;
        Ok(Some((w, h)))
    }

    /// Whether the environment's rendered views join training.
    pub fn with_rendered(&self) -> bool {
        self.rendered.unwrap_or(true)
    }

    /// Checks the ranges; the message names the field.
    pub fn validate(&self) -> Result<(), String> {
        self.input_size()?;
        if self.epochs.is_some_and(|e| !(1..=10_000).contains(&e)) {
            return Err(format!("epochs must be 1–10000 (got {:?})", self.epochs));
        }
        if self.steps.is_some_and(|e| !(1..=1_000_000).contains(&e)) {
            return Err(format!("steps must be 1–1000000 (got {:?})", self.steps));
        }
        if self.epochs.is_some() && self.steps.is_some() {
            return Err("give epochs or steps, not both".into());
        }
        if self.batch_size.is_some_and(|b| !(1..=4096).contains(&b)) {
            return Err(format!(
                "batch_size must be 1–4096 (got {:?})",
                self.batch_size
            ));
        }
        if self.lr.is_some_and(|lr| !(lr.is_finite() && lr > 0.0)) {
            return Err("lr must be a positive number".into());
        }
        if self.beta.is_some_and(|b| !(b.is_finite() && b > 0.0)) {
            return Err("beta must be a positive number".into());
        }
        if self.val_fraction.is_some_and(|v| !(0.0..0.9).contains(&v)) {
            return Err("val_fraction must be in [0, 0.9)".into());
        }
        if self.real_share.is_some_and(|v| !(0.0..=1.0).contains(&v)) {
            return Err("real_share must be in [0, 1]".into());
        }
        Ok(())
    }
}

/// The payload of an `evaluate` job.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct EvaluateParams {
    /// The version to evaluate (default: the one the parent train job stored, else the active).
    pub version: Option<i64>,
    /// Also evaluate the active version on the same test images and say which is better.
    pub compare_with_active: bool,
}

/// The payload of a `retrain` job: the parameters of its render and train steps.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RetrainParams {
    /// The render step.
    pub render: RenderParams,
    /// The train step.
    pub train: TrainParams,
}

impl RetrainParams {
    /// Checks both steps' parameters.
    pub fn validate(&self) -> Result<(), String> {
        self.render.validate().map_err(|e| format!("render.{e}"))?;
        self.train.validate().map_err(|e| format!("train.{e}"))
    }
}

/// The pipeline of a retrain: render → train → evaluate (against the active model) → retrain
/// (promote), each the child of the one before. Enqueue it with
/// [`squeezepose_store::jobs::Jobs::enqueue_chain`]; the last job is the one to follow. An
/// idempotency key is suffixed per step.
pub fn retrain_chain(
    environment_id: i64,
    params: &RetrainParams,
    priority: i64,
    idempotency_key: Option<&str>,
) -> Vec<NewJob> {
    let step = |kind: JobKind, payload: Value, suffix: &str| {
        let mut job = NewJob::new(kind, payload)
            .environment(environment_id)
            .priority(priority);
        if let Some(k) = idempotency_key {
            job = job.idempotency_key(format!("{k}{suffix}"));
        }
        job
    };
    vec![
        step(
            JobKind::Render,
            serde_json::to_value(&params.render).unwrap_or_default(),
            ":render",
        ),
        step(
            JobKind::Train,
            serde_json::to_value(&params.train).unwrap_or_default(),
            ":train",
        ),
        step(
            JobKind::Evaluate,
            json!({"compare_with_active": true}),
            ":evaluate",
        ),
        step(
            JobKind::Retrain,
            serde_json::to_value(params).unwrap_or_default(),
            "",
        ),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaulted_payloads_keep_their_stored_form() {
        // What the queue stores for `{}` (the API enqueues the defaulted form): a contract with
        // the jobs already in databases.
        assert_eq!(
            serde_json::to_string(&RenderParams::default()).unwrap(),
            r#"{"count":50,"sampler":"envelope","seed":0,"max_width":640,"jpeg_quality":92}"#
        );
        assert_eq!(
            serde_json::to_string(&TrainParams::default()).unwrap(),
            r#"{"mode":"full","epochs":null,"steps":null,"input":null,"batch_size":null,"lr":null,"beta":null,"seed":null,"patience":null,"val_fraction":null,"real_share":null,"photometric":null,"rendered":null,"init_version":null}"#
        );
        let p: RetrainParams = serde_json::from_value(json!({})).unwrap();
        assert_eq!(p, RetrainParams::default());
        assert!(serde_json::from_value::<RenderParams>(json!({"colour": 1})).is_err());
    }

    #[test]
    fn a_retrain_is_four_chained_steps_with_suffixed_keys() {
        let chain = retrain_chain(7, &RetrainParams::default(), 3, Some("k"));
        let kinds: Vec<JobKind> = chain.iter().map(|j| j.kind).collect();
        assert_eq!(
            kinds,
            [
                JobKind::Render,
                JobKind::Train,
                JobKind::Evaluate,
                JobKind::Retrain
            ]
        );
        let keys: Vec<Option<&str>> = chain.iter().map(|j| j.idempotency_key.as_deref()).collect();
        assert_eq!(
            keys,
            [
                Some("k:render"),
                Some("k:train"),
                Some("k:evaluate"),
                Some("k")
            ]
        );
    }

    #[test]
    fn bad_parameters_name_their_field() {
        let p = RetrainParams {
            train: TrainParams {
                input: Some("10x10".into()),
                ..Default::default()
            },
            ..Default::default()
        };
        assert!(p.validate().unwrap_err().starts_with("train.input"));
        assert_eq!(
            TrainParams {
                input: Some("160x120".into()),
                ..Default::default()
            }
            .input_size(),
            Ok(Some((160, 120)))
        );
    }
}
