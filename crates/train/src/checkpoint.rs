//! Resumable checkpoints: one safetensors file holding the current weights (`w.*`), the Adam moments
//! (`m.*`, `v.*`), the best weights so far (`best.*`) and a JSON state (`state`: epoch, step count,
//! history, the run's fingerprint). Written to a temporary sibling and renamed, so a crash never
//! leaves a half-written checkpoint; only epochs whose loss stayed finite are written.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use serde::{Deserialize, Serialize};
use squeezepose_model::{Tensor as ModelTensor, Weights};

use crate::TrainError;
use crate::loss::LearnedWeighting;
use crate::train::{EpochRecord, Mode};

/// What a checkpoint must agree with to be resumed by a run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Fingerprint {
    /// Training mode.
    pub mode: Mode,
    /// Input `[width, height]`.
    pub input: [usize; 2],
    /// Seed.
    pub seed: u64,
    /// Training images.
    pub train_images: usize,
    /// Validation images.
    pub val_images: usize,
    /// Position normalization centre.
    pub position_centre: [f32; 3],
    /// Position normalization scale.
    pub position_scale: f32,
    /// The descriptor flattens the last feature map ([`squeezepose_model::ModelSpec::with_spatial_descriptor`]).
    #[serde(default)]
    pub spatial_descriptor: bool,
    /// Batches are augmented on the fly.
    #[serde(default)]
    pub augment: bool,
    /// Views are turned about their centres ([`crate::turn`]).
    #[serde(default)]
    pub turn: bool,
    /// Least share of real images per epoch.
    #[serde(default)]
    pub real_share: f64,
    /// The fixed β (`None`: learned weighting).
    #[serde(default)]
    pub beta: Option<f64>,
    /// Outputs of the rotation head (4: quaternion, 6: two matrix columns); checkpoints from
    /// before the columns head had 4.
    #[serde(default = "quaternion_outputs")]
    pub rotation_outputs: usize,
}

fn quaternion_outputs() -> usize {
    squeezepose_model::RotationOutput::Quaternion.width()
}

/// The state of a run after an epoch.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    /// The run it belongs to.
    pub fingerprint: Fingerprint,
    /// Last completed epoch (1-based).
    pub epoch: usize,
    /// Weights after that epoch (running statistics included).
    pub weights: Weights,
    /// Adam step count.
    pub adam_t: u64,
    /// Adam first moments.
    pub adam_m: BTreeMap<String, Tensor>,
    /// Adam second moments.
    pub adam_v: BTreeMap<String, Tensor>,
    /// Records of the epochs so far.
    pub history: Vec<EpochRecord>,
    /// Best validation epoch so far, its score and weights.
    pub best: Option<(usize, f64, Weights)>,
    /// The learned loss weighting's state (when the run learns it).
    pub weighting: Option<LearnedWeighting>,
}

#[derive(Serialize, Deserialize)]
struct State {
    fingerprint: Fingerprint,
    epoch: usize,
    adam_t: u64,
    history: Vec<EpochRecord>,
    best: Option<(usize, f64)>,
    #[serde(default)]
    weighting: Option<LearnedWeighting>,
}

fn err(path: &Path, message: impl Into<String>) -> TrainError {
    TrainError::Checkpoint {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

fn weights_to(
    map: &mut HashMap<String, Tensor>,
    prefix: &str,
    w: &Weights,
) -> Result<(), TrainError> {
    for (name, t) in w.iter() {
        map.insert(
            format!("{prefix}{name}"),
            Tensor::from_slice(&t.data, t.shape.as_slice(), &Device::Cpu)?,
        );
    }
    Ok(())
}

fn weights_from(map: &HashMap<String, Tensor>, prefix: &str) -> Result<Weights, TrainError> {
    let mut w = Weights::new();
    for (k, t) in map {
        if let Some(name) = k.strip_prefix(prefix) {
            let data = t.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            w.insert(name, ModelTensor::new(t.dims().to_vec(), data)?);
        }
    }
    Ok(w)
}

/// Writes `ck` to `path` atomically.
pub fn save(path: &Path, ck: &Checkpoint) -> Result<(), TrainError> {
    let mut map = HashMap::new();
    weights_to(&mut map, "w.", &ck.weights)?;
    if let Some((_, _, w)) = &ck.best {
        weights_to(&mut map, "best.", w)?;
    }
    for (prefix, moments) in [("m.", &ck.adam_m), ("v.", &ck.adam_v)] {
        for (name, t) in moments {
            map.insert(
                format!("{prefix}{name}"),
                t.to_device(&Device::Cpu)?.to_dtype(DType::F32)?,
            );
        }
    }
    let state = State {
        fingerprint: ck.fingerprint.clone(),
        epoch: ck.epoch,
        adam_t: ck.adam_t,
        history: ck.history.clone(),
        best: ck.best.as_ref().map(|(e, s, _)| (*e, *s)),
        weighting: ck.weighting,
    };
    let json = serde_json::to_vec(&state).expect("state serializes");
    let len = json.len();
    map.insert("state".into(), Tensor::from_vec(json, len, &Device::Cpu)?);
    if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| err(path, e.to_string()))?;
    }
    let tmp: PathBuf = path.with_extension("tmp");
    candle_core::safetensors::save(&map, &tmp).map_err(|e| err(path, e.to_string()))?;
    std::fs::rename(&tmp, path).map_err(|e| err(path, e.to_string()))
}

/// Reads a checkpoint written by [`save`]; moments are placed on `device`.
pub fn load(path: &Path, device: &Device) -> Result<Checkpoint, TrainError> {
    let map =
        candle_core::safetensors::load(path, &Device::Cpu).map_err(|e| err(path, e.to_string()))?;
    let state = map
        .get("state")
        .ok_or_else(|| err(path, "no state record (not a training checkpoint)"))?;
    let state: State =
        serde_json::from_slice(&state.to_vec1::<u8>()?).map_err(|e| err(path, e.to_string()))?;
    let moments = |prefix: &str| -> Result<BTreeMap<String, Tensor>, TrainError> {
        let mut out = BTreeMap::new();
        for (k, t) in &map {
            if let Some(name) = k.strip_prefix(prefix) {
                out.insert(name.to_string(), t.to_device(device)?);
            }
        }
        Ok(out)
    };
    let adam_m = moments("m.")?;
    let adam_v = moments("v.")?;
    let best = match state.best {
        Some((e, s)) => Some((e, s, weights_from(&map, "best.")?)),
        None => None,
    };
    Ok(Checkpoint {
        fingerprint: state.fingerprint,
        epoch: state.epoch,
        weights: weights_from(&map, "w.")?,
        adam_t: state.adam_t,
        adam_m,
        adam_v,
        history: state.history,
        best,
        weighting: state.weighting,
    })
}
