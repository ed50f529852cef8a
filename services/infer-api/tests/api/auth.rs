//! Authentication and authorization: every route × no key, reader, operator, admin, keys scoped
//! to this environment and to another one.

use squeezepose_store::keys::Role;

use crate::helpers::{Db, TestApp, both_backends, error_code, jpeg, model_file};

#[test]
fn the_matrix_covers_every_route_of_the_openapi_document() {
    let doc: serde_json::Value =
        serde_json::from_str(&squeezepose_infer_api::openapi::spec_json()).unwrap();
    let mut documented: Vec<String> = doc["paths"]
        .as_object()
        .unwrap()
        .iter()
        .flat_map(|(path, ops)| {
            ops.as_object()
                .unwrap()
                .keys()
                .map(move |m| format!("{} {path}", m.to_uppercase()))
        })
        .collect();
    let mut tested: Vec<String> = ROUTES
        .iter()
        .map(|r| {
            format!(
                "{} {}",
                r.method,
                r.path
                    .replace("/1", "/{version}")
                    .replace("{job}", "{id}")
                    .replace("{image}", "{id}")
            )
        })
        .collect();
    documented.sort();
    tested.sort();
    assert_eq!(tested, documented);
}

both_backends!(
    every_route_answers_each_kind_of_key_as_its_role_and_scope_allow,
    bad_and_revoked_keys_are_unauthenticated,
    only_operators_of_the_environment_activate_and_this_replica_serves_the_new_version_at_once,
);

/// Who calls.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Caller {
    NoKey,
    Unscoped(Role),
    /// A key of the environment the route touches.
    ThisEnvironment(Role),
    /// A key of another environment (admin: even the strongest role is refused).
    OtherEnvironment(Role),
}

/// What a route touches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Target {
    /// Nothing (public routes).
    None,
    /// The environment `site` (with an active model version 1).
    Site,
    /// A fresh environment made for this one call (the route destroys it).
    Fresh,
    /// The environment collection: allowed to unscoped keys only.
    Collection,
}

/// A route, what it touches and the role it needs (`None`: public).
struct Route {
    method: &'static str,
    /// `{env}` is replaced by the target environment's name.
    path: &'static str,
    target: Target,
    needs: Option<Role>,
    /// The success status.
    ok: u16,
}

const fn route(
    method: &'static str,
    path: &'static str,
    target: Target,
    needs: Option<Role>,
    ok: u16,
) -> Route {
    Route {
        method,
        path,
        target,
        needs,
        ok,
    }
}

const READER: Option<Role> = Some(Role::Reader);
/// The report file of the site's model version 1.
const REPORT_FILE: &str = "report.json";
const OPERATOR: Option<Role> = Some(Role::Operator);

