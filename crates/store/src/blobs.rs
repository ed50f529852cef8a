//! The blob store for images, meshes, models and reports, through `object_store`.
//!
//! - `file://DIR` (or a bare path): a local directory, the default (`file://squeezepose-data/blobs`).
//! - `s3://BUCKET[/PREFIX]?endpoint=URL&region=R&allow_http=true`: any S3-compatible store;
//!   credentials come from the usual `AWS_*` environment variables (or `access_key_id` /
//!   `secret_access_key` query parameters, for tests).
//! - `memory://`: in-process, for tests.
//!
//! Uploads are content-addressed: the key is `sha256/<first two hex digits>/<hex digest>` of the
//! bytes, so the same content is stored once. Every write is atomic: a reader sees the whole
//! object or none (temp file + rename locally, single PUT or completed multipart upload on S3).
//! Streaming uploads are hashed on the way through and written in parts, so memory stays bounded
//! by a few parts whatever the size.

use std::sync::Arc;

use bytes::Bytes;
use futures::stream::BoxStream;
use futures::{Stream, StreamExt, TryStreamExt};
use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use object_store::memory::InMemory;
use object_store::path::Path;
use object_store::prefix::PrefixStore;
use object_store::{ObjectStore, PutPayload, WriteMultipart};
use rand::RngCore;
use sha2::{Digest, Sha256};
use tokio::io::AsyncRead;

use crate::error::{Error, Result};

/// Size of one part of a streaming upload (S3 wants at least 5 MiB per part but the last).
const PART_SIZE: usize = 8 * 1024 * 1024;
/// Parts in flight at once during a streaming upload.
const PARTS_IN_FLIGHT: usize = 2;

/// A stored blob's address and facts.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize)]
pub struct StoredBlob {
    /// The key to fetch it with (`sha256/ab/ab…`).
    pub key: String,
    /// Hex SHA-256 of the content.
    pub sha256: String,
    /// Size in bytes.
    pub size: u64,
}

/// A blob store; cheap to clone.
#[derive(Debug, Clone)]
pub struct BlobStore {
    inner: Arc<dyn ObjectStore>,
    url: String,
}

fn invalid(url: &str, reason: impl Into<String>) -> Error {
    Error::InvalidStorageUrl {
        url: url.to_owned(),
        reason: reason.into(),
    }
}

/// The content-addressed key `bytes` are stored under (what [`BlobStore::put_bytes`] answers).
pub fn key_of(bytes: &[u8]) -> String {
    key_for_sha256(&hex::encode(Sha256::digest(bytes)))
}

/// The content-addressed key of a digest.
pub fn key_for_sha256(hex: &str) -> String {
    format!("sha256/{}/{hex}", &hex[..2])
}

fn parse_key(key: &str) -> Result<Path> {
    Path::parse(key).map_err(|e| Error::InvalidArgument(format!("blob key {key:?}: {e}")))
}

fn temp_key() -> Path {
    let mut b = [0u8; 16];
    rand::rng().fill_bytes(&mut b);
    Path::from(format!("tmp/{}", hex::encode(b)))
}

