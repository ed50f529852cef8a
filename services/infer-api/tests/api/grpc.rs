//! The gRPC API: unary and streaming localization, bad input, health and reflection.

use squeezepose_infer_api::Localization;
use squeezepose_proto::v1::{LocalizeRequest, localize_stream_response};
use squeezepose_store::keys::Role;
use tonic::Request;

use crate::helpers::{
    Db, both_backends, engine_prediction, jpeg, jpeg_header_only, model_file, spawn_app,
    spawn_app_with,
};

both_backends!(
    grpc_localize_and_stream_answer_what_http_answers,
    bad_grpc_input_answers_client_codes_and_the_server_keeps_serving,
    the_grpc_health_and_reflection_services_list_the_localizer,
    a_grpc_call_beyond_capacity_is_refused_before_its_message_is_read,
);

fn authorized<T>(message: T, key: &str) -> Request<T> {
    let mut r = Request::new(message);
    r.metadata_mut()
        .insert("authorization", format!("Bearer {key}").parse().unwrap());
    r
}

async fn grpc_localize_and_stream_answer_what_http_answers(db: Db) {
    let app = spawn_app(db).await;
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

async fn bad_grpc_input_answers_client_codes_and_the_server_keeps_serving(db: Db) {
    let app = spawn_app_with(db, |c| c.max_body_bytes = 64 * 1024).await;
    let env = app.create_environment("yard", None).await;
    app.register_model(&env, &model_file(4), true).await;
    app.create_environment("bare", None).await;
    let key = app.key(Role::Reader, None).await;
    let other = app.create_environment("other", None).await;
    let key_of_other = app.key(Role::Reader, Some(other.id)).await;
    let mut client = app.grpc_client().await;
    let good = LocalizeRequest {
        environment: "yard".into(),
        image: jpeg(64, 48, 1),
        content_type: String::new(),
        frame_id: 9,
    };
    let with = |f: &dyn Fn(&mut LocalizeRequest)| {
        let mut r = good.clone();
        f(&mut r);
        r
    };
    let cases: Vec<(&str, LocalizeRequest, &str, tonic::Code)> = vec![
        (
            "empty image",
            with(&|r| r.image.clear()),
            &key,
            tonic::Code::InvalidArgument,
        ),
        (
            "garbage",
            with(&|r| r.image = b"garbage".to_vec()),
            &key,
            tonic::Code::InvalidArgument,
        ),
        (
            "wrong content type",
            with(&|r| r.content_type = "text/plain".into()),
            &key,
            tonic::Code::InvalidArgument,
        ),
        (
            "over the pixel limit",
            with(&|r| r.image = jpeg_header_only(20_000, 10_000)),
            &key,
            tonic::Code::OutOfRange,
        ),
        (
            "unknown environment",
            with(&|r| r.environment = "nowhere".into()),
            &key,
            tonic::Code::NotFound,
        ),
        (
            "no active model",
            with(&|r| r.environment = "bare".into()),
            &key,
            tonic::Code::FailedPrecondition,
        ),
        (
            // As for an environment that does not exist: no name oracle.
            "key of another environment",
            good.clone(),
            &key_of_other,
            tonic::Code::NotFound,
        ),
        (
            "bad key",
            good.clone(),
            "sp_0123456789ab_wrong",
            tonic::Code::Unauthenticated,
        ),
    ];
    for (what, request, k, code) in cases {
        let status = client.localize(authorized(request, k)).await.unwrap_err();
        assert_eq!(status.code(), code, "{what}: {status:?}");
        assert!(!status.message().is_empty(), "{what}");
        let answer = client.localize(authorized(good.clone(), &key)).await;
        assert_eq!(answer.unwrap().into_inner().frame_id, 9, "after {what}");
    }
    // Over the message size limit: refused by the transport with a client code.
    let big = with(&|r| r.image = vec![0xFF; 100 * 1024]);
    let status = client.localize(authorized(big, &key)).await.unwrap_err();
    assert!(
        matches!(
            status.code(),
            tonic::Code::OutOfRange | tonic::Code::ResourceExhausted
        ),
        "{status:?}"
    );
    assert!(
        client
            .localize(authorized(good.clone(), &key))
            .await
            .is_ok()
    );
    // A stream without a key is refused at once.
    let status = client
        .localize_stream(Request::new(tokio_stream::iter(vec![good.clone()])))
        .await
        .unwrap_err();
    assert_eq!(status.code(), tonic::Code::Unauthenticated);
    app.stop().await;
}

async fn the_grpc_health_and_reflection_services_list_the_localizer(db: Db) {
    let app = spawn_app(db).await;
    let channel = tonic::transport::Channel::from_shared(app.grpc.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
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
    use tonic_reflection::pb::v1::ServerReflectionRequest;
    use tonic_reflection::pb::v1::server_reflection_client::ServerReflectionClient;
    use tonic_reflection::pb::v1::server_reflection_request::MessageRequest;
    use tonic_reflection::pb::v1::server_reflection_response::MessageResponse;
    let mut reflection = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut answers = reflection
        .server_reflection_info(tokio_stream::iter(vec![request]))
        .await
        .unwrap()
        .into_inner();
    let answer = answers.message().await.unwrap().expect("one answer");
    let Some(MessageResponse::ListServicesResponse(list)) = answer.message_response else {
        panic!("{answer:?}");
    };
    let names: Vec<&str> = list.service.iter().map(|s| s.name.as_str()).collect();
    assert!(
        names.contains(&squeezepose_proto::LOCALIZER_SERVICE),
        "{names:?}"
    );
    assert!(names.contains(&"grpc.health.v1.Health"), "{names:?}");
    app.stop().await;
}

/// The code a unary call with `request` gets (it must fail).
async fn failing_code(
    app: &crate::helpers::TestApp,
    request: &LocalizeRequest,
    key: &str,
) -> tonic::Code {
    let mut client = app.grpc_client().await;
    client
        .localize(authorized(request.clone(), key))
        .await
        .expect_err("the call must fail")
        .code()
}

async fn a_grpc_call_beyond_capacity_is_refused_before_its_message_is_read(db: Db) {
    use tokio::io::AsyncWriteExt;
    let app = spawn_app_with(db, |c| {
        c.max_in_flight = 1;
        c.max_body_bytes = 1 << 20;
    })
    .await;
    let env = app.create_environment("yard", None).await;
    app.register_model(&env, &model_file(4), true).await;
    let key = app.key(Role::Reader, None).await;
    // A message over the limit: with a free slot the decoder reads it and refuses it…
    let oversized = LocalizeRequest {
        environment: "yard".into(),
        image: vec![0xAB; 2 << 20],
        content_type: "image/jpeg".into(),
        frame_id: 0,
    };
    assert_eq!(
        failing_code(&app, &oversized, &key).await,
        tonic::Code::OutOfRange
    );
    // …with the one slot held (an HTTP localize whose upload never finishes), the same call is
    // answered from its headers: overloaded, not "too large", so its message was never decoded.
    let addr = app.http.trim_start_matches("http://").to_owned();
    let mut stalled = tokio::net::TcpStream::connect(&addr).await.unwrap();
    stalled
        .write_all(
            format!(
                "POST /v1/environments/yard/localize HTTP/1.1\r\nHost: x\r\n\
                 Authorization: Bearer {key}\r\nContent-Type: image/jpeg\r\n\
                 Content-Length: 100000\r\n\r\nab"
            )
            .as_bytes(),
        )
        .await
        .unwrap();
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        let code = failing_code(&app, &oversized, &key).await;
        if code == tonic::Code::ResourceExhausted {
            break;
        }
        assert_eq!(code, tonic::Code::OutOfRange);
        assert!(
            std::time::Instant::now() < deadline,
            "the stalled upload never took the slot"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
    // Once the upload goes away, the slot is free again.
    drop(stalled);
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    while failing_code(&app, &oversized, &key).await != tonic::Code::OutOfRange {
        assert!(
            std::time::Instant::now() < deadline,
            "the slot was never given back"
        );
        tokio::time::sleep(std::time::Duration::from_millis(50)).await;
    }
}
