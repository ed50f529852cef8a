//! An environment's data through the API: dataset archives (all or nothing, errors with file and
//! line, no path leaving the archive), single posed images, the scene mesh; and jobs (start,
//! idempotency, get, list, cancel), all with 4xx JSON errors for bad input.

use squeezepose_store::keys::Role;

use crate::helpers::{
    Db, TestApp, both_backends, colmap_archive, colmap_files, engine_prediction, error_code,
    image_form, jpeg, model_file, plane_scene_zip, png, spawn_app,
};

both_backends!(
    a_dataset_archive_imports_every_image_or_none,
    malformed_archives_are_refused_with_the_file_and_line,
    single_images_are_posted_as_forms_and_listed_with_filters,
    a_scene_is_stored_only_when_its_mesh_loads,
    image_files_scene_status_and_report_files_are_read_back_only_by_their_names,
    jobs_are_started_followed_listed_and_cancelled,
    a_multipart_localize_answers_one_pose_per_image_part_in_order,
);

async fn post_dataset(app: &TestApp, key: &str, query: &str, body: Vec<u8>) -> reqwest::Response {
    app.client
        .post(format!("{}/v1/environments/site/datasets{query}", app.http))
        .bearer_auth(key)
        .body(body)
        .send()
        .await
        .unwrap()
}

async fn images(app: &TestApp, key: &str, query: &str) -> Vec<serde_json::Value> {
    let r = app
        .client
        .get(format!("{}/v1/environments/site/images{query}", app.http))
        .bearer_auth(key)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    r.json().await.unwrap()
}

fn tar(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let refs: Vec<(&str, &[u8])> = entries
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    squeezepose_dataset::archive::tar_of(&refs)
}

async fn a_dataset_archive_imports_every_image_or_none(db: Db) {
    let app = spawn_app(db).await;
    let env = app.create_environment("site", None).await;
    let key = app.key(Role::Operator, None).await;
    let r = post_dataset(
        &app,
        &key,
        "?format=colmap&split=train",
        colmap_archive("a", 3),
    )
    .await;
    assert_eq!(r.status(), 201);
    let summary: serde_json::Value = r.json().await.unwrap();
    assert_eq!(summary["imported"], 3, "{summary}");
    assert_eq!(summary["format"], "colmap");
    assert_eq!(summary["camera_set"], true, "{summary}");
    let listed = images(&app, &key, "?split=train").await;
    assert_eq!(listed.len(), 3);
    assert_eq!(listed[0]["source"], "real");
    assert!(
        listed[0]["pose"]["position"]["z"].is_number(),
        "{}",
        listed[0]
    );
    // The environment took the dataset's camera.
    let env_now = app.store.environments().get(env.id).await.unwrap().unwrap();
    assert_eq!(env_now.camera.unwrap().width, 64);
    // The same archive again: one name is taken, nothing more is imported.
    let r = post_dataset(&app, &key, "?format=colmap", colmap_archive("a", 4)).await;
    assert_eq!(error_code(r).await, (409, "already_exists".to_owned()));
    assert_eq!(app.store.images().count(env.id, None).await.unwrap(), 3);
    // A zip of a Cambridge file into the test split (the format detected).
    let (_, _, files) = colmap_files("c", 2);
    let mut entries = vec![(
        "cam/dataset_test.txt".to_owned(),
        format!(
            "{}c0.jpg 0 0 1 1 0 0 0\nc1.jpg 0.5 0 1 1 0 0 0\n",
            squeezepose_dataset::cambridge::HEADER
        )
        .into_bytes(),
    )];
    entries.push((
        "cam/cameras.txt".into(),
        b"1 PINHOLE 64 48 50 50 32 24\n".to_vec(),
    ));
    entries.extend(files.into_iter().map(|(n, b)| (format!("cam/{n}"), b)));
    let refs: Vec<(&str, &[u8])> = entries
        .iter()
        .map(|(n, b)| (n.as_str(), b.as_slice()))
        .collect();
    let zip = squeezepose_dataset::archive::zip_of(&refs);
    let r = post_dataset(&app, &key, "?split=test", zip).await;
    assert_eq!(r.status(), 201);
    let summary: serde_json::Value = r.json().await.unwrap();
    assert_eq!(
        (summary["format"].as_str(), summary["imported"].as_i64()),
        (Some("cambridge"), Some(2))
    );
    assert_eq!(images(&app, &key, "?split=test").await.len(), 2);
    // A reader may list but not import.
    let reader = app.key(Role::Reader, None).await;
    assert_eq!(images(&app, &reader, "").await.len(), 5);
    let r = post_dataset(&app, &reader, "", colmap_archive("r", 1)).await;
    assert_eq!(error_code(r).await, (403, "permission_denied".to_owned()));
    app.stop().await;
}

