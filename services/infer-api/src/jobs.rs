//! Jobs (DESIGN §7, §8): start render, train, evaluate and retrain jobs on an environment, follow
//! their progress, cancel them, list them. The workers (`services/render-worker`,
//! `services/trainer-worker`) run them; this module only validates parameters (the contracts of
//! `crates/jobs`, which the workers parse too) and talks to the store's queue.
//!
//! A retrain is the pipeline render → train → evaluate → retrain (promote), each step the child of
//! the one before; the API answers the last job, whose result says which version was trained and
//! whether it was promoted. Cancelling that job cancels the steps still running or queued.

use std::collections::HashMap;
use std::sync::Arc;

use axum::Json;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use squeezepose_jobs::{EvaluateParams, RenderParams, RetrainParams, TrainParams};
use squeezepose_store::jobs::{Job, JobFilter, JobKind, JobStatus, NewJob};
use squeezepose_store::keys::Role;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::Principal;
use crate::data::query;
use crate::error::{ApiError, ErrorBody, ErrorCode};
use crate::extract::{JsonBody, Path};
use crate::manage::Manager;
use crate::state::AppState;

fn invalid(message: impl Into<String>) -> ApiError {
    ApiError::new(ErrorCode::InvalidArgument, message)
}

/// The body of `POST /v1/environments/{env}/jobs`.
#[derive(Debug, Clone, Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct NewJobBody {
    /// `render`, `train`, `evaluate` or `retrain`.
    pub kind: String,
    /// The job's parameters (all optional). render: `count`, `sampler` (perturb, volume,
    /// trajectory), `seed`, `max_width`, `jpeg_quality`. train: `mode` (head, full), `epochs`,
    /// `input` (`WxH`), `batch_size`, `lr`, `beta`, `seed`, `patience`, `val_fraction`,
    /// `rendered`, `init_version`. evaluate: `version`, `compare_with_active`. retrain: `render`
    /// and `train` objects as above.
    #[serde(default)]
    #[schema(value_type = Option<Object>)]
    pub params: Option<Value>,
    /// Higher runs first (default 0).
    #[serde(default)]
    pub priority: Option<i64>,
    /// A second request with the same key answers the first job (200) instead of starting another.
    #[serde(default)]
    pub idempotency_key: Option<String>,
}

/// A job as the API shows it.
#[derive(Debug, Clone, Serialize, Deserialize, ToSchema)]
pub struct JobBody {
    /// Its id.
    pub id: i64,
    /// `render`, `train`, `evaluate` or `retrain`.
    pub kind: String,
    /// The environment's name (`null` when it was deleted or the job has none).
    pub environment: Option<String>,
    /// `queued`, `running`, `succeeded`, `failed`, `cancelled` or `dead`.
    pub status: String,
    /// Higher runs first.
    pub priority: i64,
    /// The parameters it was started with.
    #[schema(value_type = Object)]
    pub params: Value,
    /// Claims so far.
    pub attempts: i64,
    /// Attempts before it is `dead`.
    pub max_attempts: i64,
    /// Progress, 0–1.
    pub progress: f64,
    /// The worker's last progress message.
    pub progress_message: Option<String>,
    /// The result of a succeeded job.
    #[schema(value_type = Option<Object>)]
    pub result: Option<Value>,
    /// The last error: `{"message", "attempt", "retryable"}`.
    #[schema(value_type = Option<Object>)]
    pub error: Option<Value>,
    /// The step before it in a pipeline.
    pub parent_id: Option<i64>,
    /// A cancel was asked while it ran.
    pub cancel_requested: bool,
    /// Enqueued, epoch milliseconds.
    pub created_at: i64,
    /// First claimed, epoch milliseconds.
    pub started_at: Option<i64>,
    /// Finished, epoch milliseconds.
    pub finished_at: Option<i64>,
}

