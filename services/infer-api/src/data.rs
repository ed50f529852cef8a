//! An environment's data (DESIGN §8): dataset import from a tar or zip archive (COLMAP, Cambridge
//! or 7-Scenes layout), single posed images, and the scene mesh.
//!
//! Uploads are untrusted: archives are unpacked into a temporary folder with
//! [`squeezepose_dataset::archive`] (no entry may leave it, sizes are bounded), read with
//! `crates/dataset`'s readers (bad rows fail the whole import, each named by file and line inside
//! the archive), and every image's header is checked before anything is stored. An import is
//! all-or-nothing, even across a crash: its blobs are written first and all its rows in one
//! transaction ([`squeezepose_store::images::Images::import`]). Meshes are validated by loading them with
//! `crates/render`. CPU and file work runs on blocking threads.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use axum::Json;
use axum::body::Body;
use axum::extract::rejection::QueryRejection;
use axum::extract::{Query, Request, State};
use axum::http::{HeaderMap, StatusCode, header};
use axum::response::{IntoResponse, Response};
use bytes::Bytes;
use serde::Serialize;
use serde_json::Value;
use squeezepose_dataset::{DatasetError, Format, LoadOptions};
use squeezepose_geom::{Camera, Pose};
use squeezepose_render::upload::{self, MeshFormat};
use squeezepose_store::images::{Image, ImageFilter, NewImage, Source, Split};
use squeezepose_store::keys::Role;
use squeezepose_store::scenes::SceneFormat;
use utoipa::ToSchema;
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

use crate::auth::Principal;
use crate::error::{ApiError, ErrorBody, ErrorCode};
use crate::extract::{Binary, Path as UrlPath, read_body};
use crate::manage::Manager;
use crate::multipart;
use crate::state::AppState;

fn invalid(message: impl Into<String>) -> ApiError {
    ApiError::new(ErrorCode::InvalidArgument, message)
}

