//! Checkpoints: a folder with `model.safetensors` (the weights), `config.json` (the training
//! spec, the network shape and the train-split normalisation: everything needed to rebuild
//! inputs) and `metrics.json` (train and val metrics side by side, with the two baselines).

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::path::Path;

use super::model::{ModelConfig, load_checkpoint};
use super::train::{DataSpec, MetricsFile, TrainSpec, TrainedModel};
use crate::data::types::NUSCENES_ATTRIBUTION;
use crate::observation::{N_OUT, Normalizer};
use crate::planner::LearnedPlanner;
use crate::util::io::{write_atomic, write_json};

/// `config.json` of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointConfig {
    pub format: String,
    pub train: TrainSpec,
    pub data: DataSpec,
    pub model: ModelConfig,
    /// The feature layout the network reads: one name per input, in order
    /// ([`crate::observation::InputSet::feature_names`] of `train.inputs`).
    pub feature_names: Vec<String>,
    pub normalizer: Normalizer,
    /// Epoch (1-based) whose weights were kept.
    pub best_epoch: usize,
    pub attribution: String,
}

/// Attribution of outputs derived from a data version.
pub fn data_attribution(version: &str) -> &'static str {
    if version == "highway-env" {
        "highway-env (MIT); no nuScenes data"
    } else {
        NUSCENES_ATTRIBUTION
    }
}

/// The checkpoint format tag in `config.json`.
pub const CHECKPOINT_FORMAT: &str = "sim-eval-checkpoint-v2";

/// Write `model.safetensors` and `config.json` into `dir` (the weights first, so a folder
/// with a config always has its weights).
pub fn write_checkpoint_files(dir: &Path, trained: &TrainedModel) -> Result<()> {
    write_atomic(&dir.join("model.safetensors"), &trained.weights)?;
    write_json(&dir.join("config.json"), &trained.config)
}

/// Write `model.safetensors`, `config.json` and `metrics.json` into `dir`.
pub fn write_checkpoint(dir: &Path, trained: &TrainedModel, metrics: &MetricsFile) -> Result<()> {
    write_checkpoint_files(dir, trained)?;
    write_json(&dir.join("metrics.json"), metrics)
}

/// Read a checkpoint folder's config.
pub fn read_config(dir: &Path) -> Result<CheckpointConfig> {
    if !dir.is_dir() {
        bail!(
            "checkpoint {} does not exist (expected a folder with config.json and model.safetensors)",
            dir.display()
        );
    }
    let path = dir.join("config.json");
    let text = std::fs::read_to_string(&path)
        .with_context(|| format!("cannot read {}", path.display()))?;
    let cfg: CheckpointConfig = serde_json::from_str(&text).map_err(|e| {
        anyhow::anyhow!(
            "{}: malformed checkpoint config at line {} column {}: {e}",
            path.display(),
            e.line(),
            e.column()
        )
    })?;
    if cfg.format != CHECKPOINT_FORMAT {
        bail!(
            "{}: format {:?} is not {CHECKPOINT_FORMAT:?}",
            path.display(),
            cfg.format
        );
    }
    let n_in = cfg.train.inputs.n_features();
    cfg.normalizer
        .check(n_in)
        .with_context(|| format!("{}: bad normalizer", path.display()))?;
    if cfg.model.n_in != n_in || cfg.model.n_out != N_OUT {
        bail!(
            "{}: the model maps {} features to {} outputs, but its inputs {} have {n_in} features and plans {N_OUT} outputs",
            path.display(),
            cfg.model.n_in,
            cfg.model.n_out,
            cfg.train.inputs
        );
    }
    let expected = cfg.train.inputs.feature_names();
    if cfg.feature_names != expected {
        bail!(
            "{}: feature_names do not match the layout of inputs {} in this build (first difference at feature {}); retrain the checkpoint",
            path.display(),
            cfg.train.inputs,
            cfg.feature_names
                .iter()
                .zip(&expected)
                .position(|(a, b)| a != b)
                .unwrap_or(cfg.feature_names.len().min(expected.len()))
        );
    }
    Ok(cfg)
}

/// Load a checkpoint folder as a planner.
pub fn load_planner(dir: &Path) -> Result<(CheckpointConfig, LearnedPlanner)> {
    let cfg = read_config(dir)?;
    let mlp = load_checkpoint(&dir.join("model.safetensors"), &cfg.model)?;
    let label = format!(
        "{}-{}-s{}",
        cfg.train.encoding, cfg.train.loss, cfg.train.seed
    );
    let planner = LearnedPlanner::new(
        label,
        cfg.train.encoding,
        cfg.train.obs_spec(),
        cfg.normalizer.clone(),
        mlp,
    )
    .with_context(|| format!("checkpoint {}", dir.display()))?;
    Ok((cfg, planner))
}