fn body(job: Job, environment: Option<String>) -> JobBody {
    JobBody {
        id: job.id,
        kind: job.kind.as_str().to_owned(),
        environment,
        status: job.status.as_str().to_owned(),
        priority: job.priority,
        params: job.payload,
        attempts: job.attempts,
        max_attempts: job.max_attempts,
        progress: job.progress,
        progress_message: job.progress_message,
        result: job.result,
        error: job.error,
        parent_id: job.parent_id,
        cancel_requested: job.cancel_requested,
        created_at: job.created_at,
        started_at: job.started_at,
        finished_at: job.finished_at,
    }
}

/// Parses and checks a kind's parameters, answering them in their full (defaulted) form.
fn checked_params(kind: JobKind, params: Option<Value>) -> Result<Value, ApiError> {
    let params = params.unwrap_or_else(|| serde_json::json!({}));
    fn typed<T: serde::de::DeserializeOwned + Serialize>(
        params: Value,
        check: impl FnOnce(&T) -> Result<(), String>,
    ) -> Result<Value, ApiError> {
        let t: T = serde_json::from_value(params).map_err(|e| invalid(format!("params: {e}")))?;
        check(&t).map_err(|e| invalid(format!("params.{e}")))?;
        serde_json::to_value(&t).map_err(ApiError::internal)
    }
    match kind {
        JobKind::Render => typed::<RenderParams>(params, RenderParams::validate),
        JobKind::Train => typed::<TrainParams>(params, TrainParams::validate),
        JobKind::Evaluate => typed::<EvaluateParams>(params, |_| Ok(())),
        JobKind::Retrain => typed::<RetrainParams>(params, RetrainParams::validate),
    }
}

impl Manager {
    async fn env_names(&self) -> Result<HashMap<i64, String>, ApiError> {
        Ok(self
            .store
            .environments()
            .list()
            .await?
            .into_iter()
            .map(|e| (e.id, e.name))
            .collect())
    }

    /// Starts a job on an environment; answers it and whether this call created it.
    pub async fn start_job(
        &self,
        caller: &Principal,
        env_name: &str,
        new: NewJobBody,
    ) -> Result<(JobBody, bool), ApiError> {
        let env = self.environment(caller, env_name, Role::Operator).await?;
        let kind: JobKind = new.kind.parse().map_err(|_| {
            invalid(format!(
                "kind must be render, train, evaluate or retrain (got {:?})",
                new.kind
            ))
        })?;
        let params = checked_params(kind, new.params)?;
        if matches!(kind, JobKind::Render | JobKind::Retrain)
            && self.store.scenes().current(env.id).await?.is_none()
        {
            return Err(ApiError::new(
                ErrorCode::FailedPrecondition,
                format!("environment {env_name:?} has no scene to render: PUT one first"),
            ));
        }
        if let Some(k) = &new.idempotency_key
            && (k.is_empty() || k.len() > 200)
        {
            return Err(invalid("idempotency_key must be 1–200 characters"));
        }
        let priority = new.priority.unwrap_or(0);
        let enqueued = if kind == JobKind::Retrain {
            let p: RetrainParams = serde_json::from_value(params).map_err(ApiError::internal)?;
            let chain = squeezepose_jobs::retrain_chain(
                env.id,
                &p,
                priority,
                new.idempotency_key.as_deref(),
            );
            self.store
                .jobs()
                .enqueue_chain(chain)
                .await?
                .pop()
                .ok_or_else(|| ApiError::internal(anyhow::anyhow!("empty retrain chain")))?
        } else {
            let mut job = NewJob::new(kind, params)
                .environment(env.id)
                .priority(priority);
            if let Some(k) = &new.idempotency_key {
                job = job.idempotency_key(k.clone());
            }
            self.store.jobs().enqueue(job).await.map_err(|e| match e {
                squeezepose_store::Error::IdempotencyConflict { .. } => ApiError::new(
                    ErrorCode::AlreadyExists,
                    "that idempotency_key was used for a job of another kind",
                ),
                other => other.into(),
            })?
        };
        if enqueued.created {
            self.audit(
                caller,
                "job.start",
                format!("job:{}", enqueued.job.id),
                serde_json::json!({"kind": kind.as_str(), "environment": env.name}),
            )
            .await?;
        }
        Ok((body(enqueued.job, Some(env.name)), enqueued.created))
    }

