//! Checkpoints: model weights under their PyTorch names in a standard
//! safetensors file, the model's JSON config in the metadata, and, for a
//! training checkpoint, everything a resumed run needs to continue bit for bit.
//!
//! What one file holds:
//!
//! | where | what |
//! |---|---|
//! | tensor `<param name>` | each model weight, `F32`, PyTorch layout (`linear.weight` is `[out, in]`) |
//! | tensor `optimizer.<param name>.exp_avg` / `.exp_avg_sq` | AdamW moments (training checkpoints) |
//! | tensor `ema.<param name>` | EMA shadow weights (training checkpoints with EMA) |
//! | metadata `format` | `"pt"`, as `safetensors.torch.save_file` writes |
//! | metadata `hint.config` | [`ModelConfig`] as JSON: architecture, preset, hyper-parameters, normalisation statistics |
//! | metadata `hint.training` | step, RNG state, AdamW hyper-parameters and per-parameter step counts, EMA decay, trainer extras |
//!
//! A PyTorch user opens the file with `safetensors.torch.load_file` and passes
//! the dict (minus the `optimizer.`/`ema.` entries) to `load_state_dict`.

pub mod error;
pub mod format;

pub use error::CheckpointError;

use crate::nn::ema::Ema;
use crate::nn::optim::{AdamW, AdamWConfig, Moments};
use crate::nn::params::{join_name, NamedTensors};
use crate::tensor::Tensor;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// Tensor-name prefix of the optimiser moments.
pub const OPTIMIZER_PREFIX: &str = "optimizer";
/// Tensor-name prefix of the EMA shadow weights.
pub const EMA_PREFIX: &str = "ema";
const CONFIG_KEY: &str = "hint.config";
const TRAINING_KEY: &str = "hint.training";

/// Per-feature normalisation statistics (z-scoring: `(x − mean) / std`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    /// Mean of each feature.
    pub mean: Vec<f32>,
    /// Standard deviation of each feature.
    pub std: Vec<f32>,
}

/// What a checkpoint's weights are: enough to rebuild the model and to
/// normalise its inputs the way it was trained.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelConfig {
    /// The architecture's name (e.g. `"hint-vae"`).
    pub architecture: String,
    /// The named size preset the model was built from (e.g. `"tiny"`, `"paper"`).
    pub preset: String,
    /// The hyper-parameters, as the model's own config type serialises them.
    pub hyperparameters: serde_json::Value,
    /// Normalisation statistics by name (e.g. `"motion"` → 262 means and stds).
    pub normalisation: BTreeMap<String, NormStats>,
}

/// Everything besides the weights that a resumed training run needs.
#[derive(Clone, Debug, PartialEq)]
pub struct TrainingState {
    /// Completed training steps.
    pub step: u64,
    /// The trainer's random generator ([`crate::tensor::SeededRng::state`]).
    pub rng_state: [u64; 4],
    /// The optimiser with its per-parameter moments.
    pub optimizer: AdamW,
    /// The EMA of the weights, when the run keeps one.
    pub ema: Option<Ema>,
    /// Trainer-specific counters (stage, sampler position, ...), opaque here.
    pub extra: serde_json::Value,
}

/// The JSON form of [`TrainingState`] minus its tensors.
#[derive(Serialize, Deserialize)]
struct TrainingMeta {
    step: u64,
    rng_state: [u64; 4],
    adamw: AdamWConfig,
    optimizer_steps: BTreeMap<String, u64>,
    ema_decay: Option<f64>,
    extra: serde_json::Value,
}

/// A loaded checkpoint.
#[derive(Clone, Debug, PartialEq)]
pub struct Checkpoint {
    /// The file it was read from (named in later errors).
    pub path: PathBuf,
    /// The model weights by PyTorch name.
    pub params: NamedTensors,
    /// The model's config.
    pub config: ModelConfig,
    /// Present in training checkpoints.
    pub training: Option<TrainingState>,
}

