//! `squeezepose serve`: the inference API (HTTP and gRPC), the render worker and the trainer
//! worker in one process over one store (DESIGN §8, §9). Defaults: SQLite and blobs under
//! `./squeezepose-data`, HTTP on 127.0.0.1:8080, gRPC on 127.0.0.1:50051; the first start of an
//! empty store creates an admin key and prints it once.
//!
//! On start it prints, on stdout, `http: http://ADDR`, `grpc: http://ADDR` and (first start)
//! `admin key: sp_…`, one per line, so that scripts and tests can bind port 0 and read the
//! addresses back. [`serve_until_ctrl_c`] is the blocking entry point for other subcommands
//! (`demo` ends by serving its model through it).

use std::future::Future;
use std::net::SocketAddr;
use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use squeezepose_infer_api::{App, Config, ListenAddrs, Listeners};
use squeezepose_store::Store;
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::keys::Role;
use squeezepose_store::worker::WorkerConfig;
use tokio_util::sync::CancellationToken;

/// Which workers run inside `serve`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) struct WorkerSet {
    /// The render worker (`render` jobs).
    pub(crate) render: bool,
    /// The trainer worker (`train`, `evaluate`, `retrain` jobs).
    pub(crate) train: bool,
}

impl WorkerSet {
    /// Both workers.
    pub(crate) const ALL: WorkerSet = WorkerSet {
        render: true,
        train: true,
    };
}

fn parse_publish(s: &str) -> Result<(String, PathBuf), String> {
    let (name, file) = s
        .split_once('=')
        .ok_or_else(|| format!("{s:?} is not NAME=FILE.onnx"))?;
    if name.is_empty() || file.is_empty() {
        return Err(format!("{s:?} is not NAME=FILE.onnx"));
    }
    Ok((name.to_owned(), PathBuf::from(file)))
}

fn parse_workers(s: &str) -> Result<WorkerSet, String> {
    match s.trim() {
        "all" => return Ok(WorkerSet::ALL),
        "none" => {
            return Ok(WorkerSet {
                render: false,
                train: false,
            });
        }
        _ => {}
    }
    let mut set = WorkerSet {
        render: false,
        train: false,
    };
    for part in s.split(',') {
        match part.trim() {
            "render" => set.render = true,
            "train" | "trainer" => set.train = true,
            other => {
                return Err(format!(
                    "unknown worker {other:?} (all, none, or a list of render, train)"
                ));
            }
        }
    }
    Ok(set)
}

/// Flags of `squeezepose serve`.
#[derive(Debug, Clone, Args)]
pub(crate) struct ServeArgs {
    #[command(flatten)]
    pub(crate) addrs: ListenAddrs,
    /// Workers to run in this process: all, none, or a comma-separated list of render, train.
    #[arg(long = "workers", env = "SQUEEZEPOSE_WORKERS", default_value = "all", value_parser = parse_workers)]
    pub(crate) run_workers: WorkerSet,
    /// Serve a model file as the active model of an environment, `NAME=FILE.onnx` (the environment
    /// is created when missing; a file already active there is not published again). Repeatable.
    #[arg(long, env = "SQUEEZEPOSE_PUBLISH", value_delimiter = ',', value_parser = parse_publish)]
    pub(crate) publish: Vec<(String, PathBuf)>,
    /// Do not create and print an admin key when the store has no key yet.
    #[arg(long, env = "SQUEEZEPOSE_NO_ADMIN_KEY")]
    pub(crate) no_admin_key: bool,
    #[command(flatten)]
    pub(crate) config: Config,
    #[command(flatten)]
    pub(crate) file: squeezepose_config::ConfigFile,
}

// `new`, `Ready::store` and `Ready::blobs` are the hooks `demo` serves its model through.
#[allow(dead_code)]
impl ServeArgs {
    /// The defaults of `squeezepose serve` over the given database and blob store.
    pub(crate) fn new(database_url: impl Into<String>, storage: impl Into<String>) -> Self {
        Self {
            addrs: ListenAddrs::default(),
            run_workers: WorkerSet::ALL,
            publish: Vec::new(),
            no_admin_key: false,
            config: Config::new(database_url, storage),
            file: Default::default(),
        }
    }
}

