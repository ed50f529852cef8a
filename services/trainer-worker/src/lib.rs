//! `squeezepose-trainer-worker`: claims `train`, `evaluate` and `retrain` jobs from the store's
//! queue (DESIGN §5, §7).
//!
//! - **train** ([`squeezepose_jobs::TrainParams`], resolved into a [`Recipe`] by [`recipe`]):
//!   trains SqueezePoseNet on the environment's training split (real images, plus its rendered
//!   views unless `rendered: false`; its validation split when it has one, else a held-out share),
//!   evaluates the exported file on the test split, and stores a new candidate model version with
//!   the metrics (the DESIGN §9 `eval --json` summary plus a training summary; the per-image report
//!   and the plots are stored as blobs named in `metrics.report_files`). The version is keyed by
//!   the job id, so a re-run after a crash finds it instead of publishing a second one.
//! - **evaluate** ([`squeezepose_jobs::EvaluateParams`]): evaluates a version (given, else the one
//!   its parent train job stored, else the active one) on the current test split and, with
//!   `compare_with_active`, the active version on the same images; the result says whether the
//!   candidate is better.
//! - **retrain**: the last job of the pipeline render → train → evaluate → retrain that the API
//!   enqueues (see [`squeezepose_jobs::retrain_chain`]); it promotes the evaluated candidate when
//!   it is better than the active model (lower median position error, then lower median rotation
//!   error), or when there is no active model.
//!
//! CPU work (preprocessing, training, inference) runs on blocking threads; progress goes out with
//! the heartbeats; a cancelled job stops at the next epoch.

use std::ops::ControlFlow;
use std::sync::Arc;

use serde_json::{Value, json};
use squeezepose_geom::{ErrorSummary, Pose, PoseError};
use squeezepose_jobs::{EvaluateParams, TrainMode, TrainParams};
use squeezepose_model::{EngineOptions, ModelSpec, PoseModel, Preprocessor, ResizePolicy};
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::images::{ImageFilter, Source, Split};
use squeezepose_store::jobs::JobKind;
use squeezepose_store::worker::{JobContext, JobError, Outcome, Worker, WorkerConfig};
use squeezepose_train::{EvalReport, ImageResult, Init, Mode, Recipe, Sample, TrainConfig};
use tokio_util::sync::CancellationToken;

/// The kinds this worker claims.
pub const KINDS: [JobKind; 3] = [JobKind::Train, JobKind::Evaluate, JobKind::Retrain];

/// The recipe of a train job: [`Recipe::default`] with every field the job gives applied.
pub fn recipe(params: &TrainParams) -> Result<Recipe, String> {
    let mut r = Recipe::default();
    r.input = params.input_size()?.unwrap_or(r.input);
    r.photometric = params.photometric.unwrap_or(r.photometric) && params.mode == TrainMode::Full;
    let t = &mut r.train;
    t.mode = match params.mode {
        TrainMode::Head => Mode::Head,
        TrainMode::Full => Mode::Full,
    };
    if let Some(e) = params.epochs {
        t.epochs = e;
        t.steps = None;
    }
    t.steps = params.steps.or(t.steps);
    t.batch_size = params.batch_size.unwrap_or(t.batch_size);
    t.lr = params.lr.unwrap_or(t.lr);
    t.beta = params.beta;
    t.seed = params.seed.unwrap_or(t.seed);
    if let Some(p) = params.patience {
        t.patience = (p > 0).then_some(p);
    }
    t.real_share = params.real_share.unwrap_or(t.real_share);
    Ok(r)
}

/// One stored image, fetched: name, pose, encoded bytes, rendered or not.
struct Fetched {
    name: String,
    pose: Pose,
    bytes: bytes::Bytes,
    rendered: bool,
}

/// Shared state of a trainer worker.
#[derive(Debug, Clone)]
pub struct TrainerWorker {
    store: Store,
    blobs: BlobStore,
}