/// Query parameters as a map, with a JSON error for a malformed query string.
pub(crate) fn query(
    q: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<HashMap<String, String>, ApiError> {
    q.map(|Query(m)| m)
        .map_err(|e| invalid(format!("malformed query string: {e}")))
}

fn parse_split(s: &str) -> Result<Split, ApiError> {
    s.parse()
        .map_err(|_| invalid(format!("split must be train, val or test (got {s:?})")))
}

/// What a dataset import stored.
#[derive(Debug, Clone, Serialize, serde::Deserialize, ToSchema)]
pub struct ImportSummary {
    /// The format read.
    pub format: String,
    /// The split the images went into.
    pub split: String,
    /// Images imported.
    pub imported: usize,
    /// Cameras in the dataset.
    pub cameras: usize,
    /// Whether the environment took the dataset's camera (it had none).
    pub camera_set: bool,
    /// Non-fatal findings (renormalized quaternions, assumed intrinsics).
    pub warnings: Vec<String>,
}

/// An image as the API shows it.
#[derive(Debug, Clone, Serialize, serde::Deserialize, ToSchema)]
pub struct ImageBody {
    /// Its id.
    pub id: i64,
    /// Unique within the environment.
    pub name: String,
    /// `train`, `val` or `test`.
    pub split: String,
    /// `real` or `rendered`.
    pub source: String,
    /// Camera-to-world pose: `{"position":{"x","y","z"},"orientation":{"w","x","y","z"}}`.
    #[schema(value_type = Object)]
    pub pose: Value,
    /// Intrinsics, when they differ from the environment's.
    #[schema(value_type = Option<Object>)]
    pub camera: Option<Value>,
    /// The render job that produced it.
    pub produced_by_job: Option<i64>,
    /// Creation time, epoch milliseconds.
    pub created_at: i64,
}

/// Pose and camera as the store encodes them (the store parsed them as it read the row).
impl TryFrom<Image> for ImageBody {
    type Error = ApiError;

    fn try_from(i: Image) -> Result<Self, ApiError> {
        Ok(Self {
            id: i.id,
            name: i.name,
            split: i.split.as_str().to_owned(),
            source: i.source.as_str().to_owned(),
            pose: serde_json::to_value(i.pose).map_err(ApiError::internal)?,
            camera: i
                .camera
                .map(serde_json::to_value)
                .transpose()
                .map_err(ApiError::internal)?,
            produced_by_job: i.produced_by_job,
            created_at: i.created_at,
        })
    }
}

/// A stored scene.
#[derive(Debug, Clone, Serialize, serde::Deserialize, ToSchema)]
pub struct SceneBody {
    /// Its id.
    pub id: i64,
    /// `glb` or `zip`.
    pub format: String,
    /// Triangles kept for rendering.
    pub triangles: usize,
    /// Vertices.
    pub vertices: usize,
    /// Textures decoded.
    pub textures: usize,
    /// The mesh's axis-aligned bounds in world metres: `{"min":{"x","y","z"},"max":{…}}`. An
    /// environment without an `extent` (or with one from its previous scene) takes these bounds as
    /// its extent, marked `"from": "scene"`.
    #[schema(value_type = Object)]
    pub bounds: Value,
    /// Upload time, epoch milliseconds.
    pub created_at: i64,
}

/// The environment's current scene, as `GET /v1/environments/{env}/scene` answers it.
#[derive(Debug, Clone, Serialize, serde::Deserialize, ToSchema)]
pub struct SceneStatus {
    /// Its id.
    pub id: i64,
    /// `glb` or `zip`.
    pub format: String,
    /// The stored file's size in bytes.
    pub size_bytes: u64,
    /// Upload time, epoch milliseconds.
    pub created_at: i64,
    /// Scenes uploaded to this environment so far (the newest is current).
    pub uploads: usize,
}

/// Headers for stored bytes served back: their type, no sniffing, and a policy under which the
/// document cannot run anything if a browser opens it directly.
pub(crate) fn file_headers(media_type: &str) -> [(header::HeaderName, String); 3] {
    [
        (header::CONTENT_TYPE, media_type.to_owned()),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff".to_owned()),
        (
            header::CONTENT_SECURITY_POLICY,
            "default-src 'none'; style-src 'unsafe-inline'; sandbox".to_owned(),
        ),
    ]
}

/// One image ready to store.
struct Prepared {
    name: String,
    pose: Pose,
    camera: Option<Camera>,
    path: PathBuf,
}

/// Where the dataset of `format` is inside the unpacked archive `root`.
fn dataset_root(root: &Path, format: Option<Format>, split: Split) -> Result<PathBuf, ApiError> {
    let mut dirs = vec![root.to_path_buf()];
    let mut candidates: Vec<PathBuf> = Vec::new();
    // Breadth-first, so the shallowest match wins; bounded depth.
    for _depth in 0..6 {
        let mut next = Vec::new();
        for dir in &dirs {
            let Ok(entries) = std::fs::read_dir(dir) else {
                continue;
            };
            let mut entries: Vec<_> = entries.filter_map(Result::ok).map(|e| e.path()).collect();
            entries.sort();
            for p in entries {
                if p.is_dir() {
                    next.push(p);
                } else if format.is_none_or(|f| f == Format::Cambridge)
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("dataset_") && n.ends_with(".txt"))
                {
                    candidates.push(p);
                }
            }
            let is_colmap = dir.join("cameras.txt").is_file() && dir.join("images.txt").is_file();
            match format {
                Some(Format::Colmap) | None if is_colmap => return Ok(dir.clone()),
                Some(Format::SevenScenes) | None => {
                    if let Ok((Format::SevenScenes, p)) = squeezepose_dataset::detect(dir) {
                        return Ok(p);
                    }
                }
                _ => {}
            }
        }
        if !candidates.is_empty() {
            let wanted = format!("dataset_{}.txt", split.as_str());
            if let Some(p) = candidates
                .iter()
                .find(|p| p.file_name().is_some_and(|n| n == wanted.as_str()))
            {
                return Ok(p.clone());
            }
            if candidates.len() == 1 {
                return Ok(candidates.remove(0));
            }
            return Err(invalid(format!(
                "the archive holds several Cambridge files and none is {wanted}"
            )));
        }
        dirs = next;
    }
    Err(invalid(match format {
        Some(Format::Colmap) => {
            "no COLMAP model (cameras.txt and images.txt) in the archive".into()
        }
        Some(Format::Cambridge) => "no Cambridge dataset_*.txt file in the archive".into(),
        Some(Format::SevenScenes) => {
            "no 7-Scenes sequence (frame-*.pose.txt) in the archive".into()
        }
        None => "no COLMAP, Cambridge or 7-Scenes dataset in the archive".to_owned(),
    }))
}

