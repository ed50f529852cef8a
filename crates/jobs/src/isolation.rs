//! Jobs in the sandbox: a worker runs the CPU-heavy part of a job (loading a mesh, rendering,
//! training, evaluating) as a [`squeezepose_sandbox::Task`] in a child process with limits, so a
//! job can never take the worker (or `squeezepose serve` around it) down.

use std::path::Path;

use squeezepose_sandbox::{Failure, Limits, Sandbox, Task, TaskError};
use squeezepose_store::worker::{JobContext, JobError};

/// The sandbox of one worker's jobs: `defaults`, overridden by `{prefix}_MEMORY_MB`,
/// `{prefix}_CPU_SECONDS` and `{prefix}_WALL_SECONDS` (a bad value is logged and ignored).
pub fn sandbox_from_env(prefix: &str, defaults: Limits) -> Sandbox {
    let limits = Limits::from_env(prefix, defaults).unwrap_or_else(|e| {
        tracing::error!(error = %e, "ignoring the job limits in the environment");
        defaults
    });
    Sandbox::new(limits)
}

/// A task's own failure as the job's: permanent or retryable as the task said.
pub fn job_error(e: TaskError) -> JobError {
    if e.permanent {
        JobError::Permanent(e.message)
    } else {
        JobError::Retryable(e.message)
    }
}

/// Runs `task` on `dir` in `sandbox`, its progress reported as the job's. A child that dies (a
/// limit, a crash) fails the attempt retryably, with how it died: a job that keeps killing its
/// child ends `dead` with that reason once its attempts are spent.
pub async fn run_sandboxed(
    sandbox: &Sandbox,
    task: &Task,
    dir: &Path,
    ctx: &JobContext,
) -> Result<(), JobError> {
    let progress = {
        let ctx = ctx.clone();
        move |p: f64, m: &str| ctx.set_progress(p, m)
    };
    sandbox.run(task, dir, progress).await.map_err(|e| match e {
        Failure::Task(e) => job_error(e),
        Failure::Died(m) | Failure::Io(m) => JobError::Retryable(m),
    })
}