/// Saves model weights and config to `path` atomically (see
/// [`format::write_atomic`]).
pub fn save_model(
    path: &Path,
    params: &NamedTensors,
    config: &ModelConfig,
) -> Result<(), CheckpointError> {
    save(path, params, config, None)
}

/// Saves a training checkpoint: weights, config and [`TrainingState`], atomically.
///
/// Panics if a parameter name begins with the reserved `optimizer.` or `ema.`
/// prefixes, or if the optimiser or EMA hold a parameter the model lacks
/// (both are programming errors).
pub fn save_training(
    path: &Path,
    params: &NamedTensors,
    config: &ModelConfig,
    training: &TrainingState,
) -> Result<(), CheckpointError> {
    save(path, params, config, Some(training))
}

fn save(
    path: &Path,
    params: &NamedTensors,
    config: &ModelConfig,
    training: Option<&TrainingState>,
) -> Result<(), CheckpointError> {
    for name in params.names() {
        assert!(
            !is_reserved(name),
            "checkpoint::save: parameter `{name}` uses a reserved prefix"
        );
    }
    // Borrowed, not copied: the optimiser state alone is twice the model.
    let mut extra: Vec<(String, &Tensor)> = Vec::new();
    let mut metadata = HashMap::new();
    metadata.insert("format".to_string(), "pt".to_string());
    metadata.insert(CONFIG_KEY.to_string(), to_json(config));
    if let Some(tr) = training {
        let mut steps = BTreeMap::new();
        for (name, m) in tr.optimizer.all_moments() {
            assert!(
                params.contains(name),
                "checkpoint::save: optimiser state for unknown parameter `{name}`"
            );
            let base = join_name(OPTIMIZER_PREFIX, name);
            extra.push((join_name(&base, "exp_avg"), &m.exp_avg));
            extra.push((join_name(&base, "exp_avg_sq"), &m.exp_avg_sq));
            steps.insert(name.to_string(), m.step);
        }
        if let Some(ema) = &tr.ema {
            for (name, t) in ema.shadow().iter() {
                assert!(
                    params.contains(name),
                    "checkpoint::save: EMA of unknown parameter `{name}`"
                );
                extra.push((join_name(EMA_PREFIX, name), t));
            }
        }
        let meta = TrainingMeta {
            step: tr.step,
            rng_state: tr.rng_state,
            adamw: tr.optimizer.config,
            optimizer_steps: steps,
            ema_decay: tr.ema.as_ref().map(|e| e.decay()),
            extra: tr.extra.clone(),
        };
        metadata.insert(TRAINING_KEY.to_string(), to_json(&meta));
    }
    let all: Vec<(&str, &Tensor)> = params
        .iter()
        .chain(extra.iter().map(|(n, t)| (n.as_str(), *t)))
        .collect();
    let bytes = format::to_bytes(path, &all, metadata)?;
    format::write_atomic(path, &bytes)
}

fn to_json<T: Serialize>(value: &T) -> String {
    // Serialising plain structs of strings, numbers and maps with string keys
    // cannot fail; a failure would be a bug in this file.
    serde_json::to_string(value).expect("checkpoint metadata serialises to JSON")
}

fn is_reserved(name: &str) -> bool {
    [OPTIMIZER_PREFIX, EMA_PREFIX]
        .iter()
        .any(|p| name.strip_prefix(p).is_some_and(|r| r.starts_with('.')))
}

/// Loads a checkpoint written by [`save_model`] or [`save_training`], checking
/// the file's structure, dtypes, metadata and the consistency of the training
/// state with the weights. Use [`Checkpoint::expect_params`] (or
/// [`load_for`]) to check the weights against a model.
pub fn load(path: &Path) -> Result<Checkpoint, CheckpointError> {
    let bytes = std::fs::read(path).map_err(|source| CheckpointError::Io {
        path: path.to_path_buf(),
        action: "reading",
        source,
    })?;
    load_from_bytes(path, &bytes)
}