/// The message of a dataset error with paths shown relative to the archive.
fn dataset_message(e: &DatasetError, root: &Path) -> String {
    let prefix = format!("{}/", root.display());
    match e {
        DatasetError::BadRows(rows) => {
            let mut s = format!(
                "{} bad row{}, nothing imported:",
                rows.len(),
                if rows.len() == 1 { "" } else { "s" }
            );
            for r in rows.iter().take(20) {
                s.push_str(&format!(
                    " {}:{}: {};",
                    r.file.display().to_string().replace(&prefix, ""),
                    r.line,
                    r.message
                ));
            }
            if rows.len() > 20 {
                s.push_str(&format!(" … and {} more", rows.len() - 20));
            }
            s
        }
        other => other.to_string().replace(&prefix, ""),
    }
}

/// What an archive holds, checked and ready to store.
struct ReadArchive {
    format: Format,
    images: Vec<Prepared>,
    cameras: usize,
    single_camera: Option<Camera>,
    warnings: Vec<String>,
}

/// The store's name for a mesh format.
fn scene_format(format: MeshFormat) -> SceneFormat {
    match format {
        MeshFormat::Obj => SceneFormat::Obj,
        MeshFormat::Gltf => SceneFormat::Gltf,
        MeshFormat::Glb => SceneFormat::Glb,
        MeshFormat::Ply => SceneFormat::Ply,
        MeshFormat::Zip => SceneFormat::Zip,
    }
}

/// Unpacks and reads a dataset archive (blocking).
fn read_archive(
    archive: &Path,
    work: &Path,
    format: Option<Format>,
    split: Split,
    max_pixels: u64,
) -> Result<ReadArchive, ApiError> {
    let root = work.join("dataset");
    squeezepose_dataset::archive::extract(
        archive,
        &root,
        squeezepose_dataset::archive::Limits::default(),
    )
    .map_err(|e| match e {
        squeezepose_dataset::archive::ArchiveError::Io { .. } => ApiError::internal(e),
        other => invalid(other.to_string()),
    })?;
    let at = dataset_root(&root, format, split)?;
    let (found, path) =
        squeezepose_dataset::detect(&at).map_err(|e| invalid(dataset_message(&e, &root)))?;
    if let Some(f) = format
        && f != found
    {
        return Err(invalid(format!(
            "the archive holds a {found} dataset, not {f}"
        )));
    }
    let ds = match found {
        Format::Colmap => squeezepose_dataset::colmap::read(&path, &LoadOptions::default()),
        Format::Cambridge => squeezepose_dataset::cambridge::read(&path, &LoadOptions::default()),
        Format::SevenScenes => {
            squeezepose_dataset::seven_scenes::read(&path, &LoadOptions::default())
        }
    }
    .map_err(|e| invalid(dataset_message(&e, &root)))?;
    if ds.is_empty() {
        return Err(invalid("the dataset has no images"));
    }
    let mut prepared = Vec::with_capacity(ds.len());
    let mut bad = Vec::new();
    for img in &ds.images {
        let Some(file) = &img.path else {
            bad.push(format!("{}: no image file", img.name));
            continue;
        };
        // The reader resolves names inside the archive; refuse anything that got out of it.
        let inside = file
            .canonicalize()
            .ok()
            .zip(root.canonicalize().ok())
            .is_some_and(|(f, r)| f.starts_with(r));
        if !inside || !squeezepose_dataset::is_safe_relative_name(&img.name) {
            bad.push(format!("{}: the image path escapes the archive", img.name));
            continue;
        }
        let head = std::fs::File::open(file).and_then(|f| {
            use std::io::Read;
            let mut buf = Vec::new();
            f.take(256 * 1024).read_to_end(&mut buf)?;
            Ok(buf)
        });
        match head.map(|h| squeezepose_model::preprocess::read_header(&h)) {
            Ok(Ok((_, w, h))) if u64::from(w) * u64::from(h) <= max_pixels => {}
            Ok(Ok((_, w, h))) => bad.push(format!("{}: {w}x{h} is over the pixel limit", img.name)),
            Ok(Err(e)) => bad.push(format!("{}: {e}", img.name)),
            Err(e) => bad.push(format!("{}: {e}", img.name)),
        }
        prepared.push(Prepared {
            name: img.name.clone(),
            pose: img.pose,
            camera: ds.camera_of(img).copied(),
            path: file.clone(),
        });
    }
    if !bad.is_empty() {
        let n = bad.len();
        bad.truncate(20);
        return Err(invalid(format!(
            "{n} unusable image{}, nothing imported: {}",
            if n == 1 { "" } else { "s" },
            bad.join("; ")
        )));
    }
    let single_camera = (ds.cameras.len() == 1)
        .then(|| ds.cameras.values().next().copied())
        .flatten();
    Ok(ReadArchive {
        format: found,
        images: prepared,
        cameras: ds.cameras.len(),
        single_camera,
        warnings: ds.warnings,
    })
}

