//! SqueezePoseNet for squeezepose: the architecture as data ([`spec`]), its parameters
//! ([`weights`]), the ONNX file format ([`onnx`]: writer and reader, pure Rust), the one preprocessing
//! function shared by training, evaluation and serving ([`preprocess`]), and the inference engines
//! behind one trait ([`engine`]: tract by default, onnxruntime when its shared library is available).
//!
//! ```no_run
//! use squeezepose_model::{ModelMeta, ModelSpec, Weights, read_model, write_onnx};
//! let spec = ModelSpec::squeezenet11(224, 224);
//! let weights = Weights::kaiming(&spec, 42);
//! let bytes = write_onnx(&spec, &weights, &ModelMeta::default()).unwrap();
//! let back = read_model(&bytes).unwrap();
//! assert_eq!(back.weights, weights);
//! ```

pub mod bench;
pub mod engine;
pub mod jpeg_dc;
pub mod onnx;
pub mod preprocess;
pub mod spec;
pub mod weights;

pub use engine::{
    ChosenEngine, Engine, EngineError, EngineKind, EngineOptions, PoseModel, Prediction,
    choose_engine, find_ort_in, find_ort_library, load_engine,
};
pub use onnx::{LoadedModel, TrunkImport, read_model, read_squeezenet_trunk, write_onnx};
pub use preprocess::{ImageError, Preprocessor, RgbImage, preprocess};

pub use spec::{
    ConvLayer, FcLayer, FireLayer, IMAGENET_MEAN, IMAGENET_STD, Layer, MaxPoolLayer, ModelSpec,
    ParamKind, ParamSpec, RotationOutput,
};
pub use weights::{ModelMeta, ResizePolicy, Tensor, Weights};

/// Errors about model files, specs and weights.
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// The bytes are not a readable ONNX protobuf.
    #[error("not an ONNX file: {0}")]
    NotOnnx(String),
    /// A valid ONNX file that is not a squeezepose model (or not a SqueezeNet, for the trunk reader).
    #[error("not a squeezepose model: {0}")]
    NotOurs(String),
    /// A tensor is missing or has the wrong shape or values.
    #[error("bad weights: {0}")]
    Shape(String),
    /// The metadata is missing or invalid.
    #[error("bad model metadata: {0}")]
    Metadata(String),
    /// The spec is inconsistent.
    #[error("bad model spec: {0}")]
    Spec(String),
    /// Reading or writing a file failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        #[source]
        source: std::io::Error,
    },
}
