//! The gRPC API: unary and streaming localization, health and reflection.

use squeezepose_infer_api::Localization;
use squeezepose_proto::v1::{LocalizeRequest, localize_stream_response};
use squeezepose_store::keys::Role;
use tonic::Request;

use crate::helpers::{engine_prediction, jpeg, model_file, spawn_app};

fn authorized<T>(message: T, key: &str) -> Request<T> {
    let mut r = Request::new(message);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {key}").parse().unwrap());
    r
}

#[tokio::test]
async fn grpc_localize_and_stream_answer_what_http_answers() {
    let app = spawn_app().await;
    let env = app.create_environment("yard", None).await;
    let onnx = model_file(4);
    app.register_model(&env, &onnx, true).await;
    let key = app.key(Role::Reader, None).await;
    let image = jpeg(150, 100, 7);
    let http: Localization = app
        .localize("yard", Some(&key), Some("image/jpeg"), image.clone())
        .await
        .json()
        .await
        .unwrap();
    let (p, q) = engine_prediction(&onnx, &image);
    let mut client = app.grpc_client().await;

    let request = LocalizeRequest {
        environment: "yard".into(),
        image: image.clone(),
        content_type: "image/jpeg".into(),
        frame_id: 0,
    };
    let answer = client
        .localize(authorized(request.clone(), &key))
        .await
        .unwrap()
        .into_inner();
    let pose = answer.pose.unwrap();
    let (pos, ori) = (pose.position.unwrap(), pose.orientation.unwrap());
    assert_eq!(
        [pos.x, pos.y, pos.z],
        [
            http.pose.position.x,
            http.pose.position.y,
            http.pose.position.z
        ]
    );
    assert_eq!(
        [ori.w, ori.x, ori.y, ori.z],
        [
            http.pose.orientation.w,
            http.pose.orientation.x,
            http.pose.orientation.y,
            http.pose.orientation.z
        ]
    );
    assert!((pos.x - p[0]).abs() < 1e-6 && (ori.w - q[0]).abs() < 1e-6);
    assert_eq!(answer.model_version, http.model_version);
    assert_eq!(answer.environment, "yard");

    // Unauthenticated and unknown environment map to their gRPC codes.
    let status = client
        .localize(Request::new(request.clone()))
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::Unauthenticated);
    let mut unknown = request.clone();
    unknown.environment = "nowhere".into();
    let status = client
        .localize(authorized(unknown, &key))
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::NotFound);

    // A stream: frames answered in order, a bad frame answers its error and the stream goes on.
    let frames: Vec<LocalizeRequest> = (0..5u64)
        .map(|i| LocalizeRequest {
            frame_id: i,
            image: if i == 2 {
                b"garbage".to_vec()
            } else {
                image.clone()
            },
            ..request.clone()
        })
        .collect();
    let outbound = tokio_stream::iter(frames);
    let mut inbound = client
        .localize_stream(authorized(outbound, &key))
        .await
        .unwrap()
        .into_inner();
    let mut answers = Vec::new();
    while let Some(msg) = inbound.message().await.unwrap() {
        answers.push(msg);
    }
    assert_eq!(answers.len(), 5);
    for (i, a) in answers.iter().enumerate() {
        assert_eq!(a.frame_id, i as u64);
        match (i, a.result.as_ref().unwrap()) {
            (2, localize_stream_response::Result::Error(e)) => assert_eq!(e.code, "invalid_image"),
            (2, other) => panic!("frame 2 should fail: {other:?}"),
            (_, localize_stream_response::Result::Pose(r)) => {
                assert_eq!(
                    r.pose.as_ref().unwrap().position.unwrap().x,
                    http.pose.position.x
                );
                assert_eq!(r.frame_id, i as u64);
            }
            (_, other) => panic!("frame {i} failed: {other:?}"),
        }
    }
    app.stop().await;
}

#[tokio::test]
async fn the_grpc_health_service_reports_the_localizer_serving() {
    let app = spawn_app().await;
    let channel = tonic::transport::Channel::from_shared(app.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let r = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: squeezepose_proto::LOCALIZER_SERVICE.into(),
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        r.status,
        tonic_health::pb::health_check_response::ServingStatus::Serving as i32
    );
    app.stop().await;
}