/// Streams a request body into a temporary file, refusing more than `limit` bytes.
async fn body_to_file(
    headers: &HeaderMap,
    body: Body,
    limit: usize,
    deadline: tokio::time::Instant,
    path: &Path,
) -> Result<u64, ApiError> {
    use futures::StreamExt;
    use tokio::io::AsyncWriteExt;
    let too_large = || {
        ApiError::new(
            ErrorCode::PayloadTooLarge,
            format!("the upload is larger than the {limit} bytes accepted"),
        )
    };
    let declared = headers
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok());
    if declared.is_some_and(|n| n > limit as u64) {
        return Err(too_large());
    }
    let mut file = tokio::fs::File::create(path)
        .await
        .map_err(ApiError::internal)?;
    let mut stream = body.into_data_stream();
    let mut total = 0u64;
    loop {
        let chunk = match tokio::time::timeout_at(deadline, stream.next()).await {
            Err(_) => {
                return Err(ApiError::new(
                    ErrorCode::Timeout,
                    "the upload took too long to arrive",
                ));
            }
            Ok(None) => break,
            Ok(Some(chunk)) => chunk.map_err(|_| invalid("could not read the request body"))?,
        };
        total += chunk.len() as u64;
        if total > limit as u64 {
            return Err(too_large());
        }
        file.write_all(&chunk).await.map_err(ApiError::internal)?;
    }
    file.flush().await.map_err(ApiError::internal)?;
    if total == 0 {
        return Err(ApiError::new(
            ErrorCode::EmptyBody,
            "the request body is empty: send the archive",
        ));
    }
    Ok(total)
}

/// The answer for an import with a name the environment already has.
fn taken(image: &str, environment: &str) -> ApiError {
    ApiError::new(
        ErrorCode::AlreadyExists,
        format!("image {image:?} already exists in environment {environment:?}; nothing imported"),
    )
}

/// A blocking task's panic or cancellation as an internal error.
fn joined<T>(r: Result<Result<T, ApiError>, tokio::task::JoinError>) -> Result<T, ApiError> {
    r.map_err(ApiError::internal)?
}

impl Manager {
    /// Imports a dataset archive into an environment's split, all or nothing.
    pub async fn import_dataset(
        &self,
        caller: &Principal,
        name: &str,
        format: Option<Format>,
        split: Split,
        archive: &Path,
        max_pixels: u64,
    ) -> Result<ImportSummary, ApiError> {
        let env = self.environment(caller, name, Role::Operator).await?;
        let work = tempfile::tempdir().map_err(ApiError::internal)?;
        let ReadArchive {
            format: found,
            images: prepared,
            cameras,
            single_camera,
            warnings,
        } = {
            let (archive, work) = (archive.to_owned(), work.path().to_owned());
            joined(
                tokio::task::spawn_blocking(move || {
                    read_archive(&archive, &work, format, split, max_pixels)
                })
                .await,
            )?
        };
        // Conflicts first, so a taken name fails the import before any blob is written (the
        // transaction below checks again, against concurrent writers).
        for p in &prepared {
            if self
                .store
                .images()
                .get_by_name(env.id, &p.name)
                .await?
                .is_some()
            {
                return Err(taken(&p.name, name));
            }
        }
        // Blobs first (content-addressed: one a crash leaves behind is unreferenced, and a retry
        // writes the same key), then every row in one transaction: a process killed at any
        // point leaves no row, and the same archive posted again imports.
        // Each key is staged before its blob is written, so that the blobs of an import killed
        // before its commit are found and deleted at the next start (store::staging).
        let staging = self.store.staging();
        let batch = staging.new_batch();
        let mut rows = Vec::with_capacity(prepared.len());
        for p in &prepared {
            let bytes = tokio::fs::read(&p.path).await.map_err(ApiError::internal)?;
            staging
                .add(&batch, &[squeezepose_store::blobs::key_of(&bytes)])
                .await?;
            let blob = self.blobs.put_bytes(Bytes::from(bytes)).await?;
            rows.push(NewImage {
                environment_id: env.id,
                name: p.name.clone(),
                split,
                source: Source::Real,
                pose: p.pose,
                camera: p.camera,
                blob_key: blob.key,
                produced_by_job: None,
            });
        }
        let camera = if env.camera.is_none() {
            single_camera
        } else {
            None
        };
        let imported = match self
            .store
            .images()
            .import(env.id, &rows, camera.as_ref())
            .await
        {
            Ok(i) => i,
            Err(squeezepose_store::Error::AlreadyExists { value, .. }) => {
                return Err(taken(&value, name));
            }
            Err(e) => return Err(e.into()),
        };
        staging.unstage(&batch).await?;
        let created = imported.images;
        let camera_set = imported.camera_set;
        self.audit(
            caller,
            "dataset.import",
            format!("env:{}", env.id),
            serde_json::json!({"format": found.name(), "split": split.as_str(), "images": created.len()}),
        )
        .await?;
        Ok(ImportSummary {
            format: found.name().to_owned(),
            split: split.as_str().to_owned(),
            imported: created.len(),
            cameras,
            camera_set,
            warnings,
        })
    }