/// Every route of the API.
const ROUTES: &[Route] = &[
    route(
        "POST",
        "/v1/environments",
        Target::Collection,
        OPERATOR,
        201,
    ),
    route("GET", "/v1/environments", Target::Collection, READER, 200),
    route("GET", "/v1/me", Target::Collection, READER, 200),
    route("GET", "/v1/environments/{env}", Target::Site, READER, 200),
    route(
        "PATCH",
        "/v1/environments/{env}",
        Target::Site,
        OPERATOR,
        200,
    ),
    route(
        "DELETE",
        "/v1/environments/{env}",
        Target::Fresh,
        OPERATOR,
        204,
    ),
    route(
        "POST",
        "/v1/environments/{env}/localize",
        Target::Site,
        READER,
        200,
    ),
    route(
        "GET",
        "/v1/environments/{env}/models",
        Target::Site,
        READER,
        200,
    ),
    route(
        "GET",
        "/v1/environments/{env}/models/1",
        Target::Site,
        READER,
        200,
    ),
    route(
        "GET",
        "/v1/environments/{env}/models/1/onnx",
        Target::Site,
        READER,
        200,
    ),
    route(
        "GET",
        "/v1/environments/{env}/models/1/files/{name}",
        Target::Site,
        READER,
        200,
    ),
    route(
        "POST",
        "/v1/environments/{env}/models/1/activate",
        Target::Site,
        OPERATOR,
        200,
    ),
    route(
        "POST",
        "/v1/environments/{env}/datasets",
        Target::Site,
        OPERATOR,
        201,
    ),
    route(
        "POST",
        "/v1/environments/{env}/images",
        Target::Site,
        OPERATOR,
        201,
    ),
    route(
        "GET",
        "/v1/environments/{env}/images",
        Target::Site,
        READER,
        200,
    ),
    route(
        "GET",
        "/v1/environments/{env}/images/{image}/file",
        Target::Site,
        READER,
        200,
    ),
    route(
        "PUT",
        "/v1/environments/{env}/scene",
        Target::Site,
        OPERATOR,
        201,
    ),
    route(
        "GET",
        "/v1/environments/{env}/scene",
        Target::Site,
        READER,
        200,
    ),
    route(
        "POST",
        "/v1/environments/{env}/jobs",
        Target::Site,
        OPERATOR,
        201,
    ),
    route("GET", "/v1/jobs", Target::Collection, READER, 200),
    route("GET", "/v1/jobs/{job}", Target::Site, READER, 200),
    route("POST", "/v1/jobs/{job}/cancel", Target::Site, OPERATOR, 200),
    route("GET", "/healthz", Target::None, None, 200),
    route("GET", "/readyz", Target::None, None, 200),
    route("GET", "/metrics", Target::None, None, 200),
    route("GET", "/openapi.json", Target::None, None, 200),
    route("GET", "/docs", Target::None, None, 200),
];

/// The status `caller` must get on `route`, independently of the server's code.
fn expected(route: &Route, caller: Caller) -> (u16, Option<&'static str>) {
    let Some(needs) = route.needs else {
        return (route.ok, None);
    };
    let denied = (403, Some("permission_denied"));
    match caller {
        Caller::NoKey => (401, Some("unauthenticated")),
        // The collection belongs to no environment: any scoped key may list (its own), none may
        // create.
        Caller::ThisEnvironment(r) | Caller::OtherEnvironment(r)
            if route.target == Target::Collection =>
        {
            if needs == Role::Reader && r >= needs {
                (route.ok, None)
            } else {
                denied
            }
        }
        // Another environment is, to a scoped key with the role, one that does not exist (no
        // name oracle); without the role it is refused before anything is looked up.
        Caller::OtherEnvironment(r) if r >= needs => (404, Some("not_found")),
        Caller::OtherEnvironment(_) => denied,
        Caller::Unscoped(r) | Caller::ThisEnvironment(r) if r >= needs => (route.ok, None),
        Caller::Unscoped(_) | Caller::ThisEnvironment(_) => denied,
    }
}

/// What the routes of the site name: a job, an image and a report file of model version 1.
struct Fixture {
    job: i64,
    image: i64,
}

async fn call(
    app: &TestApp,
    route: &Route,
    env: &str,
    fixture: &Fixture,
    key: Option<&str>,
    image: &[u8],
    n: usize,
) -> reqwest::Response {
    let url = format!(
        "{}{}",
        app.http,
        route
            .path
            .replace("{env}", env)
            .replace("{job}", &fixture.job.to_string())
            .replace("{image}", &fixture.image.to_string())
            .replace("{name}", REPORT_FILE)
    );
    let mut req = match route.method {
        "GET" => app.client.get(url),
        "POST" => app.client.post(url),
        "PUT" => app.client.put(url),
        "PATCH" => app.client.patch(url),
        "DELETE" => app.client.delete(url),
        other => unreachable!("{other}"),
    };
    if route.path.ends_with("/datasets") {
        req = req.body(crate::helpers::colmap_archive(&format!("m{n}-"), 1));
    } else if route.path.ends_with("/images") && route.method == "POST" {
        let (ct, body) = crate::helpers::image_form(&format!("single-{n}.jpg"), image);
        req = req.header("content-type", ct).body(body);
    } else if route.path.ends_with("/scene") && route.method == "PUT" {
        req = req.body(crate::helpers::plane_scene_zip());
    } else if route.path.ends_with("/jobs") && route.method == "POST" {
        req = req.json(&serde_json::json!({"kind": "train", "params": {"epochs": 1}}));
    } else if route.path.ends_with("/localize") {
        req = req
            .header("content-type", "image/jpeg")
            .body(image.to_vec());
    } else if route.method == "POST" && route.target == Target::Collection {
        req = req.json(&serde_json::json!({"name": format!("new-{n}")}));
    } else if route.method == "PATCH" {
        req = req.json(&serde_json::json!({"description": format!("edit {n}")}));
    }
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    req.send().await.unwrap()
}