    /// A job `caller` may see.
    async fn visible_job(&self, caller: &Principal, id: &str, role: Role) -> Result<Job, ApiError> {
        caller.require_role(role)?;
        let id: i64 = id
            .parse()
            .map_err(|_| invalid(format!("job id {id:?} is not a number")))?;
        // Another environment's job, for a scoped key, is a job that does not exist.
        let not_found = || ApiError::new(ErrorCode::NotFound, format!("job {id} not found"));
        let job = self.store.jobs().get(id).await?.ok_or_else(not_found)?;
        match (caller.environment_id, job.environment_id) {
            (Some(scope), Some(env)) if scope != env => Err(not_found()),
            (Some(_), None) => Err(not_found()),
            _ => Ok(job),
        }
    }

    async fn job_body(&self, job: Job) -> Result<JobBody, ApiError> {
        let env = match job.environment_id {
            Some(id) => self.store.environments().get(id).await?.map(|e| e.name),
            None => None,
        };
        Ok(body(job, env))
    }

    /// One job.
    pub async fn get_job(&self, caller: &Principal, id: &str) -> Result<JobBody, ApiError> {
        let job = self.visible_job(caller, id, Role::Reader).await?;
        self.job_body(job).await
    }

    /// Cancels a job (a pipeline's last job: the whole pipeline).
    pub async fn cancel_job(&self, caller: &Principal, id: &str) -> Result<JobBody, ApiError> {
        let job = self.visible_job(caller, id, Role::Operator).await?;
        // The steps before it first, so none starts after the cancel.
        let mut ancestors = Vec::new();
        let mut parent = job.parent_id;
        while let Some(p) = parent {
            let Some(j) = self.store.jobs().get(p).await? else {
                break;
            };
            parent = j.parent_id;
            ancestors.push(j);
            if ancestors.len() > 16 {
                break;
            }
        }
        for a in ancestors.iter().rev() {
            if !a.status.is_terminal() {
                self.store.jobs().cancel(a.id).await?;
            }
        }
        let cancelled = self.store.jobs().cancel(job.id).await?;
        self.audit(
            caller,
            "job.cancel",
            format!("job:{}", job.id),
            serde_json::json!({"kind": job.kind.as_str(), "status": cancelled.status.as_str()}),
        )
        .await?;
        self.job_body(cancelled).await
    }

    /// Jobs, newest first: `env`, `status`, `kind`, `before_id`, `limit` filters; a scoped key
    /// sees its environment's only.
    pub async fn list_jobs(
        &self,
        caller: &Principal,
        q: &HashMap<String, String>,
    ) -> Result<Vec<JobBody>, ApiError> {
        caller.require_role(Role::Reader)?;
        let mut filter = JobFilter::default();
        for (k, v) in q {
            match k.as_str() {
                "env" => {
                    let env = self.environment(caller, v, Role::Reader).await?;
                    filter.environment_id = Some(env.id);
                }
                "status" => {
                    filter.status = Some(v.parse::<JobStatus>().map_err(|_| {
                        invalid(format!(
                            "status must be queued, running, succeeded, failed, cancelled or dead (got {v:?})"
                        ))
                    })?)
                }
                "kind" => {
                    filter.kind = Some(v.parse::<JobKind>().map_err(|_| {
                        invalid(format!(
                            "kind must be render, train, evaluate or retrain (got {v:?})"
                        ))
                    })?)
                }
                "before_id" => {
                    filter.before_id = Some(
                        v.parse()
                            .map_err(|_| invalid(format!("before_id {v:?} is not a number")))?,
                    )
                }
                "limit" => {
                    let n: u32 = v
                        .parse()
                        .map_err(|_| invalid(format!("limit {v:?} is not a number")))?;
                    if !(1..=1000).contains(&n) {
                        return Err(invalid("limit must be 1–1000"));
                    }
                    filter.limit = Some(n);
                }
                other => return Err(invalid(format!("unknown query parameter {other:?}"))),
            }
        }
        if let Some(scope) = caller.environment_id {
            filter.environment_id = Some(scope);
        }
        let names = self.env_names().await?;
        Ok(self
            .store
            .jobs()
            .list(&filter)
            .await?
            .into_iter()
            .map(|j| {
                let env = j.environment_id.and_then(|id| names.get(&id).cloned());
                body(j, env)
            })
            .collect())
    }
}

