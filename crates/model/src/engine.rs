//! Inference engines behind one trait.
//!
//! - [`TractEngine`] (default, pure Rust): the file is loaded once, its batch dimension concretized
//!   to 1 and optimized into one plan; a bounded pool of run states (one per worker) shares that
//!   plan, each warmed up at load. [`Engine::infer`] blocks the calling thread (call it from a
//!   blocking pool, never on an async reactor) and waits when all states are busy, so concurrency
//!   is bounded by [`EngineOptions::workers`].
//! - [`OrtEngine`]: onnxruntime through the `ort` crate, loading `libonnxruntime.so` at run time
//!   from [`EngineOptions::ort_library`] (the `ORT_DYLIB_PATH` of the CLI; the PyPI wheel
//!   `onnxruntime` ships the library in `onnxruntime/capi/`), so building needs no download.
//! - [`EngineKind::Auto`] (the default of every command and service; the library's is tract) takes onnxruntime when its
//!   library can be found and loads ([`find_ort_library`]: the configured path, a copy beside the
//!   executable or in the image's `/usr/lib/squeezepose`, a system installation, or the Python
//!   package `onnxruntime`), tract otherwise. [`choose_engine`] settles it once per process, so
//!   that every model of a server runs on the engine it reports.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Condvar, Mutex};

use tract_linalg::multithread::{Executor, multithread_tract_scope};
use tract_onnx::prelude::*;

use crate::ModelError;
use crate::onnx::{INPUT_NAME, LoadedModel, ORIENTATION_OUTPUT, POSITION_OUTPUT, read_model};
use crate::preprocess::{ImageError, Preprocessor};

/// One pose estimate as the network outputs it: camera-to-world position (world metres) and unit
/// quaternion (w, x, y, z), not yet canonicalized to w ≥ 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Prediction {
    /// Camera centre in world coordinates.
    pub position: [f32; 3],
    /// Orientation quaternion (w, x, y, z), unit norm.
    pub orientation: [f32; 4],
}

/// Errors of loading and running an engine.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// The model file is unusable.
    #[error(transparent)]
    Model(#[from] ModelError),
    /// An image could not be preprocessed.
    #[error(transparent)]
    Image(#[from] ImageError),
    /// The onnxruntime library is not available (not configured, missing or incompatible).
    #[error("onnxruntime is not available: {0}")]
    OrtUnavailable(String),
    /// The backend failed to load or run the graph.
    #[error("{engine} failed: {message}")]
    Backend {
        /// `tract` or `onnxruntime`.
        engine: &'static str,
        /// The backend's message.
        message: String,
    },
    /// The input tensor has the wrong length for the batch size.
    #[error("input has {got} floats, {expected} expected for {n} images of 3x{height}x{width}")]
    InputShape {
        /// Floats given.
        got: usize,
        /// Floats needed.
        expected: usize,
        /// Batch size.
        n: usize,
        /// Model input width.
        width: usize,
        /// Model input height.
        height: usize,
    },
}

/// An inference backend for one model. Implementations are shareable across threads.
pub trait Engine: Send + Sync {
    /// `tract` or `onnxruntime`.
    fn name(&self) -> &'static str;
    /// Input `(width, height)` of the model.
    fn input_size(&self) -> (usize, usize);
    /// Runs `n` preprocessed images (`input` holds `n * 3 * H * W` floats, image after image in
    /// the [`crate::preprocess`] layout) and returns one prediction per image, in order. Blocks the
    /// calling thread.
    fn infer(&self, input: &[f32], n: usize) -> Result<Vec<Prediction>, EngineError>;
}

/// Which backend to load.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum EngineKind {
    /// Pure-Rust tract (the library default: deterministic, nothing to find; the commands and
    /// services default to `Auto`).
    #[default]
    Tract,
    /// onnxruntime (shared library loaded at run time).
    Ort,
    /// onnxruntime when its library can be found and loads, tract otherwise.
    Auto,
}

