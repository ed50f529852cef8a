//! Prometheus metrics of one service instance (no global registry: each [`Metrics`] owns its own,
//! so tests can run several servers in one process).

use std::time::Duration;

use prometheus_client::encoding::EncodeLabelSet;
use prometheus_client::metrics::counter::Counter;
use prometheus_client::metrics::family::Family;
use prometheus_client::metrics::gauge::Gauge;
use prometheus_client::metrics::histogram::{Histogram, exponential_buckets};
use prometheus_client::registry::Registry;

/// Labels of an HTTP request count.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct HttpLabels {
    route: String,
    method: String,
    status: u16,
}

/// Labels of an HTTP latency.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct RouteLabels {
    route: String,
}

/// Labels of a gRPC call count.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct GrpcLabels {
    method: String,
    code: String,
}

/// Labels of a job count.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct JobLabels {
    kind: String,
    status: String,
}

/// Labels of the inference engine in use.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct EngineLabels {
    engine: String,
}

/// Labels of a per-environment value.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct EnvironmentLabels {
    environment: String,
}

/// Labels of a shed or rejected localization.
#[derive(Clone, Debug, Hash, PartialEq, Eq, EncodeLabelSet)]
struct ReasonLabels {
    reason: String,
}

fn job_histogram() -> Histogram {
    // 0.1 s … ~3.6 h.
    Histogram::new(exponential_buckets(0.1, 2.0, 18))
}

fn latency_histogram() -> Histogram {
    // 0.5 ms … ~16 s.
    Histogram::new(exponential_buckets(0.0005, 2.0, 16))
}

/// The service's metrics and their registry.
#[derive(Debug)]
pub struct Metrics {
    registry: Registry,
    http_requests: Family<HttpLabels, Counter>,
    http_latency: Family<RouteLabels, Histogram, fn() -> Histogram>,
    grpc_requests: Family<GrpcLabels, Counter>,
    grpc_latency: Family<RouteLabels, Histogram, fn() -> Histogram>,
    preprocess: Histogram,
    inference: Histogram,
    models_loaded: Gauge,
    shed: Family<ReasonLabels, Counter>,
    jobs: Family<JobLabels, Gauge>,
    job_duration: Family<JobLabels, Histogram, fn() -> Histogram>,
    engine: Family<EngineLabels, Gauge>,
    model_version: Family<EnvironmentLabels, Gauge>,
    /// The last job read into `job_duration`: `(finished_at, id)`. Starts at this instance's
    /// creation, so each replica counts the jobs that ended while it ran (a restart resets the
    /// histogram, as for every Prometheus counter). The async lock also keeps two concurrent
    /// scrapes from counting a job twice.
    job_watermark: tokio::sync::Mutex<(i64, i64)>,
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

impl Metrics {
    /// A fresh registry with every metric registered.
    pub fn new() -> Self {
        let mut registry = Registry::with_prefix("squeezepose");
        let http_requests = Family::<HttpLabels, Counter>::default();
        registry.register(
            "http_requests",
            "HTTP requests by route template, method and status",
            http_requests.clone(),
        );
        let http_latency =
            Family::<RouteLabels, Histogram, fn() -> Histogram>::new_with_constructor(
                latency_histogram,
            );
        registry.register(
            "http_request_duration_seconds",
            "HTTP request latency by route template",
            http_latency.clone(),
        );
        let grpc_requests = Family::<GrpcLabels, Counter>::default();
        registry.register(
            "grpc_requests",
            "gRPC localizations by method and status code (stream frames count one each)",
            grpc_requests.clone(),
        );
        let grpc_latency =
            Family::<RouteLabels, Histogram, fn() -> Histogram>::new_with_constructor(
                latency_histogram,
            );
        registry.register(
            "grpc_request_duration_seconds",
            "gRPC localization latency by method (per frame for streams)",
            grpc_latency.clone(),
        );
        let preprocess = latency_histogram();
        registry.register(
            "localize_preprocess_seconds",
            "Time decoding and preprocessing one image",
            preprocess.clone(),
        );
        let inference = latency_histogram();
        registry.register(
            "localize_inference_seconds",
            "Time running the network on one image",
            inference.clone(),
        );
        let models_loaded = Gauge::default();
        registry.register(
            "models_loaded",
            "Models loaded and serving (one per environment with an active model in use)",
            models_loaded.clone(),
        );
        let shed = Family::<ReasonLabels, Counter>::default();
        registry.register(
            "localize_shed",
            "Localizations refused before running, by reason (overloaded, timeout)",
            shed.clone(),
        );
        let jobs = Family::<JobLabels, Gauge>::default();
        registry.register(
            "jobs",
            "Jobs in the store's queue by kind and status (read when scraped)",
            jobs.clone(),
        );
        let job_duration =
            Family::<JobLabels, Histogram, fn() -> Histogram>::new_with_constructor(job_histogram);
        registry.register(
            "job_duration_seconds",
            "Run time of the jobs that ended (first claim to end) by kind and final status, read from \
             the store when scraped",
            job_duration.clone(),
        );
        let engine = Family::<EngineLabels, Gauge>::default();
        registry.register(
            "engine",
            "The inference engine this replica runs its models on (tract or onnxruntime): 1",
            engine.clone(),
        );
        let model_version = Family::<EnvironmentLabels, Gauge>::default();
        registry.register(
            "model_version",
            "The model version this replica serves per environment (absent: none loaded)",
            model_version.clone(),
        );
        let now_ms = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_millis() as i64);
        Self {
            registry,
            http_requests,
            http_latency,
            grpc_requests,
            grpc_latency,
            preprocess,
            inference,
            models_loaded,
            shed,
            jobs,
            job_duration,
            engine,
            model_version,
            job_watermark: tokio::sync::Mutex::new((now_ms, 0)),
        }
    }

