//! The planner rows of a scenario: a checkpoint, inline training specs (one per encoding,
//! trained once and cached under a hash of spec and data), one planner per
//! cross-validation fold, or the log expert.

use anyhow::{Context, Result, bail};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;

use super::RunContext;
use super::compare::scene_folds;
use super::scenario::{HIGHWAY_ENV, LoadedScenario};
use super::sources::{SCENARIONET_VERSION, training_logs};
use crate::data::types::DrivingLog;
use crate::learn::train::{DataSpec, TrainSpec, load_planner, train, write_checkpoint_files};
use crate::planner::LearnedPlanner;
use crate::planner::encoding::Encoding;
use crate::util::hash::hex;

/// The drivers of one row of the report: one planner, or one per CV fold.
pub struct PlannerGroup {
    pub name: String,
    pub encoding: Option<Encoding>,
    /// How the planner was obtained, for the report.
    pub origin: String,
    /// scene name → planner driving it (`None`: the expert).
    pub by_scene: BTreeMap<String, Option<LearnedPlanner>>,
}

/// Content hash of a training spec plus the data it trains on.
pub fn training_key(spec: &TrainSpec, version: &str, logs: &[DrivingLog]) -> String {
    let mut h = Sha256::new();
    h.update(b"sim-eval planner cache v1\n");
    h.update(env!("CARGO_PKG_VERSION").as_bytes());
    h.update(serde_json::to_vec(spec).expect("spec serialises"));
    h.update(version.as_bytes());
    for log in logs {
        h.update(log.name.as_bytes());
        for e in &log.ego {
            h.update(e.t_us.to_le_bytes());
            for v in [e.pose.x, e.pose.y, e.pose.yaw] {
                h.update(v.to_bits().to_le_bytes());
            }
        }
        h.update((log.keyframes.len() as u64).to_le_bytes());
        h.update((log.agents.len() as u64).to_le_bytes());
        for a in &log.agents {
            h.update(a.id.as_bytes());
            h.update((a.poses.len() as u64).to_le_bytes());
            if let (Some(f), Some(l)) = (a.poses.first(), a.poses.last()) {
                for v in [f.pose.x, f.pose.y, l.pose.x, l.pose.y] {
                    h.update(v.to_bits().to_le_bytes());
                }
            }
        }
    }
    hex(&h.finalize())
}

/// Train (or fetch from the cache) the planner of `spec` on `logs`.
pub fn cached_planner(
    ctx: &RunContext,
    spec: &TrainSpec,
    version: &str,
    logs: &[DrivingLog],
) -> Result<LearnedPlanner> {
    let key = training_key(spec, version, logs);
    let dir = ctx.cache_dir.join(&key[..16]);
    if dir.join("config.json").is_file() && dir.join("model.safetensors").is_file() {
        if let Ok((_, p)) = load_planner(&dir) {
            eprintln!(
                "planner {} {} seed {}: from the cache ({})",
                spec.encoding,
                spec.loss,
                spec.seed,
                dir.display()
            );
            return Ok(p);
        }
        eprintln!(
            "warning: cached planner {} is unreadable; retraining",
            dir.display()
        );
    }
    let data = DataSpec {
        version: version.to_string(),
        train_scenes: logs.iter().map(|l| l.name.clone()).collect(),
        val_scenes: Vec::new(),
    };
    let trained = train(spec, logs, data, None)?;
    write_checkpoint_files(&dir, &trained)
        .with_context(|| format!("caching the trained planner in {}", dir.display()))?;
    Ok(trained.planner)
}

/// Build every planner row of a scenario. `logs` are the logs it drives (used by
/// cross-validation), `version` their data version.
pub fn build_planners(
    ctx: &RunContext,
    sc: &LoadedScenario,
    logs: &[DrivingLog],
    version: &str,
) -> Result<Vec<PlannerGroup>> {
    let scenes: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    build_planner_rows(ctx, sc, &scenes, logs, version)
}

