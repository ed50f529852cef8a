//! The store's conformance suite: every test runs against SQLite and against PostgreSQL
//! (`SQUEEZEPOSE_TEST_POSTGRES`; skipped loudly when unset), each on a fresh database.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use squeezepose_geom::{Camera, Geodetic, Pose};
use squeezepose_store::environments::EnvironmentFields;
use squeezepose_store::images::{ImageFilter, NewImage, Source, Split};
use squeezepose_store::jobs::{Failure, Heartbeat, JobFilter, JobKind, JobStatus, NewJob};
use squeezepose_store::keys::Role;
use squeezepose_store::models::ModelStatus;
use squeezepose_store::scenes::SceneFormat;
use squeezepose_store::worker::{JobContext, JobError, Outcome, Worker, WorkerConfig};
use squeezepose_store::{Error, ManualClock, Store};
use tokio_util::sync::CancellationToken;

use squeezepose_store::both_backends;
use squeezepose_store::testsuite::{Kind, TestDb};

const SEC: i64 = 1000;

both_backends! {
    migrations_run_once_even_when_many_processes_start_together => migrations_run_once_even_when_many_processes_start_together_sqlite, migrations_run_once_even_when_many_processes_start_together_postgres;
    environments_are_created_found_updated_and_deleted => environments_are_created_found_updated_and_deleted_sqlite, environments_are_created_found_updated_and_deleted_postgres;
    images_scenes_and_models_round_trip => images_scenes_and_models_round_trip_sqlite, images_scenes_and_models_round_trip_postgres;
    an_activation_is_announced_by_the_store_once_it_commits => an_activation_is_announced_sqlite, an_activation_is_announced_postgres;
    api_keys_verify_only_their_own_unrevoked_secret => api_keys_verify_only_their_own_unrevoked_secret_sqlite, api_keys_verify_only_their_own_unrevoked_secret_postgres;
    an_imported_key_verifies_once_and_importing_it_again_changes_nothing => an_imported_key_sqlite, an_imported_key_postgres;
    audit_log_appends_and_pages_newest_first => audit_log_appends_and_pages_newest_first_sqlite, audit_log_appends_and_pages_newest_first_postgres;
    an_import_is_all_or_nothing_and_sets_a_missing_camera => an_import_is_all_or_nothing_and_sets_a_missing_camera_sqlite, an_import_is_all_or_nothing_and_sets_a_missing_camera_postgres;
    the_same_idempotency_key_gives_the_same_job => the_same_idempotency_key_gives_the_same_job_sqlite, the_same_idempotency_key_gives_the_same_job_postgres;
    claims_follow_kinds_priority_and_run_after => claims_follow_kinds_priority_and_run_after_sqlite, claims_follow_kinds_priority_and_run_after_postgres;
    heartbeats_extend_the_lease_and_record_progress => heartbeats_extend_the_lease_and_record_progress_sqlite, heartbeats_extend_the_lease_and_record_progress_postgres;
    failures_back_off_exponentially_then_the_job_dies => failures_back_off_exponentially_then_the_job_dies_sqlite, failures_back_off_exponentially_then_the_job_dies_postgres;
    cancel_stops_a_queued_job_now_and_a_running_one_at_its_heartbeat => cancel_stops_a_queued_job_now_and_a_running_one_at_its_heartbeat_sqlite, cancel_stops_a_queued_job_now_and_a_running_one_at_its_heartbeat_postgres;
    expired_leases_are_reclaimed_and_the_late_worker_is_refused => expired_leases_are_reclaimed_and_the_late_worker_is_refused_sqlite, expired_leases_are_reclaimed_and_the_late_worker_is_refused_postgres;
    a_child_runs_after_its_parent_succeeds_and_fails_with_it => a_child_runs_after_its_parent_succeeds_and_fails_with_it_sqlite, a_child_runs_after_its_parent_succeeds_and_fails_with_it_postgres;
    jobs_are_listed_filtered_and_counted => jobs_are_listed_filtered_and_counted_sqlite, jobs_are_listed_filtered_and_counted_postgres;
    finished_jobs_are_read_in_the_order_they_ended => finished_jobs_are_read_in_the_order_they_ended_sqlite, finished_jobs_are_read_in_the_order_they_ended_postgres;
    unknown_kinds_and_malformed_payloads_are_rejected_without_stopping_workers => unknown_kinds_and_malformed_payloads_are_rejected_without_stopping_workers_sqlite, unknown_kinds_and_malformed_payloads_are_rejected_without_stopping_workers_postgres;
    run_once_handles_one_job_then_reports_empty => run_once_handles_one_job_then_reports_empty_sqlite, run_once_handles_one_job_then_reports_empty_postgres;
    the_worker_loop_heartbeats_while_a_long_handler_runs => the_worker_loop_heartbeats_while_a_long_handler_runs_sqlite, the_worker_loop_heartbeats_while_a_long_handler_runs_postgres;
    shutdown_lets_a_quick_job_finish_and_releases_a_slow_one => shutdown_lets_a_quick_job_finish_and_releases_a_slow_one_sqlite, shutdown_lets_a_quick_job_finish_and_releases_a_slow_one_postgres;
    eight_workers_complete_4000_jobs_exactly_once => eight_workers_complete_4000_jobs_exactly_once_sqlite, eight_workers_complete_4000_jobs_exactly_once_postgres;
    a_database_down_at_start_is_retried_until_it_comes_up => a_database_down_at_start_is_retried_until_it_comes_up_sqlite, a_database_down_at_start_is_retried_until_it_comes_up_postgres;
    an_enqueue_wakes_an_idle_worker => an_enqueue_wakes_an_idle_worker_sqlite, an_enqueue_wakes_an_idle_worker_postgres;
    a_database_outage_mid_run_loses_no_job => a_database_outage_mid_run_loses_no_job_sqlite, a_database_outage_mid_run_loses_no_job_postgres;
    typed_columns_keep_their_json_and_a_bad_stored_value_is_an_error => typed_columns_keep_their_json_and_a_bad_stored_value_is_an_error_sqlite, typed_columns_keep_their_json_and_a_bad_stored_value_is_an_error_postgres;
    the_blobs_of_an_interrupted_upload_are_deleted_and_nothing_else => the_blobs_of_an_interrupted_upload_are_deleted_sqlite, the_blobs_of_an_interrupted_upload_are_deleted_postgres;
}

async fn the_blobs_of_an_interrupted_upload_are_deleted_and_nothing_else(db: &TestDb) {
    use squeezepose_store::blobs::BlobStore;
    let (store, clock) = clocked(&db.store().await);
    let dir = tempfile::tempdir().unwrap();
    let blobs = BlobStore::open(&format!("file://{}", dir.path().display())).unwrap();
    let env = store
        .environments()
        .create("yard", EnvironmentFields::default())
        .await
        .unwrap()
        .id;
    let staging = store.staging();
    // Stages its key, writes the blob (as an upload does) and answers the key.
    let upload = |content: &'static [u8], batch: String| {
        let (staging, blobs) = (store.staging(), blobs.clone());
        async move {
            let key = squeezepose_store::blobs::key_of(content);
            staging
                .add(&batch, std::slice::from_ref(&key))
                .await
                .unwrap();
            let stored = blobs
                .put_bytes(bytes::Bytes::from_static(content))
                .await
                .unwrap();
            assert_eq!(stored.key, key);
            key
        }
    };
    // An import that committed its rows but died before unstaging…
    let committed = upload(b"committed image", staging.new_batch()).await;
    store
        .images()
        .create(&NewImage {
            environment_id: env,
            name: "a.jpg".into(),
            split: Split::Train,
            source: Source::Real,
            pose: pose(1.0),
            camera: None,
            blob_key: committed.clone(),
            produced_by_job: None,
        })
        .await
        .unwrap();
    // …one killed before its commit, one whose content a newer upload is writing again…
    let orphan = upload(b"orphaned image", staging.new_batch()).await;
    let again = upload(b"uploaded twice", staging.new_batch()).await;
    let unrelated = blobs
        .put_bytes(bytes::Bytes::from_static(b"a report nobody staged"))
        .await
        .unwrap()
        .key;
    clock.advance(2 * 3600 * SEC);
    let fresh_batch = staging.new_batch();
    assert_eq!(upload(b"uploaded twice", fresh_batch.clone()).await, again);
    let fresh = upload(b"an upload under way", fresh_batch.clone()).await;
    assert_eq!(staging.count().await.unwrap(), 5);

    let deleted = staging
        .collect(&blobs, Duration::from_secs(3600))
        .await
        .unwrap();
    assert_eq!(deleted, 1, "only the orphan goes");
    assert!(!blobs.exists(&orphan).await.unwrap());
    for kept in [&committed, &again, &fresh, &unrelated] {
        assert!(blobs.exists(kept).await.unwrap(), "{kept} was deleted");
    }
    // The stale batches are forgotten; the upload under way keeps its keys until it unstages.
    assert_eq!(staging.count().await.unwrap(), 2);
    staging.unstage(&fresh_batch).await.unwrap();
    assert_eq!(staging.count().await.unwrap(), 0);
    // Collecting again finds nothing to do.
    assert_eq!(staging.collect(&blobs, Duration::ZERO).await.unwrap(), 0);
}

