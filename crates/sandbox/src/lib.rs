//! `squeezepose-sandbox`: runs work on untrusted input in a child process with resource limits, so
//! that nothing an upload makes the work do (an allocation beyond memory, which aborts a Rust
//! process; an endless loop; a crash in a decoder) can take the API or a worker down with it.
//!
//! A [`Task`] is a named function over a folder: it reads its request from the folder and writes
//! its results there (plain files; the caller writes the request and reads the results). Every
//! binary that runs tasks calls [`dispatch`] first thing in `main`: in a process started as a
//! sandbox child it lowers its own limits ([`Limits`]: data segment, CPU time; no core files; it
//! dies with its parent), runs the one task, writes the outcome and exits; otherwise it records
//! which tasks this executable can run and returns.
//!
//! [`Sandbox::run`] starts the child (the running executable, re-invoked; or a given program),
//! forwards the progress it reports, kills it when the returned future is dropped (a cancelled
//! job) or when it runs past its wall-clock limit, and says in words how it died:
//!
//! ```text
//! the render process was aborted (SIGABRT): memory allocation of 8589934592 bytes failed
//! (limits: 512 MiB of memory)
//! ```
//!
//! In a process whose `main` did not dispatch the task (a test harness embedding a worker), or
//! with [`Isolation::InProcess`], the task runs on a blocking thread of the caller instead, with
//! the same folder protocol and no limits.

use std::io::Write;
use std::os::unix::process::ExitStatusExt;
use std::path::{Path, PathBuf};
use std::process::{ExitStatus, Stdio};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::io::{AsyncBufReadExt, AsyncReadExt};

/// The environment variable that makes a process a sandbox child running the named task.
pub const TASK_ENV: &str = "SQUEEZEPOSE_SANDBOX_TASK";
/// The environment variable that carries the child's limits (`data=BYTES,cpu=SECONDS`).
pub const LIMITS_ENV: &str = "SQUEEZEPOSE_SANDBOX_LIMITS";
/// The file, in the task's folder, where the child records its outcome.
const OUTCOME_FILE: &str = ".sandbox-outcome.json";
/// The exit code of a child that could not set itself up (unknown task, no folder, limits).
const EXIT_SETUP: i32 = 86;
/// How much of the child's standard error is kept for the failure message.
const STDERR_TAIL: usize = 4096;
/// Progress lines longer than this are ignored.
const MAX_LINE: usize = 4096;

/// The function of a task: works in the folder, reports progress, says whether it failed.
pub type TaskFn = fn(&Path, &Reporter) -> Result<(), TaskError>;

/// A named unit of work a binary can run as a sandbox child.
#[derive(Debug, Clone, Copy)]
pub struct Task {
    /// Unique among the tasks of one binary (e.g. `render`, `validate-scene`).
    pub name: &'static str,
    /// What it does.
    pub run: TaskFn,
}

/// A failure the task itself reports (bad input, say): its own message, and whether a retry could
/// succeed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, thiserror::Error)]
#[error("{message}")]
pub struct TaskError {
    /// What went wrong, for the job's error or the API's answer.
    pub message: String,
    /// Whether retrying cannot help.
    pub permanent: bool,
}

impl TaskError {
    /// A failure that a retry cannot fix (the input is bad).
    pub fn permanent(e: impl std::fmt::Display) -> Self {
        Self {
            message: e.to_string(),
            permanent: true,
        }
    }

    /// A failure worth retrying (an I/O error, say).
    pub fn retryable(e: impl std::fmt::Display) -> Self {
        Self {
            message: e.to_string(),
            permanent: false,
        }
    }
}

/// How a sandboxed run failed.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Failure {
    /// The task ran to its end and reported this.
    #[error("{0}")]
    Task(TaskError),
    /// The child died before it could report (a limit, a crash): how, in words.
    #[error("{0}")]
    Died(String),
    /// The child could not be started, or its folder not read.
    #[error("{0}")]
    Io(String),
}

/// The progress sink of a running task.
pub struct Reporter {
    sink: Sink,
    cancelled: Arc<AtomicBool>,
}

/// The caller's progress callback, for a task in process.
type ProgressFn = Box<dyn Fn(f64, &str) + Send + Sync>;

enum Sink {
    /// A child: one JSON line per report on standard output, read by the parent.
    Stdout,
    /// In process: the caller's callback.
    Callback(ProgressFn),
}

#[derive(Serialize, Deserialize)]
struct ProgressLine {
    progress: f64,
    message: String,
}