    /// Adds one posed image from a multipart form (`image`, `pose`, optional `split`, `name`,
    /// `camera`).
    pub async fn add_image(
        &self,
        caller: &Principal,
        env_name: &str,
        parts: Vec<multipart::Part>,
        max_pixels: u64,
    ) -> Result<ImageBody, ApiError> {
        let env = self.environment(caller, env_name, Role::Operator).await?;
        let mut image = None;
        let mut pose = None;
        let mut split = Split::Train;
        let mut name = None;
        let mut camera = None;
        let text = |p: &multipart::Part| {
            std::str::from_utf8(&p.data)
                .map(|s| s.trim().to_owned())
                .map_err(|_| invalid(format!("field {:?} is not UTF-8 text", p.name)))
        };
        for part in &parts {
            match part.name.as_str() {
                "image" => image = Some(part),
                "pose" => {
                    let p: Pose = serde_json::from_slice(&part.data).map_err(|e| {
                        invalid(format!(
                            "pose: {e} (expected {{\"position\":{{\"x\",\"y\",\"z\"}},\"orientation\":{{\"w\",\"x\",\"y\",\"z\"}}}})"
                        ))
                    })?;
                    pose = Some(p);
                }
                "split" => split = parse_split(&text(part)?)?,
                "name" => name = Some(text(part)?),
                "camera" => {
                    let c: Camera = serde_json::from_slice(&part.data)
                        .map_err(|e| invalid(format!("camera: {e}")))?;
                    camera = Some(c);
                }
                other => return Err(invalid(format!("unknown form field {other:?}"))),
            }
        }
        let image = image.ok_or_else(|| invalid("the form has no \"image\" part"))?;
        let pose = pose.ok_or_else(|| invalid("the form has no \"pose\" part"))?;
        if image.data.is_empty() {
            return Err(ApiError::new(
                ErrorCode::EmptyBody,
                "the image part is empty",
            ));
        }
        let (format, w, h) = squeezepose_model::preprocess::read_header(&image.data)?;
        if u64::from(w) * u64::from(h) > max_pixels {
            return Err(ApiError::new(
                ErrorCode::ImageTooLarge,
                format!("{w}x{h} is more than the {max_pixels} pixels accepted"),
            ));
        }
        let blob = self.blobs.put_bytes(image.data.clone()).await?;
        let name = match name.or_else(|| image.filename.clone()) {
            Some(n) => n,
            None => format!(
                "upload/{}.{}",
                &blob.sha256[..16],
                format!("{format:?}").to_ascii_lowercase()
            ),
        };
        if name.len() > 512 || !squeezepose_dataset::is_safe_relative_name(&name) {
            return Err(invalid(format!(
                "image name {name:?} must be a relative path without .., at most 512 bytes"
            )));
        }
        let created = self
            .store
            .images()
            .create(&NewImage {
                environment_id: env.id,
                name,
                split,
                source: Source::Real,
                pose,
                camera,
                blob_key: blob.key,
                produced_by_job: None,
            })
            .await?;
        self.audit(
            caller,
            "image.create",
            format!("env:{}", env.id),
            serde_json::json!({"image": created.id, "name": created.name}),
        )
        .await?;
        created.try_into()
    }