async fn every_route_answers_each_kind_of_key_as_its_role_and_scope_allow(db: Db) {
    let app = crate::helpers::spawn_app(db).await;
    let site = app.create_environment("site", None).await;
    let elsewhere = app.create_environment("elsewhere", None).await;
    // Version 1 with a report file, an image and a scene, for the routes that read them.
    let report = app.put_blob(b"{\"images\":[]}").await;
    let metrics = serde_json::json!({"report_files": {REPORT_FILE: report}});
    app.register_model_with_metrics(&site, &model_file(1), &metrics, true)
        .await;
    let image = app
        .add_real_image(&site, "fixture.jpg", &jpeg(32, 24, 3))
        .await;
    app.put_scene_directly(&site, &crate::helpers::plane_scene_zip())
        .await;
    let job = app
        .store
        .jobs()
        .enqueue(
            squeezepose_store::jobs::NewJob::new(
                squeezepose_store::jobs::JobKind::Train,
                serde_json::json!({}),
            )
            .environment(site.id),
        )
        .await
        .unwrap()
        .job
        .id;
    let fixture = Fixture { job, image };
    let image = jpeg(64, 48, 1);
    let mut callers = vec![Caller::NoKey];
    for role in [Role::Reader, Role::Operator, Role::Admin] {
        callers.push(Caller::Unscoped(role));
        callers.push(Caller::ThisEnvironment(role));
        callers.push(Caller::OtherEnvironment(role));
    }
    let mut checked = 0;
    let mut created = 0;
    let mut deleted = 0;
    for caller in &callers {
        for route in ROUTES {
            checked += 1;
            let target = match route.target {
                Target::Fresh => {
                    app.create_environment(&format!("doomed-{checked}"), None)
                        .await
                }
                _ => site.clone(),
            };
            let key = match *caller {
                Caller::NoKey => None,
                Caller::Unscoped(r) => Some(app.key(r, None).await),
                Caller::ThisEnvironment(r) => Some(app.key(r, Some(target.id)).await),
                Caller::OtherEnvironment(r) => Some(app.key(r, Some(elsewhere.id)).await),
            };
            let (status, code) = expected(route, *caller);
            let r = call(
                &app,
                route,
                &target.name,
                &fixture,
                key.as_deref(),
                &image,
                checked,
            )
            .await;
            let what = format!("{} {} as {caller:?}", route.method, route.path);
            match code {
                None => assert_eq!(r.status().as_u16(), status, "{what}"),
                Some(code) => {
                    assert_eq!(error_code(r).await, (status, code.to_owned()), "{what}")
                }
            }
            if status == 201 && route.path == "/v1/environments" {
                created += 1;
            }
            if status == 204 {
                deleted += 1;
            }
        }
    }
    assert_eq!(checked, 10 * ROUTES.len());
    // The refusals had no effect, the successes did: environments created by the two unscoped
    // writer roles, and the fresh ones deleted by the four writer keys.
    assert_eq!((created, deleted), (2, 4));
    let names: Vec<String> = app
        .store
        .environments()
        .list()
        .await
        .unwrap()
        .into_iter()
        .map(|e| e.name)
        .collect();
    let doomed = names.iter().filter(|n| n.starts_with("doomed-")).count();
    assert_eq!(doomed, callers.len() - 4, "{names:?}");
    assert_eq!(names.iter().filter(|n| n.starts_with("new-")).count(), 2);
    // Every mutating call that got through is in the audit log, with the key's public prefix.
    let audit = app
        .store
        .audit_log()
        .list(Some("model.activate"), None, 100)
        .await
        .unwrap();
    // Operator and admin, unscoped and scoped to the site: four activations.
    assert_eq!(audit.len(), 4, "{audit:?}");
    assert!(
        audit.iter().all(|e| e.actor.starts_with("sp_")),
        "{audit:?}"
    );
    for action in [
        "environment.create",
        "environment.update",
        "environment.delete",
    ] {
        let n = app
            .store
            .audit_log()
            .list(Some(action), None, 100)
            .await
            .unwrap()
            .len();
        let want = if action == "environment.create" { 2 } else { 4 };
        assert_eq!(n, want, "{action}");
    }
    app.stop().await;
}