async fn malformed_archives_are_refused_with_the_file_and_line(db: Db) {
    let app = spawn_app(db).await;
    let env = app.create_environment("site", None).await;
    let key = app.key(Role::Operator, None).await;
    let (cameras, images_txt, files) = colmap_files("b", 3);
    let with = |images_txt: &str, extra: &[(String, Vec<u8>)]| {
        let mut e = vec![
            ("m/cameras.txt".to_owned(), cameras.clone().into_bytes()),
            ("m/images.txt".to_owned(), images_txt.as_bytes().to_vec()),
        ];
        e.extend(files.iter().map(|(n, b)| (format!("m/{n}"), b.clone())));
        e.extend_from_slice(extra);
        tar(&e)
    };
    // A bad quaternion on the third image line (line 6 of images.txt).
    let bad_rows = images_txt.replace("3 1 0 0 0", "3 1 0 0 x");
    let r = post_dataset(&app, &key, "?format=colmap", with(&bad_rows, &[])).await;
    let status = r.status().as_u16();
    let body: serde_json::Value = r.json().await.unwrap();
    let message = body["error"]["message"].as_str().unwrap_or_default();
    assert_eq!(status, 400, "{body}");
    assert!(message.contains("m/images.txt:6"), "{message}");
    assert!(!message.contains("/tmp"), "{message}");
    // An image name that climbs out of the archive.
    let escaping = images_txt.replace("b2.jpg", "../../../etc/hostname");
    let r = post_dataset(&app, &key, "?format=colmap", with(&escaping, &[])).await;
    assert_eq!(error_code(r).await.0, 400);
    // An entry that climbs out (written by hand: tar::Builder refuses it).
    let mut header = tar::Header::new_gnu();
    header.as_gnu_mut().unwrap().name[..11].copy_from_slice(b"../evil.txt");
    header.set_size(1);
    header.set_entry_type(tar::EntryType::Regular);
    header.set_cksum();
    let mut evil = header.as_bytes().to_vec();
    evil.extend_from_slice(&[b'x'; 512]);
    evil.extend_from_slice(&[0u8; 1024]);
    let r = post_dataset(&app, &key, "", evil).await;
    let (status, code) = error_code(r).await;
    assert_eq!((status, code.as_str()), (400, "invalid_argument"));
    // A file that is not an image, listed as one.
    let not_image = vec![("m/b1.jpg".to_owned(), b"not a jpeg".to_vec())];
    let mut e = vec![
        ("m/cameras.txt".to_owned(), cameras.clone().into_bytes()),
        ("m/images.txt".to_owned(), images_txt.clone().into_bytes()),
    ];
    e.extend(
        files
            .iter()
            .filter(|(n, _)| n != "b1.jpg")
            .map(|(n, b)| (format!("m/{n}"), b.clone())),
    );
    e.extend(not_image);
    let r = post_dataset(&app, &key, "", tar(&e)).await;
    assert_eq!(error_code(r).await.0, 400);
    // Not an archive, empty, wrong format, unknown split or parameter, truncated.
    let good = with(&images_txt, &[]);
    for (query, body, want) in [
        ("", b"just some bytes".to_vec(), 400),
        ("", Vec::new(), 400),
        ("?format=cambridge", good.clone(), 400),
        ("?format=ply", good.clone(), 400),
        ("?split=holdout", good.clone(), 400),
        ("?colour=blue", good.clone(), 400),
        ("", good[..good.len() / 2].to_vec(), 400),
    ] {
        let r = post_dataset(&app, &key, query, body).await;
        assert_eq!(error_code(r).await.0, want, "{query}");
    }
    assert_eq!(app.store.images().count(env.id, None).await.unwrap(), 0);
    // The server still serves, and the good archive imports.
    let r = post_dataset(&app, &key, "?format=colmap", good).await;
    assert_eq!(r.status(), 201);
    app.stop().await;
}

