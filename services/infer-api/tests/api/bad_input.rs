//! Bad input answers a 4xx JSON error, never a 5xx, and the server keeps serving; overload is
//! shed with 503 and `Retry-After`; a slow request answers 504.

use squeezepose_store::keys::Role;
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::helpers::{
    Db, both_backends, error_code, jpeg, jpeg_header_only, model_file, png, png_header_only,
    spawn_app_with,
};

both_backends!(
    every_kind_of_bad_input_answers_its_4xx_json_error_and_the_server_keeps_serving,
    a_chunked_upload_over_the_body_limit_is_refused_while_it_streams,
    the_pixel_limit_is_configurable_below_the_maximum,
    too_many_requests_in_flight_are_shed_with_503_and_retry_after,
    a_request_past_the_timeout_answers_504_timeout,
    slow_and_idle_connections_are_closed_and_connections_are_capped,
    rejections_of_path_and_method_are_json_and_metric_labels_stay_bounded,
);

/// What, environment, content type, body, expected status and error code.
type Case<'a> = (&'a str, &'a str, Option<&'a str>, Vec<u8>, u16, &'a str);

async fn every_kind_of_bad_input_answers_its_4xx_json_error_and_the_server_keeps_serving(db: Db) {
    let app = spawn_app_with(db, |c| c.max_body_bytes = 1024 * 1024).await;
    let env = app.create_environment("lab", None).await;
    app.register_model(&env, &model_file(1), true).await;
    app.create_environment("empty", None).await;
    let key = app.key(Role::Reader, None).await;
    let good = jpeg(120, 90, 1);
    let mut truncated = good.clone();
    truncated.truncate(good.len() / 2);
    let mut truncated_png = png(64, 64, 2);
    truncated_png.truncate(truncated_png.len() - 30);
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
            "json content type",
            "lab",
            Some("application/json"),
            b"{}".to_vec(),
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
            "jpeg header without data",
            "lab",
            Some("image/jpeg"),
            jpeg_header_only(640, 480),
            400,
            "invalid_image",
        ),
        (
            "truncated png",
            "lab",
            Some("image/png"),
            truncated_png,
            400,
            "invalid_image",
        ),
        (
            "a 1x1 jpeg carries no pose",
            "lab",
            Some("image/jpeg"),
            jpeg(1, 1, 1),
            400,
            "invalid_image",
        ),
        (
            "an 8x8 png carries no pose",
            "lab",
            Some("image/png"),
            png(8, 8, 1),
            400,
            "invalid_image",
        ),
        (
            "png over the pixel limit",
            "lab",
            Some("image/png"),
            png_header_only(20_000, 10_000),
            413,
            "image_too_large",
        ),
        (
            "jpeg over the pixel limit",
            "lab",
            Some("image/jpeg"),
            jpeg_header_only(20_000, 10_000),
            413,
            "image_too_large",
        ),
        (
            "zero-sized png",
            "lab",
            Some("image/png"),
            png_header_only(0, 10),
            400,
            "invalid_image",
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
    // A content type with parameters and in capitals is still an image.
    let r = app
        .localize("lab", Some(&key), Some("Image/JPEG; q=1"), good.clone())
        .await;
    assert_eq!(r.status(), 200);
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
    // No 5xx was ever answered.
    let text = app.metrics_text().await;
    // (Only /readyz may have answered 503, while the service started.)
    let server_errors: Vec<&str> = text
        .lines()
        .filter(|l| l.contains("route=\"/v1/") && l.contains("status=\"5"))
        .collect();
    assert!(server_errors.is_empty(), "{server_errors:?}");
    app.stop().await;
}