    /// Records the inference engine in use (`tract` or `onnxruntime`).
    pub fn set_engine(&self, name: &str) {
        self.engine
            .get_or_create(&EngineLabels {
                engine: name.to_owned(),
            })
            .set(1);
    }

    /// Records the version `environment` is served with, or that it has none loaded.
    pub fn set_model_version(&self, environment: &str, version: Option<i64>) {
        let labels = EnvironmentLabels {
            environment: environment.to_owned(),
        };
        match version {
            Some(v) => {
                self.model_version.get_or_create(&labels).set(v);
            }
            None => {
                self.model_version.remove(&labels);
            }
        }
    }

    /// Counts one HTTP request.
    pub fn observe_http(&self, route: &str, method: &str, status: u16, elapsed: Duration) {
        self.http_requests
            .get_or_create(&HttpLabels {
                route: route.to_owned(),
                method: method.to_owned(),
                status,
            })
            .inc();
        self.http_latency
            .get_or_create(&RouteLabels {
                route: route.to_owned(),
            })
            .observe(elapsed.as_secs_f64());
    }

    /// Counts one gRPC localization (a unary call or one stream frame).
    pub fn observe_grpc(&self, method: &str, code: tonic::Code, elapsed: Duration) {
        self.grpc_requests
            .get_or_create(&GrpcLabels {
                method: method.to_owned(),
                code: format!("{code:?}"),
            })
            .inc();
        self.grpc_latency
            .get_or_create(&RouteLabels {
                route: method.to_owned(),
            })
            .observe(elapsed.as_secs_f64());
    }

    /// Records the preprocessing and inference times of one image.
    pub fn observe_localize(&self, preprocess: Duration, inference: Duration) {
        self.preprocess.observe(preprocess.as_secs_f64());
        self.inference.observe(inference.as_secs_f64());
    }

    /// Counts one shed localization.
    pub fn shed(&self, reason: &str) {
        self.shed
            .get_or_create(&ReasonLabels {
                reason: reason.to_owned(),
            })
            .inc();
    }

    /// Sets the job counts, every kind × status pair (0 where there is none).
    pub fn set_jobs(&self, counts: &squeezepose_store::jobs::JobCounts) {
        use squeezepose_store::jobs::{JobKind, JobStatus};
        for kind in JobKind::ALL {
            for status in JobStatus::ALL {
                self.jobs
                    .get_or_create(&JobLabels {
                        kind: kind.as_str().to_owned(),
                        status: status.as_str().to_owned(),
                    })
                    .set(counts.get(kind, status));
            }
        }
    }

    /// Reads the jobs that ended since the last call from `store` into the job-duration histogram
    /// (jobs cancelled before they ran have no run time and are skipped). On a store error the
    /// watermark stays where the last good page left it.
    pub async fn collect_finished_jobs(
        &self,
        store: &squeezepose_store::Store,
    ) -> Result<usize, squeezepose_store::Error> {
        const PAGE: u32 = 1000;
        let mut watermark = self.job_watermark.lock().await;
        let mut seen = 0;
        loop {
            let page = store
                .jobs()
                .finished_after(watermark.0, watermark.1, PAGE)
                .await?;
            for job in &page {
                if let Some(seconds) = job.run_seconds() {
                    self.job_duration
                        .get_or_create(&JobLabels {
                            kind: job.kind.as_str().to_owned(),
                            status: job.status.as_str().to_owned(),
                        })
                        .observe(seconds);
                }
                *watermark = (job.finished_at, job.id);
            }
            seen += page.len();
            if page.len() < PAGE as usize {
                return Ok(seen);
            }
        }
    }

    /// Sets the number of models loaded.
    pub fn set_models_loaded(&self, n: usize) {
        self.models_loaded.set(n as i64);
    }

    /// The OpenMetrics text exposition of every metric.
    pub fn encode(&self) -> String {
        let mut out = String::new();
        // Writing to a String cannot fail.
        let _ = prometheus_client::encoding::text::encode(&mut out, &self.registry);
        out
    }
}

/// The content type of [`Metrics::encode`].
pub const CONTENT_TYPE: &str = "application/openmetrics-text; version=1.0.0; charset=utf-8";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn observed_requests_appear_in_the_exposition() {
        let m = Metrics::new();
        m.observe_http("/healthz", "GET", 200, Duration::from_millis(3));
        m.observe_http("/healthz", "GET", 200, Duration::from_millis(3));
        m.set_models_loaded(2);
        m.set_engine("onnxruntime");
        m.set_model_version("atrium", Some(3));
        m.set_model_version("puzzle", Some(1));
        m.set_model_version("puzzle", None);
        let text = m.encode();
        assert!(
            text.contains(r#"squeezepose_model_version{environment="atrium"} 3"#),
            "{text}"
        );
        assert!(!text.contains(r#"environment="puzzle""#), "{text}");
        assert!(
            text.contains(r#"squeezepose_engine{engine="onnxruntime"} 1"#),
            "{text}"
        );
        assert!(
            text.contains(
                r#"squeezepose_http_requests_total{route="/healthz",method="GET",status="200"} 2"#
            ),
            "{text}"
        );
        assert!(text.contains("squeezepose_models_loaded 2"), "{text}");
        assert!(
            text.contains("squeezepose_http_request_duration_seconds_bucket"),
            "{text}"
        );
    }
}