/// The job routes, each declared once with its documentation.
pub(crate) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::default()
        .routes(routes!(start_job))
        .routes(routes!(list_jobs))
        .routes(routes!(get_job))
        .routes(routes!(cancel_job))
}

/// Starts a render, train, evaluate or retrain job.
#[utoipa::path(
    post,
    path = "/v1/environments/{env}/jobs",
    tag = "jobs",
    params(("env" = String, Path, description = "Environment name")),
    request_body(content = NewJobBody, content_type = "application/json"),
    responses(
        (status = 201, description = "Queued (a retrain answers its last step)", body = JobBody),
        (status = 200, description = "The job already started with this idempotency key", body = JobBody),
        (status = 400, description = "Unknown kind or bad parameters", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
        (status = 409, description = "No scene to render, or the idempotency key is another kind's", body = ErrorBody),
        (status = 415, description = "Not application/json", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn start_job(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path(env): Path<String>,
    JsonBody(new): JsonBody<NewJobBody>,
) -> Result<Response, ApiError> {
    let (job, created) = manager.start_job(&caller, &env, new).await?;
    let status = if created {
        StatusCode::CREATED
    } else {
        StatusCode::OK
    };
    Ok((status, Json(job)).into_response())
}

/// One job: status, progress, result or error.
#[utoipa::path(
    get,
    path = "/v1/jobs/{id}",
    tag = "jobs",
    params(("id" = i64, Path, description = "Job id")),
    responses(
        (status = 200, description = "The job", body = JobBody),
        (status = 400, description = "Id is not a number", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown job (or, for a scoped key, another environment's)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn get_job(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path(id): Path<String>,
) -> Result<Json<JobBody>, ApiError> {
    Ok(Json(manager.get_job(&caller, &id).await?))
}

/// Cancels a job: a queued one at once, a running one at its worker's next heartbeat; a
/// retrain's earlier steps with it. A finished job is answered as it is.
#[utoipa::path(
    post,
    path = "/v1/jobs/{id}/cancel",
    tag = "jobs",
    params(("id" = i64, Path, description = "Job id")),
    responses(
        (status = 200, description = "The job as it now stands", body = JobBody),
        (status = 400, description = "Id is not a number", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown job (or, for a scoped key, another environment's)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn cancel_job(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    Path(id): Path<String>,
) -> Result<Json<JobBody>, ApiError> {
    Ok(Json(manager.cancel_job(&caller, &id).await?))
}

/// Jobs, newest first.
#[utoipa::path(
    get,
    path = "/v1/jobs",
    tag = "jobs",
    params(
        ("env" = Option<String>, Query, description = "Only this environment's"),
        ("status" = Option<String>, Query, description = "queued, running, succeeded, failed, cancelled or dead"),
        ("kind" = Option<String>, Query, description = "render, train, evaluate or retrain"),
        ("before_id" = Option<i64>, Query, description = "Only ids below this (paging)"),
        ("limit" = Option<u32>, Query, description = "At most this many (1–1000, default 100)"),
    ),
    responses(
        (status = 200, description = "Jobs", body = Vec<JobBody>),
        (status = 400, description = "Bad filter", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn list_jobs(
    State(manager): State<Arc<Manager>>,
    caller: Principal,
    q: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<Json<Vec<JobBody>>, ApiError> {
    let q = query(q)?;
    Ok(Json(manager.list_jobs(&caller, &q).await?))
}
