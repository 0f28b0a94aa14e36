//! `sim-eval train` and `sim-eval eval` as jobs: where the demonstrations come from (the
//! nuScenes splits, or IDM/MOBIL expert episodes collected in highway-env), training, the
//! open-loop metrics of the checkpoint beside the two baselines, and writing it.

use anyhow::{Result, bail};
use indicatif::ProgressBar;
use std::path::{Path, PathBuf};

use super::scenario::HIGHWAY_ENV;
use crate::data::types::DrivingLog;
use crate::data::{LoadOptions, load_nuscenes, split_scenes};
use crate::learn::checkpoint::{CheckpointConfig, load_planner, read_config, write_checkpoint};
use crate::learn::train::{DataSpec, MetricsFile, TrainSpec, split_metrics, train};
use crate::sim::highway::{HighwayConfig, collect_demos};
use crate::util::python::PythonEnv;

/// Where a training job's demonstrations come from.
#[derive(Clone, Debug)]
pub enum Demos {
    /// The nuScenes tables under `dataroot`: `train_split` to fit, `val_split` to report.
    Nuscenes {
        dataroot: PathBuf,
        version: String,
        train_split: String,
        val_split: String,
    },
    /// `episodes` IDM/MOBIL expert episodes from seed `seed` (and a quarter as many, at
    /// least 2, from `seed + 10000` for validation).
    HighwayEnv {
        python: PythonEnv,
        env_id: String,
        episodes: usize,
        seed: u64,
    },
}

/// The logs of a named split, with their drivable areas (the `drivable` inputs read them).
pub fn load_split(dataroot: &Path, version: &str, split: &str) -> Result<Vec<DrivingLog>> {
    load_nuscenes(
        dataroot,
        &LoadOptions {
            version: version.to_string(),
            scenes: Some(split_scenes(version, split)?),
            load_maps: true,
        },
    )
}

/// The data version and the train and validation logs of `demos`.
pub fn demo_logs(demos: &Demos) -> Result<(String, Vec<DrivingLog>, Vec<DrivingLog>)> {
    match demos {
        Demos::Nuscenes {
            dataroot,
            version,
            train_split,
            val_split,
        } => Ok((
            version.clone(),
            load_split(dataroot, version, train_split)?,
            load_split(dataroot, version, val_split)?,
        )),
        Demos::HighwayEnv {
            python,
            env_id,
            episodes,
            seed,
        } => {
            if *episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let cfg = HighwayConfig {
                env_id: env_id.clone(),
                ..Default::default()
            };
            cfg.validate()?;
            let n_val = (episodes / 4).max(2);
            eprintln!("collecting {episodes} + {n_val} highway-env expert episodes ({env_id})");
            let tr = collect_demos(python, &cfg, *episodes, *seed)?;
            let va = collect_demos(python, &cfg, n_val, seed + 10_000)?;
            Ok((HIGHWAY_ENV.to_string(), tr, va))
        }
    }
}

fn data_name(version: &str) -> String {
    if version == HIGHWAY_ENV {
        "highway-env IDM/MOBIL expert episodes".into()
    } else {
        format!("nuScenes {version}")
    }
}

/// The open-loop metrics file of a checkpoint on its train and val logs.
fn metrics_file(
    cfg: &CheckpointConfig,
    planner: &crate::planner::LearnedPlanner,
    train_logs: &[DrivingLog],
    val_logs: &[DrivingLog],
    history: Vec<crate::learn::train::EpochLog>,
) -> Result<MetricsFile> {
    let (model, cv, lr) = split_metrics(&cfg.train, planner, train_logs, val_logs)?;
    Ok(MetricsFile {
        attribution: cfg.attribution.clone(),
        data: format!(
            "{} ({} train scenes, {} val scenes)",
            data_name(&cfg.data.version),
            train_logs.len(),
            val_logs.len()
        ),
        encoding: cfg.train.encoding,
        loss: cfg.train.loss,
        seed: cfg.train.seed,
        best_epoch: cfg.best_epoch,
        model,
        constant_velocity: cv,
        linear_regression: lr,
        history,
    })
}

/// Train `spec` on `demos` and write the checkpoint folder `out`; returns its metrics.
pub fn train_checkpoint(
    spec: &TrainSpec,
    demos: &Demos,
    out: &Path,
    progress: Option<&ProgressBar>,
) -> Result<MetricsFile> {
    spec.validate()?;
    let (version, train_logs, val_logs) = demo_logs(demos)?;
    let data = DataSpec {
        version,
        train_scenes: train_logs.iter().map(|l| l.name.clone()).collect(),
        val_scenes: val_logs.iter().map(|l| l.name.clone()).collect(),
    };
    let trained = train(spec, &train_logs, data, progress)?;
    let metrics = metrics_file(
        &trained.config,
        &trained.planner,
        &train_logs,
        &val_logs,
        trained.history.clone(),
    )?;
    write_checkpoint(out, &trained, &metrics)?;
    Ok(metrics)
}

/// The open-loop metrics of the checkpoint `dir` on the scenes it names, from `dataroot`.
pub fn evaluate_checkpoint(dir: &Path, dataroot: &Path, version: &str) -> Result<MetricsFile> {
    let cfg = read_config(dir)?;
    let (_, planner) = load_planner(dir)?;
    if cfg.data.version != version {
        bail!(
            "checkpoint {} was trained on {} but --version is {}",
            dir.display(),
            cfg.data.version,
            version
        );
    }
    let load = |names: &[String]| {
        load_nuscenes(
            dataroot,
            &LoadOptions {
                version: version.to_string(),
                scenes: Some(names.to_vec()),
                load_maps: true,
            },
        )
    };
    let train_logs = load(&cfg.data.train_scenes)?;
    let val_logs = load(&cfg.data.val_scenes)?;
    metrics_file(&cfg, &planner, &train_logs, &val_logs, Vec::new())
}