/// [`load`] on the bytes of a file already in memory; `path` names it in errors.
pub fn load_from_bytes(path: &Path, bytes: &[u8]) -> Result<Checkpoint, CheckpointError> {
    let raw = format::parse(path, bytes)?;
    let bad_meta = |detail: String| CheckpointError::BadMetadata {
        path: path.to_path_buf(),
        detail,
    };
    let config_text = raw.metadata.get(CONFIG_KEY).ok_or_else(|| {
        bad_meta(format!(
            "no `{CONFIG_KEY}` entry, so this is not a hint checkpoint"
        ))
    })?;
    let config: ModelConfig = serde_json::from_str(config_text)
        .map_err(|e| bad_meta(format!("`{CONFIG_KEY}` is not a valid model config: {e}")))?;

    let mut params = NamedTensors::new();
    let mut opt_tensors = NamedTensors::new();
    let mut ema_tensors = NamedTensors::new();
    let opt_dot = format!("{OPTIMIZER_PREFIX}.");
    let ema_dot = format!("{EMA_PREFIX}.");
    let stray: Vec<String> = raw
        .tensors
        .names()
        .filter(|n| is_reserved(n))
        .map(str::to_string)
        .collect();
    for (name, t) in raw.tensors {
        if let Some(rest) = name.strip_prefix(&opt_dot) {
            opt_tensors.insert(rest, t);
        } else if let Some(rest) = name.strip_prefix(&ema_dot) {
            ema_tensors.insert(rest, t);
        } else {
            params.insert(name, t);
        }
    }

    let training = match raw.metadata.get(TRAINING_KEY) {
        None => {
            if !stray.is_empty() {
                return Err(CheckpointError::Unexpected {
                    path: path.to_path_buf(),
                    names: stray,
                });
            }
            None
        }
        Some(text) => {
            let meta: TrainingMeta = serde_json::from_str(text).map_err(|e| {
                bad_meta(format!(
                    "`{TRAINING_KEY}` is not a valid training state: {e}"
                ))
            })?;
            Some(training_state(
                path,
                &params,
                meta,
                opt_tensors,
                ema_tensors,
            )?)
        }
    };
    Ok(Checkpoint {
        path: path.to_path_buf(),
        params,
        config,
        training,
    })
}

/// Rebuilds the optimiser and EMA from their tensors, checking that they
/// cover exactly the parameters they should, with the parameters' shapes.
fn training_state(
    path: &Path,
    params: &NamedTensors,
    meta: TrainingMeta,
    mut opt_tensors: NamedTensors,
    ema_tensors: NamedTensors,
) -> Result<TrainingState, CheckpointError> {
    let mut optimizer = AdamW::new(meta.adamw);
    let mut missing = Vec::new();
    for (name, &step) in &meta.optimizer_steps {
        let Some(p) = params.get(name) else {
            return Err(CheckpointError::Unexpected {
                path: path.to_path_buf(),
                names: vec![join_name(OPTIMIZER_PREFIX, name)],
            });
        };
        let mut take = |what: &str| {
            let key = join_name(name, what);
            let t = opt_tensors.remove(&key);
            if t.is_none() {
                missing.push(join_name(OPTIMIZER_PREFIX, &key));
            }
            t
        };
        let (Some(exp_avg), Some(exp_avg_sq)) = (take("exp_avg"), take("exp_avg_sq")) else {
            continue;
        };
        for (what, t) in [("exp_avg", &exp_avg), ("exp_avg_sq", &exp_avg_sq)] {
            expect_shape(
                path,
                &join_name(OPTIMIZER_PREFIX, &join_name(name, what)),
                t,
                p.shape(),
            )?;
        }
        optimizer.set_moments(
            name,
            Moments {
                step,
                exp_avg,
                exp_avg_sq,
            },
        );
    }
    if !missing.is_empty() {
        return Err(CheckpointError::Missing {
            path: path.to_path_buf(),
            names: missing,
        });
    }
    if !opt_tensors.is_empty() {
        return Err(CheckpointError::Unexpected {
            path: path.to_path_buf(),
            names: opt_tensors
                .names()
                .map(|n| join_name(OPTIMIZER_PREFIX, n))
                .collect(),
        });
    }
    let ema = match meta.ema_decay {
        Some(decay) if !(0.0..=1.0).contains(&decay) => {
            return Err(CheckpointError::BadMetadata {
                path: path.to_path_buf(),
                detail: format!("EMA decay {decay} is not in [0, 1]"),
            })
        }
        Some(decay) => {
            let expected = params.shapes();
            check_names_and_shapes(path, &ema_tensors, &expected, EMA_PREFIX)?;
            Some(Ema::from_shadow(decay, ema_tensors))
        }
        None if !ema_tensors.is_empty() => {
            return Err(CheckpointError::Unexpected {
                path: path.to_path_buf(),
                names: ema_tensors
                    .names()
                    .map(|n| join_name(EMA_PREFIX, n))
                    .collect(),
            })
        }
        None => None,
    };
    Ok(TrainingState {
        step: meta.step,
        rng_state: meta.rng_state,
        optimizer,
        ema,
        extra: meta.extra,
    })
}

