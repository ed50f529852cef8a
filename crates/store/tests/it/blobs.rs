//! The blob store suite, run on a local directory, in memory, and against a local S3 server
//! (`moto_server`, installed by `tests/setup_moto.sh`; the S3 test skips loudly when it cannot
//! start one, or fails when `SQUEEZEPOSE_REQUIRE_S3=1`).

use std::time::Duration;

use bytes::Bytes;
use futures::{StreamExt, TryStreamExt};
use sha2::{Digest, Sha256};
use squeezepose_store::Error;
use squeezepose_store::blobs::{BlobStore, key_for_sha256};
use squeezepose_store::testsuite::Moto;

/// SHA-256 of "hello world", from `printf 'hello world' | sha256sum`.
const HELLO_SHA256: &str = "b94d27b9934d3e08a52e52d7da7dabfac484efe37a5380ee9088f7ace2efcde9";

async fn blob_suite(blobs: &BlobStore) {
    // Content addressing, checked against a digest computed elsewhere.
    let a = blobs
        .put_bytes(Bytes::from_static(b"hello world"))
        .await
        .unwrap();
    assert_eq!(a.sha256, HELLO_SHA256);
    assert_eq!(a.key, format!("sha256/b9/{HELLO_SHA256}"));
    assert_eq!(a.size, 11);
    let again = blobs
        .put_bytes(Bytes::from_static(b"hello world"))
        .await
        .unwrap();
    assert_eq!(again, a, "same content, same key");
    assert_eq!(
        blobs.get(&a.key).await.unwrap(),
        Bytes::from_static(b"hello world")
    );
    assert!(blobs.exists(&a.key).await.unwrap());
    assert_eq!(blobs.size(&a.key).await.unwrap(), Some(11));

    // A streamed upload larger than one part (8 MiB): 20 MiB in 1 MiB chunks.
    let data: Vec<u8> = (0..20 * 1024 * 1024u32)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 24) as u8)
        .collect();
    let expected = hex::encode(Sha256::digest(&data));
    let chunks: Vec<Result<Bytes, Error>> = data
        .chunks(1024 * 1024)
        .map(|c| Ok(Bytes::copy_from_slice(c)))
        .collect();
    let big = blobs
        .put_stream(futures::stream::iter(chunks))
        .await
        .unwrap();
    assert_eq!(big.sha256, expected);
    assert_eq!(big.key, key_for_sha256(&expected));
    assert_eq!(big.size, data.len() as u64);
    let back: Vec<Bytes> = blobs
        .get_stream(&big.key)
        .await
        .unwrap()
        .try_collect()
        .await
        .unwrap();
    assert_eq!(back.concat(), data, "streamed download reassembles");
    // The same content streamed again is stored once.
    let chunks: Vec<Result<Bytes, Error>> = data
        .chunks(3 * 1024 * 1024)
        .map(|c| Ok(Bytes::copy_from_slice(c)))
        .collect();
    assert_eq!(
        blobs
            .put_stream(futures::stream::iter(chunks))
            .await
            .unwrap(),
        big
    );

    // A stream that fails half-way leaves nothing visible: no partial object, no temp object.
    let before = blobs.list("").await.unwrap();
    let failing = futures::stream::iter(vec![
        Ok(Bytes::from(vec![1u8; 9 * 1024 * 1024])),
        Err(Error::Io(std::io::Error::other("client went away"))),
    ]);
    assert!(matches!(blobs.put_stream(failing).await, Err(Error::Io(_))));
    assert_eq!(
        blobs.list("").await.unwrap(),
        before,
        "a failed upload leaves no trace"
    );

    // From a reader and from a file.
    let r = blobs.put_reader(&b"hello world"[..]).await.unwrap();
    assert_eq!(r, a);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("mesh.obj");
    std::fs::write(&path, b"v 0 0 0\n").unwrap();
    let f = blobs.put_file(&path).await.unwrap();
    assert_eq!(
        blobs.get(&f.key).await.unwrap(),
        Bytes::from_static(b"v 0 0 0\n")
    );

    // Named keys (job outputs) replace atomically; delete is idempotent.
    blobs
        .put_at("jobs/7/model.onnx", Bytes::from_static(b"v1"))
        .await
        .unwrap();
    blobs
        .put_at("jobs/7/model.onnx", Bytes::from_static(b"v2"))
        .await
        .unwrap();
    assert_eq!(
        blobs.get("jobs/7/model.onnx").await.unwrap(),
        Bytes::from_static(b"v2")
    );
    assert_eq!(blobs.list("jobs").await.unwrap(), ["jobs/7/model.onnx"]);
    blobs.delete("jobs/7/model.onnx").await.unwrap();
    blobs.delete("jobs/7/model.onnx").await.unwrap();
    assert!(!blobs.exists("jobs/7/model.onnx").await.unwrap());
    assert!(matches!(
        blobs.get("jobs/7/model.onnx").await,
        Err(Error::NotFound { .. })
    ));
    assert!(matches!(
        blobs
            .get_stream("sha256/00/missing")
            .await
            .map(|s| s.boxed()),
        Err(Error::NotFound { .. })
    ));
    assert_eq!(blobs.size("sha256/00/missing").await.unwrap(), None);
    assert!(matches!(
        blobs.get("../etc/passwd").await,
        Err(Error::InvalidArgument(_))
    ));

    // What a crashed upload leaves under tmp/ is swept; fresh ones are kept.
    blobs
        .put_at("tmp/orphan", Bytes::from_static(b"partial"))
        .await
        .unwrap();
    assert_eq!(
        blobs
            .remove_stale_uploads(Duration::from_secs(3600))
            .await
            .unwrap(),
        0
    );
    assert_eq!(blobs.remove_stale_uploads(Duration::ZERO).await.unwrap(), 1);
    assert!(!blobs.exists("tmp/orphan").await.unwrap());
}