async fn an_activation_is_announced_by_the_store_once_it_commits(db: &TestDb) {
    let store = db.store().await;
    let env = store
        .environments()
        .create("hall", EnvironmentFields::default())
        .await
        .unwrap();
    let v1 = store
        .models()
        .create_for_job(env.id, "sha256/aa", &json!({}), None)
        .await
        .unwrap();
    if db.kind == Kind::Sqlite {
        // Nothing to announce to (SQLite replicas poll); activation works the same.
        store.models().activate(env.id, v1.version).await.unwrap();
        store.models().announce("hall").await.unwrap();
        return;
    }
    let mut listener = sqlx::postgres::PgListener::connect(&db.url).await.unwrap();
    listener
        .listen(squeezepose_store::models::MODELS_CHANNEL)
        .await
        .unwrap();
    // A refused activation (no such version) rolls back and announces nothing; the good one
    // announces the environment's name.
    assert!(store.models().activate(env.id, 99).await.is_err());
    store.models().activate(env.id, v1.version).await.unwrap();
    let n = tokio::time::timeout(Duration::from_secs(10), listener.recv())
        .await
        .expect("the activation is announced")
        .unwrap();
    assert_eq!(n.payload(), "hall");
    store.models().announce("hall").await.unwrap();
    let n = tokio::time::timeout(Duration::from_secs(10), listener.recv())
        .await
        .expect("the announcement arrives")
        .unwrap();
    assert_eq!(n.payload(), "hall");
    assert!(
        tokio::time::timeout(Duration::from_millis(300), listener.recv())
            .await
            .is_err(),
        "one notification per change"
    );
    // The store's own listener (the one `LISTEN` connection the workers share) hands the same
    // announcements to every subscriber, after a first resync.
    let a = store.model_notices().expect("postgres has notices");
    let b = store.model_notices().unwrap();
    let next = |mut rx: tokio::sync::broadcast::Receiver<squeezepose_store::ModelNotice>| async move {
        loop {
            let n = tokio::time::timeout(Duration::from_secs(10), rx.recv())
                .await
                .expect("a notice arrives")
                .unwrap();
            if n != squeezepose_store::ModelNotice::Resync {
                return n;
            }
        }
    };
    let (wait_a, wait_b) = (next(a), next(b));
    // Give the listener time to connect (its first resync) before announcing.
    tokio::time::sleep(Duration::from_millis(500)).await;
    store.models().announce("hall").await.unwrap();
    let hall = squeezepose_store::ModelNotice::Activated {
        environment: "hall".into(),
    };
    assert_eq!(wait_a.await, hall);
    assert_eq!(wait_b.await, hall);
}

fn clocked(store: &Store) -> (Store, ManualClock) {
    let clock = ManualClock::new(1_700_000_000_000);
    (store.with_clock(Arc::new(clock.clone())), clock)
}

async fn migrations_run_once_even_when_many_processes_start_together(db: &TestDb) {
    let opens = (0..4).map(|_| {
        let cfg = db.config();
        tokio::spawn(async move { Store::open(cfg).await })
    });
    let stores: Vec<Store> = futures::future::join_all(opens)
        .await
        .into_iter()
        .map(|r| r.expect("task").expect("every concurrent open succeeds"))
        .collect();
    let store = &stores[0];
    let row: (i64,) = sqlx::query_as("SELECT COUNT(*) FROM _sqlx_migrations")
        .fetch_one(store.pool())
        .await
        .unwrap();
    let files = std::fs::read_dir(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/../../migrations/sqlite"
    ))
    .unwrap()
    .count() as i64;
    assert_eq!(row.0, files, "each migration is recorded once");
    // Opening again is a no-op.
    let again = db.store().await;
    again
        .environments()
        .create("after-reopen", EnvironmentFields::default())
        .await
        .unwrap();
    assert_eq!(store.environments().list().await.unwrap().len(), 1);
}

