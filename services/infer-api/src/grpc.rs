//! The gRPC API (tonic): `squeezepose.v1.Localizer` as a thin adapter over [`PoseService`], plus
//! the standard health service and reflection.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use futures::{Stream, StreamExt};
use squeezepose_proto::v1 as pb;
use squeezepose_proto::v1::localizer_server::{Localizer, LocalizerServer};
use tonic::{Request, Response, Status, Streaming};

use crate::auth::Principal;
use crate::error::{ApiError, ErrorCode};
use crate::metrics::Metrics;
use crate::service::{Localization, PoseService};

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

    /// The tonic server for this adapter, accepting messages up to `max_message_bytes`.
    pub fn into_server(self, max_message_bytes: usize) -> LocalizerServer<Self> {
        LocalizerServer::new(self)
            .max_decoding_message_size(max_message_bytes)
            .max_encoding_message_size(64 * 1024)
    }

    async fn authenticate<T>(&self, request: &Request<T>) -> Result<Principal, ApiError> {
        let header = request
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        self.service.authenticate(header).await
    }

    async fn localize_one(
        &self,
        caller: &Principal,
        request: pb::LocalizeRequest,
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
        let admission = self.service.admit()?;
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
        let result = async {
            let caller = self.authenticate(&request).await?;
            self.localize_one(&caller, request.into_inner()).await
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
                let result = this.localize_one(&caller, frame).await;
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