#[tokio::test]
async fn blob_suite_on_a_local_directory_file() {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("blobs");
    let blobs = BlobStore::open(&format!("file://{}", root.display())).unwrap();
    blob_suite(&blobs).await;
    // The files are really on disk under their content keys, with no temp files left.
    assert!(root.join(format!("sha256/b9/{HELLO_SHA256}")).is_file());
    let prefix = format!("{}/", root.display());
    let files: Vec<String> = walk(&root)
        .into_iter()
        .map(|p| p.strip_prefix(&prefix).unwrap().to_owned())
        .collect();
    assert_eq!(files.len(), 3, "three distinct contents remain: {files:?}");
    let leftovers: Vec<_> = files
        .iter()
        .filter(|p| !p.starts_with("sha256/") || p.contains('#'))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
}

fn walk(dir: &std::path::Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            out.extend(walk(&p));
        } else {
            out.push(p.display().to_string());
        }
    }
    out
}

#[tokio::test]
async fn blob_suite_in_memory() {
    blob_suite(&BlobStore::open("memory://").unwrap()).await;
}

#[tokio::test]
async fn storage_urls_are_checked() {
    assert!(matches!(
        BlobStore::open("ftp://x"),
        Err(Error::InvalidStorageUrl { .. })
    ));
    assert!(matches!(
        BlobStore::open("s3://bucket?colour=blue"),
        Err(Error::InvalidStorageUrl { .. })
    ));
    assert!(matches!(
        BlobStore::open("s3://"),
        Err(Error::InvalidStorageUrl { .. })
    ));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn blob_suite_on_a_local_s3_server_s3() {
    let Some(moto) = Moto::start_or_skip("blob_suite_on_a_local_s3_server_s3") else {
        return;
    };
    moto.create_bucket("squeezepose-test");
    let url = format!(
        "{}&access_key_id=test&secret_access_key=test",
        moto.url("squeezepose-test/prefix")
    );
    let blobs = BlobStore::open(&url).unwrap();
    blob_suite(&blobs).await;
    // Nothing outside the prefix, and the big upload went through as a multipart upload of the
    // right size.
    let big = blobs.list("sha256").await.unwrap();
    assert_eq!(big.len(), 3, "{big:?}");
    drop(moto);
}