async fn single_images_are_posted_as_forms_and_listed_with_filters(db: Db) {
    let app = spawn_app(db).await;
    app.create_environment("site", None).await;
    let key = app.key(Role::Operator, None).await;
    let post = |ct: String, body: Vec<u8>| {
        app.client
            .post(format!("{}/v1/environments/site/images", app.http))
            .bearer_auth(&key)
            .header("content-type", ct)
            .body(body)
            .send()
    };
    let (ct, body) = image_form("one.jpg", &jpeg(64, 48, 1));
    let r = post(ct.clone(), body.clone()).await.unwrap();
    assert_eq!(r.status(), 201);
    let image: serde_json::Value = r.json().await.unwrap();
    assert_eq!(
        (image["name"].as_str(), image["split"].as_str()),
        (Some("one.jpg"), Some("train"))
    );
    assert_eq!(image["pose"]["position"]["y"], 2.0);
    let r = post(ct.clone(), body).await.unwrap();
    assert_eq!(error_code(r).await, (409, "already_exists".to_owned()));
    // Bad forms.
    let (_, not_image) = image_form("two.jpg", b"not an image");
    let r = post(ct.clone(), not_image).await.unwrap();
    assert_eq!(error_code(r).await, (400, "invalid_image".to_owned()));
    let (_, escaping) = image_form("../x.jpg", &jpeg(8, 8, 1));
    let r = post(ct.clone(), escaping).await.unwrap();
    assert_eq!(error_code(r).await.0, 400);
    let r = post("application/json".into(), b"{}".to_vec())
        .await
        .unwrap();
    assert_eq!(error_code(r).await.0, 415);
    let r = post(ct.clone(), b"--sp-boundary-1234\r\ngarbage".to_vec())
        .await
        .unwrap();
    assert_eq!(error_code(r).await.0, 400);
    let no_pose = squeezepose_infer_api::multipart::build(
        "sp-boundary-1234",
        &[("image", Some("a.jpg"), &jpeg(8, 8, 2))],
    );
    let r = post(ct.clone(), no_pose).await.unwrap();
    assert_eq!(error_code(r).await.0, 400);
    let test_image = squeezepose_infer_api::multipart::build(
        "sp-boundary-1234",
        &[
            ("image", Some("t.jpg"), &jpeg(8, 8, 3)),
            ("split", None, b"test"),
            (
                "pose",
                None,
                br#"{"position":{"x":0,"y":0,"z":0},"orientation":{"w":1,"x":0,"y":0,"z":0}}"#,
            ),
        ],
    );
    assert_eq!(post(ct, test_image).await.unwrap().status(), 201);
    assert_eq!(images(&app, &key, "").await.len(), 2);
    assert_eq!(images(&app, &key, "?split=test").await.len(), 1);
    assert_eq!(images(&app, &key, "?source=rendered").await.len(), 0);
    assert_eq!(images(&app, &key, "?limit=1").await.len(), 1);
    for bad in ["?split=x", "?limit=0", "?after_id=x", "?zoom=2"] {
        let r = app
            .client
            .get(format!("{}/v1/environments/site/images{bad}", app.http))
            .bearer_auth(&key)
            .send()
            .await
            .unwrap();
        assert_eq!(error_code(r).await.0, 400, "{bad}");
    }
    app.stop().await;
}

async fn a_scene_is_stored_only_when_its_mesh_loads(db: Db) {
    let app = spawn_app(db).await;
    let env = app.create_environment("site", None).await;
    let key = app.key(Role::Operator, None).await;
    let put = |body: Vec<u8>| {
        app.client
            .put(format!("{}/v1/environments/site/scene", app.http))
            .bearer_auth(&key)
            .body(body)
            .send()
    };
    let r = put(plane_scene_zip()).await.unwrap();
    assert_eq!(r.status(), 201);
    let scene: serde_json::Value = r.json().await.unwrap();
    assert_eq!(
        (scene["format"].as_str(), scene["triangles"].as_i64()),
        (Some("zip"), Some(2))
    );
    // Its bounds, which become the extent of an environment that had none.
    let want = serde_json::json!({"min": {"x": 0.0, "y": 0.0, "z": 0.0}, "max": {"x": 1.0, "y": 1.0, "z": 0.0}});
    assert_eq!(scene["bounds"], want);
    let extent = app
        .store
        .environments()
        .get(env.id)
        .await
        .unwrap()
        .unwrap()
        .extent
        .unwrap();
    assert_eq!(
        (&extent["min"], &extent["max"], &extent["from"]),
        (&want["min"], &want["max"], &serde_json::json!("scene"))
    );
    let zip = squeezepose_dataset::archive::zip_of;
    for (body, status) in [
        (zip(&[("a.obj", b"# nothing here\n")]), 400),
        (zip(&[("a.obj", b"v 0 0 0\nf 1 2 3\n")]), 400),
        (zip(&[("readme.txt", b"no mesh")]), 400),
        (zip(&[("../a.obj", b"v 0 0 0\n")]), 400),
        (b"glTF\x02\x00\x00\x00garbage".to_vec(), 400),
        (b"solid ascii stl".to_vec(), 415),
        (Vec::new(), 400),
    ] {
        let r = put(body).await.unwrap();
        assert_eq!(error_code(r).await.0, status);
    }
    let current = app.store.scenes().current(env.id).await.unwrap().unwrap();
    assert_eq!(current.id, scene["id"].as_i64().unwrap());
    assert_eq!(app.store.scenes().list(env.id).await.unwrap().len(), 1);
    app.stop().await;
}

