//! Operator endpoints: environments and model versions over HTTP.

use squeezepose_geom::{EnuFrame, Geodetic, Vector3};
use squeezepose_infer_api::Localization;
use squeezepose_store::keys::Role;

use crate::helpers::{Db, both_backends, error_code, jpeg, model_file, spawn_app};

both_backends!(
    environments_are_created_listed_changed_and_deleted_over_http,
    bad_environment_requests_answer_4xx_json_errors,
    a_model_version_is_shown_and_its_onnx_file_downloaded_byte_for_byte,
);

async fn environments_are_created_listed_changed_and_deleted_over_http(db: Db) {
    let app = spawn_app(db).await;
    let operator = app.key(Role::Operator, None).await;
    let url = format!("{}/v1/environments", app.http);
    let camera = serde_json::json!({
        "width": 640, "height": 480, "model": "PINHOLE",
        "fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0
    });
    let r = app
        .client
        .post(&url)
        .bearer_auth(&operator)
        .json(&serde_json::json!({"name": "quarry", "description": "north pit", "camera": camera}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let created: serde_json::Value = r.json().await.unwrap();
    assert_eq!(created["name"], "quarry");
    assert_eq!(created["description"], "north pit");
    assert_eq!(created["camera"], camera);
    assert!(created["geodetic_origin"].is_null());
    let r = app
        .client
        .post(&url)
        .bearer_auth(&operator)
        .json(&serde_json::json!({"name": "airfield"}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);

    let list: Vec<serde_json::Value> = app
        .client
        .get(&url)
        .bearer_auth(&operator)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let names: Vec<&str> = list.iter().map(|e| e["name"].as_str().unwrap()).collect();
    assert_eq!(names, ["airfield", "quarry"]);
    // A scoped key sees its own environment only.
    let quarry = app
        .store
        .environments()
        .get_by_name("quarry")
        .await
        .unwrap()
        .unwrap();
    let scoped = app.key(Role::Reader, Some(quarry.id)).await;
    let list: Vec<serde_json::Value> = app
        .client
        .get(&url)
        .bearer_auth(&scoped)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(list.len(), 1);
    assert_eq!(list[0]["name"], "quarry");

    // Geo-reference it while a model serves: the next localization answers WGS84 at once.
    app.register_model(&quarry, &model_file(3), true).await;
    let image = jpeg(64, 48, 5);
    let before: Localization = app
        .localize("quarry", Some(&scoped), Some("image/jpeg"), image.clone())
        .await
        .json()
        .await
        .unwrap();
    assert!(before.geodetic.is_none());
    let origin = Geodetic {
        lat: -33.8568,
        lon: 151.2153,
        height: 20.0,
    };
    let r = app
        .client
        .patch(format!("{url}/quarry"))
        .bearer_auth(&operator)
        .json(&serde_json::json!({"geodetic_origin": origin}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let patched: serde_json::Value = r.json().await.unwrap();
    assert_eq!(patched["description"], "north pit", "untouched fields stay");
    assert_eq!(patched["camera"], camera);
    assert_eq!(patched["geodetic_origin"]["lat"], origin.lat);
    let after: Localization = app
        .localize("quarry", Some(&scoped), Some("image/jpeg"), image)
        .await
        .json()
        .await
        .unwrap();
    let g = after.geodetic.expect("geo-referenced now");
    let enu = EnuFrame::new(origin).to_enu(&Geodetic {
        lat: g.lat,
        lon: g.lon,
        height: g.height,
    });
    let p = after.pose.position;
    assert!((enu - Vector3::new(p.x, p.y, p.z)).norm() < 1e-6);

    let r = app
        .client
        .get(format!("{url}/quarry"))
        .bearer_auth(&scoped)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let got: serde_json::Value = r.json().await.unwrap();
    assert_eq!(got, patched);

    // Delete: gone from the store, from the registry (localize answers 404) and from lists.
    let r = app
        .client
        .delete(format!("{url}/quarry"))
        .bearer_auth(&operator)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 204);
    let r = app
        .localize(
            "quarry",
            Some(&operator),
            Some("image/jpeg"),
            jpeg(64, 48, 5),
        )
        .await;
    assert_eq!(error_code(r).await, (404, "not_found".to_owned()));
    let r = app
        .client
        .get(format!("{url}/quarry"))
        .bearer_auth(&operator)
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (404, "not_found".to_owned()));
    // Its scoped key went with it.
    let r = app
        .client
        .get(&url)
        .bearer_auth(&scoped)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 401);
    app.stop().await;
}

async fn bad_environment_requests_answer_4xx_json_errors(db: Db) {
    let app = spawn_app(db).await;
    let operator = app.key(Role::Operator, None).await;
    app.create_environment("taken", None).await;
    let url = format!("{}/v1/environments", app.http);
    let cases: Vec<(&str, Option<&str>, String, u16, &str)> = vec![
        (
            "not JSON",
            Some("application/json"),
            "{nope".into(),
            400,
            "invalid_argument",
        ),
        (
            "wrong content type",
            Some("text/plain"),
            r#"{"name":"x"}"#.into(),
            415,
            "unsupported_media_type",
        ),
        (
            "no content type",
            None,
            r#"{"name":"x"}"#.into(),
            415,
            "unsupported_media_type",
        ),
        (
            "empty body",
            Some("application/json"),
            String::new(),
            400,
            "empty_body",
        ),
        (
            "missing name",
            Some("application/json"),
            "{}".into(),
            400,
            "invalid_argument",
        ),
        (
            "unknown field",
            Some("application/json"),
            r#"{"name":"x","colour":"red"}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "bad name",
            Some("application/json"),
            r#"{"name":"../etc"}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "dot name",
            Some("application/json"),
            r#"{"name":".."}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "flag-like name",
            Some("application/json"),
            r#"{"name":"-x"}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "hidden name",
            Some("application/json"),
            r#"{"name":".hidden"}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "camera too large",
            Some("application/json"),
            r#"{"name":"x","camera":{"width":8192,"height":4000000000,"model":"PINHOLE","fx":500,"fy":500,"cx":4096,"cy":2000}}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "camera negative focal",
            Some("application/json"),
            r#"{"name":"x","camera":{"width":640,"height":480,"model":"PINHOLE","fx":-500,"fy":500,"cx":320,"cy":240}}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "name taken",
            Some("application/json"),
            r#"{"name":"taken"}"#.into(),
            409,
            "already_exists",
        ),
        (
            "bad camera",
            Some("application/json"),
            r#"{"name":"x","camera":{"model":"FISHEYE"}}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "bad origin",
            Some("application/json"),
            r#"{"name":"x","geodetic_origin":{"lat":91,"lon":0,"height":0}}"#.into(),
            400,
            "invalid_argument",
        ),
        (
            "oversized",
            Some("application/json"),
            format!(r#"{{"name":"x","description":"{}"}}"#, "a".repeat(2 << 20)),
            413,
            "payload_too_large",
        ),
    ];
    for (what, ct, body, status, code) in cases {
        let mut req = app.client.post(&url).bearer_auth(&operator).body(body);
        if let Some(ct) = ct {
            req = req.header("content-type", ct);
        }
        let r = req.send().await.unwrap();
        assert_eq!(error_code(r).await, (status, code.to_owned()), "{what}");
    }
    let r = app
        .client
        .patch(format!("{url}/nowhere"))
        .bearer_auth(&operator)
        .json(&serde_json::json!({"description": "x"}))
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (404, "not_found".to_owned()));
    let r = app
        .client
        .patch(format!("{url}/taken"))
        .bearer_auth(&operator)
        .json(&serde_json::json!({"name": "renamed"}))
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (400, "invalid_argument".to_owned()));
    // Nothing was created by the refused requests.
    let names: Vec<String> = app
        .store
        .environments()
        .list()
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.name)
        .collect();
    assert_eq!(names, ["taken"]);
    app.stop().await;
}

