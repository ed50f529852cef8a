//! The deployment of `deploy/k8s` on one machine: PostgreSQL, a local S3 (moto), the
//! migration Job, 2 API replicas, 2 render workers and 2 trainer workers, run as processes with
//! the commands, environment variables, config files, ports and probe paths of
//! `deploy/k8s/base` (read from it: see `topology`), so a drift between the manifests and the
//! code fails here. It checks that
//! - the replicas wait for the migration Job instead of migrating, and the Job's bootstrap admin
//!   key works;
//! - retrains started on replica A complete with their jobs spread over both workers of each
//!   kind, none claimed twice;
//! - a model activated through A (by a retrain's promotion, and by hand both ways) is served by
//!   replica B within 2 s, with no failed request on either replica meanwhile;
//! - a SIGKILLed trainer's job is finished by the other once its lease expires, with one model
//!   version;
//! - a SIGTERMed API replica reports not ready while it still serves, finishes the requests in
//!   flight (none fails) and exits cleanly within its grace period.
//!
//! Needs PostgreSQL (`SQUEEZEPOSE_TEST_POSTGRES`) and moto (`crates/store/tests/setup_moto.sh`);
//! skips loudly without them (CI has both, and fails instead). Logs of every replica are kept in
//! its folder and printed for the failing step; `SQUEEZEPOSE_TEST_SHOW_LOGS=1` streams them.

use crate::common;
#[path = "multi_replica/topology.rs"]
mod topology;

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use serde_json::{Value, json};
use squeezepose_store::testsuite::{Moto, TestDb};
use topology::{Cluster, Manifests, Replica};

use common::{ok, p};

const API: (&str, &str) = ("Deployment", "squeezepose-infer-api");
const RENDER: (&str, &str) = ("Deployment", "squeezepose-render-worker");
const TRAINER: (&str, &str) = ("Deployment", "squeezepose-trainer-worker");
const MIGRATE: (&str, &str) = ("Job", "squeezepose-migrate");

/// A tiny retrain (as serve_e2e's), with enough rendering and training that two jobs of a
/// kind overlap.
const RETRAIN: &str = r#"{"render": {"count": 24, "max_width": 48}, "train": {"mode": "full", "epochs": 6, "input": "48x36", "batch_size": 8, "patience": 0}}"#;

/// HTTP with the admin key.
struct Client {
    http: reqwest::Client,
    key: String,
}

impl Client {
    async fn call(&self, method: reqwest::Method, url: &str, body: Option<Value>) -> (u16, Value) {
        let mut r = self.http.request(method, url).bearer_auth(&self.key);
        if let Some(b) = body {
            r = r.json(&b);
        }
        let resp = r.send().await.unwrap_or_else(|e| panic!("{url}: {e}"));
        let status = resp.status().as_u16();
        let text = resp.text().await.unwrap();
        (
            status,
            serde_json::from_str(&text).unwrap_or(Value::String(text)),
        )
    }

    async fn get(&self, url: &str) -> Value {
        let (status, v) = self.call(reqwest::Method::GET, url, None).await;
        assert_eq!(status, 200, "GET {url}: {v}");
        v
    }

    async fn post(&self, url: &str, body: Value) -> Value {
        let (status, v) = self.call(reqwest::Method::POST, url, Some(body)).await;
        assert!((200..300).contains(&status), "POST {url}: {status} {v}");
        v
    }

    /// Localizes `image` on `base`: `Ok(model version)`, or `Err(what went wrong)`.
    async fn localize(&self, base: &str, env: &str, image: &[u8]) -> Result<i64, String> {
        let resp = self
            .http
            .post(format!("{base}/v1/environments/{env}/localize"))
            .bearer_auth(&self.key)
            .header("content-type", "image/jpeg")
            .body(image.to_vec())
            .send()
            .await
            .map_err(|e| format!("transport: {e}"))?;
        let status = resp.status().as_u16();
        let body: Value = resp.json().await.map_err(|e| format!("body: {e}"))?;
        if status != 200 {
            return Err(format!("{status} {body}"));
        }
        body["model_version"]
            .as_i64()
            .ok_or_else(|| format!("no model_version in {body}"))
    }
}

