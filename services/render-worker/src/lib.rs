//! `squeezepose-render-worker`: claims `render` jobs from the store's queue and renders
//! augmentation views of the environment's current scene (DESIGN §6, §7).
//!
//! A render job (payload [`squeezepose_jobs::RenderParams`]) samples `count` poses around the environment's real
//! training poses (or above the mesh, or along them), renders them with the environment's camera
//! (scaled down to at most `max_width` pixels wide), and stores each view as a JPEG blob and an
//! image of the training split marked `rendered`, named `render/<job>/<n>.jpg`. Poses come from a
//! seeded sampler, so a re-run of the job after a crash produces the same names and
//! [`squeezepose_store::images::Images::create_or_get`] publishes each view once.
//!
//! Run it alone with `squeezepose-render-worker --database-url URL --storage URL`; embed it with
//! [`run`] (as `squeezepose serve` does) or step it with [`RenderWorker::run_once`] in tests.

use std::path::Path;
use std::sync::Arc;

use serde::{Deserialize, Serialize};
use serde_json::{Value, json};
use squeezepose_geom::{Camera, Pose};
use squeezepose_jobs::isolation::{self, job_error as task_error, run_sandboxed};
use squeezepose_jobs::{RenderParams, SamplerKind};
use squeezepose_render::envelope::EnvelopeConfig;
use squeezepose_render::sampler::{PerturbConfig, Sampler, VolumeConfig};
use squeezepose_render::upload::{self, MeshFormat, SceneError};
use squeezepose_render::{RenderOptions, Renderer};
use squeezepose_sandbox::{Limits, Reporter, Sandbox, Task, TaskError};
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::images::{ImageFilter, NewImage, Source, Split};
use squeezepose_store::jobs::JobKind;
use squeezepose_store::scenes::SceneFormat;
use squeezepose_store::worker::{JobContext, JobError, Outcome, Worker, WorkerConfig};
use tokio_util::sync::CancellationToken;

/// The kinds this worker claims.
pub const KINDS: [JobKind; 1] = [JobKind::Render];

/// The camera of an environment's views: its own intrinsics, else those of its first real
/// training image. (The store parses stored cameras; one that does not parse is a permanent
/// failure of the job, never skipped.)
pub async fn environment_camera(
    store: &Store,
    environment_id: i64,
    env_camera: Option<&Camera>,
) -> Result<Option<Camera>, JobError> {
    if let Some(c) = env_camera {
        return Ok(Some(*c));
    }
    let first = store
        .images()
        .list(
            environment_id,
            &ImageFilter {
                split: Some(Split::Train),
                source: Some(Source::Real),
                limit: Some(1),
                ..Default::default()
            },
        )
        .await
        .map_err(JobError::from)?;
    Ok(first.first().and_then(|image| image.camera))
}

/// The sandbox tasks of this worker, for [`squeezepose_sandbox::dispatch`] in `main`.
pub const TASKS: [Task; 1] = [RENDER_TASK];

/// Loads the scene, samples the poses and renders the views (in a child process).
const RENDER_TASK: Task = Task {
    name: "render",
    run: render_task,
};

/// The limits of a render job's process by default: 8 GiB of memory, no CPU limit (a job is
/// cancelled instead). `SQUEEZEPOSE_RENDER_JOB_MEMORY_MB`, `…_CPU_SECONDS` and `…_WALL_SECONDS`
/// override them.
pub const DEFAULT_LIMITS: Limits = Limits {
    memory_bytes: Some(8 << 30),
    cpu_seconds: None,
    wall: None,
};

/// The sandbox of render jobs as the environment configures it (see [`DEFAULT_LIMITS`]).
pub fn sandbox_from_env() -> Sandbox {
    isolation::sandbox_from_env("SQUEEZEPOSE_RENDER_JOB", DEFAULT_LIMITS)
}

/// Shared state of a render worker.
#[derive(Debug, Clone)]
pub struct RenderWorker {
    store: Store,
    blobs: BlobStore,
    sandbox: Sandbox,
}