impl EngineKind {
    /// Parses `tract`, `ort` (or `onnxruntime`) and `auto`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "tract" => Some(Self::Tract),
            "ort" | "onnxruntime" => Some(Self::Ort),
            "auto" => Some(Self::Auto),
            _ => None,
        }
    }
}

/// How to load an engine.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EngineOptions {
    /// Backend choice.
    pub kind: EngineKind,
    /// Threads one inference may use (intra-op). 1 gives the lowest per-request cost under load.
    pub threads: usize,
    /// Maximum concurrent inferences (run states / sessions kept); further callers wait.
    pub workers: usize,
    /// Path of `libonnxruntime.so` for [`EngineKind::Ort`] / [`EngineKind::Auto`].
    pub ort_library: Option<PathBuf>,
}

impl Default for EngineOptions {
    fn default() -> Self {
        Self {
            kind: EngineKind::Tract,
            threads: 1,
            workers: std::thread::available_parallelism().map_or(1, |n| n.get()),
            ort_library: None,
        }
    }
}

/// The engine a process settled on ([`choose_engine`]).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ChosenEngine {
    /// The options to load every model with: `kind` is [`EngineKind::Tract`] or
    /// [`EngineKind::Ort`] (never `Auto`), and an onnxruntime engine names its library.
    pub options: EngineOptions,
    /// `tract` or `onnxruntime`, as [`Engine::name`] says.
    pub name: &'static str,
    /// Why: the library onnxruntime was loaded from, or why `auto` fell back to tract.
    pub detail: String,
}

/// Settles which engine `options` mean in this process: `Auto` becomes onnxruntime when
/// [`find_ort_library`] finds a library that loads, tract otherwise (with the reason); `Ort`
/// fails when no library loads. Loading the library is process-wide and final.
pub fn choose_engine(options: &EngineOptions) -> Result<ChosenEngine, EngineError> {
    let tract = |detail: String| ChosenEngine {
        options: EngineOptions {
            kind: EngineKind::Tract,
            ort_library: None,
            ..options.clone()
        },
        name: "tract",
        detail,
    };
    if options.kind == EngineKind::Tract {
        return Ok(tract("requested".into()));
    }
    let loaded = find_ort_library(options.ort_library.as_deref())
        .map_err(EngineError::OrtUnavailable)
        .and_then(|library| init_ort(Some(&library)).map(|()| library));
    match (loaded, options.kind) {
        (Ok(library), _) => Ok(ChosenEngine {
            detail: library.display().to_string(),
            options: EngineOptions {
                kind: EngineKind::Ort,
                ort_library: Some(library),
                ..options.clone()
            },
            name: "onnxruntime",
        }),
        (Err(EngineError::OrtUnavailable(why)), EngineKind::Auto) => {
            Ok(tract(format!("onnxruntime unavailable: {why}")))
        }
        (Err(e), _) => Err(e),
    }
}

/// Where `libonnxruntime.so` is: `configured` when given (the `--ort-library` flag or
/// `ORT_DYLIB_PATH`), else the first found of: beside the executable (and in its `../lib`), the
/// container image's `/usr/lib/squeezepose`, the system's library folders, and the Python package
/// `onnxruntime` of the `python3` on `PATH`. The error says where it looked.
pub fn find_ort_library(configured: Option<&Path>) -> Result<PathBuf, String> {
    if let Some(path) = configured {
        return Ok(path.to_owned());
    }
    // Looked for once per process (it may ask Python).
    static FOUND: std::sync::OnceLock<Result<PathBuf, String>> = std::sync::OnceLock::new();
    FOUND.get_or_init(search_ort_library).clone()
}

