//! `multipart/form-data` (RFC 7578) for the API's uploads, read with axum's own [`Multipart`]
//! (multer) from a body already read under the request's size limit and deadline, with a 4xx
//! error for every malformed input; and [`build`], the form a client sends.

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Request};
use axum::http::request::Parts;
use axum::http::{HeaderMap, header};
use bytes::Bytes;

use crate::error::{ApiError, ErrorCode};

/// One part of a form.
#[derive(Debug, Clone, PartialEq)]
pub struct Part {
    /// The field name (`Content-Disposition: form-data; name="…"`).
    pub name: String,
    /// The file name, when the part is a file.
    pub filename: Option<String>,
    /// The part's `Content-Type`, if given.
    pub content_type: Option<String>,
    /// The content.
    pub data: Bytes,
}

fn bad(message: impl Into<String>) -> ApiError {
    ApiError::new(ErrorCode::InvalidArgument, message)
}

/// Whether the request's media type is `multipart/form-data` (whatever its parameters).
pub fn is_form(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.split(';').next())
        .is_some_and(|essence| essence.trim().eq_ignore_ascii_case("multipart/form-data"))
}

/// 415 unless the request is `multipart/form-data`.
pub fn require_form(headers: &HeaderMap) -> Result<(), ApiError> {
    if is_form(headers) {
        return Ok(());
    }
    let ct = headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or("");
    Err(ApiError::new(
        ErrorCode::UnsupportedMediaType,
        format!("send Content-Type: multipart/form-data (got {ct:?})"),
    ))
}

/// The most parts a form may have (a localize request's images, an image upload's fields): each
/// image of a localize request is a decode and an inference, so the work one request can ask
/// for is bounded.
pub const MAX_PARTS: usize = 32;

/// Splits a form into its parts (at most [`MAX_PARTS`]). `head` is the request's head: its
/// `Content-Type` carries the boundary, and its extensions carry the router's lifted default body
/// limit (the body was read under the API's own limit already).
pub async fn parse(head: Parts, body: Bytes) -> Result<Vec<Part>, ApiError> {
    let request = Request::from_parts(head, Body::from(body));
    let mut form = Multipart::from_request(request, &())
        .await
        .map_err(|e| bad(format!("not a multipart/form-data body: {}", e.body_text())))?;
    let mut parts = Vec::new();
    while let Some(field) = form
        .next_field()
        .await
        .map_err(|e| bad(format!("malformed multipart body: {}", e.body_text())))?
    {
        if parts.len() == MAX_PARTS {
            return Err(bad(format!(
                "a form may have at most {MAX_PARTS} parts (send more images in more requests)"
            )));
        }
        let name = field
            .name()
            .map(str::to_owned)
            .ok_or_else(|| bad("a multipart part has no name"))?;
        let filename = field.file_name().map(str::to_owned);
        let content_type = field.content_type().map(str::to_owned);
        let data = field.bytes().await.map_err(|e| {
            bad(format!(
                "malformed multipart body (part {name:?}): {}",
                e.body_text()
            ))
        })?;
        parts.push(Part {
            name,
            filename,
            content_type,
            data,
        });
    }
    Ok(parts)
}

/// Builds a `multipart/form-data` body (for clients and tests): `(name, filename, bytes)`.
pub fn build(boundary: &str, parts: &[(&str, Option<&str>, &[u8])]) -> Vec<u8> {
    let mut out = Vec::new();
    for (name, filename, data) in parts {
        out.extend_from_slice(format!("--{boundary}\r\n").as_bytes());
        match filename {
            Some(f) => out.extend_from_slice(
                format!("Content-Disposition: form-data; name=\"{name}\"; filename=\"{f}\"\r\nContent-Type: application/octet-stream\r\n\r\n").as_bytes(),
            ),
            None => out.extend_from_slice(
                format!("Content-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes(),
            ),
        }
        out.extend_from_slice(data);
        out.extend_from_slice(b"\r\n");
    }
    out.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn head(content_type: &str) -> Parts {
        let (parts, ()) = Request::builder()
            .header(header::CONTENT_TYPE, content_type)
            .body(())
            .unwrap()
            .into_parts();
        parts
    }

    async fn parse_form(content_type: &str, body: &[u8]) -> Result<Vec<Part>, ApiError> {
        parse(head(content_type), Bytes::copy_from_slice(body)).await
    }

    #[tokio::test]
    async fn a_built_form_parses_back() {
        let body = build(
            "xyz",
            &[
                ("pose", None, br#"{"a":1}"#),
                ("image", Some("a.jpg"), b"\xff\xd8\r\n--xy\r\nbytes"),
            ],
        );
        let parts = parse_form("multipart/form-data; boundary=xyz", &body)
            .await
            .unwrap();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[0].name, "pose");
        assert_eq!(&parts[0].data[..], br#"{"a":1}"#);
        assert_eq!(parts[1].filename.as_deref(), Some("a.jpg"));
        assert_eq!(&parts[1].data[..], b"\xff\xd8\r\n--xy\r\nbytes");
    }

    #[tokio::test]
    async fn a_form_may_have_at_most_max_parts() {
        let image: &[u8] = b"x";
        let parts = |n: usize| vec![("image", Some("a.jpg"), image); n];
        let full = build("xyz", &parts(MAX_PARTS));
        let ct = "multipart/form-data; boundary=xyz";
        assert_eq!(parse_form(ct, &full).await.unwrap().len(), MAX_PARTS);
        let over = build("xyz", &parts(MAX_PARTS + 1));
        let e = parse_form(ct, &over).await.unwrap_err();
        assert_eq!(e.code, ErrorCode::InvalidArgument);
        assert!(e.message.contains("at most 32 parts"), "{}", e.message);
    }

    #[tokio::test]
    async fn a_semicolon_inside_a_quoted_file_name_is_part_of_the_name() {
        let body = build("xyz", &[("image", Some("a;b=c.jpg"), b"bytes")]);
        let parts = parse_form("multipart/form-data; boundary=\"xyz\"", &body)
            .await
            .unwrap();
        assert_eq!(parts[0].name, "image");
        assert_eq!(parts[0].filename.as_deref(), Some("a;b=c.jpg"));
        assert_eq!(&parts[0].data[..], b"bytes");
    }

    #[tokio::test]
    async fn malformed_forms_are_client_errors() {
        for body in [&b"--xyz"[..], b"--xyz\r\nno end", b"garbage"] {
            let e = parse_form("multipart/form-data; boundary=xyz", body)
                .await
                .unwrap_err();
            assert_eq!(e.code, ErrorCode::InvalidArgument, "{body:?}");
        }
        let e = parse_form("multipart/form-data", b"--xyz--\r\n")
            .await
            .unwrap_err();
        assert_eq!(e.code, ErrorCode::InvalidArgument);
        let mut headers = HeaderMap::new();
        headers.insert(header::CONTENT_TYPE, "application/json".parse().unwrap());
        assert_eq!(
            require_form(&headers).unwrap_err().code,
            ErrorCode::UnsupportedMediaType
        );
        headers.insert(
            header::CONTENT_TYPE,
            "Multipart/Form-Data; boundary=ab".parse().unwrap(),
        );
        assert!(require_form(&headers).is_ok());
    }
}
