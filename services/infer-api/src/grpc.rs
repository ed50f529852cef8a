//! The gRPC API (tonic): `squeezepose.v1.Localizer` as a thin adapter over [`PoseService`], plus
//! the standard health service and reflection.

use std::convert::Infallible;
use std::pin::Pin;
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Instant;

use axum::http;
use futures::future::{Either, Ready, ready};
use futures::{Stream, StreamExt};
use squeezepose_proto::v1 as pb;
use squeezepose_proto::v1::localizer_server::{Localizer, LocalizerServer};
use tonic::{Request, Response, Status, Streaming};

use crate::auth::Principal;
use crate::error::{ApiError, ErrorCode};
use crate::metrics::Metrics;
use crate::service::{Admission, Localization, PoseService};

/// The path of the unary `Localize` call.
const LOCALIZE_PATH: &str = "/squeezepose.v1.Localizer/Localize";

/// The `Localizer` gRPC service over a [`PoseService`].
#[derive(Clone)]
pub struct GrpcLocalizer {
    service: Arc<dyn PoseService>,
    metrics: Arc<Metrics>,
}

impl GrpcLocalizer {
    /// An adapter over `service`.
    pub fn new(service: Arc<dyn PoseService>, metrics: Arc<Metrics>) -> Self {
        Self { service, metrics }
    }

    /// The tonic server for this adapter, accepting messages up to `max_message_bytes`, with
    /// admission before decoding ([`Admitted`]).
    pub fn into_server(self, max_message_bytes: usize) -> Admitted<LocalizerServer<Self>> {
        let service = self.service.clone();
        let server = LocalizerServer::new(self)
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(64 * 1024);
        Admitted {
            inner: server,
            service,
        }
    }

    async fn authenticate<T>(&self, request: &Request<T>) -> Result<Principal, ApiError> {
        let header = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        self.service.authenticate(header).await
    }

    /// Localizes one frame in `admission`'s slot (a unary call's, taken before its message was
    /// decoded), else in a slot admitted now (a stream's frame).
    async fn localize_one(
        &self,
        caller: &Principal,
        request: pb::LocalizeRequest,
        admission: Option<Admission>,
    ) -> Result<pb::LocalizeResponse, ApiError> {
        let essence = request
            .content_type
            .split(';')
            .next()
            .unwrap_or("")
            .trim()
            .to_ascii_lowercase();
        match essence.as_str() {
            "" | "image/jpeg" | "image/jpg" | "image/png" => {}
            other => {
                return Err(ApiError::new(
                    ErrorCode::UnsupportedMediaType,
                    format!("unsupported content_type {other:?}: send image/jpeg or image/png"),
                ));
            }
        }
        if request.image.is_empty() {
            return Err(ApiError::new(ErrorCode::EmptyBody, "the image is empty"));
        }
        let admission = match admission {
            Some(a) => a,
            None => self.service.admit()?,
        };
        let answer = self
            .service
            .localize(
                admission,
                caller,
                &request.environment,
                request.image.into(),
            )
            .await?;
        Ok(to_proto(answer, request.frame_id))
    }
}

/// The protobuf form of an answer.
pub fn to_proto(l: Localization, frame_id: u64) -> pb::LocalizeResponse {
    pb::LocalizeResponse {
        pose: Some(pb::Pose {
            position: Some(pb::Vector3 {
                x: l.pose.position.x,
                y: l.pose.position.y,
                z: l.pose.position.z,
            }),
            orientation: Some(pb::Quaternion {
                w: l.pose.orientation.w,
                x: l.pose.orientation.x,
                y: l.pose.orientation.y,
                z: l.pose.orientation.z,
            }),
        }),
        model_version: l.model_version,
        environment: l.environment,
        geodetic: l.geodetic.map(|g| pb::GeodeticPosition {
            lat: g.lat,
            lon: g.lon,
            height: g.height,
        }),
        decode_ms: l.decode_ms,
        inference_ms: l.inference_ms,
        frame_id,
    }
}

type ResponseStream =
    Pin<Box<dyn Stream<Item = Result<pb::LocalizeStreamResponse, Status>> + Send>>;