fn search_ort_library() -> Result<PathBuf, String> {
    let mut dirs = Vec::new();
    if let Some(exe_dir) = std::env::current_exe()
        .ok()
        .and_then(|e| e.parent().map(Path::to_owned))
    {
        dirs.push(exe_dir.join("../lib"));
        dirs.push(exe_dir);
    }
    dirs.extend(
        [
            "/usr/lib/squeezepose",
            "/usr/local/lib",
            "/usr/lib",
            "/usr/lib/x86_64-linux-gnu",
            "/usr/lib/aarch64-linux-gnu",
            "/opt/onnxruntime/lib",
        ]
        .map(PathBuf::from),
    );
    if let Some(found) = find_ort_in(&dirs) {
        return Ok(found);
    }
    if let Some(capi) = python_onnxruntime_dir()
        && let Some(found) = find_ort_in(&[capi.join("capi")])
    {
        return Ok(found);
    }
    Err(format!(
        "no libonnxruntime.so in {} or in a Python onnxruntime package (set ORT_DYLIB_PATH)",
        dirs.iter()
            .map(|d| d.display().to_string())
            .collect::<Vec<_>>()
            .join(", ")
    ))
}

/// The first `libonnxruntime.so` (or versioned `libonnxruntime.so.1…`) file in `dirs`, in order.
pub fn find_ort_in(dirs: &[PathBuf]) -> Option<PathBuf> {
    dirs.iter().find_map(|dir| {
        let plain = dir.join("libonnxruntime.so");
        if plain.is_file() {
            return Some(plain);
        }
        let mut versioned: Vec<PathBuf> = std::fs::read_dir(dir)
            .ok()?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_file()
                    && p.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.starts_with("libonnxruntime.so."))
            })
            .collect();
        versioned.sort();
        versioned.pop()
    })
}

/// The folder of the `onnxruntime` Python package, asked of `python3` (at most 10 s).
fn python_onnxruntime_dir() -> Option<PathBuf> {
    use std::process::{Command, Stdio};
    let mut child = Command::new("python3")
        .args([
            "-c",
            "import os, onnxruntime; print(os.path.dirname(onnxruntime.__file__))",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .ok()?;
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(10);
    loop {
        match child.try_wait() {
            Ok(Some(status)) if status.success() => break,
            Ok(None) if std::time::Instant::now() < deadline => {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                return None;
            }
        }
    }
    let mut out = String::new();
    std::io::Read::read_to_string(&mut child.stdout.take()?, &mut out).ok()?;
    let dir = PathBuf::from(out.trim());
    dir.is_dir().then_some(dir)
}

/// Loads an engine for the ONNX file `bytes` (one of ours: see [`crate::onnx::read_model`]).
pub fn load_engine(bytes: &[u8], options: &EngineOptions) -> Result<Arc<dyn Engine>, EngineError> {
    let model = read_model(bytes)?;
    let size = (model.spec.input_width, model.spec.input_height);
    load_engine_for(bytes, size, options)
}

fn load_engine_for(
    bytes: &[u8],
    size: (usize, usize),
    options: &EngineOptions,
) -> Result<Arc<dyn Engine>, EngineError> {
    let chosen;
    let options = match options.kind {
        EngineKind::Tract => options,
        EngineKind::Ort | EngineKind::Auto => {
            chosen = choose_engine(options)?;
            if options.kind == EngineKind::Auto && chosen.name == "tract" {
                tracing::info!(reason = %chosen.detail, "using tract");
            }
            &chosen.options
        }
    };
    match options.kind {
        EngineKind::Ort => Ok(Arc::new(OrtEngine::load(bytes, size, options)?)),
        EngineKind::Tract | EngineKind::Auto => {
            Ok(Arc::new(TractEngine::load(bytes, size, options)?))
        }
    }
}

/// A checked-out resource pool: `take` blocks until an item is free; the guard returns it.
struct Pool<T> {
    items: Mutex<Vec<T>>,
    freed: Condvar,
}

impl<T> Pool<T> {
    fn new(items: Vec<T>) -> Self {
        Self {
            items: Mutex::new(items),
            freed: Condvar::new(),
        }
    }

    fn take(&self) -> PoolGuard<'_, T> {
        let mut items = self.items.lock().unwrap_or_else(|e| e.into_inner());
        loop {
            if let Some(item) = items.pop() {
                return PoolGuard {
                    pool: self,
                    item: Some(item),
                };
            }
            items = self.freed.wait(items).unwrap_or_else(|e| e.into_inner());
        }
    }

    /// Takes up to `n` items without waiting for more than the first.
    fn take_up_to(&self, n: usize) -> Vec<PoolGuard<'_, T>> {
        let mut out = vec![self.take()];
        let mut items = self.items.lock().unwrap_or_else(|e| e.into_inner());
        while out.len() < n {
            match items.pop() {
                Some(item) => out.push(PoolGuard {
                    pool: self,
                    item: Some(item),
                }),
                None => break,
            }
        }
        out
    }
}

