//! The render and trainer workers stepped with `run_once` over a real store and blob folder, each
//! test on SQLite and on PostgreSQL (`SQUEEZEPOSE_TEST_POSTGRES`; skipped loudly when unset), on a
//! fresh database: effects keyed by the job id (a re-run publishes nothing twice), permanent
//! failures for jobs that can never succeed, and promotion only of a better model. (Here, beside
//! the CLI, because it needs both workers and no service depends on another.) The jobs run in
//! child processes of the `squeezepose` binary, as in production; one that dies there fails its
//! attempt, and the worker (this process) lives on.

use bytes::Bytes;
use serde_json::json;
use squeezepose_geom::{Camera, Pose};
use squeezepose_jobs::{RetrainParams, retrain_chain};
use squeezepose_model::{ModelMeta, ModelSpec, Weights, write_onnx};
use squeezepose_render_worker::RenderWorker;
use squeezepose_sandbox::{Isolation, Limits, Sandbox};
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::environments::{Environment, EnvironmentFields};
use squeezepose_store::images::{NewImage, Source, Split};
use squeezepose_store::jobs::{JobKind, JobStatus, NewJob};
use squeezepose_store::scenes::SceneFormat;
use squeezepose_store::worker::{Outcome, Worker, WorkerConfig};
use squeezepose_trainer_worker::TrainerWorker;

// The store's test harness: a fresh database per test on either backend and `both_backends!`.
use squeezepose_store::both_backends;
use squeezepose_store::testsuite::TestDb;

both_backends! {
    a_retrain_renders_trains_evaluates_and_promotes_and_a_rerun_publishes_nothing_twice
        => a_retrain_publishes_once_on_sqlite, a_retrain_publishes_once_on_postgres;
    a_candidate_worse_than_the_active_model_is_not_promoted
        => a_worse_candidate_is_not_promoted_on_sqlite, a_worse_candidate_is_not_promoted_on_postgres;
    jobs_that_can_never_succeed_fail_at_once_without_retries
        => hopeless_jobs_fail_at_once_on_sqlite, hopeless_jobs_fail_at_once_on_postgres;
    a_stored_pose_that_does_not_parse_fails_the_render_job_instead_of_being_dropped
        => a_bad_stored_pose_fails_the_render_job_on_sqlite, a_bad_stored_pose_fails_the_render_job_on_postgres;
    a_job_that_keeps_killing_its_process_goes_dead_and_the_worker_lives_on
        => a_job_killing_its_process_goes_dead_on_sqlite, a_job_killing_its_process_goes_dead_on_postgres;
}

/// Jobs in child processes of the `squeezepose` binary under `limits`.
fn child_processes(limits: Limits) -> Sandbox {
    Sandbox {
        isolation: Isolation::Program(env!("CARGO_BIN_EXE_squeezepose").into()),
        limits,
    }
}

struct Fixture {
    store: Store,
    blobs: BlobStore,
    env: Environment,
    _dir: tempfile::TempDir,
}

fn jpeg(width: u16, height: u16, seed: u32) -> Vec<u8> {
    let mut rgb = Vec::new();
    for y in 0..u32::from(height) {
        for x in 0..u32::from(width) {
            rgb.extend_from_slice(&[(x * 4 + seed) as u8, (y * 5) as u8, ((x + y) * seed) as u8]);
        }
    }
    let mut out = Vec::new();
    jpeg_encoder::Encoder::new(&mut out, 90)
        .encode(&rgb, width, height, jpeg_encoder::ColorType::Rgb)
        .unwrap();
    out
}