async fn environments_are_created_found_updated_and_deleted(db: &TestDb) {
    let store = db.store().await;
    let envs = store.environments();
    let fields = EnvironmentFields {
        description: Some("campus".into()),
        camera: Some(camera()),
        geodetic_origin: Some(origin()),
        extent: None,
    };
    let e = envs.create("kings-college", fields).await.unwrap();
    assert_eq!(e.name, "kings-college");
    assert_eq!(e.camera, Some(camera()));
    assert_eq!(e.geodetic_origin, Some(origin()));
    assert!(matches!(
        envs.create("kings-college", EnvironmentFields::default())
            .await,
        Err(Error::AlreadyExists {
            what: "environment",
            ..
        })
    ));
    for bad in [
        "bad name!",
        "",
        ".",
        "..",
        "-rf",
        ".hidden",
        "_x",
        &"a".repeat(129),
    ] {
        assert!(
            matches!(
                envs.create(bad, EnvironmentFields::default()).await,
                Err(Error::InvalidArgument(_))
            ),
            "{bad:?} accepted as an environment name"
        );
    }
    // A description has a bound too, on create and on update.
    let long = EnvironmentFields {
        description: Some("d".repeat(4097)),
        ..Default::default()
    };
    assert!(matches!(
        envs.create("long", long.clone()).await,
        Err(Error::InvalidArgument(m)) if m.contains("at most 4096 bytes")
    ));
    assert!(matches!(
        envs.update(e.id, long).await,
        Err(Error::InvalidArgument(_))
    ));
    for good in ["a", "9", "a.b-c_d", &"a".repeat(128)] {
        let e = envs
            .create(good, EnvironmentFields::default())
            .await
            .unwrap();
        assert_eq!(e.name, good);
        assert!(envs.delete(e.id).await.unwrap());
    }
    assert_eq!(
        envs.get_by_name("kings-college").await.unwrap().unwrap().id,
        e.id
    );
    let u = envs
        .update(
            e.id,
            EnvironmentFields {
                description: Some("Cambridge".into()),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    assert_eq!(u.description, "Cambridge");
    assert_eq!(
        u.geodetic_origin, e.geodetic_origin,
        "fields not given stay"
    );
    envs.create("a-first", EnvironmentFields::default())
        .await
        .unwrap();
    let names: Vec<String> = envs
        .list()
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.name)
        .collect();
    assert_eq!(names, ["a-first", "kings-college"]);
    // Deleting cascades to the environment's rows.
    let job = store
        .jobs()
        .enqueue(NewJob::new(JobKind::Train, json!({})).environment(e.id))
        .await
        .unwrap()
        .job;
    assert!(envs.delete(e.id).await.unwrap());
    assert!(!envs.delete(e.id).await.unwrap());
    assert!(envs.get(e.id).await.unwrap().is_none());
    assert!(
        store.jobs().get(job.id).await.unwrap().is_none(),
        "jobs cascade with their environment"
    );
    assert!(matches!(
        envs.update(e.id, EnvironmentFields::default()).await,
        Err(Error::NotFound { .. })
    ));
}

fn pose(x: f64) -> Pose {
    serde_json::from_value(json!({"position": {"x": x, "y": 0.0, "z": 1.0}, "orientation": {"w": 1.0, "x": 0.0, "y": 0.0, "z": 0.0}})).unwrap()
}

fn camera() -> Camera {
    serde_json::from_value(json!({"model": "PINHOLE", "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480})).unwrap()
}

fn origin() -> Geodetic {
    serde_json::from_value(json!({"lat": 52.2, "lon": 0.12, "height": 10.0})).unwrap()
}

async fn images_scenes_and_models_round_trip(db: &TestDb) {
    let store = db.store().await;
    let env = store
        .environments()
        .create("shop", EnvironmentFields::default())
        .await
        .unwrap()
        .id;
    let images = store.images();
    let mut new = NewImage {
        environment_id: env,
        name: "seq1/frame-000.png".into(),
        split: Split::Train,
        source: Source::Real,
        pose: pose(1.5),
        camera: None,
        blob_key: "sha256/ab/abc".into(),
        produced_by_job: None,
    };
    let a = images.create(&new).await.unwrap();
    assert_eq!(a.pose, pose(1.5));
    assert_eq!(a.pose.position.x, 1.5);
    assert!(matches!(
        images.create(&new).await,
        Err(Error::AlreadyExists { .. })
    ));
    assert_eq!(
        images.create_or_get(&new).await.unwrap().id,
        a.id,
        "create_or_get is idempotent"
    );
    new.name = "seq1/frame-001.png".into();
    new.split = Split::Test;
    images.create(&new).await.unwrap();
    new.name = "render/1/0.png".into();
    new.source = Source::Rendered;
    assert!(
        matches!(images.create(&new).await, Err(Error::InvalidArgument(_))),
        "rendered never in test"
    );
    new.split = Split::Train;
    images.create(&new).await.unwrap();
    assert_eq!(images.count(env, None).await.unwrap(), 3);
    assert_eq!(images.count(env, Some(Split::Train)).await.unwrap(), 2);
    let rendered = images
        .list(
            env,
            &ImageFilter {
                source: Some(Source::Rendered),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    assert_eq!(rendered.len(), 1);
    assert_eq!(rendered[0].name, "render/1/0.png");
    let page = images
        .list(
            env,
            &ImageFilter {
                after_id: Some(a.id),
                limit: Some(1),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    assert_eq!(page.len(), 1);
    assert!(page[0].id > a.id);

    let scenes = store.scenes();
    assert!(scenes.current(env).await.unwrap().is_none());
    scenes
        .create(env, "sha256/11/11", SceneFormat::Obj)
        .await
        .unwrap();
    let s2 = scenes
        .create(env, "sha256/22/22", SceneFormat::Glb)
        .await
        .unwrap();
    assert_eq!(scenes.current(env).await.unwrap().unwrap(), s2);
    assert_eq!(scenes.list(env).await.unwrap().len(), 2);

    let models = store.models();
    let job1 = store
        .jobs()
        .enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap()
        .job
        .id;
    let job2 = store
        .jobs()
        .enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap()
        .job
        .id;
    let m1 = models
        .create_for_job(env, "sha256/m1", &json!({"median_m": 1.2}), Some(job1))
        .await
        .unwrap();
    let again = models
        .create_for_job(env, "sha256/other", &json!({}), Some(job1))
        .await
        .unwrap();
    assert_eq!(
        again, m1,
        "a second publication by the same job returns the first"
    );
    let m2 = models
        .create_for_job(env, "sha256/m2", &json!({}), Some(job2))
        .await
        .unwrap();
    assert_eq!((m1.version, m2.version), (1, 2));
    assert_eq!(m2.status, ModelStatus::Candidate);
    models.activate(env, 1).await.unwrap();
    let active = models.activate(env, 2).await.unwrap();
    assert_eq!(active.status, ModelStatus::Active);
    assert_eq!(
        models.get(m1.id).await.unwrap().unwrap().status,
        ModelStatus::Retired
    );
    assert_eq!(models.active(env).await.unwrap().unwrap().version, 2);
    // Roll back.
    models.activate(env, 1).await.unwrap();
    assert_eq!(models.active(env).await.unwrap().unwrap().version, 1);
    assert!(matches!(
        models.activate(env, 9).await,
        Err(Error::NotFound { .. })
    ));
    assert_eq!(
        models.active(env).await.unwrap().unwrap().version,
        1,
        "a failed activation changes nothing"
    );
    let m = models
        .set_metrics(m2.id, &json!({"median_m": 0.4}))
        .await
        .unwrap();
    assert_eq!(m.metrics["median_m"], 0.4);
    assert_eq!(
        models
            .list(env)
            .await
            .unwrap()
            .iter()
            .map(|m| m.version)
            .collect::<Vec<_>>(),
        [2, 1]
    );
    assert_eq!(models.get_by_job(job2).await.unwrap().unwrap().id, m2.id);
}

async fn api_keys_verify_only_their_own_unrevoked_secret(db: &TestDb) {
    let store = db.store().await;
    let env = store
        .environments()
        .create("e", EnvironmentFields::default())
        .await
        .unwrap()
        .id;
    let keys = store.api_keys();
    let (plain, key) = keys.create(Role::Operator, Some(env), "ci").await.unwrap();
    assert!(plain.starts_with(&key.prefix));
    let stored: (String,) = sqlx::query_as("SELECT hash FROM api_keys WHERE id = $1")
        .bind(key.id)
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert!(!stored.0.contains(&plain[16..]), "the secret is not stored");
    let v = keys
        .verify(&plain)
        .await
        .unwrap()
        .expect("valid key verifies");
    assert_eq!((v.role, v.environment_id), (Role::Operator, Some(env)));
    assert!(v.role.allows(Role::Reader) && !v.role.allows(Role::Admin));
    let mut wrong = plain.clone();
    let last = wrong.pop().unwrap();
    wrong.push(if last == '0' { '1' } else { '0' });
    assert!(keys.verify(&wrong).await.unwrap().is_none());
    assert!(keys.verify("garbage").await.unwrap().is_none());
    assert!(keys.list().await.unwrap()[0].last_used_at.is_some());
    keys.revoke(key.id).await.unwrap();
    assert!(
        keys.verify(&plain).await.unwrap().is_none(),
        "revoked keys fail"
    );
    assert!(matches!(
        keys.revoke(999).await,
        Err(Error::NotFound { .. })
    ));
}

async fn an_imported_key_verifies_once_and_importing_it_again_changes_nothing(db: &TestDb) {
    let store = db.store().await;
    let keys = store.api_keys();
    let plain = format!("sp_{}_{}", "ab12".repeat(3), "0f".repeat(20));
    assert!(keys.import(&plain, Role::Admin, "bootstrap").await.unwrap());
    assert!(!keys.import(&plain, Role::Admin, "bootstrap").await.unwrap());
    let v = keys
        .verify(&plain)
        .await
        .unwrap()
        .expect("the imported key verifies");
    assert_eq!(
        (v.role, v.environment_id, v.label.as_str()),
        (Role::Admin, None, "bootstrap")
    );
    assert_eq!(keys.list().await.unwrap().len(), 1);
    for bad in [
        "sp_short",
        &plain.to_uppercase(),
        &plain.replace("sp_", "xx_"),
        &format!("{}é", &plain[..54]),
    ] {
        assert!(
            matches!(
                keys.import(bad, Role::Admin, "").await,
                Err(Error::InvalidArgument(_))
            ),
            "{bad:?}"
        );
    }
}

async fn audit_log_appends_and_pages_newest_first(db: &TestDb) {
    let store = db.store().await;
    let log = store.audit_log();
    for i in 0..5 {
        let action = if i % 2 == 0 {
            "model.activate"
        } else {
            "environment.create"
        };
        log.append("cli", action, &format!("env:{i}"), &json!({"i": i}))
            .await
            .unwrap();
    }
    let all = log.list(None, None, 3).await.unwrap();
    assert_eq!(
        all.iter()
            .map(|e| e.details["i"].as_i64().unwrap())
            .collect::<Vec<_>>(),
        [4, 3, 2]
    );
    let next = log.list(None, Some(all[2].id), 10).await.unwrap();
    assert_eq!(next.len(), 2);
    let act = log.list(Some("model.activate"), None, 10).await.unwrap();
    assert_eq!(act.len(), 3);
    assert!(
        act.iter()
            .all(|e| e.action == "model.activate" && e.actor == "cli")
    );
}

async fn an_import_is_all_or_nothing_and_sets_a_missing_camera(db: &TestDb) {
    let store = db.store().await;
    let env = store
        .environments()
        .create("imports", EnvironmentFields::default())
        .await
        .unwrap();
    let image = |name: &str| NewImage {
        environment_id: env.id,
        name: name.into(),
        split: Split::Train,
        source: Source::Real,
        pose: Pose::identity(),
        camera: None,
        blob_key: format!("sha256/{name}"),
        produced_by_job: None,
    };
    let count = || async {
        store
            .images()
            .list(env.id, &ImageFilter::default())
            .await
            .unwrap()
            .len()
    };
    // A name twice in one import: nothing is stored, the camera stays unset.
    let e = store
        .images()
        .import(
            env.id,
            &[image("a"), image("b"), image("a")],
            Some(&camera()),
        )
        .await
        .unwrap_err();
    assert!(
        matches!(e, Error::AlreadyExists { ref value, .. } if value == "a"),
        "{e:?}"
    );
    assert_eq!(count().await, 0);
    let env_now = store.environments().get(env.id).await.unwrap().unwrap();
    assert_eq!(env_now.camera, None);
    // A bad camera on one row: nothing.
    let mut bad = image("c");
    bad.camera = Some(Camera::pinhole(-1.0, 1.0, 1.0, 1.0, 2, 2));
    assert!(
        store
            .images()
            .import(env.id, &[image("a"), bad], None)
            .await
            .is_err()
    );
    assert_eq!(count().await, 0);
    // A good import: every row, and the camera (the environment had none).
    let done = store
        .images()
        .import(env.id, &[image("a"), image("b")], Some(&camera()))
        .await
        .unwrap();
    assert!(done.camera_set);
    assert_eq!(
        done.images
            .iter()
            .map(|i| i.name.as_str())
            .collect::<Vec<_>>(),
        ["a", "b"]
    );
    assert_eq!(count().await, 2);
    // The camera is set only when missing; a taken name fails the next import whole.
    let e = store
        .images()
        .import(env.id, &[image("z"), image("b")], Some(&camera()))
        .await
        .unwrap_err();
    assert!(matches!(e, Error::AlreadyExists { .. }));
    assert_eq!(count().await, 2);
    let again = store
        .images()
        .import(env.id, &[image("z")], Some(&camera()))
        .await
        .unwrap();
    assert!(!again.camera_set);
}

async fn the_same_idempotency_key_gives_the_same_job(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    let a = jobs
        .enqueue(NewJob::new(JobKind::Render, json!({"n": 1})).idempotency_key("upload-42"))
        .await
        .unwrap();
    let b = jobs
        .enqueue(NewJob::new(JobKind::Render, json!({"n": 2})).idempotency_key("upload-42"))
        .await
        .unwrap();
    assert!(a.created && !b.created);
    assert_eq!(a.job.id, b.job.id);
    assert_eq!(b.job.payload, json!({"n": 1}), "the first job stands");
    let err = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})).idempotency_key("upload-42"))
        .await
        .unwrap_err();
    assert!(
        matches!(err, Error::IdempotencyConflict { existing_job, .. } if existing_job == a.job.id)
    );
    // Concurrent enqueues with one key create one job.
    let tasks = (0..8).map(|i| {
        let s = store.clone();
        tokio::spawn(async move {
            s.jobs()
                .enqueue(NewJob::new(JobKind::Train, json!({"i": i})).idempotency_key("race"))
                .await
        })
    });
    let results: Vec<_> = futures::future::join_all(tasks)
        .await
        .into_iter()
        .map(|r| r.unwrap().unwrap())
        .collect();
    assert_eq!(results.iter().filter(|e| e.created).count(), 1);
    assert!(results.iter().all(|e| e.job.id == results[0].job.id));
    assert_eq!(jobs.counts(None).await.unwrap().total(), 2);
    // Keys are unique per environment: another environment's same key is another job, and the
    // client reads back the key it sent.
    let envs = store.environments();
    let a_env = envs
        .create("a", EnvironmentFields::default())
        .await
        .unwrap();
    let b_env = envs
        .create("b", EnvironmentFields::default())
        .await
        .unwrap();
    let in_env = |env: i64, n: i64| {
        NewJob::new(JobKind::Render, json!({"n": n}))
            .environment(env)
            .idempotency_key("upload-42")
    };
    let ja = jobs.enqueue(in_env(a_env.id, 3)).await.unwrap();
    let jb = jobs.enqueue(in_env(b_env.id, 4)).await.unwrap();
    assert!(
        ja.created && jb.created,
        "one environment's key took another's job"
    );
    assert_ne!(ja.job.id, a.job.id);
    assert_ne!(ja.job.id, jb.job.id);
    assert_eq!(jb.job.environment_id, Some(b_env.id));
    assert_eq!(jb.job.idempotency_key.as_deref(), Some("upload-42"));
    let again = jobs.enqueue(in_env(b_env.id, 5)).await.unwrap();
    assert!(!again.created);
    assert_eq!(again.job.id, jb.job.id);
    let batch = jobs
        .enqueue_many(vec![in_env(a_env.id, 6), in_env(b_env.id, 7)])
        .await
        .unwrap();
    assert_eq!(
        batch
            .iter()
            .map(|e| (e.created, e.job.id))
            .collect::<Vec<_>>(),
        vec![(false, ja.job.id), (false, jb.job.id)]
    );
    assert_eq!(jobs.counts(None).await.unwrap().total(), 4);
}

async fn claims_follow_kinds_priority_and_run_after(db: &TestDb) {
    let base = db.store().await;
    let (store, clock) = clocked(&base);
    let jobs = store.jobs();
    let now = store.now_ms();
    let low = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap()
        .job;
    let high = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})).priority(5))
        .await
        .unwrap()
        .job;
    let later = jobs
        .enqueue(
            NewJob::new(JobKind::Train, json!({}))
                .priority(9)
                .run_after(now + 60 * SEC),
        )
        .await
        .unwrap()
        .job;
    let render = jobs
        .enqueue(NewJob::new(JobKind::Render, json!({})))
        .await
        .unwrap()
        .job;
    let lease = Duration::from_secs(30);
    assert!(
        jobs.claim("w", &[JobKind::Evaluate], lease)
            .await
            .unwrap()
            .is_none()
    );
    assert!(jobs.claim("w", &[], lease).await.unwrap().is_none());
    let c = jobs
        .claim("w", &[JobKind::Train], lease)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(
        c.job.id, high.id,
        "highest priority first; the delayed one is not yet runnable"
    );
    assert_eq!(c.job.status, JobStatus::Running);
    assert_eq!((c.job.attempts, c.lease.attempt), (1, 1));
    assert_eq!(c.lease.expires_at, now + 30 * SEC);
    assert_eq!(c.job.lease_owner.as_deref(), Some("w"));
    assert_eq!(
        jobs.claim("w", &[JobKind::Train], lease)
            .await
            .unwrap()
            .unwrap()
            .job
            .id,
        low.id
    );
    assert!(
        jobs.claim("w", &[JobKind::Train], lease)
            .await
            .unwrap()
            .is_none()
    );
    clock.advance(60 * SEC);
    assert_eq!(
        jobs.claim("w", &[JobKind::Train], lease)
            .await
            .unwrap()
            .unwrap()
            .job
            .id,
        later.id
    );
    let r = jobs
        .claim("w2", &[JobKind::Train, JobKind::Render], lease)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(r.job.id, render.id);
}

