//! Health, readiness, metrics and the localize path over HTTP.

use squeezepose_geom::{EnuFrame, Geodetic, Vector3};
use squeezepose_infer_api::Localization;
use squeezepose_store::keys::Role;

use crate::helpers::{
    Db, TestApp, both_backends, engine_prediction, jpeg, model_file, png, spawn_app,
};

both_backends!(
    health_and_readiness_answer_ok_and_metrics_are_prometheus_text,
    a_jpeg_and_a_png_are_localized_with_the_engines_own_prediction,
    a_geo_referenced_environment_answers_the_wgs84_position_of_the_camera,
    clients_of_two_replicas_see_no_failure_while_versions_are_activated_and_rolled_back,
);

fn assert_close(a: f64, b: f64) {
    assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
}

async fn health_and_readiness_answer_ok_and_metrics_are_prometheus_text(db: Db) {
    let app = spawn_app(db).await;
    let r = app
        .client
        .get(format!("{}/healthz", app.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<serde_json::Value>().await.unwrap()["status"], "ok");
    let r = app
        .client
        .get(format!("{}/readyz", app.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["database"], true);
    let r = app
        .client
        .get(format!("{}/metrics", app.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let text = r.text().await.unwrap();
    assert!(
        text.contains(
            r#"squeezepose_http_requests_total{route="/healthz",method="GET",status="200"} 1"#
        ),
        "{text}"
    );
    assert!(text.contains("squeezepose_models_loaded"), "{text}");
    assert!(
        text.contains(r#"squeezepose_jobs{kind="render",status="queued"} 0"#),
        "{text}"
    );
    // Queue depth is read from the store when scraped.
    use squeezepose_store::jobs::{JobKind, NewJob};
    for kind in [JobKind::Render, JobKind::Render, JobKind::Retrain] {
        app.store
            .jobs()
            .enqueue(NewJob::new(kind, serde_json::json!({})))
            .await
            .unwrap();
    }
    let text = app.metrics_text().await;
    for line in [
        r#"squeezepose_jobs{kind="render",status="queued"} 2"#,
        r#"squeezepose_jobs{kind="retrain",status="queued"} 1"#,
        r#"squeezepose_jobs{kind="train",status="queued"} 0"#,
    ] {
        assert!(text.contains(line), "{line} in {text}");
    }
    // Job durations: a render job that ran ~200 ms, one cancelled before it ran (no run time).
    let claimed = app
        .store
        .jobs()
        .claim(
            "test",
            &[JobKind::Render],
            std::time::Duration::from_secs(60),
        )
        .await
        .unwrap()
        .unwrap();
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    app.store
        .jobs()
        .complete(&claimed.lease, &serde_json::json!({}))
        .await
        .unwrap();
    let queued = app
        .store
        .jobs()
        .list(&Default::default())
        .await
        .unwrap()
        .into_iter()
        .find(|j| j.kind == JobKind::Retrain)
        .unwrap();
    app.store.jobs().cancel(queued.id).await.unwrap();
    let value = |text: &str, series: &str| -> Option<f64> {
        text.lines()
            .find_map(|l| l.strip_prefix(series)?.trim().parse().ok())
    };
    let count = r#"squeezepose_job_duration_seconds_count{kind="render",status="succeeded"}"#;
    let sum = r#"squeezepose_job_duration_seconds_sum{kind="render",status="succeeded"}"#;
    for _ in 0..2 {
        // A second scrape counts nothing twice.
        let text = app.metrics_text().await;
        assert_eq!(value(&text, count), Some(1.0), "{text}");
        let seconds = value(&text, sum).unwrap();
        assert!((0.2..30.0).contains(&seconds), "{seconds} s in {text}");
        assert!(
            !text.contains(r#"squeezepose_job_duration_seconds_count{kind="retrain""#),
            "a job cancelled before it ran has no run time: {text}"
        );
    }
    let r = app
        .client
        .get(format!("{}/docs", app.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let html = r.text().await.unwrap();
    assert!(
        html.contains("openapi.json") && !html.contains("https://"),
        "docs must be self-contained"
    );
    app.stop().await;
}

async fn a_jpeg_and_a_png_are_localized_with_the_engines_own_prediction(db: Db) {
    let app = spawn_app(db).await;
    let env = app.create_environment("hall", None).await;
    let onnx = model_file(1);
    let model = app.register_model(&env, &onnx, true).await;
    let key = app.key(Role::Reader, None).await;
    for (image, ct) in [
        (jpeg(160, 120, 3), "image/jpeg"),
        (png(100, 90, 5), "image/png"),
    ] {
        let r = app
            .localize("hall", Some(&key), Some(ct), image.clone())
            .await;
        assert_eq!(r.status(), 200, "{ct}");
        let answer: Localization = r.json().await.unwrap();
        let (p, q) = engine_prediction(&onnx, &image);
        assert_close(answer.pose.position.x, p[0]);
        assert_close(answer.pose.position.y, p[1]);
        assert_close(answer.pose.position.z, p[2]);
        assert_close(answer.pose.orientation.w, q[0]);
        assert_close(answer.pose.orientation.x, q[1]);
        assert_close(answer.pose.orientation.y, q[2]);
        assert_close(answer.pose.orientation.z, q[3]);
        assert!(answer.pose.orientation.w >= 0.0);
        assert_eq!(answer.model_version, model.version);
        assert_eq!(answer.environment, "hall");
        assert!(answer.geodetic.is_none());
        assert!(answer.decode_ms > 0.0 && answer.inference_ms > 0.0);
    }
    let text = app.metrics_text().await;
    assert!(
        text.contains(r#"squeezepose_http_requests_total{route="/v1/environments/{env}/localize",method="POST",status="200"} 2"#),
        "{text}"
    );
    assert!(
        text.contains("squeezepose_localize_inference_seconds_count 2"),
        "{text}"
    );
    assert!(text.contains("squeezepose_models_loaded 1"), "{text}");
    app.stop().await;
}

async fn a_geo_referenced_environment_answers_the_wgs84_position_of_the_camera(db: Db) {
    let app = spawn_app(db).await;
    let origin = Geodetic {
        lat: 47.3769,
        lon: 8.5417,
        height: 408.0,
    };
    let env = app.create_environment("zurich", Some(origin)).await;
    app.register_model(&env, &model_file(2), true).await;
    let key = app.key(Role::Reader, Some(env.id)).await;
    let r = app
        .localize("zurich", Some(&key), Some("image/jpeg"), jpeg(64, 48, 1))
        .await;
    assert_eq!(r.status(), 200);
    let answer: Localization = r.json().await.unwrap();
    let g = answer.geodetic.expect("geodetic position");
    // Back to ENU with the geometry crate: the camera centre again.
    let enu = EnuFrame::new(origin).to_enu(&Geodetic {
        lat: g.lat,
        lon: g.lon,
        height: g.height,
    });
    let p = answer.pose.position;
    assert!(
        (enu - Vector3::new(p.x, p.y, p.z)).norm() < 1e-6,
        "{enu:?} vs {p:?}"
    );
    // And close to the origin in degrees: an untrained model answers metres, not kilometres.
    assert!((g.lat - origin.lat).abs() < 0.1 && (g.lon - origin.lon).abs() < 0.1);
    app.stop().await;
}

/// What one looping client saw.
#[derive(Debug, Default)]
struct Seen {
    answers: Vec<Localization>,
    failures: Vec<String>,
}

/// A client localizing `image` on `app` in a loop until `stop`.
fn looping_client(
    app: &TestApp,
    key: &str,
    image: &[u8],
    stop: &std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> tokio::task::JoinHandle<Seen> {
    let (http, client, key, image, stop) = (
        app.http.clone(),
        app.client.clone(),
        key.to_owned(),
        image.to_vec(),
        stop.clone(),
    );
    tokio::spawn(async move {
        let mut seen = Seen::default();
        while !stop.load(std::sync::atomic::Ordering::Relaxed) {
            let r = client
                .post(format!("{http}/v1/environments/swap/localize"))
                .bearer_auth(&key)
                .header("content-type", "image/jpeg")
                .body(image.clone())
                .send()
                .await;
            match r {
                Ok(r) if r.status() == 200 => seen.answers.push(r.json().await.unwrap()),
                Ok(r) => seen.failures.push(format!(
                    "{}: {}",
                    r.status(),
                    r.text().await.unwrap_or_default()
                )),
                Err(e) => seen.failures.push(e.to_string()),
            }
        }
        seen
    })
}

/// Waits until `app` answers `version` for `image`.
async fn wait_for_version(app: &TestApp, key: &str, image: &[u8], version: i64) {
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        let r = app
            .localize("swap", Some(key), Some("image/jpeg"), image.to_vec())
            .await;
        assert_eq!(r.status(), 200);
        if r.json::<Localization>().await.unwrap().model_version == version {
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{} never served version {version}",
            app.http
        );
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

async fn clients_of_two_replicas_see_no_failure_while_versions_are_activated_and_rolled_back(
    db: Db,
) {
    let a = spawn_app(db).await;
    let b = a.replica(|_| {}).await;
    let env = a.create_environment("swap", None).await;
    let onnx1 = model_file(10);
    let onnx2 = model_file(20);
    let v1 = a.register_model(&env, &onnx1, true).await;
    let v2 = a.register_model(&env, &onnx2, false).await;
    let reader = a.key(Role::Reader, None).await;
    let operator = a.key(Role::Operator, None).await;
    let image = jpeg(128, 96, 9);
    let (p1, _) = engine_prediction(&onnx1, &image);
    let (p2, _) = engine_prediction(&onnx2, &image);
    assert!(
        (p1[0] - p2[0]).abs() > 1e-6,
        "the two versions must answer differently"
    );
    wait_for_version(&b, &reader, &image, v1.version).await;

    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let clients: Vec<_> = [&a, &a, &b, &b]
        .into_iter()
        .map(|app| looping_client(app, &reader, &image, &stop))
        .collect();
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    // Promote v2 through replica a's API: a serves it before answering, b follows.
    let r = a
        .client
        .post(format!(
            "{}/v1/environments/swap/models/{}/activate",
            a.http, v2.version
        ))
        .bearer_auth(&operator)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    wait_for_version(&a, &reader, &image, v2.version).await;
    wait_for_version(&b, &reader, &image, v2.version).await;
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    // Roll back to v1 behind both replicas' backs (a worker or a third replica): both follow.
    a.store.models().activate(env.id, v1.version).await.unwrap();
    wait_for_version(&a, &reader, &image, v1.version).await;
    wait_for_version(&b, &reader, &image, v1.version).await;
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);

    let mut seen_versions = std::collections::HashSet::new();
    for c in clients {
        let seen = c.await.unwrap();
        assert!(
            seen.failures.is_empty(),
            "failed requests: {:?}",
            seen.failures
        );
        assert!(!seen.answers.is_empty());
        // Each client sees v1, then v2, then v1 again: versions change at most twice, and each
        // answer is its version's own prediction (no request mixes two models).
        let mut changes = 0;
        for w in seen.answers.windows(2) {
            if w[0].model_version != w[1].model_version {
                changes += 1;
            }
        }
        assert!(changes <= 2, "{changes} version changes");
        for a in &seen.answers {
            seen_versions.insert(a.model_version);
            let expected = if a.model_version == v2.version {
                p2
            } else {
                p1
            };
            assert!((a.pose.position.x - expected[0]).abs() < 1e-6, "{a:?}");
        }
    }
    assert!(
        seen_versions.contains(&v1.version) && seen_versions.contains(&v2.version),
        "{seen_versions:?}"
    );
    b.stop().await;
    a.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn on_postgres_a_replica_hears_an_activation_at_once_without_polling() {
    if !crate::helpers::postgres_enabled(module_path!()) {
        return;
    }
    let a = spawn_app(Db::Postgres).await;
    // b polls once an hour: only the NOTIFY can tell it.
    let b = a
        .replica(|c| c.model_poll_interval = std::time::Duration::from_secs(3600))
        .await;
    let env = a.create_environment("swap", None).await;
    let v1 = a.register_model(&env, &model_file(10), true).await;
    let v2 = a.register_model(&env, &model_file(20), false).await;
    let reader = a.key(Role::Reader, None).await;
    let operator = a.key(Role::Operator, None).await;
    let image = jpeg(64, 48, 9);
    // b loads v1 on first use.
    wait_for_version(&b, &reader, &image, v1.version).await;
    let started = std::time::Instant::now();
    let r = a
        .client
        .post(format!(
            "{}/v1/environments/swap/models/{}/activate",
            a.http, v2.version
        ))
        .bearer_auth(&operator)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    wait_for_version(&b, &reader, &image, v2.version).await;
    assert!(
        started.elapsed() < std::time::Duration::from_secs(10),
        "{:?}",
        started.elapsed()
    );
    b.stop().await;
    a.stop().await;
}
