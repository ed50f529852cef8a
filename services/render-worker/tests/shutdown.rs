//! The built `squeezepose-render-worker` binary against a fresh database (SQLite, and PostgreSQL
//! when `SQUEEZEPOSE_TEST_POSTGRES` is set; skipped loudly otherwise) and a `file://` blob folder:
//! SIGTERM stops it cleanly (exit status 0) and promptly.

use std::process::Stdio;
use std::time::Duration;

use tokio::io::{AsyncBufReadExt, BufReader};

// The store's test harness: a fresh database per test on either backend and `both_backends!`.
use squeezepose_store::both_backends;
use squeezepose_store::testsuite::TestDb;

both_backends! {
    sigterm_stops_the_worker_cleanly
        => sigterm_stops_the_worker_on_sqlite, sigterm_stops_the_worker_on_postgres;
}

async fn sigterm_stops_the_worker_cleanly(db: &TestDb) {
    // Migrated beforehand, as `squeezepose migrate` does: the worker (not told to migrate)
    // requires the schema and finds it.
    db.store().await;
    let blobs = tempfile::tempdir().unwrap();
    let storage = format!("file://{}", blobs.path().display());
    let mut child = tokio::process::Command::new(env!("CARGO_BIN_EXE_squeezepose-render-worker"))
        .args(["--database-url", &db.url, "--storage", &storage])
        .env("RUST_LOG", "info")
        .env("NO_COLOR", "1")
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit())
        .kill_on_drop(true)
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let mut log = Vec::new();
    // Connected, migrated, signal handlers installed, claiming.
    tokio::time::timeout(Duration::from_secs(60), async {
        while let Some(line) = lines.next_line().await.unwrap() {
            let started = line.contains("worker started");
            log.push(line);
            if started {
                return;
            }
        }
        panic!("the worker exited before it started: {log:#?}");
    })
    .await
    .unwrap_or_else(|_| panic!("the worker did not start within 60 s: {log:#?}"));

    let pid = child.id().unwrap().to_string();
    let kill = std::process::Command::new("kill")
        .args(["-TERM", &pid])
        .status()
        .unwrap();
    assert!(kill.success(), "kill -TERM {pid}: {kill}");
    let status = tokio::time::timeout(Duration::from_secs(10), child.wait())
        .await
        .expect("the worker stopped within 10 s of SIGTERM")
        .unwrap();
    while let Some(line) = lines.next_line().await.unwrap() {
        log.push(line);
    }
    assert!(status.success(), "exited with {status}: {log:#?}");
    for said in ["shutting down", "worker stopped"] {
        assert!(
            log.iter().any(|l| l.contains(said)),
            "no {said:?} in {log:#?}"
        );
    }
}