async fn a_chunked_upload_over_the_body_limit_is_refused_while_it_streams(db: Db) {
    let app = spawn_app_with(db, |c| c.max_body_bytes = 64 * 1024).await;
    let env = app.create_environment("lab", None).await;
    app.register_model(&env, &model_file(1), true).await;
    let key = app.key(Role::Reader, None).await;
    // No Content-Length: the limit is enforced on the bytes as they arrive.
    let addr = app.http.trim_start_matches("http://").to_owned();
    let mut socket = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let head = format!(
        "POST /v1/environments/lab/localize HTTP/1.1\r\nhost: {addr}\r\nauthorization: Bearer {key}\r\n\
         content-type: image/jpeg\r\ntransfer-encoding: chunked\r\nconnection: close\r\n\r\n"
    );
    let mut request = head.into_bytes();
    let chunk = vec![0xFFu8; 8 * 1024];
    for _ in 0..9 {
        request.extend_from_slice(format!("{:x}\r\n", chunk.len()).as_bytes());
        request.extend_from_slice(&chunk);
        request.extend_from_slice(b"\r\n");
    }
    request.extend_from_slice(b"0\r\n\r\n");
    socket.write_all(&request).await.unwrap();
    let mut answer = Vec::new();
    let _ = socket.read_to_end(&mut answer).await;
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 413"), "{answer}");
    assert!(answer.contains("\"payload_too_large\""), "{answer}");
    // Under the limit, chunked is fine.
    let good = jpeg(64, 48, 1);
    let mut socket = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let mut request = format!(
        "POST /v1/environments/lab/localize HTTP/1.1\r\nhost: {addr}\r\nauthorization: Bearer {key}\r\n\
         content-type: image/jpeg\r\ntransfer-encoding: chunked\r\nconnection: close\r\n\r\n{:x}\r\n",
        good.len()
    )
    .into_bytes();
    request.extend_from_slice(&good);
    request.extend_from_slice(b"\r\n0\r\n\r\n");
    socket.write_all(&request).await.unwrap();
    let mut answer = Vec::new();
    socket.read_to_end(&mut answer).await.unwrap();
    let answer = String::from_utf8_lossy(&answer);
    assert!(answer.starts_with("HTTP/1.1 200"), "{answer}");
    app.stop().await;
}

async fn the_pixel_limit_is_configurable_below_the_maximum(db: Db) {
    let app = spawn_app_with(db, |c| c.max_pixels = 1_000_000).await;
    let env = app.create_environment("lab", None).await;
    app.register_model(&env, &model_file(1), true).await;
    let key = app.key(Role::Reader, None).await;
    let r = app
        .localize("lab", Some(&key), Some("image/jpeg"), jpeg(1000, 1000, 1))
        .await;
    assert_eq!(r.status(), 200, "exactly at the limit");
    let r = app
        .localize("lab", Some(&key), Some("image/jpeg"), jpeg(1001, 1000, 1))
        .await;
    assert_eq!(error_code(r).await, (413, "image_too_large".to_owned()));
    app.stop().await;
}

