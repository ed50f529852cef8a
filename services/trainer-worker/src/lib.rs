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
use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use squeezepose_geom::{Camera, ErrorSummary, Pose, PoseError};
use squeezepose_jobs::isolation::{self, job_error as task_error, run_sandboxed};
use squeezepose_jobs::{EvaluateParams, TrainMode, TrainParams};
use squeezepose_model::{EngineOptions, PoseModel, Preprocessor, ResizePolicy};
use squeezepose_sandbox::{Limits, Reporter, Sandbox, Task, TaskError};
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
    t.set_length(params.epochs, params.steps);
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
    /// The stored camera (training views are turned only when it is known).
    camera: Option<Camera>,
}

/// The sandbox tasks of this worker, for [`squeezepose_sandbox::dispatch`] in `main`.
pub const TASKS: [Task; 2] = [TRAIN_TASK, EVALUATE_TASK];

/// Preprocesses, trains, exports and evaluates (in a child process).
const TRAIN_TASK: Task = Task {
    name: "train",
    run: train_task,
};

/// Evaluates one or two model files on the test images (in a child process).
const EVALUATE_TASK: Task = Task {
    name: "evaluate",
    run: evaluate_task,
};

/// The limits of a train or evaluate job's process by default: 16 GiB of memory, no CPU limit
/// (a job is cancelled instead). `SQUEEZEPOSE_TRAIN_JOB_MEMORY_MB`, `…_CPU_SECONDS` and
/// `…_WALL_SECONDS` override them.
pub const DEFAULT_LIMITS: Limits = Limits {
    memory_bytes: Some(16 << 30),
    cpu_seconds: None,
    wall: None,
};

/// The sandbox of train and evaluate jobs as the environment configures it (see
/// [`DEFAULT_LIMITS`]).
pub fn sandbox_from_env() -> Sandbox {
    isolation::sandbox_from_env("SQUEEZEPOSE_TRAIN_JOB", DEFAULT_LIMITS)
}

/// Shared state of a trainer worker.
#[derive(Debug, Clone)]
pub struct TrainerWorker {
    store: Store,
    blobs: BlobStore,
    sandbox: Sandbox,
    gpu: Option<usize>,
}

fn retryable(e: impl std::fmt::Display) -> JobError {
    JobError::retryable(e)
}

impl TrainerWorker {
    /// A worker over the store and blob store, training in child processes limited as the
    /// environment says ([`sandbox_from_env`]).
    pub fn new(store: Store, blobs: BlobStore) -> Self {
        Self::with_sandbox(store, blobs, sandbox_from_env())
    }

    /// A worker whose jobs run in `sandbox`.
    pub fn with_sandbox(store: Store, blobs: BlobStore, sandbox: Sandbox) -> Self {
        Self {
            store,
            blobs,
            sandbox,
            gpu: None,
        }
    }