async fn heartbeats_extend_the_lease_and_record_progress(db: &TestDb) {
    let base = db.store().await;
    let (store, clock) = clocked(&base);
    let jobs = store.jobs();
    jobs.enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap();
    let c = jobs
        .claim("w", &[JobKind::Train], Duration::from_secs(10))
        .await
        .unwrap()
        .unwrap();
    clock.advance(5 * SEC);
    let hb = jobs
        .heartbeat(&c.lease, 0.25, Some("epoch 1/4"), Duration::from_secs(10))
        .await
        .unwrap();
    assert_eq!(
        hb,
        Heartbeat::Continue {
            expires_at: store.now_ms() + 10 * SEC
        }
    );
    let j = jobs.require(c.job.id).await.unwrap();
    assert_eq!(
        (j.progress, j.progress_message.as_deref()),
        (0.25, Some("epoch 1/4"))
    );
    assert_eq!(j.lease_expires_at, Some(store.now_ms() + 10 * SEC));
    jobs.heartbeat(&c.lease, 7.0, None, Duration::from_secs(10))
        .await
        .unwrap();
    assert_eq!(
        jobs.require(c.job.id).await.unwrap().progress,
        1.0,
        "progress is clamped to 0–1"
    );
    // Another worker's lease, or an older attempt's, is refused.
    let mut forged = c.lease.clone();
    forged.worker_id = "intruder".into();
    assert!(matches!(
        jobs.heartbeat(&forged, 0.5, None, Duration::from_secs(10))
            .await,
        Err(Error::LeaseLost { .. })
    ));
    assert!(matches!(
        jobs.complete(&forged, &json!({})).await,
        Err(Error::LeaseLost { .. })
    ));
    let done = jobs.complete(&c.lease, &json!({"ok": true})).await.unwrap();
    assert_eq!(done.status, JobStatus::Succeeded);
    assert_eq!(done.result, Some(json!({"ok": true})));
    assert_eq!(done.lease_expires_at, None);
    // Completing again under the same lease (a lost reply) answers the stored job.
    assert_eq!(
        jobs.complete(&c.lease, &json!({"ok": true}))
            .await
            .unwrap()
            .id,
        done.id
    );
    assert!(matches!(
        jobs.heartbeat(&c.lease, 0.5, None, Duration::from_secs(1))
            .await,
        Err(Error::LeaseLost { .. })
    ));
}

async fn failures_back_off_exponentially_then_the_job_dies(db: &TestDb) {
    let base = db.store().await;
    let (store, clock) = clocked(&base);
    let jobs = store.jobs();
    let id = jobs
        .enqueue(NewJob::new(JobKind::Render, json!({})).max_attempts(3))
        .await
        .unwrap()
        .job
        .id;
    let lease = Duration::from_secs(30);
    for attempt in 1..=2i64 {
        let c = jobs
            .claim("w", &[JobKind::Render], lease)
            .await
            .unwrap()
            .expect("runnable");
        assert_eq!(c.lease.attempt, attempt);
        let now = store.now_ms();
        let j = jobs
            .fail(&c.lease, "disk full", Failure::Retryable)
            .await
            .unwrap();
        assert_eq!(j.status, JobStatus::Queued);
        let delay = j.run_after - now;
        let full = SEC << (attempt - 1); // base 1 s doubling
        assert!(
            delay >= full / 2 && delay <= full,
            "attempt {attempt}: delay {delay} ms not in [{}, {full}]",
            full / 2
        );
        assert_eq!(j.error.as_ref().unwrap()["message"], "disk full");
        assert!(
            jobs.claim("w", &[JobKind::Render], lease)
                .await
                .unwrap()
                .is_none(),
            "not before run_after"
        );
        clock.advance(delay);
    }
    let c = jobs
        .claim("w", &[JobKind::Render], lease)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(c.lease.attempt, 3);
    let j = jobs
        .fail(&c.lease, "disk full again", Failure::Retryable)
        .await
        .unwrap();
    assert_eq!(j.status, JobStatus::Dead, "dead after max_attempts");
    assert!(j.finished_at.is_some());
    assert_eq!(jobs.require(id).await.unwrap().attempts, 3);
    // The backoff keeps doubling up to its cap (60 s in these tests).
    for (attempt, full) in [(3, 4 * SEC), (6, 32 * SEC), (7, 60 * SEC), (30, 60 * SEC)] {
        let d = jobs.backoff_ms(attempt);
        assert!(d >= full / 2 && d <= full, "backoff({attempt}) = {d}");
    }
    // A permanent failure is not retried.
    jobs.enqueue(NewJob::new(JobKind::Render, json!({})).max_attempts(5))
        .await
        .unwrap();
    let c = jobs
        .claim("w", &[JobKind::Render], lease)
        .await
        .unwrap()
        .unwrap();
    let j = jobs
        .fail(&c.lease, "no scene", Failure::Permanent)
        .await
        .unwrap();
    assert_eq!((j.status, j.attempts), (JobStatus::Failed, 1));
    assert_eq!(j.error.as_ref().unwrap()["retryable"], false);
}

async fn cancel_stops_a_queued_job_now_and_a_running_one_at_its_heartbeat(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    let queued = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap()
        .job;
    let child = jobs
        .enqueue(NewJob::new(JobKind::Evaluate, json!({})).parent(queued.id))
        .await
        .unwrap()
        .job;
    assert_eq!(
        jobs.cancel(queued.id).await.unwrap().status,
        JobStatus::Cancelled
    );
    assert_eq!(
        jobs.require(child.id).await.unwrap().status,
        JobStatus::Cancelled,
        "children go with it"
    );
    assert!(
        jobs.claim(
            "w",
            &[JobKind::Train, JobKind::Evaluate],
            Duration::from_secs(5)
        )
        .await
        .unwrap()
        .is_none()
    );

    jobs.enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap();
    let c = jobs
        .claim("w", &[JobKind::Train], Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    let j = jobs.cancel(c.job.id).await.unwrap();
    assert_eq!((j.status, j.cancel_requested), (JobStatus::Running, true));
    assert_eq!(
        jobs.heartbeat(&c.lease, 0.5, None, Duration::from_secs(30))
            .await
            .unwrap(),
        Heartbeat::Cancelled
    );
    let j = jobs.require(c.job.id).await.unwrap();
    assert_eq!(j.status, JobStatus::Cancelled);
    assert!(matches!(
        jobs.complete(&c.lease, &json!({})).await,
        Err(Error::LeaseLost { .. })
    ));
    // A running job whose cancel is pending is cancelled, not retried, when its attempt fails.
    jobs.enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap();
    let c2 = jobs
        .claim("w", &[JobKind::Train], Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    jobs.cancel(c2.job.id).await.unwrap();
    let failed = jobs
        .fail(&c2.lease, "oom", Failure::Retryable)
        .await
        .unwrap();
    assert_eq!(failed.status, JobStatus::Cancelled);
    // Cancelling a finished job changes nothing.
    assert_eq!(
        jobs.cancel(c.job.id).await.unwrap().status,
        JobStatus::Cancelled
    );
    assert!(matches!(
        jobs.cancel(12345).await,
        Err(Error::NotFound { .. })
    ));

    // Through the worker: the handler's result is dropped and the job stays cancelled.
    let id = jobs
        .enqueue(NewJob::new(JobKind::Render, json!({})))
        .await
        .unwrap()
        .job
        .id;
    let mut worker = Worker::new(
        store.clone(),
        fast_worker("w-cancel", Duration::from_millis(600)),
    );
    let s2 = store.clone();
    let handler = move |ctx: JobContext| {
        let s2 = s2.clone();
        async move {
            s2.jobs().cancel(ctx.job().id).await.unwrap();
            ctx.cancelled().await;
            Ok::<_, JobError>(json!({"should": "be dropped"}))
        }
    };
    let out = tokio::time::timeout(
        Duration::from_secs(20),
        worker.run_once(&[JobKind::Render], &handler),
    )
    .await
    .unwrap()
    .unwrap();
    assert_eq!(
        out,
        Outcome::Completed {
            job_id: id,
            status: JobStatus::Cancelled
        }
    );
    assert_eq!(jobs.require(id).await.unwrap().result, None);
}

async fn expired_leases_are_reclaimed_and_the_late_worker_is_refused(db: &TestDb) {
    let base = db.store().await;
    let (store, clock) = clocked(&base);
    let jobs = store.jobs();
    let id = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})).max_attempts(2))
        .await
        .unwrap()
        .job
        .id;
    let a = jobs
        .claim("a", &[JobKind::Train], Duration::from_secs(10))
        .await
        .unwrap()
        .unwrap();
    clock.advance(9 * SEC);
    assert_eq!(jobs.reclaim_expired().await.unwrap(), 0, "not yet expired");
    clock.advance(2 * SEC);
    assert_eq!(jobs.reclaim_expired().await.unwrap(), 1);
    let j = jobs.require(id).await.unwrap();
    assert_eq!((j.status, j.attempts), (JobStatus::Queued, 1));
    let b = jobs
        .claim("b", &[JobKind::Train], Duration::from_secs(10))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(b.lease.attempt, 2);
    assert!(
        matches!(
            jobs.complete(&a.lease, &json!({"from": "a"})).await,
            Err(Error::LeaseLost { .. })
        ),
        "the late worker is refused"
    );
    assert!(matches!(
        jobs.heartbeat(&a.lease, 0.1, None, Duration::from_secs(1))
            .await,
        Err(Error::LeaseLost { .. })
    ));
    // The last attempt's lease expiring kills the job.
    clock.advance(11 * SEC);
    assert_eq!(jobs.reclaim_expired().await.unwrap(), 1);
    assert_eq!(jobs.require(id).await.unwrap().status, JobStatus::Dead);
    assert!(matches!(
        jobs.complete(&b.lease, &json!({})).await,
        Err(Error::LeaseLost { .. })
    ));
}

