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

use std::sync::Arc;

use serde_json::{Value, json};
use squeezepose_geom::{Camera, Pose};
use squeezepose_jobs::{RenderParams, SamplerKind};
use squeezepose_render::envelope::EnvelopeConfig;
use squeezepose_render::sampler::{PerturbConfig, Sampler, VolumeConfig};
use squeezepose_render::upload::{self, MeshFormat, SceneError};
use squeezepose_render::{RenderOptions, Renderer};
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

/// Shared state of a render worker.
#[derive(Debug, Clone)]
pub struct RenderWorker {
    store: Store,
    blobs: BlobStore,
}

impl RenderWorker {
    /// A worker over the store and blob store.
    pub fn new(store: Store, blobs: BlobStore) -> Self {
        Self { store, blobs }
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
        let views = {
            let ctx = ctx.clone();
            let params = params.clone();
            let format = scene_row.format;
            tokio::task::spawn_blocking(move || {
                render_views(&mesh, format, &camera, &training, &params, &ctx)
            })
            .await
            .map_err(|e| JobError::permanent(format!("rendering failed: {e}")))??
        };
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

/// Samples the poses and renders them as JPEG files (blocking; parallel over views).
fn render_views(
    mesh: &[u8],
    format: SceneFormat,
    camera: &Camera,
    training: &[Pose],
    params: &RenderParams,
    ctx: &JobContext,
) -> Result<Vec<(Pose, Vec<u8>)>, JobError> {
    let scene = upload::load(mesh, mesh_format(format)).map_err(|e| match e {
        SceneError::Io(e) => JobError::retryable(e),
        other => JobError::permanent(other),
    })?;
    let sampler = match params.sampler {
        SamplerKind::Envelope => Sampler::Envelope(EnvelopeConfig::default()),
        SamplerKind::Perturb => Sampler::Perturb(PerturbConfig::default()),
        SamplerKind::Volume => Sampler::Volume(VolumeConfig::default()),
        SamplerKind::Trajectory => Sampler::Trajectory,
    };
    let poses = sampler
        .sample(&scene, camera, training, params.count, params.seed)
        .map_err(JobError::permanent)?;
    let renderer =
        Renderer::new(&scene, camera, &RenderOptions::default()).map_err(JobError::permanent)?;
    let mut out = Vec::with_capacity(poses.len());
    for chunk in poses.chunks(16) {
        if ctx.is_cancelled() {
            return Err(JobError::retryable("cancelled"));
        }
        for (pose, image) in chunk.iter().zip(renderer.render_all(chunk)) {
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, params.jpeg_quality)
                .encode_image(&image)
                .map_err(JobError::permanent)?;
            out.push((*pose, jpeg));
        }
        ctx.set_progress(
            0.05 + 0.85 * out.len() as f64 / poses.len().max(1) as f64,
            format!("rendered {}/{}", out.len(), poses.len()),
        );
    }
    Ok(out)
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