#[tonic::async_trait]
impl Localizer for GrpcLocalizer {
    async fn localize(
        &self,
        request: Request<pb::LocalizeRequest>,
    ) -> Result<Response<pb::LocalizeResponse>, Status> {
        let started = Instant::now();
        let admission = request
            .extensions()
            .get::<AdmissionSlot>()
            .and_then(AdmissionSlot::take);
        let result = async {
            let caller = self.authenticate(&request).await?;
            self.localize_one(&caller, request.into_inner(), admission)
                .await
        }
        .await;
        let code = result
            .as_ref()
            .map_or_else(|e| e.code.grpc_code(), |_| tonic::Code::Ok);
        self.metrics
            .observe_grpc("Localize", code, started.elapsed());
        Ok(Response::new(result?))
    }

    type LocalizeStreamStream = ResponseStream;

    async fn localize_stream(
        &self,
        request: Request<Streaming<pb::LocalizeRequest>>,
    ) -> Result<Response<Self::LocalizeStreamStream>, Status> {
        let caller = self.authenticate(&request).await?;
        let inbound = request.into_inner();
        let this = self.clone();
        // Frames are answered one after the other, in order; a failed frame answers its error and
        // the stream goes on. A transport error ends the stream.
        let outbound = inbound.then(move |frame| {
            let this = this.clone();
            let caller = caller.clone();
            async move {
                let frame = frame?;
                let frame_id = frame.frame_id;
                let started = Instant::now();
                let result = this.localize_one(&caller, frame, None).await;
                let code = result
                    .as_ref()
                    .map_or_else(|e| e.code.grpc_code(), |_| tonic::Code::Ok);
                this.metrics
                    .observe_grpc("LocalizeStream", code, started.elapsed());
                let result = match result {
                    Ok(pose) => pb::localize_stream_response::Result::Pose(pose),
                    Err(e) => {
                        let message = e.client_message().to_owned();
                        pb::localize_stream_response::Result::Error(pb::LocalizeError {
                            code: e.code.as_str().to_owned(),
                            message,
                        })
                    }
                };
                Ok(pb::LocalizeStreamResponse {
                    frame_id,
                    result: Some(result),
                })
            }
        });
        Ok(Response::new(Box::pin(outbound)))
    }
}

/// The admission slot of a unary call, handed from [`Admitted`] to the handler in the request's
/// extensions (which must be `Clone`; the slot is taken once).
#[derive(Clone)]
struct AdmissionSlot(Arc<Mutex<Option<Admission>>>);

impl AdmissionSlot {
    fn take(&self) -> Option<Admission> {
        self.0.lock().unwrap_or_else(|e| e.into_inner()).take()
    }
}

/// Admission before decoding: a unary `Localize` takes its in-flight slot from its headers alone,
/// and a call beyond capacity is answered `RESOURCE_EXHAUSTED` at once, before its message (up
/// to the message limit) is read or decoded. Streams are admitted frame by frame (each frame is
/// bounded by the message limit, and the connection by its stream limits).
#[derive(Clone)]
pub struct Admitted<S> {
    inner: S,
    service: Arc<dyn PoseService>,
}

impl<S, B> tower::Service<http::Request<B>> for Admitted<S>
where
    S: tower::Service<
            http::Request<B>,
            Response = http::Response<tonic::body::Body>,
            Error = Infallible,
        >,
{
    type Response = http::Response<tonic::body::Body>;
    type Error = Infallible;
    type Future = Either<S::Future, Ready<Result<Self::Response, Infallible>>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Infallible>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, mut request: http::Request<B>) -> Self::Future {
        if request.uri().path() == LOCALIZE_PATH {
            match self.service.admit() {
                Ok(admission) => {
                    request
                        .extensions_mut()
                        .insert(AdmissionSlot(Arc::new(Mutex::new(Some(admission)))));
                }
                Err(e) => return Either::Right(ready(Ok(Status::from(e).into_http()))),
            }
        }
        Either::Left(self.inner.call(request))
    }
}

impl<S> tonic::server::NamedService for Admitted<S> {
    const NAME: &'static str = squeezepose_proto::v1::localizer_server::SERVICE_NAME;
}
