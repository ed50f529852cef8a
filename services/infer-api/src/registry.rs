//! The model registry: the active model of each environment, loaded once from the blob store and
//! shared by every request.
//!
//! Each environment's entry is an `Arc` swapped under a short write lock (never held across an
//! `.await`): a request clones the `Arc` of the model it starts with and finishes on it, so an
//! activation never fails or mixes requests in flight. Activations made through this process call
//! [`ModelRegistry::refresh`] directly; on PostgreSQL the store announces every activation with
//! `NOTIFY` on [`MODELS_CHANNEL`](squeezepose_store::models::MODELS_CHANNEL) (`Models::activate`, whoever calls it) and every replica's
//! [`ModelRegistry::listen`]
//! refreshes at once; [`ModelRegistry::poll`] (every [`crate::Config::model_poll_interval`]) finds
//! everything else (SQLite replicas, activations made without an announcement, lost
//! notifications).

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use squeezepose_geom::EnuFrame;
use squeezepose_model::{EngineOptions, PoseModel};
use squeezepose_store::blobs::BlobStore;
use squeezepose_store::environments::Environment;
use squeezepose_store::models::Model;
use squeezepose_store::{ModelNotice, Store};
use tokio::sync::broadcast::error::RecvError;
use tokio_util::sync::CancellationToken;

use crate::error::{ApiError, ErrorCode};
use crate::metrics::Metrics;

/// What the service needs of an environment.
#[derive(Debug, Clone)]
pub struct EnvironmentInfo {
    /// Its id.
    pub id: i64,
    /// Its name.
    pub name: String,
    /// The local ENU frame when the environment has a geodetic origin.
    pub enu: Option<EnuFrame>,
    /// Last change of the stored row (epoch ms), to notice edits.
    pub updated_at: i64,
}

impl EnvironmentInfo {
    fn from_row(env: &Environment) -> Self {
        // The store parsed the origin; one out of range (the API stores none) is left out loudly.
        let enu = env.geodetic_origin.and_then(|g| {
            if g.is_valid() {
                Some(EnuFrame::new(g))
            } else {
                tracing::warn!(environment = %env.name, "ignoring an out-of-range geodetic origin");
                None
            }
        });
        Self {
            id: env.id,
            name: env.name.clone(),
            enu,
            updated_at: env.updated_at,
        }
    }
}

/// A loaded model version serving an environment.
pub struct ServingModel {
    /// The stored model row's id.
    pub model_id: i64,
    /// Its version within the environment.
    pub version: i64,
    /// The model itself.
    pub model: PoseModel,
}

impl std::fmt::Debug for ServingModel {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ServingModel")
            .field("model_id", &self.model_id)
            .field("version", &self.version)
            .field("engine", &self.model.engine.name())
            .finish()
    }
}

/// One environment as the registry holds it.
#[derive(Debug, Clone)]
struct Entry {
    env: Arc<EnvironmentInfo>,
    /// `None`: no active model at the last look.
    model: Option<Arc<ServingModel>>,
}

/// What a request resolves to: the environment and the model to run (if it has one).
#[derive(Debug, Clone)]
pub struct Resolved {
    /// The environment.
    pub env: Arc<EnvironmentInfo>,
    /// Its active model, loaded.
    pub model: Option<Arc<ServingModel>>,
}

/// The active models of the environments, cached.
pub struct ModelRegistry {
    store: Store,
    blobs: BlobStore,
    options: EngineOptions,
    metrics: Arc<Metrics>,
    entries: RwLock<HashMap<String, Entry>>,
    /// Serializes loads so concurrent first requests load a model once.
    loading: tokio::sync::Mutex<()>,
}

impl std::fmt::Debug for ModelRegistry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ModelRegistry")
            .field("environments", &self.read().len())
            .finish_non_exhaustive()
    }
}

impl ModelRegistry {
    /// An empty registry over `store` and `blobs`, loading engines with `options`.
    pub fn new(
        store: Store,
        blobs: BlobStore,
        options: EngineOptions,
        metrics: Arc<Metrics>,
    ) -> Self {
        Self {
            store,
            blobs,
            options,
            metrics,
            entries: RwLock::new(HashMap::new()),
            loading: tokio::sync::Mutex::new(()),
        }
    }