/// [`build_planners`] for episodes named `scenes` (highway-env seeds have no logs).
pub(crate) fn build_planner_rows(
    ctx: &RunContext,
    sc: &LoadedScenario,
    scenes: &[String],
    logs: &[DrivingLog],
    version: &str,
) -> Result<Vec<PlannerGroup>> {
    let s = &sc.scenario;
    let p = &s.planner;
    let everywhere = |planner: Option<LearnedPlanner>| -> BTreeMap<String, Option<LearnedPlanner>> {
        scenes
            .iter()
            .map(|n| (n.clone(), planner.clone()))
            .collect()
    };
    if p.expert {
        return Ok(vec![PlannerGroup {
            name: "expert-log".into(),
            encoding: None,
            origin: "the log itself replayed through the controller and dynamics".into(),
            by_scene: everywhere(None),
        }]);
    }
    if let Some(ck) = &p.checkpoint {
        let (cfg, planner) = load_planner(ck)?;
        let transfer = cfg.data.version != version;
        if transfer && version != HIGHWAY_ENV && version != SCENARIONET_VERSION {
            bail!(
                "checkpoint {} was trained on {} but scenario {} uses {}",
                ck.display(),
                cfg.data.version,
                sc.name,
                version
            );
        }
        let seen = scenes
            .iter()
            .filter(|n| cfg.data.train_scenes.contains(n))
            .count();
        let origin = format!(
            "checkpoint {} ({} {} seed {}; trained on {} {} scenes{}{})",
            ck.display(),
            cfg.train.encoding,
            cfg.train.loss,
            cfg.train.seed,
            cfg.data.train_scenes.len(),
            cfg.data.version,
            if seen == 0 {
                String::new()
            } else {
                format!(", {seen} of the driven scenes among them")
            },
            if transfer {
                format!("; a transfer test to {version}")
            } else {
                String::new()
            }
        );
        return Ok(vec![PlannerGroup {
            name: cfg.train.encoding.to_string(),
            encoding: Some(cfg.train.encoding),
            origin,
            by_scene: everywhere(Some(planner)),
        }]);
    }
    let base = p
        .train
        .clone()
        .context("planner needs `checkpoint`, `train` or `expert`")?;
    let encodings = p.encodings.clone().unwrap_or_else(|| vec![base.encoding]);
    let mut groups = Vec::new();
    if p.cv_folds == 0 {
        let (train_version, what, train_logs) = training_logs(ctx, sc)?;
        for e in encodings {
            let spec = TrainSpec {
                encoding: e,
                ..base.clone()
            };
            let planner = cached_planner(ctx, &spec, &train_version, &train_logs)?;
            let transfer = train_version != version;
            groups.push(PlannerGroup {
                name: e.to_string(),
                encoding: Some(e),
                origin: format!(
                    "inline spec ({} {} seed {}, {} epochs) trained on {what}{}",
                    e,
                    spec.loss,
                    spec.seed,
                    spec.epochs,
                    if transfer {
                        format!("; a transfer test to {version}")
                    } else {
                        String::new()
                    }
                ),
                by_scene: everywhere(Some(planner)),
            });
        }
        return Ok(groups);
    }
    if scenes.len() < p.cv_folds {
        bail!(
            "{}: cv_folds = {} needs at least as many scenes, the source has {}",
            sc.path.display(),
            p.cv_folds,
            scenes.len()
        );
    }
    if logs.is_empty() {
        bail!(
            "{}: cross-validation needs log scenes to train on (not available with {version})",
            sc.path.display()
        );
    }
    let folds = scene_folds(scenes, p.cv_folds);
    for e in encodings {
        let spec = TrainSpec {
            encoding: e,
            ..base.clone()
        };
        let mut by_scene = BTreeMap::new();
        for fold in &folds {
            let train_logs: Vec<DrivingLog> = logs
                .iter()
                .filter(|l| !fold.contains(&l.name))
                .cloned()
                .collect();
            let planner = cached_planner(ctx, &spec, version, &train_logs)?;
            for n in fold {
                by_scene.insert(n.clone(), Some(planner.clone()));
            }
        }
        groups.push(PlannerGroup {
            name: e.to_string(),
            encoding: Some(e),
            origin: format!(
                "{}-fold cross-validation by scene: each scene driven by a planner that never saw it ({} {} seed {}, {} epochs)",
                folds.len(),
                e,
                spec.loss,
                spec.seed,
                spec.epochs
            ),
            by_scene,
        });
    }
    Ok(groups)
}