impl Reporter {
    /// Reports `fraction` (0–1) done with a message.
    pub fn progress(&self, fraction: f64, message: &str) {
        match &self.sink {
            Sink::Stdout => {
                let line = ProgressLine {
                    progress: fraction,
                    message: message.chars().take(512).collect(),
                };
                if let Ok(mut text) = serde_json::to_string(&line) {
                    text.push('\n');
                    let mut out = std::io::stdout().lock();
                    let _ = out.write_all(text.as_bytes());
                    let _ = out.flush();
                }
            }
            Sink::Callback(f) => f(fraction, message),
        }
    }

    /// Whether the caller has given up on the task (in a child always false: the parent kills
    /// it instead). Long tasks check it between steps.
    pub fn is_cancelled(&self) -> bool {
        self.cancelled.load(Ordering::Relaxed)
    }
}

/// Resource limits of a child (`None`: the inherited limit).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Limits {
    /// Data segment and private writable mappings (`RLIMIT_DATA`), bytes: an allocation beyond
    /// it fails, which aborts the child.
    pub memory_bytes: Option<u64>,
    /// CPU time (`RLIMIT_CPU`), seconds: the child gets `SIGXCPU`, then `SIGKILL` 5 s later.
    pub cpu_seconds: Option<u64>,
    /// Wall-clock time: the parent kills the child after it.
    pub wall: Option<Duration>,
}

impl Limits {
    /// `defaults`, each overridden by the environment variable `{prefix}_MEMORY_MB`,
    /// `{prefix}_CPU_SECONDS` or `{prefix}_WALL_SECONDS` when set (`0` or `none`: no limit).
    pub fn from_env(prefix: &str, defaults: Limits) -> Result<Limits, String> {
        let read = |name: &str| -> Result<Option<Option<u64>>, String> {
            let var = format!("{prefix}_{name}");
            match std::env::var(&var) {
                Err(_) => Ok(None),
                Ok(v) if v.trim() == "none" || v.trim() == "0" => Ok(Some(None)),
                Ok(v) => v
                    .trim()
                    .parse::<u64>()
                    .map(|n| Some(Some(n)))
                    .map_err(|_| format!("{var} must be a whole number or `none` (got {v:?})")),
            }
        };
        let mut limits = defaults;
        if let Some(mb) = read("MEMORY_MB")? {
            limits.memory_bytes = mb.map(|m| m.saturating_mul(1 << 20));
        }
        if let Some(s) = read("CPU_SECONDS")? {
            limits.cpu_seconds = s;
        }
        if let Some(s) = read("WALL_SECONDS")? {
            limits.wall = s.map(Duration::from_secs);
        }
        Ok(limits)
    }

    /// The limits in words, for failure messages (`512 MiB of memory, 60 s of CPU`).
    pub fn describe(&self) -> String {
        let mut parts = Vec::new();
        if let Some(m) = self.memory_bytes {
            parts.push(format!("{} MiB of memory", m >> 20));
        }
        if let Some(c) = self.cpu_seconds {
            parts.push(format!("{c} s of CPU"));
        }
        if let Some(w) = self.wall {
            parts.push(format!("{} s of wall-clock time", w.as_secs()));
        }
        if parts.is_empty() {
            "none".into()
        } else {
            parts.join(", ")
        }
    }

    fn to_env(self) -> String {
        let mut parts = Vec::new();
        if let Some(m) = self.memory_bytes {
            parts.push(format!("data={m}"));
        }
        if let Some(c) = self.cpu_seconds {
            parts.push(format!("cpu={c}"));
        }
        parts.join(",")
    }
}

/// Where a task runs.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum Isolation {
    /// In a child that re-runs this executable when its `main` dispatched the task; else in
    /// process (logged once).
    #[default]
    Auto,
    /// In a child running this program (which must [`dispatch`] the task).
    Program(PathBuf),
    /// On a blocking thread of this process (no limits).
    InProcess,
}

/// How tasks of one kind are run: where, and under which limits.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Sandbox {
    /// Child or in process.
    pub isolation: Isolation,
    /// The child's limits.
    pub limits: Limits,
}

static REGISTERED: OnceLock<Vec<&'static str>> = OnceLock::new();