async fn a_model_version_is_shown_and_its_onnx_file_downloaded_byte_for_byte(db: Db) {
    let app = spawn_app(db).await;
    let env = app.create_environment("hall", None).await;
    let onnx = model_file(7);
    let v1 = app.register_model(&env, &onnx, true).await;
    let reader = app.key(Role::Reader, Some(env.id)).await;
    let base = format!("{}/v1/environments/hall/models", app.http);
    let r = app
        .client
        .get(format!("{base}/{}", v1.version))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["version"], v1.version);
    assert_eq!(body["status"], "active");
    let r = app
        .client
        .get(format!("{base}/{}/onnx", v1.version))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.headers()["content-type"].to_str().unwrap(),
        "application/octet-stream"
    );
    let downloaded = r.bytes().await.unwrap();
    assert_eq!(downloaded.as_ref(), onnx.as_slice());
    for path in ["2", "2/onnx", "x", "x/onnx"] {
        let r = app
            .client
            .get(format!("{base}/{path}"))
            .bearer_auth(&reader)
            .send()
            .await
            .unwrap();
        let want = if path.starts_with('x') {
            (400, "invalid_argument".to_owned())
        } else {
            (404, "not_found".to_owned())
        };
        assert_eq!(error_code(r).await, want, "{path}");
    }
    app.stop().await;
}