/// An environment with a camera, 12 training and 4 test images (patterns along a line) and a
/// plane scene, in the store on `db` (which outlives the fixture) and a fresh blob folder.
async fn fixture(db: &TestDb) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let store = db.store().await;
    let blobs = BlobStore::open(&format!("file://{}/blobs", dir.path().display())).unwrap();
    let camera = Camera::pinhole(40.0, 40.0, 24.0, 18.0, 48, 36);
    let env = store
        .environments()
        .create(
            "site",
            EnvironmentFields {
                camera: Some(camera),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    for i in 0..16u32 {
        let split = if i < 12 { Split::Train } else { Split::Test };
        let blob = blobs.put_bytes(Bytes::from(jpeg(48, 36, i))).await.unwrap();
        store
            .images()
            .create(&NewImage {
                environment_id: env.id,
                name: format!("img{i}.jpg"),
                split,
                source: Source::Real,
                pose: serde_json::from_value(json!({"position": {"x": f64::from(i) * 0.2, "y": -3.0, "z": 1.0}, "orientation": {"w": std::f64::consts::FRAC_1_SQRT_2, "x": -std::f64::consts::FRAC_1_SQRT_2, "y": 0.0, "z": 0.0}})).unwrap(),
                camera: None,
                blob_key: blob.key,
                produced_by_job: None,
            })
            .await
            .unwrap();
    }
    let obj = b"v -5 0 -5\nv 5 0 -5\nv 5 0 5\nv -5 0 5\nf 1 2 3\nf 1 3 4\n";
    let zip = squeezepose_dataset::archive::zip_of(&[("plane.obj", obj)]);
    let blob = blobs.put_bytes(Bytes::from(zip)).await.unwrap();
    store
        .scenes()
        .create(env.id, &blob.key, SceneFormat::Zip)
        .await
        .unwrap();
    Fixture {
        store,
        blobs,
        env,
        _dir: dir,
    }
}

/// The version of the environment's active model (there must be one).
async fn active_version(f: &Fixture) -> i64 {
    let active = f.store.models().active(f.env.id).await.unwrap();
    active.expect("an active model").version
}

/// Runs both workers until the queue has nothing runnable for them.
async fn drain(f: &Fixture) -> Vec<(i64, JobStatus)> {
    let render = RenderWorker::with_sandbox(
        f.store.clone(),
        f.blobs.clone(),
        child_processes(squeezepose_render_worker::DEFAULT_LIMITS),
    );
    let trainer = TrainerWorker::with_sandbox(
        f.store.clone(),
        f.blobs.clone(),
        child_processes(squeezepose_trainer_worker::DEFAULT_LIMITS),
    );
    let mut rw = Worker::new(f.store.clone(), WorkerConfig::new("render-test"));
    let mut tw = Worker::new(f.store.clone(), WorkerConfig::new("trainer-test"));
    let mut done = Vec::new();
    loop {
        let a = render.run_once(&mut rw).await.unwrap();
        let b = trainer.run_once(&mut tw).await.unwrap();
        for o in [a, b] {
            if let Outcome::Completed { job_id, status } = o {
                done.push((job_id, status));
            }
        }
        if a == Outcome::Empty && b == Outcome::Empty {
            return done;
        }
    }
}

/// Puts a finished job back in the queue, as if its worker had died after its effects and
/// before recording the result.
async fn requeue(store: &Store, id: i64) {
    sqlx::query(
        "UPDATE jobs SET status = 'queued', result = NULL, finished_at = NULL, lease_owner = NULL, \
         lease_expires_at = NULL WHERE id = $1",
    )
    .bind(id)
    .execute(store.pool())
    .await
    .unwrap();
}

fn small_retrain() -> RetrainParams {
    serde_json::from_value(json!({
        "render": {"count": 4, "max_width": 48},
        "train": {"mode": "head", "epochs": 2, "input": "48x36", "batch_size": 8, "patience": 0},
    }))
    .unwrap()
}

async fn a_retrain_renders_trains_evaluates_and_promotes_and_a_rerun_publishes_nothing_twice(
    db: &TestDb,
) {
    let f = fixture(db).await;
    let chain = retrain_chain(f.env.id, &small_retrain(), 0, None);
    let jobs = f.store.jobs().enqueue_chain(chain).await.unwrap();
    let ids: Vec<i64> = jobs.iter().map(|e| e.job.id).collect();
    let done = drain(&f).await;
    let mut errors = Vec::new();
    for &id in &ids {
        errors.push(f.store.jobs().require(id).await.unwrap().error);
    }
    assert_eq!(
        done,
        ids.iter()
            .map(|&i| (i, JobStatus::Succeeded))
            .collect::<Vec<_>>(),
        "{errors:?}"
    );
    let retrain = f.store.jobs().require(ids[3]).await.unwrap();
    let result = retrain.result.unwrap();
    assert_eq!(result["promoted"], true, "{result}");
    let active = f.store.models().active(f.env.id).await.unwrap().unwrap();
    assert_eq!(active.version, 1);
    assert_eq!(active.trained_by_job, Some(ids[1]));
    assert_eq!(active.metrics["count"], 4, "{}", active.metrics);
    assert_eq!(active.metrics["training"]["rendered_images"], 4);
    // The per-image report and the plots are blobs named in the metrics.
    let files = active.metrics["report_files"].as_object().unwrap();
    assert!(files.contains_key("report.json"), "{files:?}");
    assert!(files.keys().any(|k| k.ends_with(".png")), "{files:?}");
    let report = f
        .blobs
        .get(files["report.json"].as_str().unwrap())
        .await
        .unwrap();
    let report: serde_json::Value = serde_json::from_slice(&report).unwrap();
    assert_eq!(report["per_image"].as_array().unwrap().len(), 4);
    let views = rendered(&f.store, f.env.id).await;
    assert_eq!(views.len(), 4);
    assert!(views.iter().all(|v| v.produced_by_job == Some(ids[0])));

    // The render and train steps run again (a crash before their result was recorded): the same
    // views and the same model version, nothing new.
    requeue(&f.store, ids[0]).await;
    requeue(&f.store, ids[1]).await;
    let again = drain(&f).await;
    assert_eq!(
        again,
        vec![
            (ids[0], JobStatus::Succeeded),
            (ids[1], JobStatus::Succeeded)
        ]
    );
    assert_eq!(rendered(&f.store, f.env.id).await, views);
    assert_eq!(f.store.models().list(f.env.id).await.unwrap().len(), 1);
    let train = f.store.jobs().require(ids[1]).await.unwrap();
    assert_eq!(train.result.unwrap()["model_version"], 1);
}

async fn a_candidate_worse_than_the_active_model_is_not_promoted(db: &TestDb) {
    let f = fixture(db).await;
    // Train a model (version 1), promote it.
    let chain = retrain_chain(f.env.id, &small_retrain(), 0, None);
    f.store.jobs().enqueue_chain(chain).await.unwrap();
    drain(&f).await;
    assert_eq!(active_version(&f).await, 1);
    // An untrained model that answers the same pose everywhere, far away: version 2.
    let spec = ModelSpec::squeezenet11(48, 36);
    let meta = ModelMeta {
        position_centre: [1000.0, 1000.0, 1000.0],
        ..ModelMeta::default()
    };
    let onnx = write_onnx(&spec, &Weights::kaiming(&spec, 9), &meta).unwrap();
    let blob = f.blobs.put_bytes(Bytes::from(onnx)).await.unwrap();
    let bad = f
        .store
        .models()
        .create_for_job(f.env.id, &blob.key, &json!({}), None)
        .await
        .unwrap();
    assert_eq!(bad.version, 2);
    let chain = vec![
        NewJob::new(
            JobKind::Evaluate,
            json!({"version": 2, "compare_with_active": true}),
        )
        .environment(f.env.id),
        NewJob::new(JobKind::Retrain, json!({})).environment(f.env.id),
    ];
    let jobs = f.store.jobs().enqueue_chain(chain).await.unwrap();
    drain(&f).await;
    let evaluation = f.store.jobs().require(jobs[0].job.id).await.unwrap();
    let e = evaluation.result.unwrap();
    assert_eq!(e["better"], false, "{e}");
    assert_eq!(e["active"]["model_version"], 1, "{e}");
    let retrain = f.store.jobs().require(jobs[1].job.id).await.unwrap();
    assert_eq!(retrain.status, JobStatus::Succeeded);
    assert_eq!(retrain.result.unwrap()["promoted"], false);
    assert_eq!(active_version(&f).await, 1);
}

async fn jobs_that_can_never_succeed_fail_at_once_without_retries(db: &TestDb) {
    let f = fixture(db).await;
    let bare = f
        .store
        .environments()
        .create("bare", EnvironmentFields::default())
        .await
        .unwrap();
    let jobs = [
        // No scene, no camera, no images.
        NewJob::new(JobKind::Render, json!({})).environment(bare.id),
        // No training images.
        NewJob::new(JobKind::Train, json!({"epochs": 1})).environment(bare.id),
        // Malformed parameters.
        NewJob::new(JobKind::Train, json!({"epochs": "many"})).environment(f.env.id),
        // A version that does not exist.
        NewJob::new(JobKind::Evaluate, json!({"version": 42})).environment(f.env.id),
        // No environment at all.
        NewJob::new(JobKind::Render, json!({})),
    ];
    let mut ids = Vec::new();
    for j in jobs {
        ids.push(f.store.jobs().enqueue(j).await.unwrap().job.id);
    }
    let done = drain(&f).await;
    assert_eq!(done.len(), ids.len(), "{done:?}");
    for id in ids {
        let job = f.store.jobs().require(id).await.unwrap();
        assert_eq!(job.status, JobStatus::Failed, "{job:?}");
        assert_eq!(job.attempts, 1);
        assert!(job.error.unwrap()["message"].is_string());
    }
}

async fn a_stored_pose_that_does_not_parse_fails_the_render_job_instead_of_being_dropped(
    db: &TestDb,
) {
    let f = fixture(db).await;
    let blob = f
        .blobs
        .put_bytes(Bytes::from(jpeg(48, 36, 99)))
        .await
        .unwrap();
    let image = f
        .store
        .images()
        .create(&NewImage {
            environment_id: f.env.id,
            name: "bad-pose.jpg".into(),
            split: Split::Train,
            source: Source::Real,
            pose: Pose::identity(),
            camera: None,
            blob_key: blob.key,
            produced_by_job: None,
        })
        .await
        .unwrap();
    // Written behind the store's back: the store's typed columns cannot hold it.
    sqlx::query(r#"UPDATE images SET pose = '{"position":"nowhere"}' WHERE id = $1"#)
        .bind(image.id)
        .execute(f.store.pool())
        .await
        .unwrap();
    let id = f
        .store
        .jobs()
        .enqueue(NewJob::new(JobKind::Render, json!({"count": 2})).environment(f.env.id))
        .await
        .unwrap()
        .job
        .id;
    drain(&f).await;
    let job = f.store.jobs().require(id).await.unwrap();
    assert_eq!(job.status, JobStatus::Failed, "{job:?}");
    assert_eq!(job.attempts, 1);
    let message = job.error.unwrap()["message"].as_str().unwrap().to_owned();
    assert!(
        message.contains("bad-pose.jpg") && message.contains("stored pose"),
        "{message}"
    );
}

async fn a_job_that_keeps_killing_its_process_goes_dead_and_the_worker_lives_on(db: &TestDb) {
    let f = fixture(db).await;
    // A camera of 12 MP: its frame and depth buffers need far more than the 64 MiB the job's
    // process may use, so every attempt dies allocating them.
    f.store
        .environments()
        .update(
            f.env.id,
            EnvironmentFields {
                camera: Some(Camera::pinhole(3000.0, 3000.0, 2000.0, 1500.0, 4000, 3000)),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    let job = f
        .store
        .jobs()
        .enqueue(
            NewJob::new(JobKind::Render, json!({"count": 2, "max_width": 4000}))
                .environment(f.env.id)
                .max_attempts(2),
        )
        .await
        .unwrap()
        .job;
    let limits = Limits {
        memory_bytes: Some(64 << 20),
        ..Default::default()
    };
    let render =
        RenderWorker::with_sandbox(f.store.clone(), f.blobs.clone(), child_processes(limits));
    let mut worker = Worker::new(f.store.clone(), WorkerConfig::new("render-test"));
    let mut attempts = 0;
    let job = loop {
        let outcome = render.run_once(&mut worker).await.unwrap();
        let now = f.store.jobs().require(job.id).await.unwrap();
        if now.status == JobStatus::Dead {
            break now;
        }
        if let Outcome::Completed { .. } = outcome {
            attempts += 1;
            assert_eq!(now.status, JobStatus::Queued, "{now:?}");
        }
        assert!(
            attempts <= 2,
            "the job should be dead after two attempts: {now:?}"
        );
        // Skip the backoff.
        sqlx::query("UPDATE jobs SET run_after = 0 WHERE id = $1")
            .bind(job.id)
            .execute(f.store.pool())
            .await
            .unwrap();
    };
    assert_eq!(job.attempts, 2);
    let error = job.error.expect("an error");
    let message = error["message"].as_str().unwrap();
    // (An allocation beyond the limit aborts; on a machine with very many cores a thread's
    // stack may be the allocation that fails, and that is a panic.)
    assert!(
        message.starts_with("the render process was aborted (SIGABRT)")
            || message.starts_with("the render process panicked"),
        "{message}"
    );
    assert!(message.ends_with("(limits: 64 MiB of memory)"), "{message}");
    // Nothing was published, and this process (the worker) still runs jobs: with room to work
    // in, the same environment renders.
    assert_eq!(rendered(&f.store, f.env.id).await.len(), 0);
    let ok = f
        .store
        .jobs()
        .enqueue(
            NewJob::new(JobKind::Render, json!({"count": 2, "max_width": 64}))
                .environment(f.env.id),
        )
        .await
        .unwrap()
        .job;
    let render = RenderWorker::with_sandbox(
        f.store.clone(),
        f.blobs.clone(),
        child_processes(squeezepose_render_worker::DEFAULT_LIMITS),
    );
    assert_eq!(
        render.run_once(&mut worker).await.unwrap(),
        Outcome::Completed {
            job_id: ok.id,
            status: JobStatus::Succeeded
        }
    );
    assert_eq!(rendered(&f.store, f.env.id).await.len(), 2);
}

/// The environment's rendered images.
async fn rendered(store: &Store, env: i64) -> Vec<squeezepose_store::images::Image> {
    store
        .images()
        .list(
            env,
            &squeezepose_store::images::ImageFilter {
                source: Some(Source::Rendered),
                ..Default::default()
            },
        )
        .await
        .unwrap()
}