/// First thing in `main` of every binary that runs tasks: in a sandbox child, runs the task named
/// by [`TASK_ENV`] on the folder given as the first argument and exits; otherwise records which
/// tasks this executable can run as a child and returns.
pub fn dispatch(tasks: &[Task]) {
    let Some(name) = std::env::var_os(TASK_ENV) else {
        let _ = REGISTERED.set(tasks.iter().map(|t| t.name).collect());
        return;
    };
    let code = child_main(&name.to_string_lossy(), tasks);
    std::process::exit(code);
}

fn child_main(name: &str, tasks: &[Task]) -> i32 {
    if let Err(e) = apply_own_limits() {
        eprintln!("sandbox: cannot set the limits: {e}");
        return EXIT_SETUP;
    }
    let Some(task) = tasks.iter().find(|t| t.name == name) else {
        eprintln!("sandbox: this program has no task {name:?}");
        return EXIT_SETUP;
    };
    let Some(dir) = std::env::args_os().nth(1).map(PathBuf::from) else {
        eprintln!("sandbox: no task folder given");
        return EXIT_SETUP;
    };
    let reporter = Reporter {
        sink: Sink::Stdout,
        cancelled: Arc::new(AtomicBool::new(false)),
    };
    let outcome = (task.run)(&dir, &reporter).err();
    match write_outcome(&dir, &outcome) {
        Ok(()) => 0,
        Err(e) => {
            eprintln!("sandbox: cannot write the outcome: {e}");
            EXIT_SETUP
        }
    }
}

/// The child lowers its own limits before it touches its input; it also dies with its parent
/// and never writes a core file.
fn apply_own_limits() -> std::io::Result<()> {
    use rustix::process::{Resource, Rlimit, getrlimit, setrlimit};
    let lower = |resource: Resource, soft: u64, hard: u64| {
        let cap = |v: u64| Some(getrlimit(resource).maximum.map_or(v, |m| v.min(m)));
        setrlimit(
            resource,
            Rlimit {
                current: cap(soft),
                maximum: cap(hard),
            },
        )
    };
    lower(Resource::Core, 0, 0)?;
    rustix::process::set_parent_process_death_signal(Some(rustix::process::Signal::KILL))?;
    if rustix::process::getppid().is_none_or(|p| p.as_raw_nonzero().get() == 1) {
        // The parent died before the death signal was armed.
        std::process::exit(EXIT_SETUP);
    }
    let spec = std::env::var(LIMITS_ENV).unwrap_or_default();
    for part in spec.split(',').filter(|p| !p.is_empty()) {
        let bad = || std::io::Error::other(format!("bad limit {part:?}"));
        let (key, value) = part.split_once('=').ok_or_else(bad)?;
        let value: u64 = value.parse().map_err(|_| bad())?;
        match key {
            "data" => lower(Resource::Data, value, value)?,
            "cpu" => lower(Resource::Cpu, value, value.saturating_add(5))?,
            _ => return Err(bad()),
        }
    }
    Ok(())
}

#[derive(Serialize, Deserialize)]
struct Outcome {
    error: Option<TaskError>,
}

fn write_outcome(dir: &Path, error: &Option<TaskError>) -> std::io::Result<()> {
    let tmp = dir.join(format!("{OUTCOME_FILE}.tmp"));
    let bytes = serde_json::to_vec(&Outcome {
        error: error.clone(),
    })?;
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, dir.join(OUTCOME_FILE))
}

fn read_outcome(dir: &Path) -> Option<Result<(), TaskError>> {
    let bytes = std::fs::read(dir.join(OUTCOME_FILE)).ok()?;
    let outcome: Outcome = serde_json::from_slice(&bytes).ok()?;
    Some(match outcome.error {
        None => Ok(()),
        Some(e) => Err(e),
    })
}

/// Sets the flag when the run's future is dropped (a cancelled job), for tasks in process.
struct CancelOnDrop(Arc<AtomicBool>);

impl Drop for CancelOnDrop {
    fn drop(&mut self) {
        self.0.store(true, Ordering::Relaxed);
    }
}

impl Sandbox {
    /// A child of this executable (when it dispatches the task) under `limits`.
    pub fn new(limits: Limits) -> Self {
        Self {
            isolation: Isolation::Auto,
            limits,
        }
    }

    /// Whether `task` runs in a child process (else in process).
    pub fn isolates(&self, task: &Task) -> bool {
        self.program(task).is_some()
    }

