//! The committed OpenAPI document matches the one the code generates, and the service serves it.

use crate::helpers::spawn_app;

fn committed_path() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../openapi/openapi.json")
}

#[test]
fn the_committed_openapi_document_is_up_to_date() {
    let generated = squeezepose_infer_api::openapi::spec_json();
    let path = committed_path();
    if std::env::var_os("UPDATE_OPENAPI").is_some() {
        std::fs::create_dir_all(path.parent().unwrap()).unwrap();
        std::fs::write(&path, &generated).unwrap();
    }
    let committed = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(
        committed == generated,
        "openapi/openapi.json is out of date: run `UPDATE_OPENAPI=1 cargo test -p squeezepose-infer-api --test api openapi` and commit it"
    );
    let doc: serde_json::Value = serde_json::from_str(&generated).unwrap();
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."));
    let localize = &doc["paths"]["/v1/environments/{env}/localize"]["post"];
    assert!(
        localize["requestBody"]["content"]["image/jpeg"].is_object(),
        "{localize}"
    );
    assert!(
        localize["requestBody"]["content"]["image/png"].is_object(),
        "{localize}"
    );
    assert!(localize["responses"]["409"].is_object());
    assert!(doc["components"]["securitySchemes"]["bearer"].is_object());
    // Byte bodies are binary strings (files to generated clients), not arrays of integers.
    let binary = |schema: &serde_json::Value| {
        let schema = match schema["$ref"].as_str() {
            Some(r) => &doc["components"]["schemas"][r.trim_start_matches("#/components/schemas/")],
            None => schema,
        };
        schema["type"] == "string" && schema["format"] == "binary"
    };
    for (path, method, media) in [
        ("/v1/environments/{env}/localize", "post", "image/jpeg"),
        (
            "/v1/environments/{env}/localize",
            "post",
            "multipart/form-data",
        ),
        ("/v1/environments/{env}/datasets", "post", "application/zip"),
        (
            "/v1/environments/{env}/images",
            "post",
            "multipart/form-data",
        ),
        ("/v1/environments/{env}/scene", "put", "model/gltf-binary"),
    ] {
        let schema = &doc["paths"][path][method]["requestBody"]["content"][media]["schema"];
        assert!(binary(schema), "{method} {path} {media}: {schema}");
    }
    let onnx = &doc["paths"]["/v1/environments/{env}/models/{version}/onnx"]["get"]["responses"]["200"]
        ["content"]["application/octet-stream"]["schema"];
    assert!(binary(onnx), "{onnx}");
}

#[tokio::test]
async fn the_service_serves_the_same_document() {
    let app = spawn_app(crate::helpers::Db::Sqlite).await;
    let r = app
        .client
        .get(format!("{}/openapi.json", app.http))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(
        r.text().await.unwrap(),
        squeezepose_infer_api::openapi::spec_json()
    );
    app.stop().await;
}