    fn read(&self) -> std::sync::RwLockReadGuard<'_, HashMap<String, Entry>> {
        // A panic while holding the lock cannot leave the map inconsistent (single inserts).
        self.entries.read().unwrap_or_else(|e| e.into_inner())
    }

    fn write(&self) -> std::sync::RwLockWriteGuard<'_, HashMap<String, Entry>> {
        self.entries.write().unwrap_or_else(|e| e.into_inner())
    }

    /// The number of models loaded.
    pub fn models_loaded(&self) -> usize {
        self.read().values().filter(|e| e.model.is_some()).count()
    }

    /// The environment named `name` and its active model: from the cache, or from the store
    /// (loading the model) on first use. An environment cached without an active model is looked
    /// up again, so a first activation is seen at once.
    pub async fn resolve(&self, name: &str) -> Result<Resolved, ApiError> {
        if let Some(entry) = self.read().get(name).cloned()
            && entry.model.is_some()
        {
            return Ok(Resolved {
                env: entry.env,
                model: entry.model,
            });
        }
        self.refresh(name).await
    }

    /// Reads the environment and its active model from the store and swaps the cached entry when
    /// the active version changed (loading it first: the old one serves until the new one is
    /// ready). [`ErrorCode::NotFound`] when the environment does not exist (it is dropped from the
    /// cache).
    pub async fn refresh(&self, name: &str) -> Result<Resolved, ApiError> {
        let Some(env) = self.store.environments().get_by_name(name).await? else {
            if self.write().remove(name).is_some() {
                self.metrics.set_models_loaded(self.models_loaded());
                self.metrics.set_model_version(name, None);
            }
            return Err(crate::auth::environment_not_found(name));
        };
        let active = self.store.models().active(env.id).await?;
        let info = Arc::new(EnvironmentInfo::from_row(&env));
        let model = match active {
            None => None,
            Some(row) => Some(self.load_version(name, &row).await?),
        };
        self.write().insert(
            name.to_owned(),
            Entry {
                env: info.clone(),
                model: model.clone(),
            },
        );
        self.metrics.set_models_loaded(self.models_loaded());
        self.metrics
            .set_model_version(name, model.as_ref().map(|m| m.version));
        Ok(Resolved { env: info, model })
    }

    /// The loaded model for `row`: the cached one when it is the same model, otherwise loaded from
    /// the blob store on a blocking thread.
    async fn load_version(&self, name: &str, row: &Model) -> Result<Arc<ServingModel>, ApiError> {
        let cached = |me: &Self| {
            me.read()
                .get(name)
                .and_then(|e| e.model.clone())
                .filter(|m| m.model_id == row.id)
        };
        if let Some(m) = cached(self) {
            return Ok(m);
        }
        let _guard = self.loading.lock().await;
        if let Some(m) = cached(self) {
            return Ok(m);
        }
        let bytes = self.blobs.get(&row.blob_key).await?;
        let options = self.options.clone();
        let started = std::time::Instant::now();
        let model = tokio::task::spawn_blocking(move || PoseModel::load(&bytes, &options))
            .await
            .map_err(ApiError::internal)?
            .map_err(|e| {
                ApiError::internal(anyhow::Error::new(e).context(format!(
                    "loading model {} (version {}) of environment {name:?}",
                    row.id, row.version
                )))
            })?;
        tracing::info!(
            environment = %name,
            version = row.version,
            engine = model.engine.name(),
            load_ms = started.elapsed().as_millis() as u64,
            "model loaded"
        );
        Ok(Arc::new(ServingModel {
            model_id: row.id,
            version: row.version,
            model,
        }))
    }

    /// Loads the active model of every environment (at start-up); failures are logged and left to
    /// the first request of that environment.
    pub async fn load_all(&self) -> Result<(), ApiError> {
        for env in self.store.environments().list().await? {
            if let Err(e) = self.refresh(&env.name).await {
                tracing::warn!(environment = %env.name, error = %e, "could not load the active model");
            }
        }
        Ok(())
    }

    /// PostgreSQL: refreshes an environment as soon as its activation is announced on
    /// [`MODELS_CHANNEL`](squeezepose_store::models::MODELS_CHANNEL), until `token` is cancelled. The announcements come through the store's
    /// one `LISTEN` connection ([`Store::model_notices`], shared with the job workers), which
    /// reconnects by itself; after a reconnection, or when this listener fell behind, it polls
    /// once for what it missed. Returns at once on SQLite.
    pub async fn listen(self: Arc<Self>, token: CancellationToken) {
        let Some(mut notices) = self.store.model_notices() else {
            return;
        };
        tracing::debug!("listening for model activations");
        loop {
            let notice = tokio::select! {
                () = token.cancelled() => return,
                n = notices.recv() => n,
            };
            match notice {
                Ok(ModelNotice::Activated { environment }) => {
                    match self.refresh(&environment).await {
                        Ok(r) => tracing::info!(
                            environment = %environment,
                            version = r.model.as_ref().map(|m| m.version),
                            "activation announced"
                        ),
                        Err(e) => {
                            tracing::warn!(environment = %environment, error = %e, "refresh after an announcement failed")
                        }
                    }
                }
                Ok(ModelNotice::Resync) | Err(RecvError::Lagged(_)) => {
                    if let Err(e) = self.poll().await {
                        tracing::warn!(error = %e, "model registry poll failed");
                    }
                }
                Err(RecvError::Closed) => return,
            }
        }
    }

    /// One polling round: refreshes every cached environment whose active model or settings
    /// changed in the store (activations by other replicas, deletions).
    pub async fn poll(&self) -> Result<(), ApiError> {
        let cached: Vec<(String, Entry)> = self
            .read()
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        for (name, entry) in cached {
            let current = self.store.environments().get(entry.env.id).await?;
            let changed = match &current {
                None => true,
                Some(env) if env.name != name || env.updated_at != entry.env.updated_at => true,
                Some(env) => {
                    let active = self.store.models().active(env.id).await?;
                    active.map(|m| m.id) != entry.model.as_ref().map(|m| m.model_id)
                }
            };
            if changed {
                match self.refresh(&name).await {
                    Ok(r) => tracing::info!(
                        environment = %name,
                        version = r.model.as_ref().map(|m| m.version),
                        "active model changed"
                    ),
                    Err(e) if e.code == ErrorCode::NotFound => {
                        tracing::info!(environment = %name, "environment removed")
                    }
                    Err(e) => tracing::warn!(environment = %name, error = %e, "refresh failed"),
                }
            }
        }
        Ok(())
    }
}