impl BlobStore {
    /// Opens the blob store a URL names (see the module docs); a local directory is created
    /// when missing.
    pub fn open(url: &str) -> Result<Self> {
        let inner: Arc<dyn ObjectStore> = if url.starts_with("s3://") {
            let parsed = url::Url::parse(url).map_err(|e| invalid(url, e.to_string()))?;
            let bucket = parsed
                .host_str()
                .filter(|b| !b.is_empty())
                .ok_or_else(|| invalid(url, "no bucket"))?;
            let mut b = AmazonS3Builder::from_env().with_bucket_name(bucket);
            for (k, v) in parsed.query_pairs() {
                b = match k.as_ref() {
                    "endpoint" => b.with_endpoint(v.as_ref()),
                    "region" => b.with_region(v.as_ref()),
                    "allow_http" => b.with_allow_http(v == "true" || v == "1"),
                    "access_key_id" => b.with_access_key_id(v.as_ref()),
                    "secret_access_key" => b.with_secret_access_key(v.as_ref()),
                    "virtual_hosted_style" => {
                        b.with_virtual_hosted_style_request(v == "true" || v == "1")
                    }
                    other => return Err(invalid(url, format!("unknown parameter {other:?}"))),
                };
            }
            let s3 = b.build().map_err(|e| invalid(url, e.to_string()))?;
            let prefix = parsed.path().trim_matches('/');
            if prefix.is_empty() {
                Arc::new(s3)
            } else {
                Arc::new(PrefixStore::new(s3, prefix))
            }
        } else if url == "memory://" {
            Arc::new(InMemory::new())
        } else {
            let dir = url.strip_prefix("file://").unwrap_or(url);
            if dir.is_empty() || dir.contains("://") {
                return Err(invalid(
                    url,
                    "expected file://DIR, s3://BUCKET or memory://",
                ));
            }
            std::fs::create_dir_all(dir)?;
            Arc::new(LocalFileSystem::new_with_prefix(dir)?.with_automatic_cleanup(true))
        };
        Ok(Self {
            inner,
            url: url.to_owned(),
        })
    }

    /// Wraps any `object_store` implementation.
    pub fn from_object_store(inner: Arc<dyn ObjectStore>, label: &str) -> Self {
        Self {
            inner,
            url: label.to_owned(),
        }
    }

    /// The URL it was opened from (may hold credentials for S3: do not log).
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Stores bytes under their SHA-256 (one atomic PUT).
    pub async fn put_bytes(&self, data: Bytes) -> Result<StoredBlob> {
        let sha256 = hex::encode(Sha256::digest(&data));
        let key = key_for_sha256(&sha256);
        let size = data.len() as u64;
        let path = Path::from(key.as_str());
        if !self.exists_path(&path).await? {
            self.inner.put(&path, PutPayload::from(data)).await?;
        }
        Ok(StoredBlob { key, sha256, size })
    }

    /// Stores a stream of chunks under its SHA-256, in parts: the content is hashed on the way
    /// into a temporary object, which is then renamed to its content key (or dropped when that
    /// content is already stored). On error nothing is left visible.
    pub async fn put_stream<S, E>(&self, stream: S) -> Result<StoredBlob>
    where
        S: Stream<Item = std::result::Result<Bytes, E>> + Send,
        E: Into<Error>,
    {
        let tmp = temp_key();
        let upload = self.inner.put_multipart(&tmp).await?;
        let mut writer = WriteMultipart::new_with_chunk_size(upload, PART_SIZE);
        let mut hasher = Sha256::new();
        let mut size = 0u64;
        let mut stream = std::pin::pin!(stream);
        while let Some(chunk) = stream.next().await {
            let chunk = match chunk {
                Ok(c) => c,
                Err(e) => {
                    let _ = writer.abort().await;
                    return Err(e.into());
                }
            };
            if let Err(e) = writer.wait_for_capacity(PARTS_IN_FLIGHT).await {
                let _ = writer.abort().await;
                return Err(e.into());
            }
            hasher.update(&chunk);
            size += chunk.len() as u64;
            writer.put(chunk);
        }
        writer.finish().await?;
        let sha256 = hex::encode(hasher.finalize());
        let key = key_for_sha256(&sha256);
        let path = Path::from(key.as_str());
        if self.exists_path(&path).await? {
            self.inner.delete(&tmp).await?;
        } else {
            self.inner.rename(&tmp, &path).await?;
        }
        Ok(StoredBlob { key, sha256, size })
    }

    /// Stores whatever an async reader yields (a request body, a file), streaming.
    pub async fn put_reader<R: AsyncRead + Send + Unpin>(&self, reader: R) -> Result<StoredBlob> {
        let stream = tokio_util::io::ReaderStream::with_capacity(reader, 1024 * 1024);
        self.put_stream(stream.map_err(Error::from)).await
    }