    /// An environment's images, filtered.
    pub async fn list_images(
        &self,
        caller: &Principal,
        env_name: &str,
        q: &HashMap<String, String>,
    ) -> Result<Vec<ImageBody>, ApiError> {
        let env = self.environment(caller, env_name, Role::Reader).await?;
        let mut filter = ImageFilter::default();
        for (k, v) in q {
            match k.as_str() {
                "split" => filter.split = Some(parse_split(v)?),
                "source" => {
                    filter.source = Some(v.parse().map_err(|_| {
                        invalid(format!("source must be real or rendered (got {v:?})"))
                    })?)
                }
                "after_id" => {
                    filter.after_id = Some(
                        v.parse()
                            .map_err(|_| invalid(format!("after_id {v:?} is not a number")))?,
                    )
                }
                "limit" => {
                    let n: u32 = v
                        .parse()
                        .map_err(|_| invalid(format!("limit {v:?} is not a number")))?;
                    if !(1..=10_000).contains(&n) {
                        return Err(invalid("limit must be 1–10000"));
                    }
                    filter.limit = Some(n);
                }
                other => return Err(invalid(format!("unknown query parameter {other:?}"))),
            }
        }
        self.store
            .images()
            .list(env.id, &filter)
            .await?
            .into_iter()
            .map(ImageBody::try_from)
            .collect()
    }

    /// The environment's current scene.
    pub async fn scene_status(
        &self,
        caller: &Principal,
        env_name: &str,
    ) -> Result<SceneStatus, ApiError> {
        let env = self.environment(caller, env_name, Role::Reader).await?;
        // Newest first: the first is the current one.
        let scenes = self.store.scenes().list(env.id).await?;
        let current = scenes.first().ok_or_else(|| {
            ApiError::new(
                ErrorCode::NotFound,
                format!("environment {env_name:?} has no scene yet (PUT one to /v1/environments/{env_name}/scene)"),
            )
        })?;
        let size_bytes = self.blobs.size(&current.blob_key).await?.unwrap_or(0);
        Ok(SceneStatus {
            id: current.id,
            format: current.format.as_str().to_owned(),
            size_bytes,
            created_at: current.created_at,
            uploads: scenes.len(),
        })
    }

    /// The stored bytes of one image of the environment, with their media type.
    pub async fn image_file(
        &self,
        caller: &Principal,
        env_name: &str,
        id: &str,
    ) -> Result<(Bytes, &'static str), ApiError> {
        let env = self.environment(caller, env_name, Role::Reader).await?;
        let not_found = || {
            ApiError::new(
                ErrorCode::NotFound,
                format!("image {id:?} of environment {env_name:?} not found"),
            )
        };
        let id: i64 = id
            .parse()
            .map_err(|_| invalid(format!("image id {id:?} is not a number")))?;
        let image = self
            .store
            .images()
            .get(id)
            .await?
            .filter(|i| i.environment_id == env.id)
            .ok_or_else(not_found)?;
        let bytes = self.blobs.get(&image.blob_key).await?;
        let media_type = squeezepose_model::preprocess::ImageFormat::sniff(&bytes)
            .map_or("application/octet-stream", |f| f.media_type());
        Ok((bytes, media_type))
    }

    /// Stores a scene mesh after loading it.
    pub async fn put_scene(
        &self,
        caller: &Principal,
        env_name: &str,
        bytes: Bytes,
    ) -> Result<SceneBody, ApiError> {
        let env = self.environment(caller, env_name, Role::Operator).await?;
        let mesh_format = upload::sniff(&bytes)
            .map_err(|e| ApiError::new(ErrorCode::UnsupportedMediaType, e.to_string()))?;
        let format = scene_format(mesh_format);
        // Loaded in a child process with limits: no mesh can take the API down.
        let stats = crate::scene_check::check(&self.scene_sandbox, &bytes).await?;
        let batch = self
            .store
            .staging()
            .stage(&[squeezepose_store::blobs::key_of(&bytes)])
            .await?;
        let blob = self.blobs.put_bytes(bytes).await?;
        let scene = self
            .store
            .scenes()
            .create(env.id, &blob.key, format)
            .await?;
        self.store.staging().unstage(&batch).await?;
        let xyz = |v: [f64; 3]| serde_json::json!({"x": v[0], "y": v[1], "z": v[2]});
        let bounds = serde_json::json!({"min": xyz(stats.bounds[0]), "max": xyz(stats.bounds[1])});
        let from_scene = |e: &Value| e.get("from").and_then(Value::as_str) == Some("scene");
        if env.extent.as_ref().is_none_or(from_scene) {
            // The footprint of the mapped area, for clients that draw it (the console); an
            // extent the operator set is kept.
            let mut extent = bounds.clone();
            extent["from"] = "scene".into();
            let fields = squeezepose_store::environments::EnvironmentFields {
                extent: Some(extent),
                ..Default::default()
            };
            self.store.environments().update(env.id, fields).await?;
        }
        self.audit(
            caller,
            "scene.upload",
            format!("env:{}", env.id),
            serde_json::json!({"scene": scene.id, "format": format.as_str(), "triangles": stats.triangles}),
        )
        .await?;
        Ok(SceneBody {
            id: scene.id,
            format: format.as_str().to_owned(),
            triangles: stats.triangles,
            vertices: stats.vertices,
            textures: stats.textures,
            bounds,
            created_at: scene.created_at,
        })
    }
}