async fn get(app: &TestApp, key: &str, path: &str) -> reqwest::Response {
    app.client
        .get(format!("{}{path}", app.http))
        .bearer_auth(key)
        .send()
        .await
        .unwrap()
}

async fn image_files_scene_status_and_report_files_are_read_back_only_by_their_names(db: Db) {
    let app = spawn_app(db).await;
    let site = app.create_environment("site", None).await;
    let other = app.create_environment("other", None).await;
    let key = app.key(Role::Reader, None).await;
    // Image bytes, as stored, with their type; another environment's image is not this one's.
    let bytes = jpeg(40, 30, 7);
    let id = app.add_real_image(&site, "a.jpg", &bytes).await;
    let pixels = png(8, 6, 2);
    let png_id = app.add_real_image(&site, "b.png", &pixels).await;
    let theirs = app.add_real_image(&other, "c.jpg", &jpeg(8, 8, 1)).await;
    let r = get(
        &app,
        &key,
        &format!("/v1/environments/site/images/{id}/file"),
    )
    .await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/jpeg");
    assert_eq!(r.headers()["x-content-type-options"], "nosniff");
    assert_eq!(r.bytes().await.unwrap().as_ref(), bytes.as_slice());
    let r = get(
        &app,
        &key,
        &format!("/v1/environments/site/images/{png_id}/file"),
    )
    .await;
    assert_eq!(r.headers()["content-type"], "image/png");
    assert_eq!(r.bytes().await.unwrap().as_ref(), pixels.as_slice());
    for (path, want) in [
        (
            format!("/v1/environments/site/images/{theirs}/file"),
            (404, "not_found"),
        ),
        (
            "/v1/environments/site/images/999999/file".into(),
            (404, "not_found"),
        ),
        (
            "/v1/environments/site/images/x/file".into(),
            (400, "invalid_argument"),
        ),
        (
            format!("/v1/environments/nowhere/images/{id}/file"),
            (404, "not_found"),
        ),
    ] {
        let r = get(&app, &key, &path).await;
        assert_eq!(error_code(r).await, (want.0, want.1.to_owned()), "{path}");
    }
    // The scene status: none yet, then the newest upload.
    let r = get(&app, &key, "/v1/environments/site/scene").await;
    assert_eq!(error_code(r).await, (404, "not_found".to_owned()));
    let zip = plane_scene_zip();
    app.put_scene_directly(&site, &zip).await;
    app.put_scene_directly(&site, &zip).await;
    let r = get(&app, &key, "/v1/environments/site/scene").await;
    assert_eq!(r.status(), 200);
    let scene: serde_json::Value = r.json().await.unwrap();
    let current = app.store.scenes().current(site.id).await.unwrap().unwrap();
    assert_eq!(scene["id"].as_i64(), Some(current.id));
    assert_eq!(scene["format"], "zip");
    assert_eq!(scene["size_bytes"].as_u64(), Some(zip.len() as u64));
    assert_eq!(scene["uploads"].as_u64(), Some(2));
    // Report files: only the names the version lists, never a path.
    let svg = b"<svg xmlns='http://www.w3.org/2000/svg'/>".to_vec();
    let blob = app.put_blob(&svg).await;
    let metrics = serde_json::json!({"report_files": {"errors.svg": blob}});
    app.register_model_with_metrics(&site, &model_file(1), &metrics, false)
        .await;
    let r = get(
        &app,
        &key,
        "/v1/environments/site/models/1/files/errors.svg",
    )
    .await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "image/svg+xml");
    let policy = r.headers()["content-security-policy"]
        .to_str()
        .unwrap()
        .to_owned();
    assert!(
        policy.contains("default-src 'none'") && policy.contains("sandbox"),
        "{policy}"
    );
    assert_eq!(r.bytes().await.unwrap().as_ref(), svg.as_slice());
    for (path, want) in [
        ("/v1/environments/site/models/1/files/report.json", 404),
        (
            "/v1/environments/site/models/1/files/..%2F..%2Fetc%2Fpasswd",
            404,
        ),
        ("/v1/environments/site/models/2/files/errors.svg", 404),
        ("/v1/environments/site/models/x/files/errors.svg", 400),
        ("/v1/environments/other/models/1/files/errors.svg", 404),
    ] {
        let r = get(&app, &key, path).await;
        assert_eq!(error_code(r).await.0, want, "{path}");
    }
    app.stop().await;
}

