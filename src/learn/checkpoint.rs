//! Checkpoints: a folder with `model.safetensors` (the weights), `config.json` (the training
//! spec, the network shape and the train-split normalisation: everything needed to rebuild
//! inputs), `metrics.json` (train and val metrics side by side, with the two baselines) and
//! `manifest.json` (the SHA-256 of each of the others).
//!
//! A folder is one unit: it is written whole into a temporary sibling folder and swapped in
//! with one atomic step ([`crate::util::io::write_dir_atomic`]), so a failure or a kill
//! leaves the old checkpoint (or none), and concurrent writers leave one complete checkpoint,
//! never a mix. Readers check every file against the manifest before using any of them, so a
//! folder modified by hand, half copied, or replaced while being read is an error naming the
//! file, not a model with another model's config.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use super::model::{ModelConfig, load_checkpoint_bytes};
use super::train::{DataSpec, MetricsFile, TrainSpec, TrainedModel};
use crate::data::types::NUSCENES_ATTRIBUTION;
use crate::observation::{N_OUT, Normalizer};
use crate::planner::LearnedPlanner;
use crate::util::hash::hex;
use crate::util::io::write_dir_atomic;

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
    /// How much optimisation the kept network had (absent in checkpoints written before it
    /// was recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<TrainingAmount>,
}

/// How much training a checkpoint's network had, so that the amount of data or of
/// optimisation is not mistaken for the method (a DAgger network fits a larger data set).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct TrainingAmount {
    /// Training samples of the final fit (mirrored copies included).
    pub dataset_size: usize,
    /// Epochs the final fit ran.
    pub epochs: usize,
    /// Optimiser steps of the final fit, whose network is kept: epochs × batches.
    pub optimizer_steps: u64,
    /// Samples the final fit's optimiser saw: epochs × the data set.
    pub samples_seen: u64,
    /// Optimiser steps over every fit of the run (DAgger's earlier iterations included).
    pub total_optimizer_steps: u64,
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
/// The manifest format tag in `manifest.json`.
pub const MANIFEST_FORMAT: &str = "sim-eval-manifest-v1";

pub const WEIGHTS_FILE: &str = "model.safetensors";
pub const CONFIG_FILE: &str = "config.json";
pub const METRICS_FILE: &str = "metrics.json";
pub const MANIFEST_FILE: &str = "manifest.json";
/// The planner cache's extra file: the full training key (spec, code version and data
/// fingerprint) the entry was trained for.
pub const TRAINING_KEY_FILE: &str = "training-key";

/// Every file a checkpoint folder may hold; a folder with anything else is not replaced.
pub const CHECKPOINT_FILES: &[&str] = &[
    WEIGHTS_FILE,
    CONFIG_FILE,
    METRICS_FILE,
    MANIFEST_FILE,
    TRAINING_KEY_FILE,
];

/// `manifest.json`: file name → SHA-256 (lower-case hex) of every other file of the folder.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub format: String,
    pub files: BTreeMap<String, String>,
}

fn sha256(bytes: &[u8]) -> String {
    hex(&Sha256::digest(bytes))
}

fn json_bytes<T: Serialize>(value: &T) -> Result<Vec<u8>> {
    let mut s = serde_json::to_string_pretty(value)?;
    s.push('\n');
    Ok(s.into_bytes())
}

/// Write the checkpoint folder `dir` from `files` (name, bytes) plus their manifest, as one
/// unit ([`write_dir_atomic`]).
fn write_folder(dir: &Path, files: Vec<(&str, Vec<u8>)>) -> Result<()> {
    let manifest = Manifest {
        format: MANIFEST_FORMAT.into(),
        files: files
            .iter()
            .map(|(n, b)| (n.to_string(), sha256(b)))
            .collect(),
    };
    let manifest = json_bytes(&manifest)?;
    let mut all: Vec<(&str, &[u8])> = files.iter().map(|(n, b)| (*n, b.as_slice())).collect();
    // The manifest last: a folder with a manifest has every file it names.
    all.push((MANIFEST_FILE, &manifest));
    write_dir_atomic(dir, &all, CHECKPOINT_FILES)
        .with_context(|| format!("writing checkpoint {}", dir.display()))
}