    fn program(&self, task: &Task) -> Option<PathBuf> {
        match &self.isolation {
            Isolation::InProcess => None,
            Isolation::Program(p) => Some(p.clone()),
            Isolation::Auto => {
                let registered = REGISTERED
                    .get()
                    .is_some_and(|names| names.contains(&task.name));
                if registered {
                    std::env::current_exe().ok()
                } else {
                    static WARNED: AtomicBool = AtomicBool::new(false);
                    if !WARNED.swap(true, Ordering::Relaxed) {
                        tracing::warn!(
                            task = task.name,
                            "this executable does not dispatch sandbox tasks: running them in process, without limits"
                        );
                    }
                    None
                }
            }
        }
    }

    /// Runs `task` on `dir` (which holds its request; the task writes its results there) and
    /// calls `progress` with what it reports. Dropping the future kills the child (in process:
    /// tells the task it is cancelled).
    pub async fn run<P>(&self, task: &Task, dir: &Path, progress: P) -> Result<(), Failure>
    where
        P: Fn(f64, &str) + Send + Sync + 'static,
    {
        match self.program(task) {
            Some(program) => self.run_child(&program, task, dir, progress).await,
            None => {
                let cancelled = Arc::new(AtomicBool::new(false));
                let _guard = CancelOnDrop(cancelled.clone());
                let reporter = Reporter {
                    sink: Sink::Callback(Box::new(progress)),
                    cancelled,
                };
                let (run, dir) = (task.run, dir.to_owned());
                match tokio::task::spawn_blocking(move || run(&dir, &reporter)).await {
                    Ok(r) => r.map_err(Failure::Task),
                    Err(e) => Err(Failure::Died(format!("the {} task failed: {e}", task.name))),
                }
            }
        }
    }

    async fn run_child<P>(
        &self,
        program: &Path,
        task: &Task,
        dir: &Path,
        progress: P,
    ) -> Result<(), Failure>
    where
        P: Fn(f64, &str) + Send + Sync + 'static,
    {
        let _ = std::fs::remove_file(dir.join(OUTCOME_FILE));
        let mut child = tokio::process::Command::new(program)
            .arg(dir)
            .env(TASK_ENV, task.name)
            .env(LIMITS_ENV, self.limits.to_env())
            // The message of a panic or an allocation failure, not a backtrace, is what the
            // failure needs (and what fits the kept tail of its standard error).
            .env("RUST_BACKTRACE", "0")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .kill_on_drop(true)
            .spawn()
            .map_err(|e| {
                Failure::Io(format!(
                    "cannot start the {} process ({}): {e}",
                    task.name,
                    program.display()
                ))
            })?;
        let stdout = child.stdout.take();
        let stderr = child.stderr.take();
        let progress_lines = async move {
            let Some(stdout) = stdout else { return };
            let mut lines = tokio::io::BufReader::new(stdout);
            let mut line = Vec::new();
            loop {
                line.clear();
                match (&mut lines)
                    .take(MAX_LINE as u64 + 1)
                    .read_until(b'\n', &mut line)
                    .await
                {
                    Ok(0) | Err(_) => return,
                    Ok(_) => {}
                }
                if line.len() > MAX_LINE {
                    // Skip the rest of an overlong line.
                    let mut rest = Vec::new();
                    let _ = lines.read_until(b'\n', &mut rest).await;
                    continue;
                }
                if let Ok(p) = serde_json::from_slice::<ProgressLine>(&line) {
                    progress(p.progress, &p.message);
                }
            }
        };
        let tail = Arc::new(Mutex::new(Vec::<u8>::new()));
        let stderr_tail = {
            let tail = tail.clone();
            async move {
                let Some(mut stderr) = stderr else { return };
                let mut buf = [0u8; 4096];
                while let Ok(n) = stderr.read(&mut buf).await {
                    if n == 0 {
                        return;
                    }
                    let mut t = tail.lock().unwrap_or_else(|e| e.into_inner());
                    t.extend_from_slice(&buf[..n]);
                    let excess = t.len().saturating_sub(STDERR_TAIL);
                    t.drain(..excess);
                }
            }
        };
        let wait = async {
            let (status, (), ()) = tokio::join!(child.wait(), progress_lines, stderr_tail);
            status
        };
        let status = match self.limits.wall {
            Some(wall) => match tokio::time::timeout(wall, wait).await {
                Ok(s) => s,
                Err(_) => {
                    let _ = child.kill().await;
                    return Err(Failure::Died(format!(
                        "the {} process ran past its time limit and was stopped (limits: {})",
                        task.name,
                        self.limits.describe()
                    )));
                }
            },
            None => wait.await,
        }
        .map_err(|e| Failure::Io(format!("waiting for the {} process: {e}", task.name)))?;
        if status.success()
            && let Some(outcome) = read_outcome(dir)
        {
            return outcome.map_err(Failure::Task);
        }
        let tail = tail.lock().unwrap_or_else(|e| e.into_inner()).clone();
        let message = died(task.name, status, &self.limits, &last_line(&tail));
        tracing::warn!(task = task.name, %message, "sandboxed task died");
        Err(Failure::Died(message))
    }
}

