//! A small `multipart/form-data` reader (RFC 7578) over a body already read under the size limit:
//! enough for the API's uploads (named fields, optional file names), with a 4xx error for every
//! malformed input.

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

/// The boundary of a `multipart/form-data` content type, or 415 when it is another type.
pub fn boundary(content_type: &str) -> Result<String, ApiError> {
    let mut params = content_type.split(';');
    let essence = params.next().unwrap_or("").trim();
    if !essence.eq_ignore_ascii_case("multipart/form-data") {
        return Err(ApiError::new(
            ErrorCode::UnsupportedMediaType,
            format!("send Content-Type: multipart/form-data (got {content_type:?})"),
        ));
    }
    for p in params {
        if let Some((k, v)) = p.split_once('=')
            && k.trim().eq_ignore_ascii_case("boundary")
        {
            let v = v.trim().trim_matches('"');
            if !v.is_empty() && v.len() <= 200 {
                return Ok(v.to_owned());
            }
        }
    }
    Err(bad("multipart/form-data without a boundary parameter"))
}

fn find(haystack: &[u8], needle: &[u8], from: usize) -> Option<usize> {
    if needle.is_empty() || haystack.len() < needle.len() {
        return None;
    }
    (from..=haystack.len() - needle.len()).find(|&i| &haystack[i..i + needle.len()] == needle)
}

/// A quoted or bare parameter of a `Content-Disposition` value.
fn disposition_param(value: &str, key: &str) -> Option<String> {
    for p in value.split(';').skip(1) {
        let (k, v) = p.split_once('=')?;
        if k.trim().eq_ignore_ascii_case(key) {
            return Some(v.trim().trim_matches('"').to_owned());
        }
    }
    None
}

/// Splits `body` into its parts.
pub fn parse(body: &Bytes, boundary: &str) -> Result<Vec<Part>, ApiError> {
    let delimiter = format!("--{boundary}");
    let d = delimiter.as_bytes();
    let mut pos = find(body, d, 0).ok_or_else(|| bad("multipart body without its boundary"))?;
    let mut parts = Vec::new();
    loop {
        pos += d.len();
        if body[pos..].starts_with(b"--") {
            return Ok(parts);
        }
        if !body[pos..].starts_with(b"\r\n") {
            return Err(bad("malformed multipart body (no CRLF after a boundary)"));
        }
        pos += 2;
        let head_end = find(body, b"\r\n\r\n", pos)
            .ok_or_else(|| bad("malformed multipart body (part headers never end)"))?;
        let head = std::str::from_utf8(&body[pos..head_end])
            .map_err(|_| bad("multipart part headers are not UTF-8"))?;
        let mut name = None;
        let mut filename = None;
        let mut content_type = None;
        for line in head.split("\r\n") {
            let Some((k, v)) = line.split_once(':') else {
                continue;
            };
            if k.trim().eq_ignore_ascii_case("content-disposition") {
                name = disposition_param(v, "name");
                filename = disposition_param(v, "filename");
            } else if k.trim().eq_ignore_ascii_case("content-type") {
                content_type = Some(v.trim().to_owned());
            }
        }
        let data_start = head_end + 4;
        let closing = format!("\r\n{delimiter}");
        let data_end = find(body, closing.as_bytes(), data_start)
            .ok_or_else(|| bad("malformed multipart body (a part never ends)"))?;
        parts.push(Part {
            name: name.ok_or_else(|| bad("a multipart part has no name"))?,
            filename,
            content_type,
            data: body.slice(data_start..data_end),
        });
        pos = data_end + 2;
    }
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

    #[test]
    fn a_built_form_parses_back() {
        let body = build(
            "xyz",
            &[
                ("pose", None, br#"{"a":1}"#),
                ("image", Some("a.jpg"), b"\xff\xd8\r\n--xy\r\nbytes"),
            ],
        );
        let parts = parse(&Bytes::from(body), "xyz").unwrap();
        assert_eq!(parts.len(), 2);
        assert_eq!(parts[0].name, "pose");
        assert_eq!(&parts[0].data[..], br#"{"a":1}"#);
        assert_eq!(parts[1].filename.as_deref(), Some("a.jpg"));
        assert_eq!(&parts[1].data[..], b"\xff\xd8\r\n--xy\r\nbytes");
    }

    #[test]
    fn malformed_forms_are_client_errors() {
        for body in [&b""[..], b"--xyz", b"--xyz\r\nno end", b"garbage"] {
            let e = parse(&Bytes::copy_from_slice(body), "xyz").unwrap_err();
            assert_eq!(e.code, ErrorCode::InvalidArgument, "{body:?}");
        }
        assert_eq!(
            boundary("application/json").unwrap_err().code,
            ErrorCode::UnsupportedMediaType
        );
        assert_eq!(
            boundary("multipart/form-data; boundary=\"ab\"").unwrap(),
            "ab"
        );
    }
}