async fn too_many_requests_in_flight_are_shed_with_503_and_retry_after(db: Db) {
    let app = spawn_app_with(db, |c| {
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
    let text = app.metrics_text().await;
    assert!(
        text.contains(&format!(
            "squeezepose_localize_shed_total{{reason=\"overloaded\"}} {shed}"
        )),
        "{text}"
    );
    // Once the burst is over the slot is free again.
    let r = app
        .localize("busy", Some(&key), Some("image/jpeg"), jpeg(64, 48, 1))
        .await;
    assert_eq!(r.status(), 200);
    app.stop().await;
}

async fn a_request_past_the_timeout_answers_504_timeout(db: Db) {
    let app = spawn_app_with(db, |c| {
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

/// Reads until the server closes the connection (or `limit` passes: `None`).
async fn closed_within(
    socket: &mut tokio::net::TcpStream,
    limit: std::time::Duration,
) -> Option<Vec<u8>> {
    let mut got = Vec::new();
    let read = async {
        let mut buf = [0u8; 4096];
        loop {
            match socket.read(&mut buf).await {
                Ok(0) | Err(_) => break,
                Ok(n) => got.extend_from_slice(&buf[..n]),
            }
        }
    };
    tokio::time::timeout(limit, read).await.ok().map(|()| got)
}

async fn slow_and_idle_connections_are_closed_and_connections_are_capped(db: Db) {
    use std::time::Duration;
    let app = spawn_app_with(db, |c| {
        c.header_read_timeout = Duration::from_millis(300);
        c.idle_timeout = Duration::from_millis(600);
        c.max_connections = 2;
    })
    .await;
    let addr = app.http.trim_start_matches("http://").to_owned();
    // A client that connects and sends nothing, and one that never finishes its headers, are cut
    // off (within a few times the limit, generously, for a loaded CI machine).
    let mut silent = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let mut slow = tokio::net::TcpStream::connect(&addr).await.unwrap();
    slow.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n")
        .await
        .unwrap();
    let dripping = async {
        for _ in 0..40 {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if slow.write_all(b"x-drip: 1\r\n").await.is_err() {
                return;
            }
        }
    };
    dripping.await;
    assert!(
        closed_within(&mut silent, Duration::from_secs(10))
            .await
            .is_some(),
        "a silent connection was kept open"
    );
    assert!(
        closed_within(&mut slow, Duration::from_secs(10))
            .await
            .is_some(),
        "a connection that never finished its headers was kept open"
    );
    // A kept-alive connection that goes quiet after its answer is closed too.
    let mut idle = tokio::net::TcpStream::connect(&addr).await.unwrap();
    idle.write_all(b"GET /healthz HTTP/1.1\r\nhost: x\r\n\r\n")
        .await
        .unwrap();
    let answer = closed_within(&mut idle, Duration::from_secs(10))
        .await
        .expect("an idle kept-alive connection was kept open");
    assert!(String::from_utf8_lossy(&answer).starts_with("HTTP/1.1 200"));
    // Two connections at once at most: a third waits until one of them closes (the two silent
    // ones are cut off 300 ms after they are accepted, which is after `started`).
    let started = std::time::Instant::now();
    let _a = tokio::net::TcpStream::connect(&addr).await.unwrap();
    let _b = tokio::net::TcpStream::connect(&addr).await.unwrap();
    tokio::time::sleep(Duration::from_millis(50)).await;
    // A client of its own: a pooled connection of the shared one may have been closed as idle.
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .build()
        .unwrap();
    let r = client
        .get(format!("{}/healthz", app.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        started.elapsed() >= Duration::from_millis(250),
        "a third connection was served while two were open"
    );
    app.stop().await;
}

async fn rejections_of_path_and_method_are_json_and_metric_labels_stay_bounded(db: Db) {
    let app = spawn_app_with(db, |_| {}).await;
    app.create_environment("lab", None).await;
    let key = app.key(Role::Admin, None).await;
    let addr = app.http.trim_start_matches("http://").to_owned();
    let raw = |request: String| {
        let addr = addr.clone();
        async move {
            let mut socket = tokio::net::TcpStream::connect(&addr).await.unwrap();
            socket.write_all(request.as_bytes()).await.unwrap();
            let mut answer = Vec::new();
            let _ = socket.read_to_end(&mut answer).await;
            String::from_utf8_lossy(&answer).into_owned()
        }
    };
    // A path segment that is not UTF-8 once decoded.
    let answer = raw(format!(
        "GET /v1/environments/%FF%FE HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {key}\r\nconnection: close\r\n\r\n"
    ))
    .await;
    assert!(answer.starts_with("HTTP/1.1 400"), "{answer}");
    assert!(answer.contains("application/json"), "{answer}");
    assert!(answer.contains("\"invalid_argument\""), "{answer}");
    // Invented methods: a JSON 405 (or 404), and one metric label for all of them.
    for i in 0..20 {
        let answer = raw(format!(
            "BREW{i} /v1/environments HTTP/1.1\r\nhost: x\r\nauthorization: Bearer {key}\r\nconnection: close\r\n\r\n"
        ))
        .await;
        assert!(
            answer.starts_with("HTTP/1.1 405") || answer.starts_with("HTTP/1.1 404"),
            "{answer}"
        );
        assert!(answer.contains("application/json"), "{answer}");
    }
    let metrics = app
        .client
        .get(format!("{}/metrics", app.http))
        .send()
        .await
        .unwrap()
        .text()
        .await
        .unwrap();
    assert!(!metrics.contains("BREW"), "invented methods became labels");
    assert!(metrics.contains("method=\"other\""), "{metrics}");
    app.stop().await;
}
