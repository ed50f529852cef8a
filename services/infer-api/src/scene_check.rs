//! Scene validation in the sandbox: `PUT …/scene` loads the uploaded mesh in a child process with
//! limits ([`DEFAULT_LIMITS`]), so a mesh that would exhaust memory or loop costs a 400, never
//! the API process.

use std::path::Path;

use bytes::Bytes;
use serde::{Deserialize, Serialize};
use squeezepose_render::upload;
use squeezepose_sandbox::{Failure, Limits, Reporter, Sandbox, Task, TaskError};

use crate::error::{ApiError, ErrorCode};

/// Loads the mesh in its folder and records what it holds.
pub(crate) const TASK: Task = Task {
    name: "validate-scene",
    run: validate,
};

/// The limits of a scene check by default: at most 4 GiB of memory (and no more than
/// [`memory_for`] the upload's size), 120 s of CPU, 300 s in all.
/// `SQUEEZEPOSE_SCENE_CHECK_MEMORY_MB`, `…_CPU_SECONDS` and `…_WALL_SECONDS` override them.
pub const DEFAULT_LIMITS: Limits = Limits {
    memory_bytes: Some(4 << 30),
    cpu_seconds: Some(120),
    wall: Some(std::time::Duration::from_secs(300)),
};

/// The sandbox of scene checks as the environment configures it (see [`DEFAULT_LIMITS`]).
pub fn sandbox_from_env() -> Sandbox {
    squeezepose_jobs::isolation::sandbox_from_env("SQUEEZEPOSE_SCENE_CHECK", DEFAULT_LIMITS)
}

/// The memory a mesh upload of `size` bytes may take to load: 512 MiB and 32 times its size
/// (an OBJ or PLY loads to a few times its size; compressed textures to some tens), so a small
/// upload can never make the check take more than about half a gigabyte.
pub fn memory_for(size: usize) -> u64 {
    (512u64 << 20).saturating_add((size as u64).saturating_mul(32))
}

const MESH_FILE: &str = "scene.bin";
const RESULT_FILE: &str = "checked.json";

/// What a valid mesh holds.
#[derive(Debug, Clone, Copy, Serialize, Deserialize)]
pub(crate) struct Checked {
    pub(crate) triangles: usize,
    pub(crate) vertices: usize,
    pub(crate) textures: usize,
    /// Axis-aligned bounds of the triangles' vertices, `[min, max]` as `[x, y, z]`.
    pub(crate) bounds: [[f64; 3]; 2],
}

fn validate(dir: &Path, _: &Reporter) -> Result<(), TaskError> {
    let bytes = std::fs::read(dir.join(MESH_FILE)).map_err(TaskError::retryable)?;
    let format = upload::sniff(&bytes).map_err(TaskError::permanent)?;
    let scene = upload::load(&bytes, format).map_err(|e| match e {
        upload::SceneError::Io(e) => TaskError::retryable(e),
        other => TaskError::permanent(other),
    })?;
    let stats = scene.stats();
    let (lo, hi) = scene.bounds();
    squeezepose_sandbox::write_json(
        dir,
        RESULT_FILE,
        &Checked {
            triangles: stats.triangles,
            vertices: stats.vertices,
            textures: stats.textures,
            bounds: [[lo.x, lo.y, lo.z], [hi.x, hi.y, hi.z]],
        },
    )
}

/// Loads `mesh` in `sandbox`: what it holds, a 400 naming the problem, or a 400 saying which
/// limit it ran into.
pub(crate) async fn check(sandbox: &Sandbox, mesh: &Bytes) -> Result<Checked, ApiError> {
    let dir = tempfile::tempdir().map_err(ApiError::internal)?;
    tokio::fs::write(dir.path().join(MESH_FILE), mesh)
        .await
        .map_err(ApiError::internal)?;
    let invalid = |m: String| ApiError::new(ErrorCode::InvalidArgument, m);
    let sandbox = Sandbox {
        limits: Limits {
            memory_bytes: sandbox
                .limits
                .memory_bytes
                .map(|cap| cap.min(memory_for(mesh.len()))),
            ..sandbox.limits
        },
        ..sandbox.clone()
    };
    match sandbox.run(&TASK, dir.path(), |_, _| {}).await {
        Ok(()) => squeezepose_sandbox::read_json(dir.path(), RESULT_FILE)
            .map_err(|e| ApiError::internal(anyhow::Error::msg(e.message))),
        Err(Failure::Task(e)) if e.permanent => Err(invalid(e.message)),
        Err(Failure::Task(e)) => Err(ApiError::internal(anyhow::Error::msg(e.message))),
        Err(Failure::Died(m)) => Err(invalid(format!(
            "the mesh could not be loaded within the server's limits: {m}"
        ))),
        Err(Failure::Io(m)) => Err(ApiError::internal(anyhow::Error::msg(m))),
    }
}