    /// Trains on CUDA device `gpu` (a build with the `cuda` feature) instead of the CPU, whatever
    /// the job's recipe says.
    pub fn with_gpu(mut self, gpu: Option<usize>) -> Self {
        self.gpu = gpu;
        self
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

    /// Every image of a split (optionally one source), with its bytes; each with its own camera
    /// or else `camera` (the environment's).
    async fn fetch(
        &self,
        env: i64,
        split: Split,
        source: Option<Source>,
        camera: Option<Camera>,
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
                    camera: image.camera.or(camera),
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
        let mut train_images = self
            .fetch(env_id, Split::Train, Some(Source::Real), env.camera)
            .await?;
        if train_images.is_empty() {
            return Err(JobError::permanent(format!(
                "environment {:?} has no real training images",
                env.name
            )));
        }
        if params.with_rendered() {
            train_images.extend(
                self.fetch(env_id, Split::Train, Some(Source::Rendered), env.camera)
                    .await?,
            );
        }
        let val_images = self.fetch(env_id, Split::Val, None, env.camera).await?;
        let test_images = self.fetch(env_id, Split::Test, None, env.camera).await?;
        let init = match params.init_version {
            Some(v) => Some(self.model_bytes(env_id, v).await?),
            None => None,
        };
        let dir = tempfile::tempdir().map_err(retryable)?;
        let request = TrainRequest {
            params: params.clone(),
            environment: env.name.clone(),
            job_id: job.id,
            train: write_images(dir.path(), "train", train_images)?,
            val: write_images(dir.path(), "val", val_images)?,
            test: write_images(dir.path(), "test", test_images)?,
            init: init.is_some(),
            gpu: self.gpu,
        };
        if let Some(bytes) = &init {
            std::fs::write(dir.path().join(INIT_FILE), bytes).map_err(retryable)?;
        }
        squeezepose_sandbox::write_json(dir.path(), REQUEST_FILE, &request).map_err(task_error)?;
        run_sandboxed(&self.sandbox, &TRAIN_TASK, dir.path(), ctx).await?;
        let out: TrainOutput =
            squeezepose_sandbox::read_json(dir.path(), RESULT_FILE).map_err(task_error)?;
        let onnx = std::fs::read(dir.path().join(MODEL_FILE)).map_err(retryable)?;
        let mut report_files = Vec::new();
        for name in &out.report_files {
            let bytes =
                std::fs::read(dir.path().join(REPORTS_DIR).join(name)).map_err(retryable)?;
            report_files.push((name.clone(), bytes));
        }
        let (summary, training) = (out.summary, out.training);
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
        let test = self.fetch(env_id, Split::Test, None, None).await?;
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
        let dir = tempfile::tempdir().map_err(retryable)?;
        std::fs::write(dir.path().join(MODEL_FILE), &candidate).map_err(retryable)?;
        let other_version = match other {
            Some((v, bytes)) => {
                std::fs::write(dir.path().join(OTHER_MODEL_FILE), &bytes).map_err(retryable)?;
                Some(v)
            }
            None => None,
        };
        let request = EvaluateRequest {
            test: write_images(dir.path(), "test", test)?,
            other: other_version.is_some(),
        };
        squeezepose_sandbox::write_json(dir.path(), REQUEST_FILE, &request).map_err(task_error)?;
        run_sandboxed(&self.sandbox, &EVALUATE_TASK, dir.path(), ctx).await?;
        let out: EvaluateOutput =
            squeezepose_sandbox::read_json(dir.path(), RESULT_FILE).map_err(task_error)?;
        let mine = out.candidate;
        let theirs = other_version.zip(out.other);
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
fn preprocess(images: &[Fetched], pre: &Preprocessor) -> Result<Vec<Sample>, TaskError> {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get());
    let chunk = images.len().div_ceil(threads).max(1);
    let parts: Vec<Result<Vec<Sample>, TaskError>> = std::thread::scope(|scope| {
        let handles: Vec<_> = images
            .chunks(chunk)
            .map(|part| {
                scope.spawn(move || {
                    part.iter()
                        .map(|f| {
                            let image = pre.run(&f.bytes).map_err(|e| {
                                TaskError::permanent(format!("image {:?}: {e}", f.name))
                            })?;
                            Ok(Sample {
                                name: f.name.clone(),
                                image,
                                pose: f.pose,
                                rendered: f.rendered,
                                intrinsics: f
                                    .camera
                                    .as_ref()
                                    .map(|c| squeezepose_train::turn::input_intrinsics(c, pre)),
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
                    .unwrap_or_else(|_| Err(TaskError::permanent("preprocessing panicked")))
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
fn evaluate(onnx: &[u8], test: &[Fetched]) -> Result<EvalReport, TaskError> {
    let model = PoseModel::load(onnx, &EngineOptions::default()).map_err(TaskError::permanent)?;
    let results = test
        .iter()
        .map(|f| {
            let p = model
                .predict(&f.bytes)
                .map_err(|e| TaskError::permanent(format!("image {:?}: {e}", f.name)))?;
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
        .collect::<Result<Vec<_>, TaskError>>()?;
    Ok(EvalReport::from_results(results))
}

/// Runs a trainer worker until `shutdown` is cancelled.
pub async fn run(
    store: Store,
    blobs: BlobStore,
    config: WorkerConfig,
    shutdown: CancellationToken,
) {
    run_worker(TrainerWorker::new(store, blobs), config, shutdown).await;
}

/// Runs `state` (e.g. [`TrainerWorker::with_gpu`]) as a worker until `shutdown` is cancelled.
pub async fn run_worker(state: TrainerWorker, config: WorkerConfig, shutdown: CancellationToken) {
    let store = state.store.clone();
    let state = Arc::new(state);
    let handler = move |ctx: JobContext| {
        let state = state.clone();
        async move { state.handle(ctx).await }
    };
    let mut worker = Worker::new(store, config);
    worker.run(&KINDS, &handler, shutdown).await;
}

/// The request of a task in its folder ([`TrainRequest`], [`EvaluateRequest`]).
const REQUEST_FILE: &str = "request.json";
/// What a task answers ([`TrainOutput`], [`EvaluateOutput`]).
const RESULT_FILE: &str = "result.json";
/// The trained model (train), the candidate (evaluate).
const MODEL_FILE: &str = "model.onnx";
/// The version the candidate is compared with (evaluate).
const OTHER_MODEL_FILE: &str = "other.onnx";
/// The model training starts from (train, optional).
const INIT_FILE: &str = "init.onnx";
/// The evaluation report and plots (train).
const REPORTS_DIR: &str = "reports";
/// The images, one file each.
const IMAGES_DIR: &str = "images";

/// One image in a task's folder.
#[derive(Serialize, Deserialize)]
struct ImageFile {
    name: String,
    pose: Pose,
    rendered: bool,
    /// Its file in [`IMAGES_DIR`].
    file: String,
    /// The stored camera.
    #[serde(default)]
    camera: Option<Camera>,
}

/// What a train task is asked to do.
#[derive(Serialize, Deserialize)]
struct TrainRequest {
    params: TrainParams,
    environment: String,
    job_id: i64,
    train: Vec<ImageFile>,
    val: Vec<ImageFile>,
    test: Vec<ImageFile>,
    /// Whether [`INIT_FILE`] holds the model to start from.
    init: bool,
    /// The CUDA device to train on ([`TrainerWorker::with_gpu`]).
    #[serde(default)]
    gpu: Option<usize>,
}

/// What a train task answers besides [`MODEL_FILE`] and the files in [`REPORTS_DIR`].
#[derive(Serialize, Deserialize)]
struct TrainOutput {
    summary: Option<ErrorSummary>,
    training: Value,
    report_files: Vec<String>,
}

/// What an evaluate task is asked to do.
#[derive(Serialize, Deserialize)]
struct EvaluateRequest {
    test: Vec<ImageFile>,
    /// Whether [`OTHER_MODEL_FILE`] holds a version to compare with.
    other: bool,
}

/// What an evaluate task answers.
#[derive(Serialize, Deserialize)]
struct EvaluateOutput {
    candidate: ErrorSummary,
    other: Option<ErrorSummary>,
}

/// Writes fetched images into a task's folder (named `{prefix}-N`), freeing their bytes.
fn write_images(
    dir: &Path,
    prefix: &str,
    images: Vec<Fetched>,
) -> Result<Vec<ImageFile>, JobError> {
    let folder = dir.join(IMAGES_DIR);
    std::fs::create_dir_all(&folder).map_err(retryable)?;
    images
        .into_iter()
        .enumerate()
        .map(|(i, f)| {
            let file = format!("{prefix}-{i:06}");
            std::fs::write(folder.join(&file), &f.bytes).map_err(retryable)?;
            Ok(ImageFile {
                name: f.name,
                pose: f.pose,
                rendered: f.rendered,
                file,
                camera: f.camera,
            })
        })
        .collect()
}

/// Reads the images of a task's folder back.
fn read_images(dir: &Path, list: &[ImageFile]) -> Result<Vec<Fetched>, TaskError> {
    let folder = dir.join(IMAGES_DIR);
    list.iter()
        .map(|e| {
            let bytes = std::fs::read(folder.join(&e.file)).map_err(TaskError::retryable)?;
            Ok(Fetched {
                name: e.name.clone(),
                pose: e.pose,
                bytes: bytes.into(),
                rendered: e.rendered,
                camera: e.camera,
            })
        })
        .collect()
}

/// The train task: preprocesses the images, trains, exports the ONNX file and evaluates it on
/// the test images (blocking).
fn train_task(dir: &Path, reporter: &Reporter) -> Result<(), TaskError> {
    let request: TrainRequest = squeezepose_sandbox::read_json(dir, REQUEST_FILE)?;
    let train_images = read_images(dir, &request.train)?;
    let val_images = read_images(dir, &request.val)?;
    let test_images = read_images(dir, &request.test)?;
    let init = if request.init {
        Some(std::fs::read(dir.join(INIT_FILE)).map_err(TaskError::retryable)?)
    } else {
        None
    };
    let params = &request.params;
    let recipe = recipe(params).map_err(TaskError::permanent)?;
    let (w, h) = recipe.input;
    let spec = recipe.spec();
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
        .data(&pre, real, val, rendered, params.val_fraction)
        .map_err(TaskError::permanent)?;
    let init = match &init {
        Some(bytes) => squeezepose_train::load_init(bytes, &spec).map_err(TaskError::permanent)?,
        None => Init::Scratch,
    };
    let config = TrainConfig {
        checkpoint: None,
        progress: false,
        environment: request.environment.clone(),
        version: format!("job-{}", request.job_id),
        gpu: request.gpu.or(recipe.train.gpu),
        ..recipe.train.clone()
    };
    let epochs = config.planned_epochs(data.train.len()).max(1) as f64;
    let mut observer = |r: &squeezepose_train::EpochRecord| {
        reporter.progress(
            0.05 + 0.8 * r.epoch as f64 / epochs,
            &format!("epoch {} loss {:.4}", r.epoch, r.loss),
        );
        if reporter.is_cancelled() {
            ControlFlow::Break(())
        } else {
            ControlFlow::Continue(())
        }
    };
    let outcome = squeezepose_train::train_observed(&spec, &config, &data, &init, &mut observer)
        .map_err(TaskError::permanent)?;
    let onnx = outcome.to_onnx().map_err(TaskError::permanent)?;
    reporter.progress(0.9, "evaluating on the test split");
    let (summary, files) = if test_images.is_empty() {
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
        "mode": params.mode,
        "input": format!("{w}x{h}"),
        "best_val": outcome.best_val(),
    });
    std::fs::write(dir.join(MODEL_FILE), &onnx).map_err(TaskError::retryable)?;
    let reports = dir.join(REPORTS_DIR);
    std::fs::create_dir_all(&reports).map_err(TaskError::retryable)?;
    let mut names = Vec::new();
    for (name, bytes) in files {
        std::fs::write(reports.join(&name), bytes).map_err(TaskError::retryable)?;
        names.push(name);
    }
    squeezepose_sandbox::write_json(
        dir,
        RESULT_FILE,
        &TrainOutput {
            summary,
            training,
            report_files: names,
        },
    )
}

/// The evaluate task: the candidate (and the version to compare with) on the test images.
fn evaluate_task(dir: &Path, reporter: &Reporter) -> Result<(), TaskError> {
    let request: EvaluateRequest = squeezepose_sandbox::read_json(dir, REQUEST_FILE)?;
    let test = read_images(dir, &request.test)?;
    let candidate = std::fs::read(dir.join(MODEL_FILE)).map_err(TaskError::retryable)?;
    let candidate = evaluate(&candidate, &test)?.summary;
    let other = if request.other {
        reporter.progress(0.5, "evaluating the active version");
        let bytes = std::fs::read(dir.join(OTHER_MODEL_FILE)).map_err(TaskError::retryable)?;
        Some(evaluate(&bytes, &test)?.summary)
    } else {
        None
    };
    squeezepose_sandbox::write_json(dir, RESULT_FILE, &EvaluateOutput { candidate, other })
}