struct PoolGuard<'a, T> {
    pool: &'a Pool<T>,
    item: Option<T>,
}

impl<T> std::ops::Deref for PoolGuard<'_, T> {
    type Target = T;
    fn deref(&self) -> &T {
        self.item.as_ref().expect("present until drop")
    }
}

impl<T> std::ops::DerefMut for PoolGuard<'_, T> {
    fn deref_mut(&mut self) -> &mut T {
        self.item.as_mut().expect("present until drop")
    }
}

impl<T> Drop for PoolGuard<'_, T> {
    fn drop(&mut self) {
        if let Some(item) = self.item.take() {
            self.pool
                .items
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .push(item);
            self.pool.freed.notify_one();
        }
    }
}

fn check_input(
    input: &[f32],
    n: usize,
    (width, height): (usize, usize),
) -> Result<(), EngineError> {
    let expected = n * 3 * width * height;
    if input.len() != expected || n == 0 {
        return Err(EngineError::InputShape {
            got: input.len(),
            expected,
            n,
            width,
            height,
        });
    }
    Ok(())
}

/// The tract backend: one optimized batch-1 plan, a pool of warmed-up run states.
pub struct TractEngine {
    size: (usize, usize),
    states: Pool<TypedSimpleState>,
    executor: Executor,
    threads: usize,
}

fn tract_err(e: impl std::fmt::Display) -> EngineError {
    EngineError::Backend {
        engine: "tract",
        message: format!("{e:#}"),
    }
}

impl TractEngine {
    /// Loads `bytes` with input `size = (width, height)`, concretized to batch 1 and optimized.
    pub fn load(
        bytes: &[u8],
        size: (usize, usize),
        options: &EngineOptions,
    ) -> Result<Self, EngineError> {
        let (w, h) = size;
        let plan = tract_onnx::onnx()
            .model_for_read(&mut Cursor::new(bytes))
            .map_err(tract_err)?
            .with_input_fact(0, f32::fact([1, 3, h, w]).into())
            .map_err(tract_err)?
            .into_optimized()
            .map_err(tract_err)?
            .into_runnable()
            .map_err(tract_err)?;
        let threads = options.threads.max(1);
        let executor = if threads > 1 {
            Executor::multithread(threads)
        } else {
            Executor::SingleThread
        };
        let workers = options.workers.max(1);
        let mut states = Vec::with_capacity(workers);
        let zeros = vec![0f32; 3 * w * h];
        for _ in 0..workers {
            let mut state = TypedSimpleState::new(&plan).map_err(tract_err)?;
            // Warm-up: allocates the state's buffers and pages the weights in.
            run_tract(&mut state, &zeros, size, &executor)?;
            states.push(state);
        }
        Ok(Self {
            size,
            states: Pool::new(states),
            executor,
            threads,
        })
    }
}

fn run_tract(
    state: &mut TypedSimpleState,
    image: &[f32],
    (w, h): (usize, usize),
    executor: &Executor,
) -> Result<Prediction, EngineError> {
    let input = Tensor::from_shape::<f32>(&[1, 3, h, w], image).map_err(tract_err)?;
    let outputs = match executor {
        Executor::SingleThread => state.run(tvec!(input.into())),
        pool => multithread_tract_scope(pool.clone(), || state.run(tvec!(input.into()))),
    }
    .map_err(tract_err)?;
    let get = |i: usize, len: usize| -> Result<Vec<f32>, EngineError> {
        let v = outputs.get(i).ok_or_else(|| tract_err("missing output"))?;
        let view = v.to_plain_array_view::<f32>().map_err(tract_err)?;
        let s: Vec<f32> = view.iter().copied().collect();
        if s.len() != len {
            return Err(tract_err(format!(
                "output {i} has {} values, {len} expected",
                s.len()
            )));
        }
        Ok(s)
    };
    let p = get(0, 3)?;
    let q = get(1, 4)?;
    Ok(Prediction {
        position: [p[0], p[1], p[2]],
        orientation: [q[0], q[1], q[2], q[3]],
    })
}