impl RenderWorker {
    /// A worker over the store and blob store, rendering in child processes limited as the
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
        }
    }

    /// Handles one claimed render job.
    pub async fn handle(&self, ctx: JobContext) -> Result<Value, JobError> {
        let job = ctx.job().clone();
        let params: RenderParams = job.payload_as()?;
        params.validate().map_err(JobError::Permanent)?;
        let env_id = job
            .environment_id
            .ok_or_else(|| JobError::permanent("a render job needs an environment"))?;
        let env = self
            .store
            .environments()
            .get(env_id)
            .await
            .map_err(JobError::from)?
            .ok_or_else(|| JobError::permanent(format!("environment {env_id} is gone")))?;
        let scene_row = self
            .store
            .scenes()
            .current(env_id)
            .await
            .map_err(JobError::retryable)?
            .ok_or_else(|| {
                JobError::permanent(format!("environment {:?} has no scene", env.name))
            })?;
        let camera = environment_camera(&self.store, env_id, env.camera.as_ref())
            .await?
            .ok_or_else(|| {
                JobError::permanent(format!(
                    "environment {:?} has no camera: set one or import images first",
                    env.name
                ))
            })?;
        // A stored pose that does not parse fails the job (the store's error is permanent):
        // dropping it would sample around a different trajectory than the one stored.
        let training: Vec<Pose> = self
            .store
            .images()
            .list(
                env_id,
                &ImageFilter {
                    split: Some(Split::Train),
                    source: Some(Source::Real),
                    limit: Some(10_000),
                    ..Default::default()
                },
            )
            .await
            .map_err(JobError::from)?
            .into_iter()
            .map(|i| i.pose)
            .collect();
        if training.is_empty() && params.sampler != SamplerKind::Volume {
            return Err(JobError::permanent(
                "the environment has no real training images to sample poses around (use sampler volume)",
            ));
        }
        let mesh = self
            .blobs
            .get(&scene_row.blob_key)
            .await
            .map_err(JobError::retryable)?;
        ctx.set_progress(0.05, "loading the scene");
        // A camera stored before cameras were bounded (or written around the store) must not
        // size a render: a view of 8192 x 4e9 pixels is an allocation failure, which aborts.
        let camera = scaled(&camera, params.max_width);
        camera
            .validate()
            .map_err(|e| JobError::permanent(format!("the environment's camera: {e}")))?;
        let views = self
            .render_isolated(&mesh, scene_row.format, &camera, training, &params, &ctx)
            .await?;
        if ctx.is_cancelled() {
            return Err(JobError::retryable("cancelled"));
        }
        let camera_json = serde_json::to_value(camera).map_err(JobError::permanent)?;
        let n = views.len();
        for (i, (pose, jpeg)) in views.into_iter().enumerate() {
            let blob = self
                .blobs
                .put_bytes(jpeg.into())
                .await
                .map_err(JobError::retryable)?;
            self.store
                .images()
                .create_or_get(&NewImage {
                    environment_id: env_id,
                    name: format!("render/{}/{i:05}.jpg", job.id),
                    split: Split::Train,
                    source: Source::Rendered,
                    pose,
                    camera: Some(camera),
                    blob_key: blob.key,
                    produced_by_job: Some(job.id),
                })
                .await
                .map_err(JobError::from)?;
            ctx.set_progress(0.9 + 0.1 * (i + 1) as f64 / n as f64, "storing views");
        }
        tracing::info!(job_id = job.id, environment = %env.name, views = n, "rendered views");
        Ok(json!({
            "views": n,
            "scene_id": scene_row.id,
            "camera": camera_json,
            "sampler": params.sampler,
        }))
    }

    /// Renders in the sandbox: the request and the mesh go into a fresh folder, the child writes
    /// the views there. A child that dies (a limit, a crash) fails the attempt, retryably: a job
    /// that keeps killing its child ends `dead` with the reason.
    async fn render_isolated(
        &self,
        mesh: &[u8],
        format: SceneFormat,
        camera: &Camera,
        training: Vec<Pose>,
        params: &RenderParams,
        ctx: &JobContext,
    ) -> Result<Vec<(Pose, Vec<u8>)>, JobError> {
        let dir = tempfile::tempdir().map_err(JobError::retryable)?;
        let request = RenderRequest {
            format,
            camera: *camera,
            training,
            params: params.clone(),
        };
        tokio::fs::write(dir.path().join(MESH_FILE), mesh)
            .await
            .map_err(JobError::retryable)?;
        squeezepose_sandbox::write_json(dir.path(), REQUEST_FILE, &request).map_err(task_error)?;
        run_sandboxed(&self.sandbox, &RENDER_TASK, dir.path(), ctx).await?;
        let poses: Vec<Pose> =
            squeezepose_sandbox::read_json(dir.path(), VIEWS_FILE).map_err(task_error)?;
        let mut views = Vec::with_capacity(poses.len());
        for (i, pose) in poses.into_iter().enumerate() {
            let jpeg = tokio::fs::read(dir.path().join(view_file(i)))
                .await
                .map_err(JobError::retryable)?;
            views.push((pose, jpeg));
        }
        Ok(views)
    }

    /// One step: claims a render job and handles it ([`Outcome::Empty`] when there is none).
    pub async fn run_once(&self, worker: &mut Worker) -> squeezepose_store::Result<Outcome> {
        let handler = |ctx: JobContext| async move { self.handle(ctx).await };
        worker.run_once(&KINDS, &handler).await
    }
}