fn base(r: &Replica) -> String {
    format!("http://127.0.0.1:{}", r.ports["http"])
}

/// A valid API key (`sp_` + 12 hex + `_` + 40 hex) for the Secret.
fn new_key() -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut hex = String::new();
    while hex.len() < 52 {
        let mut h = std::collections::hash_map::RandomState::new().build_hasher();
        h.write_usize(hex.len());
        hex.push_str(&format!("{:016x}", h.finish()));
    }
    format!("sp_{}_{}", &hex[..12], &hex[12..52])
}

/// Waits until `f` answers `Some`, at most `limit`; panics with `what` and the logs.
async fn until<T, F, Fut>(limit: Duration, what: &str, logs: &[&Replica], mut f: F) -> T
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Option<T>>,
{
    let deadline = Instant::now() + limit;
    loop {
        if let Some(v) = f().await {
            return v;
        }
        if Instant::now() > deadline {
            let tails: Vec<String> = logs.iter().map(|r| r.tail(30)).collect();
            panic!("{what}: not within {limit:?}\n{}", tails.join("\n"));
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn ready(http: &reqwest::Client, r: &Replica) -> bool {
    let url = r.readiness.as_ref().expect("the API has a readiness probe");
    matches!(http.get(url).timeout(Duration::from_secs(2)).send().await, Ok(resp) if resp.status() == 200)
}

/// Requests that keep localizing on the ready replicas and count what fails (the part of a
/// load balancer that matters here: it sends only to replicas whose readiness probe passes).
struct Load {
    stop: Arc<AtomicBool>,
    sent: Arc<AtomicUsize>,
    failures: Arc<std::sync::Mutex<Vec<String>>>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl Load {
    fn start(
        client: Arc<Client>,
        targets: Arc<std::sync::Mutex<Vec<String>>>,
        env: &str,
        image: Vec<u8>,
    ) -> Load {
        let stop = Arc::new(AtomicBool::new(false));
        let sent = Arc::new(AtomicUsize::new(0));
        let failures = Arc::new(std::sync::Mutex::new(Vec::new()));
        let image = Arc::new(image);
        let tasks = (0..4)
            .map(|i| {
                let (client, targets, stop, sent, failures, image, env) = (
                    client.clone(),
                    targets.clone(),
                    stop.clone(),
                    sent.clone(),
                    failures.clone(),
                    image.clone(),
                    env.to_owned(),
                );
                tokio::spawn(async move {
                    let mut n = i;
                    while !stop.load(Ordering::Relaxed) {
                        let target = {
                            let t = targets.lock().unwrap();
                            if t.is_empty() {
                                None
                            } else {
                                Some(t[n % t.len()].clone())
                            }
                        };
                        n += 1;
                        let Some(target) = target else {
                            tokio::time::sleep(Duration::from_millis(20)).await;
                            continue;
                        };
                        sent.fetch_add(1, Ordering::Relaxed);
                        if let Err(e) = client.localize(&target, &env, &image).await {
                            failures.lock().unwrap().push(format!("{target}: {e}"));
                        }
                        tokio::time::sleep(Duration::from_millis(10)).await;
                    }
                })
            })
            .collect();
        Load {
            stop,
            sent,
            failures,
            tasks,
        }
    }

    /// Stops and answers (requests sent, failures).
    async fn finish(self) -> (usize, Vec<String>) {
        self.stop.store(true, Ordering::Relaxed);
        for t in self.tasks {
            t.await.unwrap();
        }
        let failures = self.failures.lock().unwrap().clone();
        (self.sent.load(Ordering::Relaxed), failures)
    }
}

/// Waits until `base` serves `version` of `env`: the time it took from `since`.
async fn served_within(
    client: &Client,
    base: &str,
    env: &str,
    image: &[u8],
    version: i64,
    since: Instant,
    logs: &[&Replica],
) -> Duration {
    until(
        Duration::from_secs(10),
        &format!("{base} serving version {version}"),
        logs,
        || async {
            match client.localize(base, env, image).await {
                Ok(v) if v == version => Some(since.elapsed()),
                _ => {
                    tokio::time::sleep(Duration::from_millis(10)).await;
                    None
                }
            }
        },
    )
    .await
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn the_manifests_topology_retrains_swaps_models_and_survives_killed_and_stopped_replicas() {
    let Some(db) = TestDb::postgres("multi_replica").await else {
        return;
    };
    let Some(moto) = Moto::start_or_skip("multi_replica") else {
        return;
    };
    moto.create_bucket("squeezepose");
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path();
    let admin_key = new_key();
    let secrets: HashMap<(String, String), String> = [
        ("database-url", db.url.clone()),
        ("s3-access-key-id", "test".into()),
        ("s3-secret-access-key", "test".into()),
        ("admin-key", admin_key.clone()),
    ]
    .into_iter()
    .map(|(k, v)| (("squeezepose".to_owned(), k.to_owned()), v))
    .collect();
    // What the images set (deploy/docker): TMPDIR on the /tmp emptyDir, and the API image's
    // onnxruntime library, here the one CI names, if any.
    let mut image_env = vec![("TMPDIR".to_owned(), "/tmp".to_owned())];
    if let Ok(lib) = std::env::var("ORT_DYLIB_PATH") {
        image_env.push(("ORT_DYLIB_PATH".into(), lib));
    }
    let cluster = Cluster {
        manifests: Manifests::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("deploy/k8s/base")),
        bin_dir: Path::new(env!("CARGO_BIN_EXE_squeezepose"))
            .parent()
            .unwrap()
            .to_owned(),
        root: root.join("replicas"),
        secrets,
        config_overrides: [(
            ("squeezepose".to_owned(), "storage-url".to_owned()),
            moto.url("squeezepose"),
        )]
        .into_iter()
        .collect(),
        image_env,
    };
    // The manifests' own promises, before anything runs.
    let api_pod = cluster.manifests.pod(API.0, API.1);
    let api_env = &api_pod["containers"][0]["env"];
    let env_value = |name: &str| {
        api_env
            .as_array()
            .unwrap()
            .iter()
            .find(|e| e["name"] == name)
            .and_then(|e| e["value"].as_str())
            .map(str::to_owned)
    };
    let delay_ms: u64 = env_value("SQUEEZEPOSE_SHUTDOWN_DELAY_MS")
        .expect("a shutdown delay")
        .parse()
        .unwrap();
    let grace = api_pod["terminationGracePeriodSeconds"].as_u64().unwrap();
    assert!(
        grace * 1000 > 30_000 + delay_ms,
        "the grace period ({grace} s) must outlast the request deadline and the shutdown delay"
    );

    // The environment's data, made while nothing runs.
    let prepared = common::environment::prepare(&root.join("data"), 16, 4);
    let image = std::fs::read(&prepared.test_images[0]).unwrap();

    // Replicas first: they wait for the migration Job (nothing migrates at start).
    let a = cluster.launch(API.0, API.1, "api-a");
    let b = cluster.launch(API.0, API.1, "api-b");
    let http = reqwest::Client::new();
    until(
        Duration::from_secs(30),
        "replicas waiting for the migrations",
        &[&a, &b],
        || async {
            (a.logged("waiting for the database migrations")
                && b.logged("waiting for the database migrations"))
            .then_some(())
        },
    )
    .await;
    assert!(
        !ready(&http, &a).await && !ready(&http, &b).await,
        "ready before the migrations ran"
    );
    let mut job = cluster.launch(MIGRATE.0, MIGRATE.1, "migrate");
    let status = job
        .wait_exit(Duration::from_secs(60))
        .expect("the migration Job ends");
    assert!(status.success(), "migrate failed\n{}", job.tail(30));
    let report: Value = serde_json::from_str(
        job.lines()
            .iter()
            .rev()
            .find(|l| l.starts_with('{'))
            .expect("a JSON report"),
    )
    .unwrap();
    assert_eq!(report["applied"], json!([1, 2, 3]), "{report}");
    assert_eq!(report["bootstrap_admin_key"]["added"], true, "{report}");
    for r in [&a, &b] {
        until(
            Duration::from_secs(60),
            &format!("{} ready", r.name),
            &[r],
            || async { ready(&http, r).await.then_some(()) },
        )
        .await;
    }
    let readiness: Value = http
        .get(a.readiness.clone().unwrap())
        .send()
        .await
        .unwrap()
        .json()
        .await
        .unwrap();
    let expected_engine = if std::env::var_os("ORT_DYLIB_PATH").is_some() {
        "onnxruntime"
    } else {
        "tract"
    };
    assert_eq!(readiness["engine"], expected_engine, "{readiness}");
    assert!(
        http.get(a.liveness.clone().unwrap())
            .send()
            .await
            .unwrap()
            .status()
            .is_success()
    );

    let client = Arc::new(Client {
        http: http.clone(),
        key: admin_key.clone(),
    });
    let (a_url, b_url) = (base(&a), base(&b));
    let cli = |args: &[&str]| -> Value {
        let mut v: Vec<&str> = args.to_vec();
        v.extend(["--server", &a_url, "--key", &admin_key]);
        serde_json::from_str(&ok(&v)).unwrap()
    };
    let archives = &prepared.archives;
    for env in ["e1", "e2"] {
        cli(&["env", "create", env]);
        let train = cli(&[
            "env",
            "import",
            env,
            p(&archives.join("train.tar")),
            "--format",
            "colmap",
            "--split",
            "train",
        ]);
        assert_eq!(train["imported"], 16, "{train}");
        cli(&[
            "env",
            "import",
            env,
            p(&archives.join("test.tar")),
            "--split",
            "test",
        ]);
        cli(&["env", "scene", env, p(&archives.join("scene.zip"))]);
    }

    // Workers, then two retrains through replica A.
    let renders = [
        cluster.launch(RENDER.0, RENDER.1, "render-1"),
        cluster.launch(RENDER.0, RENDER.1, "render-2"),
    ];
    let mut trainers = vec![
        cluster.launch(TRAINER.0, TRAINER.1, "trainer-1"),
        cluster.launch(TRAINER.0, TRAINER.1, "trainer-2"),
    ];
    let workers: Vec<&Replica> = renders.iter().chain(trainers.iter()).collect();
    until(
        Duration::from_secs(60),
        "workers started",
        &workers,
        || async {
            workers
                .iter()
                .all(|w| w.logged("worker started"))
                .then_some(())
        },
    )
    .await;
    let params: Value = serde_json::from_str(RETRAIN).unwrap();
    let mut retrains = Vec::new();
    for env in ["e1", "e2"] {
        let job = client
            .post(
                &format!("{a_url}/v1/environments/{env}/jobs"),
                json!({"kind": "retrain", "params": params}),
            )
            .await;
        retrains.push(job["id"].as_i64().unwrap());
    }
    // While e1 retrains, B answers 409 (no model yet); the promotion reaches B within 2 s.
    let started = Instant::now();
    let mut promoted_on_b = None;
    loop {
        let mut done = true;
        for id in &retrains {
            let job = client.get(&format!("{a_url}/v1/jobs/{id}")).await;
            match job["status"].as_str().unwrap() {
                "succeeded" => {}
                "queued" | "running" => done = false,
                other => panic!(
                    "retrain {id} ended {other}: {job}\n{}",
                    workers
                        .iter()
                        .map(|w| w.tail(30))
                        .collect::<Vec<_>>()
                        .join("\n")
                ),
            }
        }
        if promoted_on_b.is_none() && client.localize(&b_url, "e1", &image).await == Ok(1) {
            promoted_on_b = Some(std::time::SystemTime::now());
        }
        if done {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(600),
            "the retrains took over 10 minutes"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    if promoted_on_b.is_none() {
        // Promoted after the last look: the first time B is seen serving it.
        served_within(&client, &b_url, "e1", &image, 1, Instant::now(), &[&b]).await;
        promoted_on_b = Some(std::time::SystemTime::now());
    }
    eprintln!("two retrains took {:.1} s", started.elapsed().as_secs_f64());
    let models = client
        .get(&format!("{a_url}/v1/environments/e1/models"))
        .await;
    let v1 = models
        .as_array()
        .unwrap()
        .iter()
        .find(|m| m["version"] == 1)
        .expect("version 1")
        .clone();
    assert_eq!(v1["status"], "active", "{v1}");
    let activated_at = v1["activated_at"].as_i64().unwrap();
    let seen_at = promoted_on_b
        .unwrap()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64;
    assert!(
        seen_at - activated_at <= 2000,
        "B served the promoted model {} ms after its activation",
        seen_at - activated_at
    );
    assert_eq!(client.localize(&b_url, "e1", &image).await, Ok(1));

    // Every job of both pipelines ran once, and each worker did some of them.
    let jobs = client.get(&format!("{a_url}/v1/jobs?limit=100")).await;
    let jobs = jobs.as_array().unwrap();
    assert_eq!(jobs.len(), 8, "{jobs:?}");
    for j in jobs {
        assert_eq!(
            (j["status"].as_str(), j["attempts"].as_i64()),
            (Some("succeeded"), Some(1)),
            "{j}"
        );
    }
    let mut claims: Vec<i64> = workers.iter().flat_map(|w| w.claimed_jobs()).collect();
    let per_worker: Vec<(String, Vec<i64>)> = workers
        .iter()
        .map(|w| (w.name.clone(), w.claimed_jobs()))
        .collect();
    claims.sort();
    let all: Vec<i64> = {
        let mut v: Vec<i64> = jobs.iter().map(|j| j["id"].as_i64().unwrap()).collect();
        v.sort();
        v
    };
    assert_eq!(claims, all, "each job claimed exactly once: {per_worker:?}");
    for (name, claimed) in &per_worker {
        assert!(
            !claimed.is_empty(),
            "{name} ran none of the jobs: {per_worker:?}"
        );
    }
    eprintln!("jobs per worker: {per_worker:?}");

    // Activations through A reach B within 2 s, both ways, while both replicas serve.
    let candidate = client
        .post(
            &format!("{a_url}/v1/environments/e1/jobs"),
            json!({"kind": "train", "params": params["train"]}),
        )
        .await;
    let candidate_id = candidate["id"].as_i64().unwrap();
    until(
        Duration::from_secs(300),
        "the candidate's training",
        &workers,
        || async {
            let job = client.get(&format!("{a_url}/v1/jobs/{candidate_id}")).await;
            match job["status"].as_str().unwrap() {
                "succeeded" => Some(()),
                "queued" | "running" => None,
                other => panic!("train {candidate_id} ended {other}: {job}"),
            }
        },
    )
    .await;
    let targets = Arc::new(std::sync::Mutex::new(vec![a_url.clone(), b_url.clone()]));
    let load = Load::start(client.clone(), targets.clone(), "e1", image.clone());
    for version in [2, 1, 2] {
        client
            .post(
                &format!("{a_url}/v1/environments/e1/models/{version}/activate"),
                json!({}),
            )
            .await;
        let at = Instant::now();
        let took = served_within(&client, &b_url, "e1", &image, version, at, &[&a, &b]).await;
        eprintln!(
            "version {version}: served by B {} ms after its activation on A",
            took.as_millis()
        );
        assert!(
            took <= Duration::from_secs(2),
            "B took {took:?} to serve version {version}"
        );
    }
    let (sent, failures) = load.finish().await;
    assert!(sent > 20, "the load sent {sent} requests");
    assert!(
        failures.is_empty(),
        "{} of {sent} requests failed while models swapped: {failures:?}",
        failures.len()
    );

    // A trainer killed in the middle of a job: the other finishes it once the lease expires.
    let long =
        json!({"mode": "full", "epochs": 40, "input": "48x36", "batch_size": 8, "patience": 0});
    let job = client
        .post(
            &format!("{a_url}/v1/environments/e2/jobs"),
            json!({"kind": "train", "params": long}),
        )
        .await;
    let id = job["id"].as_i64().unwrap();
    let holder = until(
        Duration::from_secs(60),
        "a trainer claiming the long job",
        &workers,
        || async { trainers.iter().position(|t| t.claimed_jobs().contains(&id)) },
    )
    .await;
    tokio::time::sleep(Duration::from_secs(2)).await;
    let running = client.get(&format!("{a_url}/v1/jobs/{id}")).await;
    assert_eq!(running["status"], "running", "{running}");
    trainers[holder].signal("KILL");
    trainers[holder]
        .wait_exit(Duration::from_secs(10))
        .expect("SIGKILL ends it");
    let killed_at = Instant::now();
    let other = &trainers[1 - holder];
    let finished = until(
        Duration::from_secs(180),
        "the other trainer finishing the job",
        &[other],
        || async {
            let job = client.get(&format!("{a_url}/v1/jobs/{id}")).await;
            (job["status"] == "succeeded").then_some(job)
        },
    )
    .await;
    eprintln!(
        "the killed trainer's job was finished {:.1} s later",
        killed_at.elapsed().as_secs_f64()
    );
    assert_eq!(finished["attempts"], 2, "{finished}");
    assert!(
        other.claimed_jobs().contains(&id),
        "the other trainer ran it"
    );
    let models = client
        .get(&format!("{a_url}/v1/environments/e2/models"))
        .await;
    let from_job: Vec<&Value> = models
        .as_array()
        .unwrap()
        .iter()
        .filter(|m| m["trained_by_job"] == id)
        .collect();
    assert_eq!(from_job.len(), 1, "one version from the job: {models}");
    let trainer = trainers.remove(1 - holder);

    // SIGTERM on A under load: not ready at once, still serving, then drained; B takes over.
    let load = Load::start(client.clone(), targets.clone(), "e1", image.clone());
    // The balancer's view: replicas whose readiness passes, every 100 ms.
    let stop_balancer = Arc::new(AtomicBool::new(false));
    let balancer = {
        let (http, targets, stop) = (http.clone(), targets.clone(), stop_balancer.clone());
        let probes = vec![
            (a_url.clone(), a.readiness.clone().unwrap()),
            (b_url.clone(), b.readiness.clone().unwrap()),
        ];
        tokio::spawn(async move {
            let mut seen_not_ready = HashSet::new();
            while !stop.load(Ordering::Relaxed) {
                for (url, probe) in &probes {
                    let ok = matches!(http.get(probe).timeout(Duration::from_secs(1)).send().await, Ok(r) if r.status() == 200);
                    let mut t = targets.lock().unwrap();
                    let has = t.contains(url);
                    if ok && !has {
                        t.push(url.clone());
                    } else if !ok && has {
                        t.retain(|u| u != url);
                        seen_not_ready.insert(url.clone());
                    }
                }
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
            seen_not_ready
        })
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let mut a = a;
    a.signal("TERM");
    let stopping = Instant::now();
    let draining: Value = until(
        Duration::from_secs(2),
        "A reporting not ready",
        &[&a],
        || async {
            let resp = http.get(a.readiness.clone().unwrap()).send().await.ok()?;
            (resp.status() == 503).then_some(())?;
            resp.json().await.ok()
        },
    )
    .await;
    assert_eq!(draining["draining"], true, "{draining}");
    let grace = a.termination_grace;
    let status = a
        .wait_exit(grace)
        .unwrap_or_else(|| panic!("A did not stop within its {grace:?} grace\n{}", a.tail(30)));
    assert!(status.success(), "A exited with {status}\n{}", a.tail(30));
    let stopped_after = stopping.elapsed();
    assert!(
        stopped_after >= Duration::from_millis(delay_ms),
        "A stopped after {stopped_after:?}, before its shutdown delay"
    );
    tokio::time::sleep(Duration::from_millis(500)).await;
    stop_balancer.store(true, Ordering::Relaxed);
    let seen_not_ready = balancer.await.unwrap();
    let (sent, failures) = load.finish().await;
    assert!(
        seen_not_ready.contains(&a_url),
        "the balancer saw A not ready"
    );
    assert!(sent > 20, "the load sent {sent} requests");
    assert!(
        failures.is_empty(),
        "{} of {sent} requests failed while A stopped: {failures:?}",
        failures.len()
    );
    assert_eq!(client.localize(&b_url, "e1", &image).await, Ok(2));
    drop((b, renders, trainer));
}