/// The last non-empty line of the child's standard error (a panic's or an allocation failure's
/// message), shortened.
fn last_line(tail: &[u8]) -> String {
    let text = String::from_utf8_lossy(tail);
    let before_backtrace = text.split("stack backtrace:").next().unwrap_or("");
    let line = before_backtrace
        .lines()
        .rev()
        .map(str::trim)
        .find(|l| !l.is_empty() && !l.starts_with("note: "))
        .unwrap_or("");
    line.chars().take(300).collect()
}

/// How the child died, in words.
fn died(task: &str, status: ExitStatus, limits: &Limits, last: &str) -> String {
    let how = match status.signal() {
        Some(6) => {
            "was aborted (SIGABRT), e.g. by an allocation beyond its memory limit".to_owned()
        }
        Some(24) => "ran out of its CPU time (SIGXCPU)".to_owned(),
        Some(9) => {
            "was killed (SIGKILL): its CPU time limit, or the system out of memory".to_owned()
        }
        Some(11) => "crashed (SIGSEGV)".to_owned(),
        Some(s) => format!("was killed by signal {s}"),
        None => match status.code() {
            Some(EXIT_SETUP) => "could not set itself up".to_owned(),
            Some(101) => "panicked".to_owned(),
            Some(c) => format!("exited with status {c} without an outcome"),
            None => "ended without an outcome".to_owned(),
        },
    };
    let mut message = format!("the {task} process {how}");
    if !last.is_empty() {
        message.push_str(": ");
        message.push_str(last);
    }
    message.push_str(&format!(" (limits: {})", limits.describe()));
    message
}

/// Reads a JSON request the caller wrote into the task's folder (`name` in `dir`).
pub fn read_json<T: serde::de::DeserializeOwned>(dir: &Path, name: &str) -> Result<T, TaskError> {
    let bytes = std::fs::read(dir.join(name))
        .map_err(|e| TaskError::retryable(format!("reading {name}: {e}")))?;
    serde_json::from_slice(&bytes).map_err(|e| TaskError::permanent(format!("reading {name}: {e}")))
}

/// Writes a JSON file into the task's folder.
pub fn write_json<T: Serialize>(dir: &Path, name: &str, value: &T) -> Result<(), TaskError> {
    let bytes = serde_json::to_vec(value).map_err(TaskError::permanent)?;
    std::fs::write(dir.join(name), bytes)
        .map_err(|e| TaskError::retryable(format!("writing {name}: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn limits_read_from_the_environment_words_and_all() {
        let l = Limits {
            memory_bytes: Some(512 << 20),
            cpu_seconds: Some(60),
            wall: None,
        };
        assert_eq!(l.describe(), "512 MiB of memory, 60 s of CPU");
        assert_eq!(l.to_env(), format!("data={},cpu=60", 512u64 << 20));
        assert_eq!(Limits::default().describe(), "none");
        // No variable set under this prefix: the defaults.
        assert_eq!(Limits::from_env("SQUEEZEPOSE_TEST_UNSET_PREFIX", l), Ok(l));
    }

    #[test]
    fn a_death_is_told_in_words() {
        let l = Limits {
            memory_bytes: Some(64 << 20),
            ..Default::default()
        };
        let abort = ExitStatus::from_raw(6);
        let m = died("render", abort, &l, "memory allocation of 9 bytes failed");
        assert_eq!(
            m,
            "the render process was aborted (SIGABRT), e.g. by an allocation beyond its memory \
             limit: memory allocation of 9 bytes failed (limits: 64 MiB of memory)"
        );
        let exit3 = ExitStatus::from_raw(3 << 8);
        assert!(died("x", exit3, &l, "").contains("exited with status 3"));
        assert_eq!(
            last_line(b"thread panicked at x\nboom\n\nnote: run with `RUST_BACKTRACE=1`\n"),
            "boom"
        );
        assert_eq!(
            last_line(b"memory allocation of 9 bytes failed\nstack backtrace:\n  0: f\nnote: x\n"),
            "memory allocation of 9 bytes failed"
        );
    }
}
