//! `squeezepose env|jobs|models|localize --server URL --key KEY …`: thin HTTP clients of a running
//! `squeezepose serve` (or `squeezepose-infer-api`). Each prints the server's JSON answer; an
//! error answer prints its `error.code` and message and fails.

use std::path::PathBuf;
use std::time::Duration;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use serde_json::Value;

/// Where the server is and who calls.
#[derive(Debug, Clone, Args)]
pub(crate) struct ServerArgs {
    /// Base URL of the server's HTTP API.
    #[arg(
        long,
        env = "SQUEEZEPOSE_SERVER",
        default_value = "http://127.0.0.1:8080"
    )]
    server: String,
    /// API key (`Authorization: Bearer KEY`).
    #[arg(long, env = "SQUEEZEPOSE_KEY", hide_env_values = true)]
    key: String,
}

/// `squeezepose env …`.
#[derive(Debug, Subcommand)]
pub(crate) enum EnvCommand {
    /// Create an environment.
    Create {
        /// Its name ([A-Za-z0-9._-], 1–128 characters).
        name: String,
        /// Free text.
        #[arg(long, env = "SQUEEZEPOSE_ENV_DESCRIPTION")]
        description: Option<String>,
        /// Camera intrinsics as JSON (`{"width","height","model":"PINHOLE","fx","fy","cx","cy"}`).
        #[arg(long, env = "SQUEEZEPOSE_ENV_CAMERA")]
        camera: Option<String>,
        /// WGS84 origin `LAT,LON,HEIGHT` of the local frame.
        #[arg(long, env = "SQUEEZEPOSE_ENV_ORIGIN")]
        origin: Option<String>,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// List environments.
    List {
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Show one environment.
    Get {
        /// Its name.
        name: String,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Delete an environment with its data, models and jobs.
    Delete {
        /// Its name.
        name: String,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Import a dataset archive (tar, tar.gz or zip of a COLMAP, Cambridge or 7-Scenes dataset).
    Import {
        /// The environment.
        name: String,
        /// The archive.
        archive: PathBuf,
        /// colmap, cambridge or 7scenes (default: detected).
        #[arg(long, env = "SQUEEZEPOSE_IMPORT_FORMAT")]
        format: Option<String>,
        /// train, val or test.
        #[arg(long, env = "SQUEEZEPOSE_IMPORT_SPLIT", default_value = "train")]
        split: String,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Upload the scene mesh (.glb, or a zip of .obj + .mtl + textures).
    Scene {
        /// The environment.
        name: String,
        /// The mesh file.
        file: PathBuf,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// List an environment's images.
    Images {
        /// The environment.
        name: String,
        /// train, val or test.
        #[arg(long, env = "SQUEEZEPOSE_IMAGES_SPLIT")]
        split: Option<String>,
        /// real or rendered.
        #[arg(long, env = "SQUEEZEPOSE_IMAGES_SOURCE")]
        source: Option<String>,
        #[command(flatten)]
        server: ServerArgs,
    },
}

/// `squeezepose jobs …`.
#[derive(Debug, Subcommand)]
pub(crate) enum JobsCommand {
    /// Start a job: render, train, evaluate or retrain.
    Start {
        /// The environment.
        env: String,
        /// render, train, evaluate or retrain.
        kind: String,
        /// Parameters as JSON, e.g. `{"epochs": 10}` or `{"render":{"count":50},"train":{}}`.
        #[arg(long, env = "SQUEEZEPOSE_JOB_PARAMS")]
        params: Option<String>,
        /// Wait until the job ends and print it then.
        #[arg(long, env = "SQUEEZEPOSE_JOB_WAIT")]
        wait: bool,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Show a job.
    Get {
        /// The job id.
        id: i64,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// List jobs, newest first.
    List {
        /// Only this environment's.
        #[arg(long, env = "SQUEEZEPOSE_JOBS_ENV")]
        env: Option<String>,
        /// Only jobs in this status.
        #[arg(long, env = "SQUEEZEPOSE_JOBS_STATUS")]
        status: Option<String>,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Cancel a job (a retrain: its whole pipeline).
    Cancel {
        /// The job id.
        id: i64,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Wait until a job ends; fails unless it succeeded.
    Wait {
        /// The job id.
        id: i64,
        /// Give up after this many seconds.
        #[arg(long, env = "SQUEEZEPOSE_JOB_TIMEOUT_S", default_value_t = 3600)]
        timeout_s: u64,
        #[command(flatten)]
        server: ServerArgs,
    },
}

/// `squeezepose models …`.
#[derive(Debug, Subcommand)]
pub(crate) enum ModelsCommand {
    /// List an environment's model versions with their metrics.
    List {
        /// The environment.
        env: String,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Show one version.
    Get {
        /// The environment.
        env: String,
        /// The version.
        version: i64,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Make a version the active model (promote or roll back).
    Activate {
        /// The environment.
        env: String,
        /// The version.
        version: i64,
        #[command(flatten)]
        server: ServerArgs,
    },
    /// Download a version's ONNX file.
    Download {
        /// The environment.
        env: String,
        /// The version.
        version: i64,
        /// Where to write it.
        #[arg(long, env = "SQUEEZEPOSE_MODEL_OUT")]
        out: PathBuf,
        #[command(flatten)]
        server: ServerArgs,
    },
}

/// Flags of `squeezepose localize`.
#[derive(Debug, Args)]
pub(crate) struct LocalizeArgs {
    /// The environment.
    env: String,
    /// Images (JPEG or PNG); one JSON answer per line.
    #[arg(required = true)]
    images: Vec<PathBuf>,
    #[command(flatten)]
    server: ServerArgs,
}

struct Client {
    http: reqwest::Client,
    base: String,
    key: String,
}

impl Client {
    fn new(s: &ServerArgs) -> anyhow::Result<Self> {
        Ok(Self {
            http: reqwest::Client::builder()
                .timeout(Duration::from_secs(3600))
                .build()?,
            base: s.server.trim_end_matches('/').to_owned(),
            key: s.key.clone(),
        })
    }

    fn request(&self, method: reqwest::Method, path: &str) -> reqwest::RequestBuilder {
        self.http
            .request(method, format!("{}{path}", self.base))
            .bearer_auth(&self.key)
    }

    /// Sends and answers the body, or fails with the server's error code and message.
    async fn send(&self, req: reqwest::RequestBuilder) -> anyhow::Result<bytes::Bytes> {
        let r = req
            .send()
            .await
            .with_context(|| format!("reaching {}", self.base))?;
        let status = r.status();
        let body = r.bytes().await.context("reading the answer")?;
        if status.is_success() {
            return Ok(body);
        }
        match serde_json::from_slice::<Value>(&body) {
            Ok(v) if v["error"]["code"].is_string() => bail!(
                "{} {}: {}",
                status.as_u16(),
                v["error"]["code"].as_str().unwrap_or_default(),
                v["error"]["message"].as_str().unwrap_or_default()
            ),
            _ => bail!("{}: {}", status, String::from_utf8_lossy(&body)),
        }
    }

    async fn json(&self, req: reqwest::RequestBuilder) -> anyhow::Result<Value> {
        let body = self.send(req).await?;
        if body.is_empty() {
            return Ok(Value::Null);
        }
        serde_json::from_slice(&body).context("the answer is not JSON")
    }
}

fn print(v: &Value) {
    println!(
        "{}",
        serde_json::to_string_pretty(v).unwrap_or_else(|_| v.to_string())
    );
}

fn runtime() -> anyhow::Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()?)
}

fn encode(s: &str) -> String {
    url_escape(s)
}

/// Percent-encodes a path segment or query value.
fn url_escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for b in s.bytes() {
        if b.is_ascii_alphanumeric() || b"-._~".contains(&b) {
            out.push(b as char);
        } else {
            out.push_str(&format!("%{b:02X}"));
        }
    }
    out
}

pub(crate) fn run_env(cmd: EnvCommand) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        use reqwest::Method;
        let v = match cmd {
            EnvCommand::Create {
                name,
                description,
                camera,
                origin,
                server,
            } => {
                let c = Client::new(&server)?;
                let mut body = serde_json::json!({"name": name});
                if let Some(d) = description {
                    body["description"] = d.into();
                }
                if let Some(cam) = camera {
                    body["camera"] = serde_json::from_str(&cam).context("--camera is not JSON")?;
                }
                if let Some(o) = origin {
                    let v: Vec<f64> = o
                        .split(',')
                        .map(|x| x.trim().parse::<f64>())
                        .collect::<Result<_, _>>()
                        .context("--origin is LAT,LON,HEIGHT")?;
                    let [lat, lon, height] = *v.as_slice() else {
                        bail!("--origin is LAT,LON,HEIGHT");
                    };
                    body["geodetic_origin"] =
                        serde_json::json!({"lat": lat, "lon": lon, "height": height});
                }
                c.json(c.request(Method::POST, "/v1/environments").json(&body))
                    .await?
            }
            EnvCommand::List { server } => {
                let c = Client::new(&server)?;
                c.json(c.request(Method::GET, "/v1/environments")).await?
            }
            EnvCommand::Get { name, server } => {
                let c = Client::new(&server)?;
                c.json(c.request(Method::GET, &format!("/v1/environments/{}", encode(&name))))
                    .await?
            }
            EnvCommand::Delete { name, server } => {
                let c = Client::new(&server)?;
                c.send(c.request(
                    Method::DELETE,
                    &format!("/v1/environments/{}", encode(&name)),
                ))
                .await?;
                serde_json::json!({"deleted": name})
            }
            EnvCommand::Import {
                name,
                archive,
                format,
                split,
                server,
            } => {
                let c = Client::new(&server)?;
                let bytes = tokio::fs::read(&archive)
                    .await
                    .with_context(|| format!("reading {}", archive.display()))?;
                let mut path = format!(
                    "/v1/environments/{}/datasets?split={}",
                    encode(&name),
                    encode(&split)
                );
                if let Some(f) = format {
                    path.push_str(&format!("&format={}", encode(&f)));
                }
                c.json(c.request(Method::POST, &path).body(bytes)).await?
            }
            EnvCommand::Scene { name, file, server } => {
                let c = Client::new(&server)?;
                let bytes = tokio::fs::read(&file)
                    .await
                    .with_context(|| format!("reading {}", file.display()))?;
                c.json(
                    c.request(
                        Method::PUT,
                        &format!("/v1/environments/{}/scene", encode(&name)),
                    )
                    .body(bytes),
                )
                .await?
            }
            EnvCommand::Images {
                name,
                split,
                source,
                server,
            } => {
                let c = Client::new(&server)?;
                let mut q = Vec::new();
                if let Some(s) = split {
                    q.push(format!("split={}", encode(&s)));
                }
                if let Some(s) = source {
                    q.push(format!("source={}", encode(&s)));
                }
                let path = format!(
                    "/v1/environments/{}/images{}{}",
                    encode(&name),
                    if q.is_empty() { "" } else { "?" },
                    q.join("&")
                );
                c.json(c.request(Method::GET, &path)).await?
            }
        };
        print(&v);
        Ok(())
    })
}

async fn wait_job(c: &Client, id: i64, timeout: Duration) -> anyhow::Result<Value> {
    let started = std::time::Instant::now();
    loop {
        let job = c
            .json(c.request(reqwest::Method::GET, &format!("/v1/jobs/{id}")))
            .await?;
        let status = job["status"].as_str().unwrap_or_default();
        if matches!(status, "succeeded" | "failed" | "cancelled" | "dead") {
            return Ok(job);
        }
        if started.elapsed() > timeout {
            bail!("job {id} is still {status} after {timeout:?}");
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
}

fn ended_well(job: &Value) -> anyhow::Result<()> {
    match job["status"].as_str() {
        Some("succeeded") => Ok(()),
        other => bail!(
            "job {} ended {}: {}",
            job["id"],
            other.unwrap_or("?"),
            job["error"]["message"].as_str().unwrap_or("")
        ),
    }
}

pub(crate) fn run_jobs(cmd: JobsCommand) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        use reqwest::Method;
        match cmd {
            JobsCommand::Start {
                env,
                kind,
                params,
                wait,
                server,
            } => {
                let c = Client::new(&server)?;
                let mut body = serde_json::json!({"kind": kind});
                if let Some(p) = params {
                    body["params"] = serde_json::from_str(&p).context("--params is not JSON")?;
                }
                let job = c
                    .json(
                        c.request(
                            Method::POST,
                            &format!("/v1/environments/{}/jobs", encode(&env)),
                        )
                        .json(&body),
                    )
                    .await?;
                if wait {
                    let id = job["id"].as_i64().context("the answer has no job id")?;
                    let done = wait_job(&c, id, Duration::from_secs(24 * 3600)).await?;
                    print(&done);
                    return ended_well(&done);
                }
                print(&job);
            }
            JobsCommand::Get { id, server } => {
                let c = Client::new(&server)?;
                print(
                    &c.json(c.request(Method::GET, &format!("/v1/jobs/{id}")))
                        .await?,
                );
            }
            JobsCommand::List {
                env,
                status,
                server,
            } => {
                let c = Client::new(&server)?;
                let mut q = Vec::new();
                if let Some(e) = env {
                    q.push(format!("env={}", encode(&e)));
                }
                if let Some(s) = status {
                    q.push(format!("status={}", encode(&s)));
                }
                let path = format!(
                    "/v1/jobs{}{}",
                    if q.is_empty() { "" } else { "?" },
                    q.join("&")
                );
                print(&c.json(c.request(Method::GET, &path)).await?);
            }
            JobsCommand::Cancel { id, server } => {
                let c = Client::new(&server)?;
                print(
                    &c.json(c.request(Method::POST, &format!("/v1/jobs/{id}/cancel")))
                        .await?,
                );
            }
            JobsCommand::Wait {
                id,
                timeout_s,
                server,
            } => {
                let c = Client::new(&server)?;
                let done = wait_job(&c, id, Duration::from_secs(timeout_s)).await?;
                print(&done);
                return ended_well(&done);
            }
        }
        Ok(())
    })
}

pub(crate) fn run_models(cmd: ModelsCommand) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        use reqwest::Method;
        match cmd {
            ModelsCommand::List { env, server } => {
                let c = Client::new(&server)?;
                let path = format!("/v1/environments/{}/models", encode(&env));
                print(&c.json(c.request(Method::GET, &path)).await?);
            }
            ModelsCommand::Get {
                env,
                version,
                server,
            } => {
                let c = Client::new(&server)?;
                let path = format!("/v1/environments/{}/models/{version}", encode(&env));
                print(&c.json(c.request(Method::GET, &path)).await?);
            }
            ModelsCommand::Activate {
                env,
                version,
                server,
            } => {
                let c = Client::new(&server)?;
                let path = format!(
                    "/v1/environments/{}/models/{version}/activate",
                    encode(&env)
                );
                print(&c.json(c.request(Method::POST, &path)).await?);
            }
            ModelsCommand::Download {
                env,
                version,
                out,
                server,
            } => {
                let c = Client::new(&server)?;
                let path = format!("/v1/environments/{}/models/{version}/onnx", encode(&env));
                let bytes = c.send(c.request(Method::GET, &path)).await?;
                tokio::fs::write(&out, &bytes)
                    .await
                    .with_context(|| format!("writing {}", out.display()))?;
                eprintln!("wrote {} ({} bytes)", out.display(), bytes.len());
            }
        }
        Ok(())
    })
}

pub(crate) fn run_localize(args: LocalizeArgs) -> anyhow::Result<()> {
    runtime()?.block_on(async {
        let c = Client::new(&args.server)?;
        let path = format!("/v1/environments/{}/localize", encode(&args.env));
        let mut failed = 0usize;
        for image in &args.images {
            let bytes = tokio::fs::read(image)
                .await
                .with_context(|| format!("reading {}", image.display()))?;
            let ct = if bytes.starts_with(b"\x89PNG") {
                "image/png"
            } else {
                "image/jpeg"
            };
            let req = c
                .request(reqwest::Method::POST, &path)
                .header("content-type", ct)
                .body(bytes);
            match c.json(req).await {
                Ok(mut v) => {
                    v["image"] = image.display().to_string().into();
                    println!("{v}");
                }
                Err(e) => {
                    failed += 1;
                    eprintln!("error: {}: {e:#}", image.display());
                }
            }
        }
        if failed > 0 {
            bail!("{failed} of {} images failed", args.images.len());
        }
        Ok(())
    })
}