/// What a running `serve` tells its caller once it listens.
#[allow(dead_code)]
#[derive(Debug, Clone)]
pub(crate) struct Ready {
    /// The HTTP address bound.
    pub(crate) http: SocketAddr,
    /// The gRPC address bound.
    pub(crate) grpc: SocketAddr,
    /// The admin key created on this start (an empty store), if any.
    pub(crate) admin_key: Option<String>,
    /// The store, to set up environments, models and keys before clients come.
    pub(crate) store: Store,
    /// The blob store.
    pub(crate) blobs: BlobStore,
}

/// Creates an admin key when the store has no unrevoked admin key.
async fn first_admin_key(store: &Store) -> anyhow::Result<Option<String>> {
    let keys = store.api_keys().list().await?;
    if keys
        .iter()
        .any(|k| k.role == Role::Admin && k.revoked_at.is_none())
    {
        return Ok(None);
    }
    let (key, _) = store
        .api_keys()
        .create(Role::Admin, None, "first start of squeezepose serve")
        .await?;
    Ok(Some(key))
}

/// Serves the API and runs the chosen workers until `shutdown` resolves; `on_ready` runs once
/// everything listens (before the first request is answered it may still prepare the store).
pub(crate) async fn serve(
    args: ServeArgs,
    on_ready: impl AsyncFnOnce(Ready) -> anyhow::Result<()>,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> anyhow::Result<()> {
    let store = Store::connect(args.config.database_url.expose())
        .await
        .with_context(|| format!("connecting to {}", args.config.database_url))?;
    let blobs = BlobStore::open(&args.config.storage)
        .with_context(|| format!("opening the blob store {}", args.config.storage))?;
    for (name, file) in &args.publish {
        let version = publish_model(&store, &blobs, name, file, None).await?;
        eprintln!("serving {} as version {version} of {name}", file.display());
    }
    let admin_key = if args.no_admin_key {
        None
    } else {
        first_admin_key(&store).await?
    };
    let (http, grpc) = args.addrs.bind().await?;
    let ready = Ready {
        http: http.local_addr()?,
        grpc: grpc.local_addr()?,
        admin_key,
        store: store.clone(),
        blobs: blobs.clone(),
    };
    let app = App::with_store(args.config.clone(), store.clone(), blobs.clone())?;
    let token = CancellationToken::new();
    let mut workers = Vec::new();
    if args.run_workers.render {
        workers.push(tokio::spawn(squeezepose_render_worker::run(
            store.clone(),
            blobs.clone(),
            WorkerConfig::new(WorkerConfig::unique_id("render")),
            token.clone(),
        )));
    }
    if args.run_workers.train {
        workers.push(tokio::spawn(squeezepose_trainer_worker::run(
            store.clone(),
            blobs.clone(),
            WorkerConfig::new(WorkerConfig::unique_id("trainer")),
            token.clone(),
        )));
    }
    let server = {
        let token = token.clone();
        tokio::spawn(app.serve(
            Listeners {
                http,
                grpc: Some(grpc),
            },
            async move { token.cancelled().await },
        ))
    };
    let prepared = on_ready(ready).await;
    if prepared.is_ok() {
        tokio::select! {
            () = shutdown => {}
            () = token.cancelled() => {}
        }
    }
    token.cancel();
    let served = server.await.context("the server task")?;
    for w in workers {
        let _ = w.await;
    }
    prepared?;
    served
}

/// Prints the addresses and the new admin key, one per line on stdout.
pub(crate) fn print_ready(ready: &Ready) {
    println!("http: http://{}", ready.http);
    println!("grpc: http://{}", ready.grpc);
    println!("console: http://{}/console", ready.http);
    if let Some(key) = &ready.admin_key {
        eprintln!("an admin key was created for this new store; it is shown only once:");
        println!("admin key: {key}");
    }
}

/// Serves until ctrl-c or SIGTERM on a runtime of its own (blocking): the entry point for other
/// subcommands. `on_ready` sees the bound addresses, the new admin key and the store (to publish
/// a model or create a key before printing how to reach it); when it fails, serving stops.
pub(crate) fn serve_until_ctrl_c(
    args: ServeArgs,
    on_ready: impl AsyncFnOnce(Ready) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .context("starting the async runtime")?
        .block_on(serve(
            args,
            on_ready,
            squeezepose_infer_api::shutdown_signal(),
        ))
}

/// Stores `model` (an ONNX file) as a new version of environment `name` (created when missing)
/// and activates it; answers the version (the active one, unchanged, when it holds the same
/// file). For `serve --publish` and `demo`, which serves the model it trained.
pub(crate) async fn publish_model(
    store: &Store,
    blobs: &BlobStore,
    name: &str,
    model: &std::path::Path,
    camera: Option<squeezepose_geom::Camera>,
) -> anyhow::Result<i64> {
    let env = match store.environments().get_by_name(name).await? {
        Some(e) => e,
        None => {
            store
                .environments()
                .create(
                    name,
                    squeezepose_store::environments::EnvironmentFields {
                        description: Some("published by squeezepose".into()),
                        camera,
                        ..Default::default()
                    },
                )
                .await?
        }
    };
    let bytes = tokio::fs::read(model)
        .await
        .with_context(|| format!("reading {}", model.display()))?;
    squeezepose_model::PoseModel::load(&bytes, &Default::default())
        .with_context(|| format!("{} is not a squeezepose model", model.display()))?;
    let blob = blobs.put_bytes(bytes.into()).await?;
    if let Some(active) = store.models().active(env.id).await?
        && active.blob_key == blob.key
    {
        return Ok(active.version);
    }
    let row = store
        .models()
        .create_for_job(env.id, &blob.key, &serde_json::json!({}), None)
        .await?;
    store.models().activate(env.id, row.version).await?;
    Ok(row.version)
}

pub(crate) fn run(args: ServeArgs) -> anyhow::Result<()> {
    for dir in data_dirs(&args.config) {
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    serve_until_ctrl_c(args, async |ready: Ready| {
        print_ready(&ready);
        Ok(())
    })
}

/// The local folders the database and blob URLs point into (SQLite files, `file://` blobs).
fn data_dirs(config: &Config) -> Vec<PathBuf> {
    let mut dirs = Vec::new();
    if let Some(path) = config.database_url.expose().strip_prefix("sqlite://") {
        let path = path.split('?').next().unwrap_or(path);
        if let Some(parent) = std::path::Path::new(path).parent()
            && !parent.as_os_str().is_empty()
        {
            dirs.push(parent.to_path_buf());
        }
    }
    if let Some(path) = config.storage.strip_prefix("file://") {
        dirs.push(PathBuf::from(path));
    }
    dirs
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_flags_are_consistent_and_have_their_defaults() {
        use clap::{CommandFactory, Parser};
        #[derive(Debug, Parser)]
        struct T {
            #[command(flatten)]
            serve: ServeArgs,
        }
        T::command().debug_assert();
        let t = T::try_parse_from(["serve", "--workers", "render"]).unwrap();
        assert!(t.serve.run_workers.render && !t.serve.run_workers.train);
        assert_eq!(t.serve.addrs.listen.to_string(), "127.0.0.1:8080");
        assert_eq!(t.serve.addrs.grpc_listen.to_string(), "127.0.0.1:50051");
    }

    #[test]
    fn publish_takes_name_equals_file() {
        assert_eq!(
            parse_publish("atrium=out/m.onnx").unwrap(),
            ("atrium".to_owned(), PathBuf::from("out/m.onnx"))
        );
        for bad in ["atrium", "=m.onnx", "atrium="] {
            assert!(parse_publish(bad).is_err(), "{bad}");
        }
    }

    #[test]
    fn workers_parse_as_all_none_or_a_list() {
        assert_eq!(parse_workers("all").unwrap(), WorkerSet::ALL);
        assert_eq!(
            parse_workers("render").unwrap(),
            WorkerSet {
                render: true,
                train: false
            }
        );
        assert_eq!(parse_workers("render,train").unwrap(), WorkerSet::ALL);
        assert!(!parse_workers("none").unwrap().render);
        assert!(parse_workers("paint").is_err());
    }
}
