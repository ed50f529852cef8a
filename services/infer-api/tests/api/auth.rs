//! Authentication and authorization of `/v1` routes.

use squeezepose_store::keys::Role;

use crate::helpers::{error_code, jpeg, model_file, spawn_app};

#[tokio::test]
async fn localize_needs_a_valid_key_of_the_environment() {
    let app = spawn_app().await;
    let a = app.create_environment("a", None).await;
    let b = app.create_environment("b", None).await;
    app.register_model(&a, &model_file(1), true).await;
    app.register_model(&b, &model_file(2), true).await;
    let image = jpeg(64, 64, 1);

    let r = app
        .localize("a", None, Some("image/jpeg"), image.clone())
        .await;
    assert_eq!(error_code(r).await, (401, "unauthenticated".to_owned()));
    let r = app
        .localize(
            "a",
            Some("sp_0123456789ab_nottherightsecret"),
            Some("image/jpeg"),
            image.clone(),
        )
        .await;
    assert_eq!(error_code(r).await, (401, "unauthenticated".to_owned()));
    let r = app
        .client
        .post(format!("{}/v1/environments/a/localize", app.http))
        .header("authorization", "Basic dXNlcjpwdw==")
        .header("content-type", "image/jpeg")
        .body(image.clone())
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (401, "unauthenticated".to_owned()));

    let key_of_b = app.key(Role::Reader, Some(b.id)).await;
    let r = app
        .localize("a", Some(&key_of_b), Some("image/jpeg"), image.clone())
        .await;
    assert_eq!(error_code(r).await, (403, "permission_denied".to_owned()));
    let r = app
        .localize("b", Some(&key_of_b), Some("image/jpeg"), image.clone())
        .await;
    assert_eq!(r.status(), 200);

    for role in [Role::Reader, Role::Operator, Role::Admin] {
        let key = app.key(role, None).await;
        let r = app
            .localize("a", Some(&key), Some("image/jpeg"), image.clone())
            .await;
        assert_eq!(r.status(), 200, "{role:?}");
    }

    // A revoked key stops working (after the cache's time-to-live at the latest: this one was
    // never used, so at once).
    let (revoked, record) = app
        .store
        .api_keys()
        .create(Role::Reader, None, "gone")
        .await
        .unwrap();
    app.store.api_keys().revoke(record.id).await.unwrap();
    let r = app
        .localize("a", Some(&revoked), Some("image/jpeg"), image)
        .await;
    assert_eq!(error_code(r).await, (401, "unauthenticated".to_owned()));
    app.stop().await;
}

#[tokio::test]
async fn only_operators_of_the_environment_activate_and_this_replica_serves_the_new_version_at_once()
 {
    let app = spawn_app().await;
    let env = app.create_environment("site", None).await;
    let other = app.create_environment("other", None).await;
    let v1 = app.register_model(&env, &model_file(1), true).await;
    let v2 = app.register_model(&env, &model_file(2), false).await;
    let url = format!(
        "{}/v1/environments/site/models/{}/activate",
        app.http, v2.version
    );
    let post = |key: Option<String>| {
        let mut r = app.client.post(url.clone());
        if let Some(k) = key {
            r = r.bearer_auth(k);
        }
        r.send()
    };
    let r = post(None).await.unwrap();
    assert_eq!(error_code(r).await, (401, "unauthenticated".to_owned()));
    let reader = app.key(Role::Reader, None).await;
    let r = post(Some(reader.clone())).await.unwrap();
    assert_eq!(error_code(r).await, (403, "permission_denied".to_owned()));
    let operator_of_other = app.key(Role::Operator, Some(other.id)).await;
    let r = post(Some(operator_of_other)).await.unwrap();
    assert_eq!(error_code(r).await, (403, "permission_denied".to_owned()));
    let r = app
        .client
        .post(format!(
            "{}/v1/environments/site/models/99/activate",
            app.http
        ))
        .bearer_auth(app.key(Role::Admin, None).await)
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (404, "not_found".to_owned()));

    // Serve v1 first so the registry has it cached.
    let image = jpeg(64, 64, 3);
    let r: squeezepose_infer_api::Localization = app
        .localize("site", Some(&reader), Some("image/jpeg"), image.clone())
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(r.model_version, v1.version);

    let operator = app.key(Role::Operator, Some(env.id)).await;
    let r = post(Some(operator)).await.unwrap();
    assert_eq!(r.status(), 200);
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(body["version"], v2.version);
    assert_eq!(body["status"], "active");
    // No polling needed: the activating replica swapped before answering.
    let r: squeezepose_infer_api::Localization = app
        .localize("site", Some(&reader), Some("image/jpeg"), image)
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(r.model_version, v2.version);

    let list: serde_json::Value = app
        .client
        .get(format!("{}/v1/environments/site/models", app.http))
        .bearer_auth(&reader)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let statuses: Vec<(i64, String)> = list
        .as_array()
        .unwrap()
        .iter()
        .map(|m| {
            (
                m["version"].as_i64().unwrap(),
                m["status"].as_str().unwrap().to_owned(),
            )
        })
        .collect();
    assert_eq!(
        statuses,
        vec![
            (v2.version, "active".into()),
            (v1.version, "retired".into())
        ]
    );
    let audit = app
        .store
        .audit_log()
        .list(Some("model.activate"), None, 10)
        .await
        .unwrap();
    assert_eq!(audit.len(), 1);
    app.stop().await;
}