impl Engine for TractEngine {
    fn name(&self) -> &'static str {
        "tract"
    }

    fn input_size(&self) -> (usize, usize) {
        self.size
    }

    fn infer(&self, input: &[f32], n: usize) -> Result<Vec<Prediction>, EngineError> {
        check_input(input, n, self.size)?;
        let len = 3 * self.size.0 * self.size.1;
        if n > 1 && self.threads > 1 {
            // Data parallelism over the batch: one single-threaded state per thread.
            let mut states = self.states.take_up_to(self.threads.min(n));
            let k = states.len();
            let chunk = n.div_ceil(k);
            let size = self.size;
            let results: Vec<Result<Vec<Prediction>, EngineError>> = std::thread::scope(|s| {
                let handles: Vec<_> = states
                    .iter_mut()
                    .zip(input.chunks(chunk * len))
                    .map(|(state, part)| {
                        s.spawn(move || {
                            part.chunks_exact(len)
                                .map(|img| run_tract(state, img, size, &Executor::SingleThread))
                                .collect::<Result<Vec<_>, _>>()
                        })
                    })
                    .collect();
                handles
                    .into_iter()
                    .map(|h| {
                        h.join()
                            .unwrap_or_else(|_| Err(tract_err("worker panicked")))
                    })
                    .collect()
            });
            let mut out = Vec::with_capacity(n);
            for r in results {
                out.extend(r?);
            }
            return Ok(out);
        }
        let mut state = self.states.take();
        input
            .chunks_exact(len)
            .map(|img| run_tract(&mut state, img, self.size, &self.executor))
            .collect()
    }
}

/// The onnxruntime backend: a pool of sessions on the dynamically loaded library.
pub struct OrtEngine {
    size: (usize, usize),
    sessions: Pool<ort::session::Session>,
}

fn ort_err(e: impl std::fmt::Display) -> EngineError {
    EngineError::Backend {
        engine: "onnxruntime",
        message: e.to_string(),
    }
}

/// Loads the onnxruntime shared library once per process. Missing or unconfigured paths are
/// reported without touching `ort`; once `ort` has tried a library, its outcome is final for the
/// process (the library cannot be unloaded or swapped).
fn init_ort(library: Option<&Path>) -> Result<(), EngineError> {
    static INIT: Mutex<Option<Result<(), String>>> = Mutex::new(None);
    let mut done = INIT.lock().unwrap_or_else(|e| e.into_inner());
    if let Some(r) = done.as_ref() {
        return r.clone().map_err(EngineError::OrtUnavailable);
    }
    let path = library.ok_or_else(|| {
        EngineError::OrtUnavailable(
            "no library configured (set ORT_DYLIB_PATH to libonnxruntime.so)".into(),
        )
    })?;
    if !path.is_file() {
        return Err(EngineError::OrtUnavailable(format!(
            "{} is not a file",
            path.display()
        )));
    }
    let path_str = path.display().to_string();
    // `ort` panics (rather than erroring) when the library cannot be loaded or is too old.
    let outcome = std::panic::catch_unwind(|| {
        ort::init_from(path_str.clone())
            .with_name("squeezepose")
            .commit()
            .map(|_| ())
            .map_err(|e| e.to_string())
    });
    let result = match outcome {
        Ok(r) => r,
        Err(panic) => Err(panic
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "loading the library panicked".into())),
    };
    *done = Some(result.clone());
    result.map_err(EngineError::OrtUnavailable)
}