/// Write `model.safetensors`, `config.json` and the `extra` files (e.g. the planner cache's
/// [`TRAINING_KEY_FILE`]) with their manifest as the folder `dir`, replacing an older
/// checkpoint there as one unit.
pub fn write_checkpoint_files(
    dir: &Path,
    trained: &TrainedModel,
    extra: &[(&str, &[u8])],
) -> Result<()> {
    let mut files = vec![
        (WEIGHTS_FILE, trained.weights.clone()),
        (CONFIG_FILE, json_bytes(&trained.config)?),
    ];
    for (name, bytes) in extra {
        if !CHECKPOINT_FILES.contains(name)
            || [WEIGHTS_FILE, CONFIG_FILE, MANIFEST_FILE].contains(name)
        {
            bail!("{name:?} is not an extra checkpoint file");
        }
        files.push((name, bytes.to_vec()));
    }
    write_folder(dir, files)
}

/// Write `model.safetensors`, `config.json`, `metrics.json` and their manifest as the
/// folder `dir`.
pub fn write_checkpoint(dir: &Path, trained: &TrainedModel, metrics: &MetricsFile) -> Result<()> {
    write_checkpoint_files(dir, trained, &[(METRICS_FILE, &json_bytes(metrics)?)])
}

/// Rewrite `manifest.json` over the checkpoint files now in `dir` (those the old manifest
/// lists, or every checkpoint file present). For tests and deliberate hand edits: after this
/// the folder verifies whatever it holds, so the other checks (config against weights,
/// finiteness, …) are what stand between an edit and a run.
pub fn reseal(dir: &Path) -> Result<()> {
    let mut files = Vec::new();
    for name in CHECKPOINT_FILES.iter().filter(|n| **n != MANIFEST_FILE) {
        let p = dir.join(name);
        if p.is_file() {
            files.push((
                *name,
                std::fs::read(&p).with_context(|| format!("cannot read {}", p.display()))?,
            ));
        }
    }
    write_folder(dir, files)
}

/// A checkpoint folder's files, each read once and checked against the manifest.
pub struct CheckpointFiles {
    pub dir: PathBuf,
    files: BTreeMap<String, Vec<u8>>,
}

impl CheckpointFiles {
    /// The verified bytes of file `name`, if the manifest lists it.
    pub fn get(&self, name: &str) -> Option<&[u8]> {
        self.files.get(name).map(|b| b.as_slice())
    }

    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }
}

/// Read every file of the checkpoint folder `dir` that its manifest lists and check its
/// SHA-256: a missing manifest, a listed file missing or changed, or a checkpoint file
/// present but not listed is an error naming the file.
pub fn read_verified(dir: &Path) -> Result<CheckpointFiles> {
    if !dir.exists() {
        bail!(
            "checkpoint {} does not exist (expected a folder with {CONFIG_FILE}, {WEIGHTS_FILE} and {MANIFEST_FILE})",
            dir.display()
        );
    }
    if !dir.is_dir() {
        bail!(
            "checkpoint {} is not a folder (expected a folder with {CONFIG_FILE}, {WEIGHTS_FILE} and {MANIFEST_FILE})",
            dir.display()
        );
    }
    let mpath = dir.join(MANIFEST_FILE);
    let mbytes = match std::fs::read(&mpath) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => bail!(
            "{}: missing, so the checkpoint cannot be verified (it is incomplete, or was written by an older build: train it again)",
            mpath.display()
        ),
        Err(e) => return Err(e).with_context(|| format!("cannot read {}", mpath.display())),
    };
    let manifest: Manifest = serde_json::from_slice(&mbytes).map_err(|e| {
        anyhow::anyhow!(
            "{}: malformed manifest at line {} column {}: {e}",
            mpath.display(),
            e.line(),
            e.column()
        )
    })?;
    if manifest.format != MANIFEST_FORMAT {
        bail!(
            "{}: format {:?} is not {MANIFEST_FORMAT:?}",
            mpath.display(),
            manifest.format
        );
    }
    for need in [CONFIG_FILE, WEIGHTS_FILE] {
        if !manifest.files.contains_key(need) {
            bail!("{}: does not list {need}", mpath.display());
        }
    }
    for name in manifest.files.keys() {
        if !CHECKPOINT_FILES.contains(&name.as_str()) || name == MANIFEST_FILE {
            bail!(
                "{}: lists {name:?}, which is not a checkpoint file",
                mpath.display()
            );
        }
    }
    for name in CHECKPOINT_FILES {
        if *name != MANIFEST_FILE && !manifest.files.contains_key(*name) && dir.join(name).exists()
        {
            bail!(
                "{}: not listed in {MANIFEST_FILE}, so it does not belong to this checkpoint",
                dir.join(name).display()
            );
        }
    }
    let mut files = BTreeMap::new();
    for (name, want) in &manifest.files {
        let p = dir.join(name);
        let bytes = std::fs::read(&p)
            .with_context(|| format!("cannot read {} (listed in {MANIFEST_FILE})", p.display()))?;
        let got = sha256(&bytes);
        if &got != want {
            bail!(
                "{}: corrupt checkpoint: SHA-256 {got} does not match {want} in {MANIFEST_FILE} \
                 (the file was modified or truncated, or the folder was replaced while being read)",
                p.display()
            );
        }
        files.insert(name.clone(), bytes);
    }
    Ok(CheckpointFiles {
        dir: dir.to_path_buf(),
        files,
    })
}

