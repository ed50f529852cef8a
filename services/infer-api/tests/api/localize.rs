//! Health, readiness, metrics and the localize path over HTTP.

use squeezepose_geom::{EnuFrame, Geodetic, Vector3};
use squeezepose_infer_api::Localization;
use squeezepose_store::keys::Role;

use crate::helpers::{engine_prediction, jpeg, model_file, png, spawn_app};

fn assert_close(a: f64, b: f64) {
    assert!((a - b).abs() <= 1e-6 * (1.0 + b.abs()), "{a} vs {b}");
}

#[tokio::test]
async fn health_and_readiness_answer_ok_and_metrics_are_prometheus_text() {
    let app = spawn_app().await;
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

#[tokio::test]
async fn a_jpeg_and_a_png_are_localized_with_the_engines_own_prediction() {
    let app = spawn_app().await;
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
    let text = app
        .client
        .get(format!("{}/metrics", app.http))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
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

#[tokio::test]
async fn a_geo_referenced_environment_answers_the_wgs84_position_of_the_camera() {
    let app = spawn_app().await;
    let origin = Geodetic {
        lat: 47.3769,
        lon: 8.5417,
        height: 408.0,
    };
    let env = app
        .create_environment("zurich", Some(serde_json::to_value(origin).unwrap()))
        .await;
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

#[tokio::test]
async fn clients_localizing_in_a_loop_see_no_failure_while_another_version_is_activated() {
    let app = spawn_app().await;
    let env = app.create_environment("swap", None).await;
    let v1 = app.register_model(&env, &model_file(10), true).await;
    let onnx2 = model_file(20);
    let v2 = app.register_model(&env, &onnx2, false).await;
    let key = app.key(Role::Reader, None).await;
    let image = jpeg(128, 96, 9);
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut clients = Vec::new();
    for _ in 0..3 {
        let (http, client, key, image, stop) = (
            app.http.clone(),
            app.client.clone(),
            key.clone(),
            image.clone(),
            stop.clone(),
        );
        clients.push(tokio::spawn(async move {
            let mut versions = Vec::new();
            while !stop.load(std::sync::atomic::Ordering::Relaxed) {
                let r = client
                    .post(format!("{http}/v1/environments/swap/localize"))
                    .bearer_auth(&key)
                    .header("content-type", "image/jpeg")
                    .body(image.clone())
                    .send()
                    .await
                    .unwrap();
                assert_eq!(r.status(), 200, "a request failed during the swap");
                versions.push(r.json::<Localization>().await.unwrap());
            }
            versions
        }));
    }
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    // Activated "by another replica": straight in the store; the registry's polling sees it.
    app.store
        .models()
        .activate(env.id, v2.version)
        .await
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
    loop {
        let r = app
            .localize("swap", Some(&key), Some("image/jpeg"), image.clone())
            .await;
        assert_eq!(r.status(), 200);
        if r.json::<Localization>().await.unwrap().model_version == v2.version {
            break;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "the activation was never seen"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let (p2, _) = engine_prediction(&onnx2, &image);
    let mut seen = std::collections::HashSet::new();
    for c in clients {
        let answers = c.await.unwrap();
        assert!(!answers.is_empty());
        // Versions only move forward, and a v2 answer is v2's prediction.
        let mut last = v1.version;
        for a in answers {
            assert!(a.model_version >= last);
            last = a.model_version;
            seen.insert(a.model_version);
            if a.model_version == v2.version {
                assert!((a.pose.position.x - p2[0]).abs() < 1e-6);
            }
        }
    }
    assert!(
        seen.contains(&v1.version) && seen.contains(&v2.version),
        "{seen:?}"
    );
    app.stop().await;
}