fn retryable(e: impl std::fmt::Display) -> JobError {
    JobError::retryable(e)
}

impl TrainerWorker {
    /// A worker over the store and blob store.
    pub fn new(store: Store, blobs: BlobStore) -> Self {
        Self { store, blobs }
    }

    /// Handles one claimed job of [`KINDS`].
    pub async fn handle(&self, ctx: JobContext) -> Result<Value, JobError> {
        match ctx.job().kind {
            JobKind::Train => self.train(&ctx).await,
            JobKind::Evaluate => self.evaluate(&ctx).await,
            JobKind::Retrain => self.retrain(&ctx).await,
            JobKind::Render => Err(JobError::permanent(
                "render jobs belong to the render worker",
            )),
        }
    }

    /// One step: claims a job of [`KINDS`] and handles it.
    pub async fn run_once(&self, worker: &mut Worker) -> squeezepose_store::Result<Outcome> {
        let handler = |ctx: JobContext| async move { self.handle(ctx).await };
        worker.run_once(&KINDS, &handler).await
    }

    fn environment_id(ctx: &JobContext) -> Result<i64, JobError> {
        ctx.job()
            .environment_id
            .ok_or_else(|| JobError::permanent("the job has no environment"))
    }

    /// Every image of a split (optionally one source), with its bytes.
    async fn fetch(
        &self,
        env: i64,
        split: Split,
        source: Option<Source>,
    ) -> Result<Vec<Fetched>, JobError> {
        let mut out = Vec::new();
        let mut after = None;
        loop {
            let page = self
                .store
                .images()
                .list(
                    env,
                    &ImageFilter {
                        split: Some(split),
                        source,
                        after_id: after,
                        limit: Some(1000),
                    },
                )
                .await
                .map_err(JobError::from)?;
            // (A stored pose that does not parse is the store's permanent error, never skipped.)
            let Some(last) = page.last() else { break };
            after = Some(last.id);
            for image in page {
                let bytes = self.blobs.get(&image.blob_key).await.map_err(retryable)?;
                out.push(Fetched {
                    name: image.name,
                    pose: image.pose,
                    bytes,
                    rendered: image.source == Source::Rendered,
                });
            }
        }
        Ok(out)
    }

    async fn model_bytes(&self, env: i64, version: i64) -> Result<bytes::Bytes, JobError> {
        let row = self
            .store
            .models()
            .get_version(env, version)
            .await
            .map_err(retryable)?
            .ok_or_else(|| JobError::permanent(format!("model version {version} not found")))?;
        self.blobs.get(&row.blob_key).await.map_err(retryable)
    }