impl OrtEngine {
    /// Loads `bytes` into `options.workers` onnxruntime sessions with `options.threads` intra-op
    /// threads each (graph optimizations at the highest level), warmed up.
    pub fn load(
        bytes: &[u8],
        size: (usize, usize),
        options: &EngineOptions,
    ) -> Result<Self, EngineError> {
        init_ort(options.ort_library.as_deref())?;
        use ort::session::builder::GraphOptimizationLevel;
        let mut sessions = Vec::new();
        for _ in 0..options.workers.max(1) {
            let session = ort::session::Session::builder()
                .map_err(ort_err)?
                .with_optimization_level(GraphOptimizationLevel::Level3)
                .map_err(ort_err)?
                .with_intra_threads(options.threads.max(1))
                .map_err(ort_err)?
                .with_inter_threads(1)
                .map_err(ort_err)?
                .commit_from_memory(bytes)
                .map_err(ort_err)?;
            sessions.push(session);
        }
        let engine = Self {
            size,
            sessions: Pool::new(sessions),
        };
        let zeros = vec![0f32; 3 * size.0 * size.1];
        for _ in 0..options.workers.max(1) {
            engine.infer(&zeros, 1)?;
        }
        Ok(engine)
    }
}

impl Engine for OrtEngine {
    fn name(&self) -> &'static str {
        "onnxruntime"
    }

    fn input_size(&self) -> (usize, usize) {
        self.size
    }

    fn infer(&self, input: &[f32], n: usize) -> Result<Vec<Prediction>, EngineError> {
        check_input(input, n, self.size)?;
        let (w, h) = self.size;
        let tensor =
            ort::value::TensorRef::from_array_view(([n, 3, h, w], input)).map_err(ort_err)?;
        let mut session = self.sessions.take();
        let outputs = session
            .run(ort::inputs![INPUT_NAME => tensor])
            .map_err(ort_err)?;
        let extract = |name: &str, k: usize| -> Result<Vec<f32>, EngineError> {
            let v = outputs
                .get(name)
                .ok_or_else(|| ort_err(format!("no output {name}")))?;
            let (_, data) = v.try_extract_tensor::<f32>().map_err(ort_err)?;
            if data.len() != n * k {
                return Err(ort_err(format!(
                    "{name} has {} values, {} expected",
                    data.len(),
                    n * k
                )));
            }
            Ok(data.to_vec())
        };
        let p = extract(POSITION_OUTPUT, 3)?;
        let q = extract(ORIENTATION_OUTPUT, 4)?;
        Ok((0..n)
            .map(|i| Prediction {
                position: [p[3 * i], p[3 * i + 1], p[3 * i + 2]],
                orientation: [q[4 * i], q[4 * i + 1], q[4 * i + 2], q[4 * i + 3]],
            })
            .collect())
    }
}

/// A model ready to serve: its file contents, preprocessing and engine.
pub struct PoseModel {
    /// Spec, weights and metadata read from the file.
    pub model: LoadedModel,
    /// The preprocessing the file prescribes.
    pub preprocessor: Preprocessor,
    /// The inference backend.
    pub engine: Arc<dyn Engine>,
}

impl PoseModel {
    /// Reads one of our ONNX files and loads an engine for it.
    pub fn load(bytes: &[u8], options: &EngineOptions) -> Result<Self, EngineError> {
        let model = read_model(bytes)?;
        let size = (model.spec.input_width, model.spec.input_height);
        let engine = load_engine_for(bytes, size, options)?;
        let preprocessor = Preprocessor::for_model(&model.spec, &model.meta);
        Ok(Self {
            model,
            preprocessor,
            engine,
        })
    }

    /// [`PoseModel::load`] from a file.
    pub fn load_file(path: impl AsRef<Path>, options: &EngineOptions) -> Result<Self, EngineError> {
        let path = path.as_ref();
        let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::load(&bytes, options)
    }

    /// Decodes, preprocesses and runs one encoded image (JPEG or PNG). Blocks.
    pub fn predict(&self, image: &[u8]) -> Result<Prediction, EngineError> {
        let tensor = self.preprocessor.run(image)?;
        let mut out = self.engine.infer(&tensor, 1)?;
        Ok(out.remove(0))
    }
}