fn expect_shape(
    path: &Path,
    name: &str,
    t: &Tensor,
    expected: &[usize],
) -> Result<(), CheckpointError> {
    if t.shape() == expected {
        return Ok(());
    }
    Err(CheckpointError::WrongShape {
        path: path.to_path_buf(),
        tensor: name.to_string(),
        expected: expected.to_vec(),
        found: t.shape().to_vec(),
    })
}

/// Checks that `found` holds exactly the names of `expected` with their
/// shapes; names in errors get `prefix` in front. Missing names are reported
/// before unexpected ones, and both before shape mismatches.
fn check_names_and_shapes(
    path: &Path,
    found: &NamedTensors,
    expected: &[(String, Vec<usize>)],
    prefix: &str,
) -> Result<(), CheckpointError> {
    let shown = |n: &str| join_name(prefix, n);
    let mut missing: Vec<String> = expected
        .iter()
        .filter(|(n, _)| !found.contains(n))
        .map(|(n, _)| shown(n))
        .collect();
    if !missing.is_empty() {
        missing.sort();
        return Err(CheckpointError::Missing {
            path: path.to_path_buf(),
            names: missing,
        });
    }
    let wanted: HashMap<&str, &[usize]> = expected
        .iter()
        .map(|(n, s)| (n.as_str(), s.as_slice()))
        .collect();
    let mut unexpected: Vec<String> = found
        .names()
        .filter(|n| !wanted.contains_key(n))
        .map(shown)
        .collect();
    if !unexpected.is_empty() {
        unexpected.sort();
        return Err(CheckpointError::Unexpected {
            path: path.to_path_buf(),
            names: unexpected,
        });
    }
    for (n, s) in expected {
        if let Some(t) = found.get(n) {
            expect_shape(path, &shown(n), t, s)?;
        }
    }
    Ok(())
}

impl Checkpoint {
    /// Checks the weights against a model's `(name, shape)` list: every name
    /// present, nothing extra, every shape equal.
    pub fn expect_params(&self, expected: &[(String, Vec<usize>)]) -> Result<(), CheckpointError> {
        check_names_and_shapes(&self.path, &self.params, expected, "")
    }
}

/// Loads the checkpoint at `path`, checks it against `params` (names and
/// shapes) and copies its weights into them. Returns the checkpoint for its
/// config and training state.
pub fn load_into(
    path: &Path,
    params: &[(String, crate::autograd::Var)],
) -> Result<Checkpoint, CheckpointError> {
    let c = load_for(path, &crate::nn::module::shapes(params))?;
    crate::nn::module::assign(params, &c.params);
    Ok(c)
}

/// [`load`] followed by [`Checkpoint::expect_params`].
pub fn load_for(
    path: &Path,
    expected: &[(String, Vec<usize>)],
) -> Result<Checkpoint, CheckpointError> {
    let c = load(path)?;
    c.expect_params(expected)?;
    Ok(c)
}