/// `camera` scaled down to at most `max_width` pixels wide (distortion-free cameras only).
fn scaled(camera: &Camera, max_width: u32) -> Camera {
    if camera.has_distortion() || camera.width <= max_width {
        return *camera;
    }
    let f = f64::from(max_width) / f64::from(camera.width);
    let (fx, fy) = camera.focal();
    let (cx, cy) = camera.principal_point();
    Camera::pinhole(
        fx * f,
        fy * f,
        cx * f,
        cy * f,
        max_width,
        ((f64::from(camera.height) * f).round() as u32).max(1),
    )
}

/// The loader's name for a stored scene format.
fn mesh_format(format: SceneFormat) -> MeshFormat {
    match format {
        SceneFormat::Obj => MeshFormat::Obj,
        SceneFormat::Gltf => MeshFormat::Gltf,
        SceneFormat::Glb => MeshFormat::Glb,
        SceneFormat::Ply => MeshFormat::Ply,
        SceneFormat::Zip => MeshFormat::Zip,
    }
}

/// Samples the poses and renders them as JPEG files, handing each to `emit` (blocking; parallel
/// over views); answers how many.
fn render_views(
    mesh: &[u8],
    format: SceneFormat,
    camera: &Camera,
    training: &[Pose],
    params: &RenderParams,
    reporter: &Reporter,
    mut emit: impl FnMut(usize, &Pose, Vec<u8>) -> Result<(), TaskError>,
) -> Result<usize, TaskError> {
    let scene = upload::load(mesh, mesh_format(format)).map_err(|e| match e {
        SceneError::Io(e) => TaskError::retryable(e),
        other => TaskError::permanent(other),
    })?;
    let sampler = match params.sampler {
        SamplerKind::Envelope => Sampler::Envelope(EnvelopeConfig::default()),
        SamplerKind::Perturb => Sampler::Perturb(PerturbConfig::default()),
        SamplerKind::Volume => Sampler::Volume(VolumeConfig::default()),
        SamplerKind::Trajectory => Sampler::Trajectory,
    };
    let poses = sampler
        .sample(&scene, camera, training, params.count, params.seed)
        .map_err(TaskError::permanent)?;
    let renderer =
        Renderer::new(&scene, camera, &RenderOptions::default()).map_err(TaskError::permanent)?;
    let mut done = 0;
    for chunk in poses.chunks(16) {
        if reporter.is_cancelled() {
            return Err(TaskError::retryable("cancelled"));
        }
        for (pose, image) in chunk.iter().zip(renderer.render_all(chunk)) {
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, params.jpeg_quality)
                .encode_image(&image)
                .map_err(TaskError::permanent)?;
            emit(done, pose, jpeg)?;
            done += 1;
        }
        reporter.progress(
            0.05 + 0.85 * done as f64 / poses.len().max(1) as f64,
            &format!("rendered {done}/{}", poses.len()),
        );
    }
    Ok(done)
}

/// The mesh's bytes in a render task's folder.
const MESH_FILE: &str = "scene.bin";
/// The [`RenderRequest`] in a render task's folder.
const REQUEST_FILE: &str = "request.json";
/// The poses of the rendered views (JSON), written by the task.
const VIEWS_FILE: &str = "views.json";

/// The JPEG file of view `i` in a render task's folder.
fn view_file(i: usize) -> String {
    format!("view-{i:05}.jpg")
}

/// What a render task is asked to do.
#[derive(Serialize, Deserialize)]
struct RenderRequest {
    format: SceneFormat,
    camera: Camera,
    training: Vec<Pose>,
    params: RenderParams,
}

/// The render task: reads the request and the mesh from `dir`, writes one JPEG per view and the
/// views' poses.
fn render_task(dir: &Path, reporter: &Reporter) -> Result<(), TaskError> {
    let request: RenderRequest = squeezepose_sandbox::read_json(dir, REQUEST_FILE)?;
    let mesh = std::fs::read(dir.join(MESH_FILE)).map_err(TaskError::retryable)?;
    reporter.progress(0.05, "loading the scene");
    let mut poses = Vec::new();
    render_views(
        &mesh,
        request.format,
        &request.camera,
        &request.training,
        &request.params,
        reporter,
        |i, pose, jpeg| {
            std::fs::write(dir.join(view_file(i)), jpeg).map_err(TaskError::retryable)?;
            poses.push(*pose);
            Ok(())
        },
    )?;
    squeezepose_sandbox::write_json(dir, VIEWS_FILE, &poses)
}

/// Runs a render worker until `shutdown` is cancelled.
pub async fn run(
    store: Store,
    blobs: BlobStore,
    config: WorkerConfig,
    shutdown: CancellationToken,
) {
    let state = Arc::new(RenderWorker::new(store.clone(), blobs));
    let handler = move |ctx: JobContext| {
        let state = state.clone();
        async move { state.handle(ctx).await }
    };
    let mut worker = Worker::new(store, config);
    worker.run(&KINDS, &handler, shutdown).await;
}