/// Parse and check a checkpoint's `config.json` bytes; `path` names it in errors.
pub fn parse_config(bytes: &[u8], path: &Path) -> Result<CheckpointConfig> {
    let cfg: CheckpointConfig = serde_json::from_slice(bytes).map_err(|e| {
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
    cfg.model
        .validate()
        .with_context(|| format!("{}: model", path.display()))?;
    if cfg.train.hidden != cfg.model.hidden {
        bail!(
            "{}: train.hidden {:?} and model.hidden {:?} differ",
            path.display(),
            cfg.train.hidden,
            cfg.model.hidden
        );
    }
    Ok(cfg)
}

/// Read a checkpoint folder's config (after verifying the folder, [`read_verified`]).
pub fn read_config(dir: &Path) -> Result<CheckpointConfig> {
    let files = read_verified(dir)?;
    config_of(&files)
}

fn config_of(files: &CheckpointFiles) -> Result<CheckpointConfig> {
    let bytes = files.get(CONFIG_FILE).expect("read_verified requires it");
    parse_config(bytes, &files.path(CONFIG_FILE))
}

/// Load a checkpoint folder as a planner.
pub fn load_planner(dir: &Path) -> Result<(CheckpointConfig, LearnedPlanner)> {
    let (cfg, planner, _) = load_planner_files(dir)?;
    Ok((cfg, planner))
}

/// [`load_planner`], also returning the verified files (e.g. the cache's training key).
pub fn load_planner_files(
    dir: &Path,
) -> Result<(CheckpointConfig, LearnedPlanner, CheckpointFiles)> {
    let files = read_verified(dir)?;
    let cfg = config_of(&files)?;
    let weights = files.get(WEIGHTS_FILE).expect("read_verified requires it");
    let mlp = load_checkpoint_bytes(
        weights.to_vec(),
        &cfg.model,
        &files.path(WEIGHTS_FILE).display().to_string(),
    )?;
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
    Ok((cfg, planner, files))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::learn::model::Mlp;
    use burn::tensor::Device;

    /// A small untrained checkpoint (hidden `[8]`, seed `seed`).
    fn tiny(seed: u64, hidden: &[usize]) -> TrainedModel {
        let spec = TrainSpec {
            hidden: hidden.to_vec(),
            seed,
            ..TrainSpec::default()
        };
        let cfg = spec.model_config();
        let inf = Mlp::new(&cfg, seed, &Device::flex())
            .to_inference()
            .unwrap();
        let n_in = spec.inputs.n_features();
        let feature_names = spec.inputs.feature_names();
        let normalizer = Normalizer {
            mean: vec![0.0; n_in],
            std: vec![1.0; n_in],
        };
        let planner = LearnedPlanner::new(
            "t".into(),
            spec.encoding,
            spec.obs_spec(),
            normalizer.clone(),
            inf.clone(),
        )
        .unwrap();
        TrainedModel {
            config: CheckpointConfig {
                format: CHECKPOINT_FORMAT.into(),
                train: spec,
                data: DataSpec {
                    version: "v1.0-mini".into(),
                    train_scenes: vec!["scene-0061".into()],
                    val_scenes: Vec::new(),
                },
                model: cfg,
                feature_names,
                normalizer,
                best_epoch: 1,
                attribution: NUSCENES_ATTRIBUTION.into(),
                training: None,
            },
            weights: crate::learn::mlp_fast::dense_safetensors(&inf.layers),
            planner,
            history: Vec::new(),
        }
    }

    fn err(dir: &Path) -> String {
        format!("{:#}", load_planner(dir).unwrap_err())
    }

    fn edit_config(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
        let p = dir.join(CONFIG_FILE);
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        f(&mut v);
        std::fs::write(&p, serde_json::to_vec_pretty(&v).unwrap()).unwrap();
    }

    #[test]
    fn round_trip_with_manifest_and_nothing_else_left() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        let t = tiny(1, &[8]);
        write_checkpoint_files(&dir, &t, &[(TRAINING_KEY_FILE, b"abc\n")]).unwrap();
        let (cfg, p, files) = load_planner_files(&dir).unwrap();
        assert_eq!(cfg, t.config);
        assert_eq!(p.mlp, t.planner.mlp);
        assert_eq!(files.get(TRAINING_KEY_FILE), Some(&b"abc\n"[..]));
        let mut names: Vec<_> = std::fs::read_dir(&dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        names.sort();
        assert_eq!(
            names,
            [CONFIG_FILE, MANIFEST_FILE, WEIGHTS_FILE, TRAINING_KEY_FILE]
        );
        assert_eq!(std::fs::read_dir(d.path()).unwrap().count(), 1);
        // Replacing it with another model replaces every file.
        let t2 = tiny(2, &[16, 16]);
        write_checkpoint_files(&dir, &t2, &[]).unwrap();
        let (cfg, p, files) = load_planner_files(&dir).unwrap();
        assert_eq!((cfg, p.mlp), (t2.config, t2.planner.mlp));
        assert_eq!(files.get(TRAINING_KEY_FILE), None);
        assert!(!dir.join(TRAINING_KEY_FILE).exists());
    }

    #[test]
    fn a_changed_missing_or_unlisted_file_is_an_error_naming_it() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        write_checkpoint_files(&dir, &tiny(1, &[8]), &[]).unwrap();
        // Weights of another model (a swap of one file).
        std::fs::write(dir.join(WEIGHTS_FILE), &tiny(2, &[8]).weights).unwrap();
        let e = err(&dir);
        assert!(
            e.contains("ck/model.safetensors: corrupt checkpoint: SHA-256")
                && e.contains("does not match"),
            "{e}"
        );
        write_checkpoint_files(&dir, &tiny(1, &[8]), &[]).unwrap();
        std::fs::write(dir.join(METRICS_FILE), b"{}").unwrap();
        let e = err(&dir);
        assert!(
            e.contains("metrics.json: not listed in manifest.json"),
            "{e}"
        );
        std::fs::remove_file(dir.join(METRICS_FILE)).unwrap();
        std::fs::remove_file(dir.join(MANIFEST_FILE)).unwrap();
        let e = err(&dir);
        assert!(e.contains("ck/manifest.json: missing"), "{e}");
        let e = err(&d.path().join("nope"));
        assert!(e.contains("nope does not exist"), "{e}");
        let e = format!("{:#}", read_config(&dir.join(CONFIG_FILE)).unwrap_err());
        assert!(e.contains("config.json is not a folder"), "{e}");
    }

    #[test]
    fn a_config_that_does_not_match_its_weights_is_refused() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        write_checkpoint_files(&dir, &tiny(1, &[16, 16]), &[]).unwrap();
        // One hidden layer over two-layer weights: the second layer's tensors are unused.
        edit_config(&dir, |v| {
            v["model"]["hidden"] = serde_json::json!([16]);
            v["train"]["hidden"] = serde_json::json!([16]);
        });
        reseal(&dir).unwrap();
        let e = err(&dir);
        assert!(
            e.contains("model.safetensors: the weights do not match the model in config.json (hidden widths [16])")
                && e.contains("unused tensors [\"hidden.1.bias\", \"hidden.1.weight\"]"),
            "{e}"
        );
        // The right number of layers with other widths.
        edit_config(&dir, |v| {
            v["model"]["hidden"] = serde_json::json!([256, 16]);
            v["train"]["hidden"] = serde_json::json!([256, 16]);
        });
        reseal(&dir).unwrap();
        let e = err(&dir);
        assert!(
            e.contains("tensor hidden.0.bias has shape [16], the config needs [256]"),
            "{e}"
        );
        // Three layers over two.
        edit_config(&dir, |v| {
            v["model"]["hidden"] = serde_json::json!([16, 16, 16]);
            v["train"]["hidden"] = serde_json::json!([16, 16, 16]);
        });
        reseal(&dir).unwrap();
        let e = err(&dir);
        assert!(
            e.contains("tensor hidden.2.bias (shape [16]) is missing"),
            "{e}"
        );
        // train.hidden and model.hidden disagree.
        edit_config(&dir, |v| v["train"]["hidden"] = serde_json::json!([16]));
        reseal(&dir).unwrap();
        let e = err(&dir);
        assert!(
            e.contains("train.hidden [16] and model.hidden [16, 16, 16] differ"),
            "{e}"
        );
    }

    #[test]
    fn zero_and_huge_widths_are_errors_not_panics_or_aborts() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        write_checkpoint_files(&dir, &tiny(1, &[8]), &[]).unwrap();
        for (hidden, want) in [
            (
                serde_json::json!([0, 0]),
                "hidden widths must each be 1 to 4096, got 0 in [0, 0]",
            ),
            (
                serde_json::json!([1_000_000_000u64, 1_000_000_000u64]),
                "hidden widths must each be 1 to 4096, got 1000000000",
            ),
            (
                serde_json::json!([4096, 4096, 4096, 4096]),
                "weights; at most 50000000 are allowed",
            ),
        ] {
            edit_config(&dir, |v| {
                v["model"]["hidden"] = hidden.clone();
                v["train"]["hidden"] = hidden.clone();
            });
            reseal(&dir).unwrap();
            let e = err(&dir);
            assert!(e.contains("config.json: model") && e.contains(want), "{e}");
        }
    }

    #[test]
    fn non_finite_weights_are_refused_naming_the_checkpoint() {
        let d = tempfile::tempdir().unwrap();
        let dir = d.path().join("ck");
        let mut t = tiny(1, &[8]);
        for l in t.planner.mlp.layers.iter_mut() {
            l.weight.iter_mut().for_each(|w| *w = f32::NAN);
        }
        t.weights = crate::learn::mlp_fast::dense_safetensors(&t.planner.mlp.layers);
        write_checkpoint_files(&dir, &t, &[]).unwrap();
        let e = err(&dir);
        assert!(
            e.contains("ck/model.safetensors: tensor hidden.0.weight holds a non-finite weight (NaN at index 0)"),
            "{e}"
        );
        // One infinite bias among finite weights.
        let mut t = tiny(1, &[8]);
        t.planner.mlp.layers[1].bias[3] = f32::INFINITY;
        t.weights = crate::learn::mlp_fast::dense_safetensors(&t.planner.mlp.layers);
        write_checkpoint_files(&dir, &t, &[]).unwrap();
        let e = err(&dir);
        assert!(
            e.contains("tensor output.bias holds a non-finite weight (inf at index 3)"),
            "{e}"
        );
        // The planner itself refuses non-finite weights too.
        let p = &tiny(1, &[8]).planner;
        let mut mlp = p.mlp.clone();
        mlp.layers[0].bias[0] = f32::NAN;
        let e = LearnedPlanner::new(
            "x".into(),
            p.encoding,
            crate::planner::Planner::spec(p),
            p.normalizer.clone(),
            mlp,
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("layer 0 holds a non-finite weight (NaN)"), "{e}");
    }

    #[test]
    fn a_non_checkpoint_folder_is_not_replaced() {
        let d = tempfile::tempdir().unwrap();
        std::fs::write(d.path().join("thesis.tex"), b"mine").unwrap();
        let e = format!(
            "{:#}",
            write_checkpoint_files(d.path(), &tiny(1, &[8]), &[]).unwrap_err()
        );
        assert!(e.contains("thesis.tex"), "{e}");
        assert_eq!(std::fs::read(d.path().join("thesis.tex")).unwrap(), b"mine");
    }
}
