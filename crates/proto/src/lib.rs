//! `squeezepose-proto`: the gRPC API of squeezepose (`squeezepose.v1.Localizer`, DESIGN §8),
//! generated from `proto/squeezepose/v1/localizer.proto` at build time by protox (pure Rust, no
//! system `protoc`) and tonic.
//!
//! - [`v1`]: the messages, [`v1::localizer_server`] (implement [`v1::localizer_server::Localizer`])
//!   and [`v1::localizer_client`].
//! - [`FILE_DESCRIPTOR_SET`]: the encoded descriptors, for `tonic-reflection`.

/// `squeezepose.v1`: messages, server and client.
#[allow(missing_docs, unreachable_pub, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("squeezepose.v1");
}

/// The encoded `FileDescriptorSet` of every proto in this crate, for gRPC reflection.
pub const FILE_DESCRIPTOR_SET: &[u8] =
    include_bytes!(concat!(env!("OUT_DIR"), "/squeezepose_descriptor.bin"));

/// The fully qualified name of the localization service.
pub const LOCALIZER_SERVICE: &str = "squeezepose.v1.Localizer";

#[cfg(test)]
mod tests {
    use prost::Message;

    #[test]
    fn the_descriptor_set_names_the_localizer_service() {
        let fds = prost::bytes::Bytes::from_static(super::FILE_DESCRIPTOR_SET);
        // Decode with prost's well-known FileDescriptorSet layout: field 1 = repeated file.
        #[derive(Clone, PartialEq, prost::Message)]
        struct Fds {
            #[prost(message, repeated, tag = "1")]
            file: Vec<Fd>,
        }
        #[derive(Clone, PartialEq, prost::Message)]
        struct Fd {
            #[prost(string, optional, tag = "2")]
            package: Option<String>,
            #[prost(message, repeated, tag = "6")]
            service: Vec<Svc>,
        }
        #[derive(Clone, PartialEq, prost::Message)]
        struct Svc {
            #[prost(string, optional, tag = "1")]
            name: Option<String>,
        }
        let set = Fds::decode(fds).expect("descriptor set decodes");
        let file = set
            .file
            .iter()
            .find(|f| f.package.as_deref() == Some("squeezepose.v1"))
            .expect("squeezepose.v1 file");
        assert_eq!(file.service.len(), 1);
        assert_eq!(file.service[0].name.as_deref(), Some("Localizer"));
    }

    #[test]
    fn a_stream_answer_round_trips_through_the_wire_format() {
        use super::v1::{LocalizeError, LocalizeStreamResponse, localize_stream_response::Result};
        let msg = LocalizeStreamResponse {
            frame_id: 7,
            result: Some(Result::Error(LocalizeError {
                code: "invalid_image".into(),
                message: "truncated".into(),
            })),
        };
        let back = LocalizeStreamResponse::decode(msg.encode_to_vec().as_slice()).unwrap();
        assert_eq!(back, msg);
    }
}