    async fn train(&self, ctx: &JobContext) -> Result<Value, JobError> {
        let job = ctx.job().clone();
        let params: TrainParams = job.payload_as()?;
        params.validate().map_err(JobError::Permanent)?;
        let env_id = Self::environment_id(ctx)?;
        if let Some(done) = self
            .store
            .models()
            .get_by_job(job.id)
            .await
            .map_err(retryable)?
        {
            // A re-run after a crash between storing the model and finishing the job.
            return Ok(
                json!({"model_version": done.version, "model_id": done.id, "metrics": done.metrics}),
            );
        }
        let env = self
            .store
            .environments()
            .get(env_id)
            .await
            .map_err(JobError::from)?
            .ok_or_else(|| JobError::permanent(format!("environment {env_id} is gone")))?;
        ctx.set_progress(0.0, "fetching images");
        let mut train_images = self.fetch(env_id, Split::Train, Some(Source::Real)).await?;
        if train_images.is_empty() {
            return Err(JobError::permanent(format!(
                "environment {:?} has no real training images",
                env.name
            )));
        }
        if params.with_rendered() {
            train_images.extend(
                self.fetch(env_id, Split::Train, Some(Source::Rendered))
                    .await?,
            );
        }
        let val_images = self.fetch(env_id, Split::Val, None).await?;
        let test_images = self.fetch(env_id, Split::Test, None).await?;
        let init = match params.init_version {
            Some(v) => Some(self.model_bytes(env_id, v).await?),
            None => None,
        };
        let recipe = recipe(&params).map_err(JobError::Permanent)?;
        let (w, h) = recipe.input;
        let env_name = env.name.clone();
        let ctx2 = ctx.clone();
        let params2 = params.clone();
        let job_id = job.id;
        let (onnx, summary, training, report_files) = tokio::task::spawn_blocking(move || {
            let spec = ModelSpec::squeezenet11(w, h);
            let pre = Preprocessor::new(w as u32, h as u32, ResizePolicy::CoverCenterCrop);
            let samples = preprocess(&train_images, &pre)?;
            let (real, rendered): (Vec<Sample>, Vec<Sample>) =
                samples.into_iter().partition(|s| !s.rendered);
            let val = if val_images.is_empty() {
                None
            } else {
                Some(preprocess(&val_images, &pre)?)
            };
            let n_rendered = rendered.len();
            let data = recipe
                .data(&pre, real, val, rendered, params2.val_fraction)
                .map_err(JobError::permanent)?;
            let init = match &init {
                Some(bytes) => {
                    squeezepose_train::load_init(bytes, &spec).map_err(JobError::permanent)?
                }
                None => Init::Scratch,
            };
            let config = TrainConfig {
                checkpoint: None,
                progress: false,
                environment: env_name,
                version: format!("job-{job_id}"),
                ..recipe.train.clone()
            };
            let epochs = config.planned_epochs(data.train.len()).max(1) as f64;
            let mut observer = |r: &squeezepose_train::EpochRecord| {
                ctx2.set_progress(
                    0.05 + 0.8 * r.epoch as f64 / epochs,
                    format!("epoch {} loss {:.4}", r.epoch, r.loss),
                );
                if ctx2.is_cancelled() {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            };
            let outcome =
                squeezepose_train::train_observed(&spec, &config, &data, &init, &mut observer)
                    .map_err(JobError::permanent)?;
            let onnx = outcome.to_onnx().map_err(JobError::permanent)?;
            ctx2.set_progress(0.9, "evaluating on the test split");
            let (summary, report_files) = if test_images.is_empty() {
                (None, Vec::new())
            } else {
                let report = evaluate(&onnx, &test_images)?;
                let positions: Vec<_> = train_images
                    .iter()
                    .filter(|f| !f.rendered)
                    .map(|f| f.pose.position)
                    .collect();
                (Some(report.summary), report_files(&report, &positions))
            };
            let training = json!({
                "epochs": outcome.history.last().map_or(0, |r| r.epoch),
                "stop": outcome.stop,
                "seconds": outcome.seconds,
                "images": data.train.len(),
                "rendered_images": n_rendered,
                "validation_images": data.val.len(),
                "mode": params2.mode,
                "input": format!("{w}x{h}"),
                "best_val": outcome.best_val(),
            });
            Ok::<_, JobError>((onnx, summary, training, report_files))
        })
        .await
        .map_err(|e| JobError::permanent(format!("training failed: {e}")))??;
        if ctx.is_cancelled() {
            return Err(JobError::retryable("cancelled"));
        }
        let mut metrics = match &summary {
            Some(s) => serde_json::to_value(s).map_err(JobError::permanent)?,
            None => json!({}),
        };
        metrics["test_images"] = json!(test_images_count(&summary));
        metrics["training"] = training;
        // The per-image report and the plots, as blobs named in the metrics.
        let mut files = serde_json::Map::new();
        for (name, bytes) in report_files {
            let blob = self
                .blobs
                .put_bytes(bytes.into())
                .await
                .map_err(retryable)?;
            files.insert(name, json!(blob.key));
        }
        if !files.is_empty() {
            metrics["report_files"] = Value::Object(files);
        }
        let blob = self.blobs.put_bytes(onnx.into()).await.map_err(retryable)?;
        let model = self
            .store
            .models()
            .create_for_job(env_id, &blob.key, &metrics, Some(job.id))
            .await
            .map_err(retryable)?;
        tracing::info!(job_id = job.id, environment = %env.name, version = model.version, "trained a model version");
        Ok(json!({"model_version": model.version, "model_id": model.id, "metrics": metrics}))
    }

    async fn evaluate(&self, ctx: &JobContext) -> Result<Value, JobError> {
        let job = ctx.job().clone();
        let params: EvaluateParams = job.payload_as()?;
        let env_id = Self::environment_id(ctx)?;
        let active = self
            .store
            .models()
            .active(env_id)
            .await
            .map_err(retryable)?;
        let version = match params.version {
            Some(v) => v,
            None => match self.parent_result(ctx).await? {
                Some(r) if r["model_version"].is_i64() => r["model_version"].as_i64().unwrap_or(0),
                _ => active
                    .as_ref()
                    .map(|m| m.version)
                    .ok_or_else(|| JobError::permanent("no version given and no active model"))?,
            },
        };
        let test = self.fetch(env_id, Split::Test, None).await?;
        if test.is_empty() {
            return Err(JobError::permanent(
                "the environment has no test images to evaluate on",
            ));
        }
        let candidate = self.model_bytes(env_id, version).await?;
        let other = match (&active, params.compare_with_active) {
            (Some(a), true) if a.version != version => {
                Some((a.version, self.model_bytes(env_id, a.version).await?))
            }
            _ => None,
        };
        ctx.set_progress(0.1, "evaluating");
        let test = Arc::new(test);
        let (mine, theirs) = tokio::task::spawn_blocking(move || {
            let mine = evaluate(&candidate, &test)?.summary;
            let theirs = match other {
                Some((v, bytes)) => Some((v, evaluate(&bytes, &test)?.summary)),
                None => None,
            };
            Ok::<_, JobError>((mine, theirs))
        })
        .await
        .map_err(|e| JobError::permanent(format!("evaluation failed: {e}")))??;
        let better = match &theirs {
            None => active.as_ref().is_none_or(|a| a.version != version),
            Some((_, t)) => is_better(&mine, t),
        };
        Ok(json!({
            "model_version": version,
            "metrics": mine,
            "active": theirs.map(|(v, m)| json!({"model_version": v, "metrics": m})),
            "better": better,
        }))
    }

    async fn parent_result(&self, ctx: &JobContext) -> Result<Option<Value>, JobError> {
        let Some(parent) = ctx.job().parent_id else {
            return Ok(None);
        };
        Ok(self
            .store
            .jobs()
            .require(parent)
            .await
            .map_err(retryable)?
            .result)
    }

    async fn retrain(&self, ctx: &JobContext) -> Result<Value, JobError> {
        let env_id = Self::environment_id(ctx)?;
        let evaluation = self
            .parent_result(ctx)
            .await?
            .ok_or_else(|| JobError::permanent("a retrain job runs after its evaluate step"))?;
        let version = evaluation["model_version"]
            .as_i64()
            .ok_or_else(|| JobError::permanent("the evaluate step named no model version"))?;
        let better = evaluation["better"].as_bool().unwrap_or(false);
        let previous = self
            .store
            .models()
            .active(env_id)
            .await
            .map_err(retryable)?
            .map(|m| m.version);
        if better && previous != Some(version) {
            // The store announces the activation to the API replicas.
            self.store
                .models()
                .activate(env_id, version)
                .await
                .map_err(retryable)?;
            tracing::info!(
                job_id = ctx.job().id,
                version,
                ?previous,
                "promoted a retrained model"
            );
        }
        Ok(json!({
            "model_version": version,
            "promoted": better,
            "previous_active": previous,
            "metrics": evaluation["metrics"],
            "active_metrics": evaluation["active"],
        }))
    }
}

fn test_images_count(summary: &Option<ErrorSummary>) -> usize {
    summary.as_ref().map_or(0, |s| s.count)
}

/// Whether `a` beats `b`: lower median position error, ties broken by median rotation error.
pub fn is_better(a: &ErrorSummary, b: &ErrorSummary) -> bool {
    let (pa, pb) = (a.position_error_m.median, b.position_error_m.median);
    if (pa - pb).abs() > 1e-9 {
        pa < pb
    } else {
        a.rotation_error_deg.median < b.rotation_error_deg.median
    }
}

/// Preprocesses fetched images in parallel (blocking).
fn preprocess(images: &[Fetched], pre: &Preprocessor) -> Result<Vec<Sample>, JobError> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = images.len().div_ceil(threads).max(1);
    let parts: Vec<Result<Vec<Sample>, JobError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = images
            .chunks(chunk)
            .map(|part| {
                scope.spawn(move || {
                    part.iter()
                        .map(|f| {
                            let image = pre.run(&f.bytes).map_err(|e| {
                                JobError::permanent(format!("image {:?}: {e}", f.name))
                            })?;
                            Ok(Sample {
                                name: f.name.clone(),
                                image,
                                pose: f.pose,
                                rendered: f.rendered,
                            })
                        })
                        .collect()
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .unwrap_or_else(|_| Err(JobError::permanent("preprocessing panicked")))
            })
            .collect()
    });
    let mut out = Vec::with_capacity(images.len());
    for p in parts {
        out.extend(p?);
    }
    Ok(out)
}

