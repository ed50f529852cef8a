//! A worker process killed with SIGKILL in the middle of a job: once its lease expires another
//! worker finishes the job, and the job's effects (a model row and a blob, keyed by the job id)
//! exist once. The killed worker is this very test binary, re-run in "child" mode.

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use bytes::Bytes;
use serde_json::{Value, json};
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::environments::EnvironmentFields;
use squeezepose_store::jobs::{JobKind, JobStatus, NewJob};
use squeezepose_store::worker::{JobContext, JobError, Outcome, Worker, WorkerConfig};
use squeezepose_store::{Store, StoreConfig};

use squeezepose_store::testsuite::TestDb;

const CHILD_URL: &str = "SQUEEZEPOSE_CRASH_CHILD_DB";
const CHILD_BLOBS: &str = "SQUEEZEPOSE_CRASH_CHILD_BLOBS";
const CHILD_MARKER: &str = "SQUEEZEPOSE_CRASH_CHILD_MARKER";

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_killed_mid_job_is_finished_by_another_without_duplicate_effects_sqlite() {
    if child_mode().await {
        return;
    }
    crash_scenario(
        TestDb::sqlite(),
        "a_worker_killed_mid_job_is_finished_by_another_without_duplicate_effects_sqlite",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_worker_killed_mid_job_is_finished_by_another_without_duplicate_effects_postgres() {
    if child_mode().await {
        return;
    }
    let name = "a_worker_killed_mid_job_is_finished_by_another_without_duplicate_effects_postgres";
    let Some(db) = TestDb::postgres(name).await else {
        return;
    };
    crash_scenario(db, name).await;
}

/// The job's effects, keyed by its id: a blob at `jobs/<id>/model.onnx` and a model row with
/// `trained_by_job = id`. Running it twice leaves one of each.
async fn publish(store: &Store, blobs: &BlobStore, ctx: &JobContext) -> Result<Value, JobError> {
    let job = ctx.job();
    let key = format!("jobs/{}/model.onnx", job.id);
    blobs
        .put_at(&key, Bytes::from(format!("weights of job {}", job.id)))
        .await
        .map_err(JobError::retryable)?;
    let env = job
        .environment_id
        .ok_or_else(|| JobError::permanent("no environment"))?;
    let model = store
        .models()
        .create_for_job(
            env,
            &key,
            &json!({"attempt": ctx.lease().attempt}),
            Some(job.id),
        )
        .await
        .map_err(JobError::retryable)?;
    Ok(json!({"model_id": model.id, "version": model.version}))
}

fn worker_config(id: &str) -> WorkerConfig {
    let mut c = WorkerConfig::new(id).lease(Duration::from_millis(1500));
    c.poll_min = Duration::from_millis(20);
    c.poll_max = Duration::from_millis(200);
    c.reclaim_every = Duration::from_millis(100);
    c
}

/// In the child process: claim the job, publish its effects, say so, then hang (heartbeating)
/// until killed.
async fn child_mode() -> bool {
    let Ok(url) = std::env::var(CHILD_URL) else {
        return false;
    };
    let blobs = BlobStore::open(&std::env::var(CHILD_BLOBS).unwrap()).unwrap();
    let marker = std::env::var(CHILD_MARKER).unwrap();
    let store = Store::open(StoreConfig::new(url)).await.unwrap();
    let mut worker = Worker::new(store.clone(), worker_config("child-worker"));
    let handler = |ctx: JobContext| {
        let (store, blobs, marker) = (store.clone(), blobs.clone(), marker.clone());
        async move {
            publish(&store, &blobs, &ctx).await?;
            std::fs::write(&marker, ctx.job().id.to_string()).unwrap();
            std::future::pending::<()>().await;
            unreachable!()
        }
    };
    let out = worker.run_once(&[JobKind::Train], &handler).await;
    panic!("the child should have been killed mid-job, but run_once returned {out:?}");
}

async fn crash_scenario(db: TestDb, test_name: &str) {
    let store = db.store().await;
    let dir = tempfile::tempdir().unwrap();
    let blob_url = format!("file://{}/blobs", dir.path().display());
    let blobs = BlobStore::open(&blob_url).unwrap();
    let env = store
        .environments()
        .create("crash", EnvironmentFields::default())
        .await
        .unwrap()
        .id;
    let job_id = store
        .jobs()
        .enqueue(NewJob::new(JobKind::Train, json!({"epochs": 1})).environment(env))
        .await
        .unwrap()
        .job
        .id;

    let marker = dir.path().join("effects-published");
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            &crate::libtest_path(module_path!(), test_name),
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD_URL, &db.url)
        .env(CHILD_BLOBS, &blob_url)
        .env(CHILD_MARKER, &marker)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !marker.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the child never got to the middle of its job"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the child exited early: {status}");
        }
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    let mid = store.jobs().require(job_id).await.unwrap();
    assert_eq!(
        (mid.status, mid.lease_owner.as_deref(), mid.attempts),
        (JobStatus::Running, Some("child-worker"), 1)
    );
    assert_eq!(
        store.models().list(env).await.unwrap().len(),
        1,
        "the child published before dying"
    );

    child.kill().unwrap(); // SIGKILL
    let status = child.wait().unwrap();
    use std::os::unix::process::ExitStatusExt;
    assert_eq!(status.signal(), Some(9), "killed by SIGKILL");

    let mut worker = Worker::new(store.clone(), worker_config("rescuer"));
    let handler = |ctx: JobContext| {
        let (store, blobs) = (store.clone(), blobs.clone());
        async move { publish(&store, &blobs, &ctx).await }
    };
    let t = Instant::now();
    loop {
        match worker.run_once(&[JobKind::Train], &handler).await.unwrap() {
            Outcome::Completed { job_id: id, status } => {
                assert_eq!((id, status), (job_id, JobStatus::Succeeded));
                break;
            }
            Outcome::Empty => {
                assert!(
                    t.elapsed() < Duration::from_secs(30),
                    "the job was never reclaimed"
                );
                tokio::time::sleep(Duration::from_millis(50)).await;
            }
            Outcome::Released { .. } => unreachable!(),
        }
    }
    let done = store.jobs().require(job_id).await.unwrap();
    assert_eq!(done.attempts, 2, "one crashed attempt, one that finished");
    assert_eq!(done.lease_owner.as_deref(), Some("rescuer"));
    let models = store.models().list(env).await.unwrap();
    assert_eq!(
        models.len(),
        1,
        "the re-run did not publish a second model: {models:?}"
    );
    assert_eq!(models[0].trained_by_job, Some(job_id));
    assert_eq!(done.result.unwrap()["model_id"], models[0].id);
    assert_eq!(
        blobs.list(&format!("jobs/{job_id}")).await.unwrap(),
        [format!("jobs/{job_id}/model.onnx")]
    );
}