    /// Stores a local file, streaming.
    pub async fn put_file(&self, path: &std::path::Path) -> Result<StoredBlob> {
        let f = tokio::fs::File::open(path).await?;
        self.put_reader(f).await
    }

    /// Stores bytes under a chosen key (job outputs keyed by job id, reports), atomically,
    /// replacing what was there. A re-run writing the same key leaves one object.
    pub async fn put_at(&self, key: &str, data: Bytes) -> Result<()> {
        self.inner
            .put(&parse_key(key)?, PutPayload::from(data))
            .await?;
        Ok(())
    }

    /// The whole content of a blob; [`Error::NotFound`] when there is none.
    pub async fn get(&self, key: &str) -> Result<Bytes> {
        match self.inner.get(&parse_key(key)?).await {
            Ok(r) => Ok(r.bytes().await?),
            Err(object_store::Error::NotFound { .. }) => Err(Error::NotFound {
                what: "blob",
                id: key.to_owned(),
            }),
            Err(e) => Err(e.into()),
        }
    }

    /// A blob's content as a stream of chunks (for large downloads).
    pub async fn get_stream(&self, key: &str) -> Result<BoxStream<'static, Result<Bytes>>> {
        match self.inner.get(&parse_key(key)?).await {
            Ok(r) => Ok(r.into_stream().map_err(Error::from).boxed()),
            Err(object_store::Error::NotFound { .. }) => Err(Error::NotFound {
                what: "blob",
                id: key.to_owned(),
            }),
            Err(e) => Err(e.into()),
        }
    }

    /// Whether a blob exists.
    pub async fn exists(&self, key: &str) -> Result<bool> {
        self.exists_path(&parse_key(key)?).await
    }

    /// A blob's size, if it exists.
    pub async fn size(&self, key: &str) -> Result<Option<u64>> {
        match self.inner.head(&parse_key(key)?).await {
            Ok(meta) => Ok(Some(meta.size)),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(e.into()),
        }
    }

    async fn exists_path(&self, path: &Path) -> Result<bool> {
        match self.inner.head(path).await {
            Ok(_) => Ok(true),
            Err(object_store::Error::NotFound { .. }) => Ok(false),
            Err(e) => Err(e.into()),
        }
    }

    /// Deletes a blob; deleting a missing blob is not an error.
    pub async fn delete(&self, key: &str) -> Result<()> {
        match self.inner.delete(&parse_key(key)?).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(e.into()),
        }
    }

    /// Deletes temporary upload objects (`tmp/…`) older than `older_than`: what a process that
    /// died in the middle of a streaming upload leaves behind. Answers how many were removed.
    pub async fn remove_stale_uploads(&self, older_than: std::time::Duration) -> Result<usize> {
        use crate::clock::{Clock, SystemClock};
        let cutoff =
            SystemClock.now_ms() - i64::try_from(older_than.as_millis()).unwrap_or(i64::MAX);
        let prefix = Path::from("tmp");
        let metas: Vec<_> = self.inner.list(Some(&prefix)).try_collect().await?;
        let mut removed = 0;
        for m in metas {
            if m.last_modified.timestamp_millis() <= cutoff {
                match self.inner.delete(&m.location).await {
                    Ok(()) | Err(object_store::Error::NotFound { .. }) => removed += 1,
                    Err(e) => return Err(e.into()),
                }
            }
        }
        Ok(removed)
    }

    /// Keys under a prefix (`""` for all), for maintenance and tests.
    pub async fn list(&self, prefix: &str) -> Result<Vec<String>> {
        let prefix = if prefix.is_empty() {
            None
        } else {
            Some(parse_key(prefix)?)
        };
        let metas: Vec<_> = self.inner.list(prefix.as_ref()).try_collect().await?;
        let mut keys: Vec<String> = metas.into_iter().map(|m| m.location.to_string()).collect();
        keys.sort();
        Ok(keys)
    }
}