/// The evaluation's per-image JSON report and its plots (PNG and SVG) as `(file name, bytes)`;
/// a plot that cannot be drawn is logged and left out (blocking).
fn report_files(
    report: &EvalReport,
    train_positions: &[squeezepose_geom::Vector3<f64>],
) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    if let Ok(json) = serde_json::to_vec_pretty(report) {
        out.push(("report.json".to_owned(), json));
    }
    let dir = match tempfile::tempdir() {
        Ok(d) => d,
        Err(e) => {
            tracing::warn!(error = %e, "no folder for the plots");
            return out;
        }
    };
    match squeezepose_train::plots::write_plots(report, train_positions, dir.path(), None) {
        Ok(files) => {
            for f in files {
                let name = f.file_name().map(|n| n.to_string_lossy().into_owned());
                if let (Some(name), Ok(bytes)) = (name, std::fs::read(&f)) {
                    out.push((name, bytes));
                }
            }
        }
        Err(e) => tracing::warn!(error = %e, "plots not drawn"),
    }
    out
}

/// Runs the model file on every test image (blocking) and compares with the stored poses.
fn evaluate(onnx: &[u8], test: &[Fetched]) -> Result<EvalReport, JobError> {
    let model = PoseModel::load(onnx, &EngineOptions::default()).map_err(JobError::permanent)?;
    let results = test
        .iter()
        .map(|f| {
            let p = model
                .predict(&f.bytes)
                .map_err(|e| JobError::permanent(format!("image {:?}: {e}", f.name)))?;
            let estimate = squeezepose_train::eval::pose_from(
                p.position.map(f64::from),
                p.orientation.map(f64::from),
            );
            let e = PoseError::between(&estimate, &f.pose);
            Ok(ImageResult {
                name: f.name.clone(),
                truth: f.pose,
                estimate,
                position_error_m: e.position_m,
                rotation_error_deg: e.rotation_deg,
            })
        })
        .collect::<Result<Vec<_>, JobError>>()?;
    Ok(EvalReport::from_results(results))
}

/// Runs a trainer worker until `shutdown` is cancelled.
pub async fn run(
    store: Store,
    blobs: BlobStore,
    config: WorkerConfig,
    shutdown: CancellationToken,
) {
    let state = Arc::new(TrainerWorker::new(store.clone(), blobs));
    let handler = move |ctx: JobContext| {
        let state = state.clone();
        async move { state.handle(ctx).await }
    };
    let mut worker = Worker::new(store, config);
    worker.run(&KINDS, &handler, shutdown).await;
}