async fn bad_and_revoked_keys_are_unauthenticated(db: Db) {
    let app = crate::helpers::spawn_app(db).await;
    let a = app.create_environment("a", None).await;
    app.register_model(&a, &model_file(1), true).await;
    let image = jpeg(64, 64, 1);
    let r = app
        .localize(
            "a",
            Some("sp_0123456789ab_nottherightsecret"),
            Some("image/jpeg"),
            image.clone(),
        )
        .await;
    assert_eq!(error_code(r).await, (401, "unauthenticated".to_owned()));
    for header in ["Basic dXNlcjpwdw==", "Bearer", "Bearer ", "sp_x", ""] {
        let r = app
            .client
            .post(format!("{}/v1/environments/a/localize", app.http))
            .header("authorization", header)
            .header("content-type", "image/jpeg")
            .body(image.clone())
            .send()
            .await
            .unwrap();
        assert_eq!(
            error_code(r).await,
            (401, "unauthenticated".to_owned()),
            "{header:?}"
        );
    }
    // A valid key works, then stops working once revoked (after the cache's time-to-live at the
    // latest: this one was never used, so at once).
    let (good, _) = app
        .store
        .api_keys()
        .create(Role::Reader, None, "kept")
        .await
        .unwrap();
    let r = app
        .localize("a", Some(&good), Some("image/jpeg"), image.clone())
        .await;
    assert_eq!(r.status(), 200);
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

async fn only_operators_of_the_environment_activate_and_this_replica_serves_the_new_version_at_once(
    db: Db,
) {
    let app = crate::helpers::spawn_app(db).await;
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
    let reader = app.key(Role::Reader, None).await;
    let r = post(Some(reader.clone())).await.unwrap();
    assert_eq!(error_code(r).await, (403, "permission_denied".to_owned()));
    let operator_of_other = app.key(Role::Operator, Some(other.id)).await;
    let r = post(Some(operator_of_other)).await.unwrap();
    assert_eq!(error_code(r).await, (404, "not_found".to_owned()));
    let admin = app.key(Role::Admin, None).await;
    for (path, status, code) in [
        ("site/models/99/activate", 404, "not_found"),
        ("site/models/x/activate", 400, "invalid_argument"),
        ("nowhere/models/1/activate", 404, "not_found"),
    ] {
        let r = app
            .client
            .post(format!("{}/v1/environments/{path}", app.http))
            .bearer_auth(&admin)
            .send()
            .await
            .unwrap();
        assert_eq!(error_code(r).await, (status, code.to_owned()), "{path}");
    }

    // Serve v1 first so the registry has it cached.
    let image = jpeg(64, 48, 3);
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
    assert_eq!(audit[0].target, format!("model:{}/{}", env.id, v2.version));
    assert!(audit[0].actor.starts_with("sp_") && !audit[0].actor.contains(&reader));
    app.stop().await;
}