async fn jobs_are_started_followed_listed_and_cancelled(db: Db) {
    let app = spawn_app(db).await;
    app.create_environment("site", None).await;
    let other = app.create_environment("other", None).await;
    let key = app.key(Role::Operator, None).await;
    let start = |env: &str, body: serde_json::Value| {
        app.client
            .post(format!("{}/v1/environments/{env}/jobs", app.http))
            .bearer_auth(&key)
            .json(&body)
            .send()
    };
    let r = start(
        "site",
        serde_json::json!({"kind": "train", "params": {"epochs": 2, "mode": "head"}, "idempotency_key": "k1"}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 201);
    let job: serde_json::Value = r.json().await.unwrap();
    assert_eq!(job["status"], "queued");
    assert_eq!(job["environment"], "site");
    assert_eq!(job["params"]["epochs"], 2);
    // Unset fields stay unset: the trainer applies the default recipe (the one `squeezepose
    // train` uses) when the job runs.
    assert!(job["params"]["input"].is_null(), "{job}");
    assert_eq!(job["params"]["mode"], "head");
    let again = start(
        "site",
        serde_json::json!({"kind": "train", "idempotency_key": "k1"}),
    )
    .await
    .unwrap();
    assert_eq!(again.status(), 200);
    let again: serde_json::Value = again.json().await.unwrap();
    assert_eq!(again["id"], job["id"]);
    // Keys are per environment: the other environment's same key is its own new job, never
    // this one relabelled.
    let theirs = start(
        "other",
        serde_json::json!({"kind": "train", "idempotency_key": "k1"}),
    )
    .await
    .unwrap();
    assert_eq!(theirs.status(), 201);
    let theirs: serde_json::Value = theirs.json().await.unwrap();
    assert_ne!(theirs["id"], job["id"]);
    assert_eq!(theirs["environment"], "other");
    // Bad requests.
    for body in [
        serde_json::json!({"kind": "paint"}),
        serde_json::json!({"kind": "train", "params": {"epochs": 0}}),
        serde_json::json!({"kind": "train", "params": {"input": "8x8"}}),
        serde_json::json!({"kind": "train", "params": {"colour": "red"}}),
        serde_json::json!({"kind": "render", "params": {"count": 0}}),
        serde_json::json!({"kind": "train", "surprise": 1}),
    ] {
        let r = start("site", body.clone()).await.unwrap();
        assert_eq!(error_code(r).await.0, 400, "{body}");
    }
    // Rendering needs a scene.
    let r = start("site", serde_json::json!({"kind": "retrain"}))
        .await
        .unwrap();
    assert_eq!(error_code(r).await, (409, "failed_precondition".to_owned()));
    let r = app
        .client
        .put(format!("{}/v1/environments/site/scene", app.http))
        .bearer_auth(&key)
        .body(plane_scene_zip())
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let r = start(
        "site",
        serde_json::json!({"kind": "retrain", "params": {"render": {"count": 4}, "train": {"epochs": 1}}}),
    )
    .await
    .unwrap();
    assert_eq!(r.status(), 201);
    let retrain: serde_json::Value = r.json().await.unwrap();
    assert_eq!(retrain["kind"], "retrain");
    assert!(retrain["parent_id"].is_i64(), "{retrain}");
    // Get, list with filters.
    let id = job["id"].as_i64().unwrap();
    let get = |path: String| {
        app.client
            .get(format!("{}{path}", app.http))
            .bearer_auth(&key)
            .send()
    };
    let r = get(format!("/v1/jobs/{id}")).await.unwrap();
    assert_eq!(r.status(), 200);
    let listed: Vec<serde_json::Value> = get("/v1/jobs?env=site".into())
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(listed.len(), 5, "train + render, train, evaluate, retrain");
    let listed: Vec<serde_json::Value> = get("/v1/jobs?env=site&kind=render&status=queued".into())
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(listed.len(), 1);
    for bad in [
        "/v1/jobs/abc",
        "/v1/jobs?status=sleeping",
        "/v1/jobs?limit=0",
        "/v1/jobs?colour=1",
    ] {
        let r = get(bad.into()).await.unwrap();
        assert_eq!(error_code(r).await.0, 400, "{bad}");
    }
    assert_eq!(
        error_code(get("/v1/jobs/999999".into()).await.unwrap())
            .await
            .0,
        404
    );
    assert_eq!(
        error_code(get("/v1/jobs?env=nowhere".into()).await.unwrap())
            .await
            .0,
        404
    );
    // A key of the other environment sees none of these.
    let scoped = app.key(Role::Operator, Some(other.id)).await;
    let r = app
        .client
        .get(format!("{}/v1/jobs/{id}", app.http))
        .bearer_auth(&scoped)
        .send()
        .await
        .unwrap();
    assert_eq!(error_code(r).await.0, 404);
    let mine: Vec<serde_json::Value> = app
        .client
        .get(format!("{}/v1/jobs", app.http))
        .bearer_auth(&scoped)
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let ids: Vec<&serde_json::Value> = mine.iter().map(|j| &j["id"]).collect();
    assert_eq!(ids, vec![&theirs["id"]], "only its own environment's job");
    // Cancelling the retrain cancels its whole pipeline.
    let rid = retrain["id"].as_i64().unwrap();
    let r = app
        .client
        .post(format!("{}/v1/jobs/{rid}/cancel", app.http))
        .bearer_auth(&key)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let cancelled: serde_json::Value = r.json().await.unwrap();
    assert_eq!(cancelled["status"], "cancelled");
    let listed: Vec<serde_json::Value> = get("/v1/jobs?env=site&status=cancelled".into())
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    assert_eq!(listed.len(), 4, "{listed:?}");
    app.stop().await;
}

async fn a_multipart_localize_answers_one_pose_per_image_part_in_order(db: Db) {
    let app = spawn_app(db).await;
    let env = app.create_environment("site", None).await;
    let onnx = model_file(3);
    app.register_model(&env, &onnx, true).await;
    let key = app.key(Role::Reader, None).await;
    let images = [jpeg(96, 64, 1), png(80, 80, 2), jpeg(120, 90, 3)];
    let form = squeezepose_infer_api::multipart::build(
        "b0undary",
        &[
            ("image", Some("a.jpg"), &images[0]),
            ("image", Some("b.png"), &images[1]),
            ("image", Some("c.jpg"), &images[2]),
        ],
    );
    let ct = "multipart/form-data; boundary=b0undary";
    let r = app.localize("site", Some(&key), Some(ct), form).await;
    assert_eq!(r.status(), 200);
    let answers: Vec<serde_json::Value> = r.json().await.unwrap();
    assert_eq!(answers.len(), 3);
    for (a, image) in answers.iter().zip(&images) {
        let (p, q) = engine_prediction(&onnx, image);
        assert!(
            (a["pose"]["position"]["x"].as_f64().unwrap() - p[0]).abs() < 1e-6,
            "{a}"
        );
        assert!(
            (a["pose"]["orientation"]["w"].as_f64().unwrap() - q[0]).abs() < 1e-6,
            "{a}"
        );
        assert_eq!(a["model_version"], 1);
    }
    // A bad part fails the request with its number; other fields and empty forms are refused.
    let bad = squeezepose_infer_api::multipart::build(
        "b0undary",
        &[("image", None, &images[0]), ("image", None, b"garbage")],
    );
    let r = app.localize("site", Some(&key), Some(ct), bad).await;
    let status = r.status().as_u16();
    let body: serde_json::Value = r.json().await.unwrap();
    assert_eq!(status, 400, "{body}");
    assert!(
        body["error"]["message"]
            .as_str()
            .unwrap()
            .contains("image part 2"),
        "{body}"
    );
    for form in [
        squeezepose_infer_api::multipart::build("b0undary", &[("photo", None, &images[0])]),
        squeezepose_infer_api::multipart::build("b0undary", &[]),
        b"not a form".to_vec(),
    ] {
        let r = app.localize("site", Some(&key), Some(ct), form).await;
        assert_eq!(error_code(r).await.0, 400);
    }
    let r = app
        .localize(
            "site",
            Some(&key),
            Some("multipart/form-data"),
            images[0].clone(),
        )
        .await;
    assert_eq!(error_code(r).await.0, 400);
    app.stop().await;
}