async fn a_child_runs_after_its_parent_succeeds_and_fails_with_it(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    let lease = Duration::from_secs(30);
    let all = JobKind::ALL;
    let parent = jobs
        .enqueue(NewJob::new(JobKind::Render, json!({})))
        .await
        .unwrap()
        .job;
    let child = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})).parent(parent.id))
        .await
        .unwrap()
        .job;
    let grandchild = jobs
        .enqueue(NewJob::new(JobKind::Evaluate, json!({})).parent(child.id))
        .await
        .unwrap()
        .job;
    let c = jobs.claim("w", &all, lease).await.unwrap().unwrap();
    assert_eq!(c.job.id, parent.id);
    assert!(
        jobs.claim("w", &all, lease).await.unwrap().is_none(),
        "the child waits for its parent"
    );
    jobs.complete(&c.lease, &json!({})).await.unwrap();
    let c = jobs.claim("w", &all, lease).await.unwrap().unwrap();
    assert_eq!(c.job.id, child.id);
    assert!(jobs.claim("w", &all, lease).await.unwrap().is_none());
    jobs.fail(&c.lease, "diverged", Failure::Permanent)
        .await
        .unwrap();
    let g = jobs.require(grandchild.id).await.unwrap();
    assert_eq!(
        g.status,
        JobStatus::Failed,
        "a failed parent fails its descendants"
    );
    assert!(
        g.error.unwrap()["message"]
            .as_str()
            .unwrap()
            .contains(&child.id.to_string())
    );
    // A child enqueued under an already failed parent fails at once.
    let late = jobs
        .enqueue(NewJob::new(JobKind::Evaluate, json!({})).parent(child.id))
        .await
        .unwrap()
        .job;
    assert_eq!(late.status, JobStatus::Failed);
    assert!(matches!(
        jobs.enqueue(NewJob::new(JobKind::Evaluate, json!({})).parent(9999))
            .await,
        Err(Error::NotFound { .. })
    ));
    let kids = jobs
        .list(&JobFilter {
            parent_id: Some(child.id),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(kids.len(), 2);
    // A chain: each link waits for the one before it.
    let chain = jobs
        .enqueue_chain(vec![
            NewJob::new(JobKind::Render, json!({})),
            NewJob::new(JobKind::Train, json!({})),
            NewJob::new(JobKind::Evaluate, json!({})),
        ])
        .await
        .unwrap();
    assert_eq!(chain[0].job.parent_id, None);
    assert_eq!(chain[1].job.parent_id, Some(chain[0].job.id));
    assert_eq!(chain[2].job.parent_id, Some(chain[1].job.id));
    for link in &chain {
        let c = jobs.claim("w", &all, lease).await.unwrap().unwrap();
        assert_eq!(c.job.id, link.job.id, "links run in order");
        assert!(jobs.claim("w", &all, lease).await.unwrap().is_none());
        jobs.complete(&c.lease, &json!({})).await.unwrap();
    }
}

async fn jobs_are_listed_filtered_and_counted(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    let env = store
        .environments()
        .create("e", EnvironmentFields::default())
        .await
        .unwrap()
        .id;
    for i in 0..5 {
        jobs.enqueue(NewJob::new(JobKind::Render, json!({"i": i})).environment(env))
            .await
            .unwrap();
    }
    for _ in 0..3 {
        jobs.enqueue(NewJob::new(JobKind::Train, json!({})))
            .await
            .unwrap();
    }
    let c = jobs
        .claim("w", &[JobKind::Train], Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    jobs.complete(&c.lease, &json!({})).await.unwrap();
    jobs.claim("w", &[JobKind::Render], Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    let counts = jobs.counts(None).await.unwrap();
    assert_eq!(counts.total(), 8);
    assert_eq!(counts.get(JobKind::Render, JobStatus::Queued), 4);
    assert_eq!(counts.get(JobKind::Render, JobStatus::Running), 1);
    assert_eq!(counts.get(JobKind::Train, JobStatus::Succeeded), 1);
    assert_eq!(counts.by_status(JobStatus::Queued), 6);
    assert_eq!(counts.by_kind(JobKind::Train), 3);
    assert_eq!(jobs.counts(Some(env)).await.unwrap().total(), 5);
    let renders = jobs
        .list(&JobFilter {
            kind: Some(JobKind::Render),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(renders.len(), 5);
    assert!(
        renders.windows(2).all(|w| w[0].id > w[1].id),
        "newest first"
    );
    let queued_env = jobs
        .list(&JobFilter {
            status: Some(JobStatus::Queued),
            environment_id: Some(env),
            limit: Some(2),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(queued_env.len(), 2);
    let rest = jobs
        .list(&JobFilter {
            status: Some(JobStatus::Queued),
            environment_id: Some(env),
            before_id: Some(queued_env[1].id),
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(rest.len(), 2);
    assert!(
        rest.iter()
            .all(|j| j.id < queued_env[1].id && j.status == JobStatus::Queued)
    );
}

async fn finished_jobs_are_read_in_the_order_they_ended(db: &TestDb) {
    let base = db.store().await;
    let (store, clock) = clocked(&base);
    let jobs = store.jobs();
    let lease = Duration::from_secs(60);
    let enqueue = |kind| jobs.enqueue(NewJob::new(kind, json!({})).max_attempts(1));
    let a = enqueue(JobKind::Render).await.unwrap().job.id;
    let b = enqueue(JobKind::Train).await.unwrap().job.id;
    let c = enqueue(JobKind::Render).await.unwrap().job.id;
    let d = enqueue(JobKind::Render).await.unwrap().job.id;
    // a runs 5 s and succeeds; b runs 2 s and fails for good; c is cancelled before it runs;
    // d is still running.
    let ca = jobs
        .claim("w", &[JobKind::Render], lease)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(ca.job.id, a);
    clock.advance(5 * SEC);
    jobs.complete(&ca.lease, &json!({})).await.unwrap();
    let cb = jobs
        .claim("w", &[JobKind::Train], lease)
        .await
        .unwrap()
        .unwrap();
    clock.advance(2 * SEC);
    jobs.fail(&cb.lease, "bad payload", Failure::Permanent)
        .await
        .unwrap();
    clock.advance(SEC);
    jobs.cancel(c).await.unwrap();
    let cd = jobs
        .claim("w", &[JobKind::Render], lease)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(cd.job.id, d);

    let all = jobs.finished_after(0, 0, 1000).await.unwrap();
    let seen: Vec<_> = all
        .iter()
        .map(|f| (f.id, f.kind, f.status, f.run_seconds()))
        .collect();
    assert_eq!(
        seen,
        vec![
            (a, JobKind::Render, JobStatus::Succeeded, Some(5.0)),
            (b, JobKind::Train, JobStatus::Failed, Some(2.0)),
            (c, JobKind::Render, JobStatus::Cancelled, None),
        ]
    );
    // Reading on from a watermark, a page at a time.
    let after_a = jobs
        .finished_after(all[0].finished_at, all[0].id, 1)
        .await
        .unwrap();
    assert_eq!(after_a.iter().map(|f| f.id).collect::<Vec<_>>(), vec![b]);
    let last = &all[2];
    assert!(
        jobs.finished_after(last.finished_at, last.id, 1000)
            .await
            .unwrap()
            .is_empty()
    );
    // d ends: it is the only one past the watermark.
    clock.advance(3 * SEC);
    jobs.complete(&cd.lease, &json!({})).await.unwrap();
    let next = jobs
        .finished_after(last.finished_at, last.id, 1000)
        .await
        .unwrap();
    assert_eq!(next.len(), 1);
    assert_eq!((next[0].id, next[0].run_seconds()), (d, Some(3.0)));
}

async fn unknown_kinds_and_malformed_payloads_are_rejected_without_stopping_workers(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    assert!(
        matches!(NewJob::from_json("frobnicate", "{}"), Err(Error::UnknownJobKind(k)) if k == "frobnicate")
    );
    assert!(matches!(
        NewJob::from_json("train", "{\"epochs\": "),
        Err(Error::InvalidPayload(_))
    ));
    assert!(matches!(
        jobs.enqueue(NewJob::new(JobKind::Train, json!({})).max_attempts(0))
            .await,
        Err(Error::InvalidArgument(_))
    ));
    // The database itself refuses a kind it does not know.
    let raw = sqlx::query(
        "INSERT INTO jobs (kind, status, payload, max_attempts, run_after, created_at, updated_at) \
         VALUES ('frobnicate', 'queued', '{}', 1, 0, 0, 0)",
    )
    .execute(store.pool())
    .await;
    assert!(raw.is_err(), "CHECK constraint on kind");
    // A payload corrupted in the database is failed at claim time; the next job is handed out.
    let bad = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap()
        .job
        .id;
    let good = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({"epochs": 3})))
        .await
        .unwrap()
        .job
        .id;
    let typed_bad = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({"epochs": "ten"})))
        .await
        .unwrap()
        .job
        .id;
    sqlx::query("UPDATE jobs SET payload = '{not json' WHERE id = $1")
        .bind(bad)
        .execute(store.pool())
        .await
        .unwrap();
    #[derive(serde::Deserialize)]
    struct TrainPayload {
        epochs: u32,
    }
    let handler = |ctx: JobContext| async move {
        let p: TrainPayload = ctx.job().payload_as()?;
        Ok::<_, JobError>(json!({"epochs_done": p.epochs}))
    };
    let mut worker = Worker::new(store.clone(), fast_worker("w", Duration::from_secs(30)));
    let out = worker.run_once(&[JobKind::Train], &handler).await.unwrap();
    assert_eq!(
        out,
        Outcome::Completed {
            job_id: good,
            status: JobStatus::Succeeded
        }
    );
    let b = jobs.require(bad).await;
    assert!(
        matches!(b, Err(Error::InvalidPayload(_))),
        "the row still holds the corrupt text"
    );
    let status: (String, String) = sqlx::query_as("SELECT status, error FROM jobs WHERE id = $1")
        .bind(bad)
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(status.0, "failed");
    assert!(status.1.contains("malformed payload JSON"), "{}", status.1);
    // A payload that is JSON but not what the handler expects is a permanent failure.
    let out = worker.run_once(&[JobKind::Train], &handler).await.unwrap();
    assert_eq!(
        out,
        Outcome::Completed {
            job_id: typed_bad,
            status: JobStatus::Failed
        }
    );
    let j = jobs.require(typed_bad).await.unwrap();
    assert_eq!(j.attempts, 1, "not retried");
    assert!(
        j.error.unwrap()["message"]
            .as_str()
            .unwrap()
            .contains("malformed payload")
    );
    assert_eq!(
        worker.run_once(&[JobKind::Train], &handler).await.unwrap(),
        Outcome::Empty
    );
}

fn fast_worker(id: &str, lease: Duration) -> WorkerConfig {
    let mut c = WorkerConfig::new(id).lease(lease);
    c.poll_min = Duration::from_millis(10);
    c.poll_max = Duration::from_millis(100);
    c.reclaim_every = Duration::from_millis(100);
    c.shutdown_grace = Duration::from_millis(300);
    c.error_backoff_max = Duration::from_millis(500);
    c
}

async fn run_once_handles_one_job_then_reports_empty(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    let mut worker = Worker::new(store.clone(), fast_worker("w", Duration::from_secs(30)));
    let echo = |ctx: JobContext| async move {
        Ok::<_, JobError>(json!({"echo": ctx.job().payload.clone()}))
    };
    assert_eq!(
        worker.run_once(&[JobKind::Evaluate], &echo).await.unwrap(),
        Outcome::Empty
    );
    let id = jobs
        .enqueue(NewJob::new(JobKind::Evaluate, json!({"x": 1})))
        .await
        .unwrap()
        .job
        .id;
    assert_eq!(
        worker.run_once(&[JobKind::Evaluate], &echo).await.unwrap(),
        Outcome::Completed {
            job_id: id,
            status: JobStatus::Succeeded
        }
    );
    assert_eq!(
        jobs.require(id).await.unwrap().result,
        Some(json!({"echo": {"x": 1}}))
    );
    assert_eq!(
        worker.run_once(&[JobKind::Evaluate], &echo).await.unwrap(),
        Outcome::Empty
    );
    // Retryable errors and panics go back to the queue with backoff.
    let id = jobs
        .enqueue(NewJob::new(JobKind::Evaluate, json!({})))
        .await
        .unwrap()
        .job
        .id;
    let flaky = |_ctx: JobContext| async move { Err::<Value, _>(JobError::retryable("gpu busy")) };
    assert_eq!(
        worker.run_once(&[JobKind::Evaluate], &flaky).await.unwrap(),
        Outcome::Completed {
            job_id: id,
            status: JobStatus::Queued
        }
    );
    sqlx::query("UPDATE jobs SET run_after = 0 WHERE id = $1")
        .bind(id)
        .execute(store.pool())
        .await
        .unwrap();
    let panicky = |_ctx: JobContext| async move {
        if true {
            panic!("index out of bounds");
        }
        Ok::<Value, JobError>(json!({}))
    };
    assert_eq!(
        worker
            .run_once(&[JobKind::Evaluate], &panicky)
            .await
            .unwrap(),
        Outcome::Completed {
            job_id: id,
            status: JobStatus::Queued
        }
    );
    let j = jobs.require(id).await.unwrap();
    assert_eq!(j.attempts, 2);
    assert!(
        j.error.unwrap()["message"]
            .as_str()
            .unwrap()
            .contains("handler panicked: index out of bounds")
    );
}

async fn the_worker_loop_heartbeats_while_a_long_handler_runs(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    let id = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({})))
        .await
        .unwrap()
        .job
        .id;
    // Lease 1.2 s, heartbeats every 400 ms, the handler takes 3 s: without heartbeats the lease
    // would expire and the second worker would take the job.
    let mut worker = Worker::new(
        store.clone(),
        fast_worker("slow", Duration::from_millis(1200)),
    );
    let finished = CancellationToken::new();
    let seen_progress = Arc::new(Mutex::new(Vec::new()));
    let s2 = store.clone();
    let seen = seen_progress.clone();
    let started = Arc::new(tokio::sync::Notify::new());
    let started2 = started.clone();
    let handler = move |ctx: JobContext| {
        let (s2, seen, started) = (s2.clone(), seen.clone(), started2.clone());
        async move {
            started.notify_one();
            for i in 1..=10 {
                ctx.set_progress(i as f64 / 10.0, format!("step {i}"));
                tokio::time::sleep(Duration::from_millis(300)).await;
                let j = s2.jobs().require(ctx.job().id).await.unwrap();
                seen.lock().unwrap().push(j.progress);
            }
            Ok::<_, JobError>(json!({"steps": 10}))
        }
    };
    let thief = {
        let store = store.clone();
        let finished = finished.clone();
        tokio::spawn(async move {
            started.notified().await;
            let mut w = Worker::new(store, fast_worker("thief", Duration::from_secs(5)));
            let mut stolen = 0;
            while !finished.is_cancelled() {
                if let Outcome::Completed { .. } = w
                    .run_once(&[JobKind::Train], &|_c: JobContext| async {
                        Ok::<_, JobError>(json!({}))
                    })
                    .await
                    .unwrap()
                {
                    stolen += 1;
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            stolen
        })
    };
    let out = worker.run_once(&[JobKind::Train], &handler).await.unwrap();
    finished.cancel();
    assert_eq!(
        out,
        Outcome::Completed {
            job_id: id,
            status: JobStatus::Succeeded
        }
    );
    assert_eq!(
        thief.await.unwrap(),
        0,
        "the lease never expired while heartbeats ran"
    );
    let j = jobs.require(id).await.unwrap();
    assert_eq!((j.attempts, j.result), (1, Some(json!({"steps": 10}))));
    let seen = seen_progress.lock().unwrap().clone();
    assert!(
        seen.iter().any(|p| *p > 0.0 && *p < 1.0),
        "heartbeats carried progress: {seen:?}"
    );
}

async fn shutdown_lets_a_quick_job_finish_and_releases_a_slow_one(db: &TestDb) {
    let store = db.store().await;
    let jobs = store.jobs();
    let quick = jobs
        .enqueue(NewJob::new(JobKind::Render, json!({"ms": 100})))
        .await
        .unwrap()
        .job
        .id;
    let slow = jobs
        .enqueue(NewJob::new(JobKind::Train, json!({"ms": 60_000})))
        .await
        .unwrap()
        .job
        .id;
    let started = Arc::new(tokio::sync::Notify::new());
    let handler = |ctx: JobContext| {
        let started = started.clone();
        async move {
            started.notify_one();
            let ms = ctx.job().payload["ms"].as_u64().unwrap();
            tokio::time::sleep(Duration::from_millis(ms)).await;
            Ok::<_, JobError>(json!({"slept": ms}))
        }
    };
    for (kind, id, expect) in [
        (JobKind::Render, quick, JobStatus::Succeeded),
        (JobKind::Train, slow, JobStatus::Queued),
    ] {
        let shutdown = CancellationToken::new();
        let mut worker = Worker::new(store.clone(), fast_worker("w", Duration::from_secs(30)));
        let (s, started) = (shutdown.clone(), started.clone());
        // Shutdown comes while the handler runs.
        let stopper = tokio::spawn(async move {
            started.notified().await;
            s.cancel();
        });
        tokio::time::timeout(
            Duration::from_secs(20),
            worker.run(&[kind], &handler, shutdown),
        )
        .await
        .expect("the loop stops");
        stopper.await.unwrap();
        let j = jobs.require(id).await.unwrap();
        assert_eq!(j.status, expect, "job {id}");
        if expect == JobStatus::Queued {
            assert_eq!(j.attempts, 0, "a released job does not spend an attempt");
            assert_eq!(j.lease_expires_at, None);
        }
    }
}

async fn eight_workers_complete_4000_jobs_exactly_once(db: &TestDb) {
    const WORKERS: usize = 8;
    const JOBS: usize = 4000; // 8 workers × 500 jobs
    let store = db.store().await;
    let jobs = store.jobs();
    let mut ids = Vec::with_capacity(JOBS);
    let t = Instant::now();
    for chunk in (0..JOBS).collect::<Vec<_>>().chunks(500) {
        let batch: Vec<NewJob> = chunk
            .iter()
            .map(|i| NewJob::new(JobKind::Render, json!({"i": i})))
            .collect();
        for e in jobs.enqueue_many(batch).await.unwrap() {
            ids.push(e.job.id);
        }
    }
    let enqueue_s = t.elapsed().as_secs_f64();
    let effects: Arc<Mutex<HashMap<i64, u32>>> = Arc::new(Mutex::new(HashMap::new()));
    let t = Instant::now();
    let tasks = (0..WORKERS).map(|w| {
        let store = store.clone();
        let effects = effects.clone();
        tokio::spawn(async move {
            let mut worker = Worker::new(
                store,
                fast_worker(&format!("w{w}"), Duration::from_secs(60)),
            );
            let handler = |ctx: JobContext| {
                let effects = effects.clone();
                async move {
                    *effects.lock().unwrap().entry(ctx.job().id).or_default() += 1;
                    Ok::<_, JobError>(json!({}))
                }
            };
            let mut done = 0usize;
            loop {
                match worker.run_once(&[JobKind::Render], &handler).await.unwrap() {
                    Outcome::Completed { status, .. } => {
                        assert_eq!(status, JobStatus::Succeeded);
                        done += 1;
                    }
                    Outcome::Empty => return done,
                    Outcome::Released { .. } => unreachable!("no shutdown here"),
                }
            }
        })
    });
    let per_worker: Vec<usize> = futures::future::join_all(tasks)
        .await
        .into_iter()
        .map(|r| r.unwrap())
        .collect();
    let secs = t.elapsed().as_secs_f64();
    eprintln!(
        "[{:?}] {JOBS} jobs enqueued in {enqueue_s:.2}s; {WORKERS} workers claimed+completed them in {secs:.2}s = {:.0} claims/s (per worker: {per_worker:?})",
        db.kind,
        JOBS as f64 / secs
    );
    assert_eq!(per_worker.iter().sum::<usize>(), JOBS);
    let effects = effects.lock().unwrap().clone();
    assert_eq!(effects.len(), JOBS);
    assert!(
        effects.values().all(|&n| n == 1),
        "every job ran exactly once"
    );
    let counts = jobs.counts(None).await.unwrap();
    assert_eq!(
        counts.get(JobKind::Render, JobStatus::Succeeded),
        JOBS as i64
    );
    let multi: (i64,) = sqlx::query_as("SELECT COUNT(*) FROM jobs WHERE attempts <> 1")
        .fetch_one(store.pool())
        .await
        .unwrap();
    assert_eq!(multi.0, 0, "every job was claimed exactly once");
}

async fn a_database_down_at_start_is_retried_until_it_comes_up(db: &TestDb) {
    match db.kind {
        Kind::Sqlite => {
            // Another process holds an exclusive lock on the (new) database file: start-up waits
            // (busy timeout, then retries with backoff) and gets through once the lock is gone.
            // Then a database that can never open (an unwritable path) is retried and given up
            // with an error instead of a hang.
            let path = db.url.strip_prefix("sqlite://").unwrap().to_owned();
            let (locked_tx, locked_rx) = std::sync::mpsc::channel();
            let holder = std::thread::spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread()
                    .enable_all()
                    .build()
                    .unwrap();
                rt.block_on(async {
                    use sqlx::Connection;
                    let mut c = sqlx::sqlite::SqliteConnection::connect(&format!(
                        "sqlite://{path}?mode=rwc"
                    ))
                    .await
                    .unwrap();
                    sqlx::query("BEGIN EXCLUSIVE")
                        .execute(&mut c)
                        .await
                        .unwrap();
                    locked_tx.send(()).unwrap();
                    tokio::time::sleep(Duration::from_millis(1500)).await;
                    sqlx::query("COMMIT").execute(&mut c).await.unwrap();
                    c.close().await.unwrap();
                });
            });
            locked_rx.recv().unwrap();
            let mut cfg = db.config();
            cfg.sqlite_busy_timeout = Duration::from_millis(100);
            cfg.connect_retry.max_attempts = Some(30);
            cfg.connect_retry.max_delay = Duration::from_millis(300);
            let t = Instant::now();
            let store = Store::open(cfg)
                .await
                .expect("opens once the lock is released");
            assert!(
                t.elapsed() >= Duration::from_millis(1000),
                "it had to wait for the lock"
            );
            store
                .jobs()
                .enqueue(NewJob::new(JobKind::Train, json!({})))
                .await
                .unwrap();
            holder.join().unwrap();
            // Giving up is an error, not a hang.
            let mut cfg = db.config();
            cfg.url = "sqlite:///proc/definitely/not/writable.db".into();
            cfg.connect_retry.max_attempts = Some(2);
            assert!(Store::open(cfg).await.is_err());
        }
        Kind::Postgres => {
            // The server is not listening yet: a proxy port that only opens after a second.
            let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            let port = listener.local_addr().unwrap().port();
            drop(listener);
            let upstream = url::Url::parse(&db.url).unwrap();
            let upstream_addr = format!(
                "{}:{}",
                upstream.host_str().unwrap(),
                upstream.port().unwrap_or(5432)
            );
            let mut proxied = upstream.clone();
            proxied.set_port(Some(port)).unwrap();
            let proxy = tokio::spawn(async move {
                tokio::time::sleep(Duration::from_millis(1200)).await;
                let l = tokio::net::TcpListener::bind(("127.0.0.1", port))
                    .await
                    .unwrap();
                loop {
                    let (mut client, _) = l.accept().await.unwrap();
                    let addr = upstream_addr.clone();
                    tokio::spawn(async move {
                        let mut server = tokio::net::TcpStream::connect(addr).await.unwrap();
                        let _ = tokio::io::copy_bidirectional(&mut client, &mut server).await;
                    });
                }
            });
            let mut cfg = db.config();
            cfg.url = proxied.to_string();
            cfg.connect_retry.max_attempts = Some(30);
            cfg.connect_retry.max_delay = Duration::from_millis(300);
            let t = Instant::now();
            let store = Store::open(cfg).await.expect("opens once the server is up");
            assert!(t.elapsed() >= Duration::from_millis(1000));
            store
                .jobs()
                .enqueue(NewJob::new(JobKind::Train, json!({})))
                .await
                .unwrap();
            store.close().await;
            proxy.abort();
            // A server that never comes up: a clear error after the configured attempts.
            let mut cfg = db.config();
            cfg.url = format!("postgres://postgres@127.0.0.1:{port}/x");
            cfg.connect_retry.max_attempts = Some(3);
            let err = Store::open(cfg).await.unwrap_err();
            assert!(err.is_transient(), "{err}");
        }
    }
}

async fn an_enqueue_wakes_an_idle_worker(db: &TestDb) {
    // The idle worker polls only every 30 s: it can only see the job quickly through a wake-up
    // (LISTEN/NOTIFY from another pool on PostgreSQL; the in-process signal on SQLite).
    let store = db.store().await;
    let producer = if db.kind == Kind::Postgres {
        db.store().await
    } else {
        store.clone()
    };
    let mut cfg = fast_worker("idle", Duration::from_secs(30));
    cfg.poll_min = Duration::from_secs(30);
    cfg.poll_max = Duration::from_secs(30);
    let done = Arc::new(tokio::sync::Notify::new());
    let shutdown = CancellationToken::new();
    let worker = {
        let (store, done, shutdown) = (store.clone(), done.clone(), shutdown.clone());
        tokio::spawn(async move {
            let mut w = Worker::new(store, cfg);
            let h = |_c: JobContext| {
                let done = done.clone();
                async move {
                    done.notify_one();
                    Ok::<_, JobError>(json!({}))
                }
            };
            w.run(&[JobKind::Render], &h, shutdown).await;
        })
    };
    tokio::time::sleep(Duration::from_millis(700)).await; // the worker is now idle, listening
    producer
        .jobs()
        .enqueue(NewJob::new(JobKind::Render, json!({})))
        .await
        .unwrap();
    tokio::time::timeout(Duration::from_secs(10), done.notified())
        .await
        .expect("woken well before the 30 s poll");
    shutdown.cancel();
    worker.await.unwrap();

    // Without a wake-up (another process on SQLite, where there is no NOTIFY), an idle worker
    // still finds new work by polling with backoff.
    let other_process = db.store().await;
    let mut cfg = fast_worker("poller", Duration::from_secs(30));
    cfg.poll_min = Duration::from_millis(20);
    cfg.poll_max = Duration::from_millis(300);
    let shutdown = CancellationToken::new();
    let poller = {
        let (store, shutdown) = (other_process.clone(), shutdown.clone());
        tokio::spawn(async move {
            let mut w = Worker::new(store, cfg);
            let h = |_c: JobContext| async { Ok::<_, JobError>(json!({"polled": true})) };
            w.run(&[JobKind::Evaluate], &h, shutdown).await;
        })
    };
    tokio::time::sleep(Duration::from_millis(500)).await; // idle long enough to back off
    let id = store
        .jobs()
        .enqueue(NewJob::new(JobKind::Evaluate, json!({})))
        .await
        .unwrap()
        .job
        .id;
    let t = Instant::now();
    while store.jobs().require(id).await.unwrap().status != JobStatus::Succeeded {
        assert!(
            t.elapsed() < Duration::from_secs(10),
            "the polling worker never took the job"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    shutdown.cancel();
    poller.await.unwrap();
}

/// Workers run loops over 300 jobs while the database goes away under them: on PostgreSQL every
/// connection of the test database is killed (`pg_terminate_backend`) again and again; on
/// SQLite another process holds the file's exclusive lock for a second, twice. The workers log,
/// back off, reconnect, and every job ends `succeeded`.
async fn a_database_outage_mid_run_loses_no_job(db: &TestDb) {
    const JOBS: usize = 300;
    let mut cfg = db.config();
    cfg.sqlite_busy_timeout = Duration::from_millis(50);
    cfg.acquire_timeout = Duration::from_secs(2);
    let store = Store::open(cfg).await.unwrap();
    let batch = (0..JOBS)
        .map(|i| NewJob::new(JobKind::Render, json!({"i": i})).max_attempts(10))
        .collect();
    store.jobs().enqueue_many(batch).await.unwrap();
    let effects: Arc<Mutex<HashMap<i64, u32>>> = Arc::new(Mutex::new(HashMap::new()));
    let shutdown = CancellationToken::new();
    let workers: Vec<_> = (0..4)
        .map(|w| {
            let (store, effects, shutdown) = (store.clone(), effects.clone(), shutdown.clone());
            tokio::spawn(async move {
                let mut worker =
                    Worker::new(store, fast_worker(&format!("w{w}"), Duration::from_secs(3)));
                let handler = |ctx: JobContext| {
                    let effects = effects.clone();
                    async move {
                        tokio::time::sleep(Duration::from_millis(5)).await;
                        *effects.lock().unwrap().entry(ctx.job().id).or_default() += 1;
                        Ok::<_, JobError>(json!({}))
                    }
                };
                worker.run(&[JobKind::Render], &handler, shutdown).await;
            })
        })
        .collect();
    let outages = match db.kind {
        Kind::Postgres => {
            use sqlx::Connection;
            let mut admin = sqlx::postgres::PgConnection::connect(db.pg_server().unwrap())
                .await
                .unwrap();
            let mut killed = 0i64;
            for _ in 0..8 {
                tokio::time::sleep(Duration::from_millis(150)).await;
                let rows: Vec<(bool,)> = sqlx::query_as(
                    "SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = $1 AND pid <> pg_backend_pid()",
                )
                .bind(db.pg_database().unwrap())
                .fetch_all(&mut admin)
                .await
                .unwrap();
                killed += rows.iter().filter(|r| r.0).count() as i64;
            }
            killed
        }
        Kind::Sqlite => {
            let path = db.url.strip_prefix("sqlite://").unwrap().to_owned();
            let mut held = 0;
            for _ in 0..2 {
                tokio::time::sleep(Duration::from_millis(150)).await;
                use sqlx::Connection;
                let mut c = sqlx::sqlite::SqliteConnection::connect(&format!("sqlite://{path}"))
                    .await
                    .unwrap();
                sqlx::query("PRAGMA busy_timeout = 5000")
                    .execute(&mut c)
                    .await
                    .unwrap();
                sqlx::query("BEGIN EXCLUSIVE")
                    .execute(&mut c)
                    .await
                    .unwrap();
                tokio::time::sleep(Duration::from_millis(1000)).await;
                sqlx::query("COMMIT").execute(&mut c).await.unwrap();
                c.close().await.unwrap();
                held += 1;
            }
            held
        }
    };
    assert!(outages > 0, "the outage really happened");
    let t = Instant::now();
    loop {
        let counts = store.jobs().counts(None).await;
        if let Ok(c) = counts
            && c.get(JobKind::Render, JobStatus::Succeeded) == JOBS as i64
        {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(60),
            "jobs still unfinished after the outage: {:?}",
            store.jobs().counts(None).await
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    shutdown.cancel();
    for w in workers {
        w.await.unwrap();
    }
    let effects = effects.lock().unwrap().clone();
    assert_eq!(effects.len(), JOBS, "every job ran");
    let reruns = effects.values().filter(|&&n| n > 1).count();
    eprintln!(
        "[{:?}] outage: {outages} connections killed / locks held; {reruns} of {JOBS} jobs re-run (at-least-once)",
        db.kind
    );
}

/// Poses, cameras and geodetic origins are typed in the records and JSON text in the columns,
/// encoded as before they were typed (keys sorted). A stored value that does not parse (written
/// behind the store's back) is an error naming its row and column, on every read of that row:
/// never a panic, never a silently skipped row or field.
async fn typed_columns_keep_their_json_and_a_bad_stored_value_is_an_error(db: &TestDb) {
    let store = db.store().await;
    let env = store
        .environments()
        .create(
            "site",
            EnvironmentFields {
                camera: Some(camera()),
                geodetic_origin: Some(origin()),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    let new = |name: &str| NewImage {
        environment_id: env.id,
        name: name.into(),
        split: Split::Train,
        source: Source::Real,
        pose: pose(1.5),
        camera: Some(camera()),
        blob_key: "sha256/ab/abc".into(),
        produced_by_job: None,
    };
    let good = store.images().create(&new("good.png")).await.unwrap();
    let bad_pose = store.images().create(&new("bad-pose.png")).await.unwrap();
    let bad_camera = store.images().create(&new("bad-camera.png")).await.unwrap();
    let raw = |sql: &'static str, id: i64| {
        let store = store.clone();
        async move {
            let row: (Option<String>,) = sqlx::query_as(sql)
                .bind(id)
                .fetch_one(store.pool())
                .await
                .unwrap();
            row.0
        }
    };
    // The stored encoding: a `serde_json::Value`'s, keys sorted.
    assert_eq!(
        raw("SELECT pose FROM images WHERE id = $1", good.id)
            .await
            .as_deref(),
        Some(
            r#"{"orientation":{"w":1.0,"x":0.0,"y":0.0,"z":0.0},"position":{"x":1.5,"y":0.0,"z":1.0}}"#
        )
    );
    let camera_text = r#"{"cx":320.0,"cy":240.0,"fx":500.0,"fy":500.0,"height":480,"model":"PINHOLE","width":640}"#;
    assert_eq!(
        raw("SELECT camera FROM images WHERE id = $1", good.id)
            .await
            .as_deref(),
        Some(camera_text)
    );
    assert_eq!(
        raw("SELECT camera FROM environments WHERE id = $1", env.id)
            .await
            .as_deref(),
        Some(camera_text)
    );
    assert_eq!(
        raw(
            "SELECT geodetic_origin FROM environments WHERE id = $1",
            env.id
        )
        .await
        .as_deref(),
        Some(r#"{"height":10.0,"lat":52.2,"lon":0.12}"#)
    );
    // The records serialize as the columns read.
    let as_json = serde_json::to_value(&good).unwrap();
    assert_eq!(
        as_json["pose"].to_string(),
        raw("SELECT pose FROM images WHERE id = $1", good.id)
            .await
            .unwrap()
    );
    assert_eq!(as_json["camera"].to_string(), camera_text);

    let corrupt = |sql: &'static str, id: i64| {
        let store = store.clone();
        async move {
            sqlx::query(sql)
                .bind(id)
                .execute(store.pool())
                .await
                .unwrap();
        }
    };
    // Valid JSON of the wrong shape, and a quaternion that is not a rotation.
    corrupt(
        r#"UPDATE images SET pose = '{"position":"nowhere"}' WHERE id = $1"#,
        bad_pose.id,
    )
    .await;
    // Not JSON at all.
    corrupt(
        "UPDATE images SET camera = '{not json' WHERE id = $1",
        bad_camera.id,
    )
    .await;
    expect_bad(
        store.images().get(bad_pose.id).await.map(|_| ()),
        "image",
        bad_pose.id,
        "bad-pose.png",
        "pose",
    );
    expect_bad(
        store
            .images()
            .get_by_name(env.id, "bad-camera.png")
            .await
            .map(|_| ()),
        "image",
        bad_camera.id,
        "bad-camera.png",
        "camera",
    );
    // A list that meets a bad row fails as a whole instead of leaving it out.
    expect_bad(
        store
            .images()
            .list(env.id, &ImageFilter::default())
            .await
            .map(|_| ()),
        "image",
        bad_pose.id,
        "bad-pose.png",
        "pose",
    );
    assert!(matches!(
        store.images().create_or_get(&new("bad-pose.png")).await,
        Err(Error::StoredValue { .. })
    ));
    // The good row still reads, alone and in a page that ends before the bad ones.
    assert_eq!(store.images().get(good.id).await.unwrap().unwrap(), good);
    let first = store
        .images()
        .list(
            env.id,
            &ImageFilter {
                limit: Some(1),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    assert_eq!(first.len(), 1);
    assert_eq!(first[0], good);
    // A non-unit quaternion parses as JSON but is no pose.
    corrupt(
        r#"UPDATE images SET pose = '{"orientation":{"w":2.0,"x":0.0,"y":0.0,"z":0.0},"position":{"x":0.0,"y":0.0,"z":0.0}}' WHERE id = $1"#,
        good.id,
    )
    .await;
    expect_bad(
        store.images().get(good.id).await.map(|_| ()),
        "image",
        good.id,
        "good.png",
        "pose",
    );

    corrupt(
        r#"UPDATE environments SET geodetic_origin = '{"lat":"north"}' WHERE id = $1"#,
        env.id,
    )
    .await;
    expect_bad(
        store.environments().get(env.id).await.map(|_| ()),
        "environment",
        env.id,
        "site",
        "geodetic_origin",
    );
    expect_bad(
        store.environments().list().await.map(|_| ()),
        "environment",
        env.id,
        "site",
        "geodetic_origin",
    );
    corrupt(
        r#"UPDATE environments SET geodetic_origin = NULL, camera = '[640, 480]' WHERE id = $1"#,
        env.id,
    )
    .await;
    expect_bad(
        store.environments().get_by_name("site").await.map(|_| ()),
        "environment",
        env.id,
        "site",
        "camera",
    );
    // Writing a good value through the store mends the row.
    let mended = store
        .environments()
        .update(
            env.id,
            EnvironmentFields {
                camera: Some(camera()),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    assert_eq!(mended.camera, Some(camera()));
    assert_eq!(mended.geodetic_origin, None);
}

/// Asserts a [`Error::StoredValue`] for that row and column, named in its message.
fn expect_bad(r: Result<(), Error>, table: &str, id: i64, name: &str, column: &str) {
    match r {
        Err(e @ Error::StoredValue { .. }) => {
            let Error::StoredValue {
                table: t,
                row,
                column: c,
                ..
            } = &e
            else {
                unreachable!()
            };
            assert_eq!((*t, *c), (table, column), "{e}");
            assert!(row.contains(&id.to_string()) && row.contains(name), "{e}");
            let message = e.to_string();
            assert!(
                message.contains(name) && message.contains(&format!("stored {column}")),
                "{message}"
            );
        }
        other => panic!("expected a stored-value error for {table} {name}, got {other:?}"),
    }
}
