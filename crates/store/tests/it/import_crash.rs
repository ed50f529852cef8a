//! A dataset import killed with SIGKILL half-way leaves nothing visible, and the same import
//! run again succeeds: [`Images::import`] writes every row in one transaction. The killed
//! importer is this very test binary, re-run in "child" mode.
//!
//! [`Images::import`]: squeezepose_store::images::Images::import

use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use squeezepose_geom::{Pose, UnitQuaternion, Vector3};
use squeezepose_store::environments::EnvironmentFields;
use squeezepose_store::images::{ImageFilter, NewImage, Source, Split};
use squeezepose_store::testsuite::TestDb;
use squeezepose_store::{Store, StoreConfig};

const CHILD_URL: &str = "SQUEEZEPOSE_IMPORT_CHILD_DB";
const CHILD_ENV: &str = "SQUEEZEPOSE_IMPORT_CHILD_ENV";
const CHILD_MARKER: &str = "SQUEEZEPOSE_IMPORT_CHILD_MARKER";

/// Rows of the import: enough that inserting them takes far longer than the parent waits before
/// it kills the child.
const ROWS: usize = 40_000;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_import_killed_half_way_leaves_nothing_and_a_retry_succeeds_sqlite() {
    if child_mode().await {
        return;
    }
    scenario(
        TestDb::sqlite(),
        "an_import_killed_half_way_leaves_nothing_and_a_retry_succeeds_sqlite",
    )
    .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_import_killed_half_way_leaves_nothing_and_a_retry_succeeds_postgres() {
    if child_mode().await {
        return;
    }
    let name = "an_import_killed_half_way_leaves_nothing_and_a_retry_succeeds_postgres";
    let Some(db) = TestDb::postgres(name).await else {
        return;
    };
    scenario(db, name).await;
}

fn rows(env: i64) -> Vec<NewImage> {
    (0..ROWS)
        .map(|i| NewImage {
            environment_id: env,
            name: format!("seq/{i:06}.jpg"),
            split: Split::Train,
            source: Source::Real,
            pose: Pose::new(Vector3::new(i as f64, 0.0, 1.0), UnitQuaternion::identity()),
            camera: None,
            blob_key: format!("sha256/{i:064x}"),
            produced_by_job: None,
        })
        .collect()
}

/// In the child process: say the import starts, then run it (the parent kills it meanwhile).
async fn child_mode() -> bool {
    let Ok(url) = std::env::var(CHILD_URL) else {
        return false;
    };
    let env: i64 = std::env::var(CHILD_ENV).unwrap().parse().unwrap();
    let marker = std::env::var(CHILD_MARKER).unwrap();
    let store = Store::open(StoreConfig::new(url)).await.unwrap();
    let rows = rows(env);
    std::fs::write(&marker, "importing").unwrap();
    let out = store.images().import(env, &rows, None).await;
    // Reaching here means the kill came late; the parent then sees every row, and says so.
    std::fs::write(
        &marker,
        format!("finished: {:?}", out.map(|i| i.images.len())),
    )
    .unwrap();
    std::future::pending::<()>().await;
    unreachable!()
}

async fn visible(store: &Store, env: i64) -> usize {
    let mut n = 0;
    let mut after = 0;
    loop {
        let page = store
            .images()
            .list(
                env,
                &ImageFilter {
                    after_id: Some(after),
                    limit: Some(10_000),
                    ..Default::default()
                },
            )
            .await
            .unwrap();
        let Some(last) = page.last() else {
            return n;
        };
        after = last.id;
        n += page.len();
    }
}

async fn scenario(db: TestDb, test_name: &str) {
    let store = db.store().await;
    let env = store
        .environments()
        .create("import-crash", EnvironmentFields::default())
        .await
        .unwrap()
        .id;
    let dir = tempfile::tempdir().unwrap();
    let marker = dir.path().join("marker");
    let mut child = Command::new(std::env::current_exe().unwrap())
        .args([
            &crate::libtest_path(module_path!(), test_name),
            "--exact",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(CHILD_URL, &db.url)
        .env(CHILD_ENV, env.to_string())
        .env(CHILD_MARKER, &marker)
        .stdout(Stdio::null())
        .stderr(Stdio::inherit())
        .spawn()
        .unwrap();
    let t = Instant::now();
    while !marker.exists() {
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "the child never started its import"
        );
        if let Some(status) = child.try_wait().unwrap() {
            panic!("the child exited early: {status}");
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    tokio::time::sleep(Duration::from_millis(150)).await;
    child.kill().unwrap(); // SIGKILL
    child.wait().unwrap();
    let said = std::fs::read_to_string(&marker).unwrap();
    assert_eq!(
        said, "importing",
        "the import finished within 150 ms, so this run tested nothing: raise ROWS"
    );
    assert_eq!(visible(&store, env).await, 0, "a killed import left rows");
    // The same import again: no name is taken by the dead one.
    let retry = store.images().import(env, &rows(env), None).await.unwrap();
    assert_eq!(retry.images.len(), ROWS);
    assert_eq!(visible(&store, env).await, ROWS);
}