/// The dataset, image and scene routes, each declared once with its documentation.
pub(crate) fn router() -> OpenApiRouter<AppState> {
    OpenApiRouter::default()
        .routes(routes!(import_dataset))
        .routes(routes!(add_image, list_images))
        .routes(routes!(put_scene, get_scene))
        .routes(routes!(image_file))
}

/// The stored pixels of one image (JPEG or PNG, as imported or rendered), e.g. for a gallery.
#[utoipa::path(
    get,
    path = "/v1/environments/{env}/images/{id}/file",
    tag = "data",
    params(
        ("env" = String, Path, description = "Environment name"),
        ("id" = i64, Path, description = "Image id (from the image list)"),
    ),
    responses(
        (status = 200, description = "The image file", content((Binary = "image/jpeg"), (Binary = "image/png"))),
        (status = 400, description = "Id is not a number", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment or image (or, for a scoped key, another environment)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn image_file(
    State(state): State<AppState>,
    caller: Principal,
    UrlPath((env, id)): UrlPath<(String, String)>,
) -> Result<Response, ApiError> {
    let (bytes, media_type) = state.manager.image_file(&caller, &env, &id).await?;
    Ok((file_headers(media_type), bytes).into_response())
}

/// The environment's current scene: its format, size and upload time.
#[utoipa::path(
    get,
    path = "/v1/environments/{env}/scene",
    tag = "data",
    params(("env" = String, Path, description = "Environment name")),
    responses(
        (status = 200, description = "The current scene", body = SceneStatus),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one), or no scene yet", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn get_scene(
    State(state): State<AppState>,
    caller: Principal,
    UrlPath(env): UrlPath<String>,
) -> Result<Json<SceneStatus>, ApiError> {
    Ok(Json(state.manager.scene_status(&caller, &env).await?))
}

/// Imports a dataset archive (tar, tar.gz or zip) into a split, all or nothing.
#[utoipa::path(
    post,
    path = "/v1/environments/{env}/datasets",
    tag = "data",
    params(
        ("env" = String, Path, description = "Environment name"),
        ("format" = Option<String>, Query, description = "colmap, cambridge or 7scenes (default: detected)"),
        ("split" = Option<String>, Query, description = "train (default), val or test"),
    ),
    request_body(description = "A tar, tar.gz or zip archive of the images and poses", content((Binary = "application/x-tar"), (Binary = "application/zip"))),
    responses(
        (status = 201, description = "Imported", body = ImportSummary),
        (status = 400, description = "Bad archive, unsafe path, bad rows (file and line) or images", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
        (status = 409, description = "An image name is already taken", body = ErrorBody),
        (status = 413, description = "Upload too large", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn import_dataset(
    State(state): State<AppState>,
    caller: Principal,
    UrlPath(env): UrlPath<String>,
    q: Result<Query<HashMap<String, String>>, QueryRejection>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    let q = query(q)?;
    let mut format = None;
    let mut split = Split::Train;
    for (k, v) in &q {
        match k.as_str() {
            "format" => format = Some(v.parse::<Format>().map_err(invalid)?),
            "split" => split = parse_split(v)?,
            other => return Err(invalid(format!("unknown query parameter {other:?}"))),
        }
    }
    // Check the caller before reading a large upload.
    state
        .manager
        .environment(&caller, &env, Role::Operator)
        .await?;
    let tmp = tempfile::NamedTempFile::new().map_err(ApiError::internal)?;
    let deadline = tokio::time::Instant::now() + state.upload_timeout;
    body_to_file(&headers, body, state.max_upload_bytes, deadline, tmp.path()).await?;
    let summary = state
        .manager
        .import_dataset(&caller, &env, format, split, tmp.path(), state.max_pixels)
        .await?;
    Ok((StatusCode::CREATED, Json(summary)).into_response())
}

/// Adds one posed image (multipart form: `image` file, `pose` JSON, optional `split`, `name`,
/// `camera` JSON).
#[utoipa::path(
    post,
    path = "/v1/environments/{env}/images",
    tag = "data",
    params(("env" = String, Path, description = "Environment name")),
    request_body(description = "multipart/form-data: image (file), pose (JSON), split, name, camera (JSON)", content((Binary = "multipart/form-data"))),
    responses(
        (status = 201, description = "Stored", body = ImageBody),
        (status = 400, description = "Bad form, pose or image", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
        (status = 409, description = "The name is taken", body = ErrorBody),
        (status = 413, description = "Body or image too large", body = ErrorBody),
        (status = 415, description = "Not multipart/form-data", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn add_image(
    State(state): State<AppState>,
    caller: Principal,
    UrlPath(env): UrlPath<String>,
    request: Request,
) -> Result<Response, ApiError> {
    let (head, body) = request.into_parts();
    multipart::require_form(&head.headers)?;
    let bytes = read_body(&head.headers, body, state.max_body_bytes, state.deadline()).await?;
    let parts = multipart::parse(head, bytes).await?;
    let image = state
        .manager
        .add_image(&caller, &env, parts, state.max_pixels)
        .await?;
    Ok((StatusCode::CREATED, Json(image)).into_response())
}

/// An environment's images by ascending id, filtered by `split` and `source`, paged with
/// `after_id` and `limit`.
#[utoipa::path(
    get,
    path = "/v1/environments/{env}/images",
    tag = "data",
    params(
        ("env" = String, Path, description = "Environment name"),
        ("split" = Option<String>, Query, description = "train, val or test"),
        ("source" = Option<String>, Query, description = "real or rendered"),
        ("after_id" = Option<i64>, Query, description = "Only ids above this"),
        ("limit" = Option<u32>, Query, description = "At most this many (1–10000, default 1000)"),
    ),
    responses(
        (status = 200, description = "Images", body = Vec<ImageBody>),
        (status = 400, description = "Bad filter", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn list_images(
    State(state): State<AppState>,
    caller: Principal,
    UrlPath(env): UrlPath<String>,
    q: Result<Query<HashMap<String, String>>, QueryRejection>,
) -> Result<Json<Vec<ImageBody>>, ApiError> {
    let q = query(q)?;
    Ok(Json(state.manager.list_images(&caller, &env, &q).await?))
}

/// Uploads the environment's scene: a `.glb` file, or a zip of `.obj` + `.mtl` + textures. The
/// mesh is loaded before it is stored; one that does not load is refused.
#[utoipa::path(
    put,
    path = "/v1/environments/{env}/scene",
    tag = "data",
    params(("env" = String, Path, description = "Environment name")),
    request_body(description = "GLB file or zip archive", content((Binary = "model/gltf-binary"), (Binary = "application/zip"))),
    responses(
        (status = 201, description = "Stored; it is now the environment's scene", body = SceneBody),
        (status = 400, description = "The mesh does not load, or the zip is unsafe", body = ErrorBody),
        (status = 401, description = "Missing or invalid key", body = ErrorBody),
        (status = 403, description = "Not an operator", body = ErrorBody),
        (status = 404, description = "Unknown environment (or, for a scoped key, another one)", body = ErrorBody),
        (status = 413, description = "Upload too large", body = ErrorBody),
        (status = 415, description = "Neither GLB nor zip", body = ErrorBody),
    ),
    security(("bearer" = []))
)]
pub(crate) async fn put_scene(
    State(state): State<AppState>,
    caller: Principal,
    UrlPath(env): UrlPath<String>,
    headers: HeaderMap,
    body: Body,
) -> Result<Response, ApiError> {
    state
        .manager
        .environment(&caller, &env, Role::Operator)
        .await?;
    let deadline = tokio::time::Instant::now() + state.upload_timeout;
    let bytes = read_body(&headers, body, state.max_upload_bytes, deadline).await?;
    let scene = state.manager.put_scene(&caller, &env, bytes).await?;
    Ok((StatusCode::CREATED, Json(scene)).into_response())
}
