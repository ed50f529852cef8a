//! What the HTTP handlers share: [`AppState`], and the parts of it a handler may ask for alone
//! (`State<Arc<Manager>>`, `State<Arc<dyn PoseService>>`, `State<Arc<Metrics>>`) through axum's
//! [`FromRef`]. Handlers and extractors depend on this module, never on the router's.

use std::sync::Arc;
use std::time::Duration;

use axum::extract::FromRef;
use tokio::time::Instant;

use crate::manage::Manager;
use crate::metrics::Metrics;
use crate::service::PoseService;

/// What every handler shares.
#[derive(Clone)]
pub struct AppState {
    /// The service behind both APIs.
    pub service: Arc<dyn PoseService>,
    /// The operator endpoints.
    pub manager: Arc<Manager>,
    /// Metrics of this instance.
    pub metrics: Arc<Metrics>,
    /// Largest request body, bytes.
    pub max_body_bytes: usize,
    /// Time limit of one request (body upload included).
    pub request_timeout: Duration,
    /// Largest upload (dataset archive, scene mesh), bytes.
    pub max_upload_bytes: usize,
    /// Time limit of an upload and its import.
    pub upload_timeout: Duration,
    /// Largest image, pixels.
    pub max_pixels: u64,
    /// The OpenAPI document served at `/openapi.json` ([`crate::openapi::spec_json`]).
    pub openapi_json: Arc<str>,
}

impl AppState {
    /// The deadline of a request that arrives now.
    pub(crate) fn deadline(&self) -> Instant {
        Instant::now() + self.request_timeout
    }
}

impl FromRef<AppState> for Arc<dyn PoseService> {
    fn from_ref(state: &AppState) -> Self {
        state.service.clone()
    }
}

impl FromRef<AppState> for Arc<Manager> {
    fn from_ref(state: &AppState) -> Self {
        state.manager.clone()
    }
}

impl FromRef<AppState> for Arc<Metrics> {
    fn from_ref(state: &AppState) -> Self {
        state.metrics.clone()
    }
}
