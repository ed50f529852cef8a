//! Bad input answers a 4xx JSON error, never a 5xx, and the server keeps serving.

use squeezepose_store::keys::Role;

use crate::helpers::{error_code, jpeg, model_file, png_header_only, spawn_app_with};

/// What, environment, content type, body, expected status and error code.
type Case<'a> = (&'a str, &'a str, Option<&'a str>, Vec<u8>, u16, &'a str);

#[tokio::test]
async fn every_kind_of_bad_input_answers_its_4xx_json_error_and_the_server_keeps_serving() {
    let app = spawn_app_with(|c| c.max_body_bytes = 1024 * 1024).await;
    let env = app.create_environment("lab", None).await;
    app.register_model(&env, &model_file(1), true).await;
    app.create_environment("empty", None).await;
    let key = app.key(Role::Reader, None).await;
    let good = jpeg(120, 90, 1);
    let mut truncated = good.clone();
    truncated.truncate(good.len() / 2);
    let cases: Vec<Case<'_>> = vec![
        (
            "wrong content type",
            "lab",
            Some("text/plain"),
            good.clone(),
            415,
            "unsupported_media_type",
        ),
        (
            "no content type",
            "lab",
            None,
            good.clone(),
            415,
            "unsupported_media_type",
        ),
        (
            "empty body",
            "lab",
            Some("image/jpeg"),
            vec![],
            400,
            "empty_body",
        ),
        (
            "non-image bytes",
            "lab",
            Some("image/jpeg"),
            b"hello, this is not an image".to_vec(),
            400,
            "invalid_image",
        ),
        (
            "truncated jpeg",
            "lab",
            Some("image/jpeg"),
            truncated,
            400,
            "invalid_image",
        ),
        (
            "over 100 megapixels",
            "lab",
            Some("image/png"),
            png_header_only(20_000, 10_000),
            413,
            "image_too_large",
        ),
        (
            "oversized body",
            "lab",
            Some("image/jpeg"),
            vec![0xFF; 2 * 1024 * 1024],
            413,
            "payload_too_large",
        ),
        (
            "unknown environment",
            "nowhere",
            Some("image/jpeg"),
            good.clone(),
            404,
            "not_found",
        ),
        (
            "no active model",
            "empty",
            Some("image/jpeg"),
            good.clone(),
            409,
            "no_active_model",
        ),
    ];
    for (what, env, ct, body, status, code) in cases {
        let r = app.localize(env, Some(&key), ct, body).await;
        let (got_status, got_code) = error_code(r).await;
        assert_eq!((got_status, got_code.as_str()), (status, code), "{what}");
        // Still serving.
        let r = app
            .localize("lab", Some(&key), Some("image/jpeg"), good.clone())
            .await;
        assert_eq!(r.status(), 200, "after {what}");
    }
    let r = app
        .client
        .get(format!("{}/no/such/route", app.http))
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (404, "not_found".to_owned()));
    let r = app
        .client
        .get(format!("{}/v1/environments/lab/localize", app.http))
        .bearer_auth(&key)
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (405, "method_not_allowed".to_owned()));
    app.stop().await;
}

#[tokio::test]
async fn too_many_requests_in_flight_are_shed_with_503_and_retry_after() {
    let app = spawn_app_with(|c| {
        c.workers = 1;
        c.max_in_flight = 1;
    })
    .await;
    let env = app.create_environment("busy", None).await;
    app.register_model(&env, &model_file(1), true).await;
    let key = app.key(Role::Reader, None).await;
    // Large images keep the one admitted request busy decoding while the others arrive.
    let image = jpeg(1600, 1200, 2);
    let mut tasks = Vec::new();
    for _ in 0..12 {
        let (http, client, key, image) = (
            app.http.clone(),
            app.client.clone(),
            key.clone(),
            image.clone(),
        );
        tasks.push(tokio::spawn(async move {
            let r = client
                .post(format!("{http}/v1/environments/busy/localize"))
                .bearer_auth(&key)
                .header("content-type", "image/jpeg")
                .body(image)
                .send()
                .await
                .unwrap();
            let retry_after = r
                .headers()
                .get("retry-after")
                .map(|v| v.to_str().unwrap().to_owned());
            let status = r.status().as_u16();
            let body: serde_json::Value = r.json().await.unwrap();
            (status, retry_after, body)
        }));
    }
    let mut ok = 0;
    let mut shed = 0;
    for t in tasks {
        let (status, retry_after, body) = t.await.unwrap();
        match status {
            200 => ok += 1,
            503 => {
                shed += 1;
                assert_eq!(body["error"]["code"], "overloaded");
                assert_eq!(retry_after.as_deref(), Some("1"));
            }
            other => panic!("unexpected status {other}: {body}"),
        }
    }
    assert!(ok >= 1, "at least the first request is served");
    assert!(
        shed >= 1,
        "with one slot and 12 concurrent requests some are shed"
    );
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
        text.contains(r#"squeezepose_localize_shed_total{reason="overloaded"}"#),
        "{text}"
    );
    app.stop().await;
}

#[tokio::test]
async fn a_request_past_the_timeout_answers_504_timeout() {
    let app = spawn_app_with(|c| {
        c.workers = 1;
        c.request_timeout = std::time::Duration::from_millis(1);
    })
    .await;
    let env = app.create_environment("slow", None).await;
    app.register_model(&env, &model_file(1), true).await;
    let key = app.key(Role::Reader, None).await;
    let r = app
        .localize("slow", Some(&key), Some("image/jpeg"), jpeg(2000, 1500, 1))
        .await;
    assert_eq!(error_code(r).await, (504, "timeout".to_owned()));
    app.stop().await;
}
