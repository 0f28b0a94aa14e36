//! The planner rows of a scenario. A row is one way of driving every episode:
//!
//! - a learned planner per training seed — from a checkpoint, or from the inline training
//!   spec (one row per encoding), trained once and cached under a hash of spec and data; with
//!   cross-validation, one planner per seed and fold, each driving only the scenes it never
//!   saw;
//! - the two baselines, constant velocity and linear regression, fitted on the same training
//!   scenes (per fold) as the learned rows;
//! - or the log expert.
//!
//! Training runs on the context's worker threads; every planner is seeded and trained alone,
//! so the thread count cannot change one.

use anyhow::{Context, Result, bail};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::sync::Arc;

use super::RunContext;
use super::compare::scene_folds;
use super::scenario::{HIGHWAY_ENV, LoadedScenario};
use super::sources::{SCENARIONET_VERSION, load_logs, training_logs};
use crate::data::types::DrivingLog;
use crate::learn::checkpoint::{
    TRAINING_KEY_FILE, TrainingAmount, load_planner, load_planner_files, write_checkpoint_files,
};
use crate::learn::onpolicy::{DaggerWorlds, HighwayWorlds};
use crate::learn::train::{DataSpec, TrainMode, TrainSpec, train_with_worlds, training_windows};
use crate::output::report::RowKind;
use crate::planner::encoding::Encoding;
use crate::planner::{ConstantVelocity, LinearRegression, Planner};
use crate::util::hash::hex;

/// A planner shared by the episode workers.
pub type SharedPlanner = Arc<dyn Planner + Send + Sync>;

/// What drives the episodes of one scene.
#[derive(Clone)]
pub enum Driver {
    Planner(SharedPlanner),
    /// The log's own future (built per log when the episode runs).
    LogExpert,
    /// The planner of training job `j`, which another shard trains and drives (`--shard`).
    Elsewhere(usize),
}

/// The drivers of one row for one training seed (`None` for baselines and the expert).
#[derive(Clone)]
pub struct SeedDrivers {
    pub seed: Option<u64>,
    /// Scene name → driver.
    pub by_scene: BTreeMap<String, Driver>,
}

/// One row of the report.
pub struct PlannerRow {
    pub name: String,
    pub kind: RowKind,
    pub encoding: Option<Encoding>,
    /// The input groups the row's planners read (`None`: the expert).
    pub inputs: Option<crate::observation::InputSet>,
    /// How the planners were obtained, for the report.
    pub origin: String,
    /// The scenario's seeds, then the replicate seeds (`planner.replicate_seeds`).
    pub seeds: Vec<SeedDrivers>,
    /// How many of `seeds` (at the end) are replicate seeds.
    pub replicate: usize,
    /// How much training each of the row's planners this process trained had (training job,
    /// seed index, amount; empty for untrained rows).
    pub amounts: Vec<JobAmount>,
}

/// The training amount of one planner of a row: its training job (in the run's job order),
/// its seed's index in the row, and the amount (`None`: a checkpoint that does not record
/// it).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct JobAmount {
    pub job: usize,
    pub seed: usize,
    pub amount: Option<TrainingAmount>,
}

impl PlannerRow {
    /// The scenario's training seeds of the row (empty for baselines and the expert).
    pub fn seed_list(&self) -> Vec<u64> {
        self.seeds[..self.main_seeds()]
            .iter()
            .filter_map(|s| s.seed)
            .collect()
    }
    /// How many of `seeds` are the scenario's own (the rest replicate them).
    pub fn main_seeds(&self) -> usize {
        self.seeds.len() - self.replicate
    }
}

/// Version of the training code in the planner cache key: bump it whenever training or
/// its inputs change, so that old cache entries are never taken for new ones.
pub const TRAINING_CODE_VERSION: &str = "training-v4 (checkpoints record their training amount)";

/// Version of the features of a scene group, hashed into the keys of planners that read it
/// (`None`: unchanged since the first version). Bump it whenever the group's features change.
fn input_group_version(g: crate::observation::InputGroup) -> Option<&'static str> {
    match g {
        crate::observation::InputGroup::Route => {
            Some("route-v2 (log-path routes without standstill jitter)")
        }
        _ => None,
    }
}

/// Content hash of a training spec plus the data it trains on.
pub fn training_key(spec: &TrainSpec, version: &str, logs: &[DrivingLog]) -> String {
    training_key_with(spec, version, logs, "")
}

/// [`training_key`] plus `rollouts`, what else decides DAgger's rollouts
/// ([`DaggerWorlds::key`]: the highway-env settings); an empty one leaves the key as it was.
pub fn training_key_with(
    spec: &TrainSpec,
    version: &str,
    logs: &[DrivingLog],
    rollouts: &str,
) -> String {
    let mut h = Sha256::new();
    h.update(b"sim-eval planner cache v2\n");
    if !rollouts.is_empty() {
        h.update(b"dagger rollouts\n");
        h.update((rollouts.len() as u64).to_le_bytes());
        h.update(rollouts.as_bytes());
    }
    h.update(TRAINING_CODE_VERSION.as_bytes());
    h.update(env!("CARGO_PKG_VERSION").as_bytes());
    h.update(serde_json::to_vec(spec).expect("spec serialises"));
    // The observation code of each scene group the spec reads: a change to a group's
    // features invalidates exactly the planners that read it.
    for g in spec.inputs.groups() {
        if let Some(v) = input_group_version(g) {
            h.update(v.as_bytes());
        }
    }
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
        // The map the `drivable` and `route` inputs read.
        h.update(format!("{:?}", log.source).as_bytes());
        if let Some(m) = &log.map {
            h.update(m.name().as_bytes());
            h.update((m.num_edges() as u64).to_le_bytes());
            let (lo, hi) = m.bounds();
            for v in lo.iter().chain(&hi) {
                h.update(v.to_bits().to_le_bytes());
            }
        }
        if let Some(l) = &log.lanes {
            h.update((l.lanes().len() as u64).to_le_bytes());
            h.update((l.num_segments() as u64).to_le_bytes());
            h.update((l.road_lines().len() as u64).to_le_bytes());
        }
        h.update((log.agents.len() as u64).to_le_bytes());
        // Every agent pose and box: the `agents` inputs read them.
        for a in &log.agents {
            h.update(a.id.as_bytes());
            h.update((a.poses.len() as u64).to_le_bytes());
            for p in &a.poses {
                h.update(p.t_us.to_le_bytes());
                for v in [p.pose.x, p.pose.y, p.pose.yaw] {
                    h.update(v.to_bits().to_le_bytes());
                }
            }
        }
    }
    hex(&h.finalize())
}

/// Train (or fetch from the cache) the planner of `spec` on `logs`.
///
/// An entry is the folder `<cache>/<key[..16]>`, a checkpoint with the full training key
/// ([`training_key`]: spec, code version and data fingerprint) in its
/// [`TRAINING_KEY_FILE`], all of it covered by the manifest. It is used only when it
/// verifies and its key, spec, data version and scene list all equal this job's; anything
/// else (an entry moved, swapped, edited or half written) is retrained and replaced, as one
/// unit, with a warning.
pub fn cached_planner(
    ctx: &RunContext,
    spec: &TrainSpec,
    version: &str,
    logs: &[DrivingLog],
) -> Result<crate::planner::LearnedPlanner> {
    Ok(cached_planner_with(ctx, spec, version, logs, None)?.0)
}

/// [`cached_planner`] with DAgger's rollouts in `worlds` (used by mode `dagger` only; its
/// [`DaggerWorlds::key`] joins the cache key).
pub fn cached_planner_with(
    ctx: &RunContext,
    spec: &TrainSpec,
    version: &str,
    logs: &[DrivingLog],
    worlds: Option<&dyn DaggerWorlds>,
) -> Result<(crate::planner::LearnedPlanner, Option<TrainingAmount>)> {
    let worlds = worlds.filter(|_| spec.mode == TrainMode::Dagger);
    let key = training_key_with(
        spec,
        version,
        logs,
        &worlds.map_or(String::new(), |w| w.key()),
    );
    let dir = ctx.cache_dir.join(&key[..16]);
    if let Some(hit) = cache_hit(&dir, &key, spec, version, logs, false) {
        return Ok(hit);
    }
    // Another process (a shard, a parallel `check`) or thread may be training this very
    // planner: wait for it, then take its entry instead of training it twice.
    let _lock = TrainingLock::acquire(&ctx.cache_dir, &key[..16])?;
    if let Some(hit) = cache_hit(&dir, &key, spec, version, logs, true) {
        return Ok(hit);
    }
    let data = DataSpec {
        version: version.to_string(),
        train_scenes: logs.iter().map(|l| l.name.clone()).collect(),
        val_scenes: Vec::new(),
    };
    let trained = train_with_worlds(spec, logs, data, None, worlds)?.0;
    let key_line = format!("{key}\n");
    write_checkpoint_files(&dir, &trained, &[(TRAINING_KEY_FILE, key_line.as_bytes())])
        .with_context(|| format!("caching the trained planner in {}", dir.display()))?;
    Ok((trained.planner, trained.config.training))
}

/// An exclusive `flock(2)` on `<cache>.locks/<key>.lock`, held while one planner is trained
/// (the lock files sit beside the cache, so the cache holds only checkpoints).
struct TrainingLock(#[allow(dead_code)] std::fs::File);

impl TrainingLock {
    fn acquire(cache: &std::path::Path, key: &str) -> Result<TrainingLock> {
        let mut name = cache.as_os_str().to_os_string();
        name.push(".locks");
        let dir = std::path::PathBuf::from(name);
        std::fs::create_dir_all(&dir).with_context(|| {
            format!("creating the planner cache's lock folder {}", dir.display())
        })?;
        let path = dir.join(format!("{key}.lock"));
        let f = std::fs::OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&path)
            .with_context(|| format!("opening the training lock {}", path.display()))?;
        rustix::fs::flock(&f, rustix::fs::FlockOperation::LockExclusive)
            .with_context(|| format!("locking {}", path.display()))?;
        Ok(TrainingLock(f))
    }
}

/// The cached planner of `key` in `dir` when it is there and valid; with `warn`, an entry
/// that is there but not valid is named on stderr (it is then retrained and replaced).
fn cache_hit(
    dir: &std::path::Path,
    key: &str,
    spec: &TrainSpec,
    version: &str,
    logs: &[DrivingLog],
    warn: bool,
) -> Option<(crate::planner::LearnedPlanner, Option<TrainingAmount>)> {
    if dir.exists() {
        let names: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
        let why = match load_planner_files(&dir) {
            Ok((cfg, p, files)) => {
                let stored = files.get(TRAINING_KEY_FILE).map(String::from_utf8_lossy);
                if stored.as_deref().map(str::trim) != Some(key) {
                    match stored {
                        None => "holds no training key".to_string(),
                        Some(k) => format!(
                            "was trained for key {}…, not {}…",
                            k.trim().chars().take(16).collect::<String>(),
                            &key[..16]
                        ),
                    }
                } else if cfg.train != *spec || cfg.data.version != version {
                    "holds another training spec".to_string()
                } else if cfg.data.train_scenes != names {
                    "was trained on other scenes".to_string()
                } else {
                    return Some((p, cfg.training));
                }
            }
            Err(e) => format!("is unreadable ({e:#})"),
        };
        if warn {
            eprintln!("warning: cache entry {} {why}; retraining", dir.display());
        }
    }
    None
}

/// One training job: a spec on some training logs.
struct Job<'a> {
    spec: TrainSpec,
    version: &'a str,
    logs: &'a [DrivingLog],
    /// DAgger's rollout worlds when they are not the logs' replay.
    worlds: Option<&'a dyn DaggerWorlds>,
}

/// A trained planner and how much training it had.
type Trained = (SharedPlanner, Option<TrainingAmount>);

/// Train (or fetch) every job of this shard on the context's pool; results in job order,
/// `None` for the other shards' jobs.
fn train_all(ctx: &RunContext, jobs: &[Job<'_>]) -> Result<Vec<Option<Trained>>> {
    let mine: Vec<usize> = (0..jobs.len()).filter(|&j| ctx.shard.owns(j)).collect();
    let bar = crate::util::progress::bar(mine.len() as u64, "train", "planners", ctx.progress);
    let trained = crate::util::par::with_threads(ctx.threads, || {
        crate::util::par::map(&mine, |&j| {
            let job = &jobs[j];
            let r = cached_planner_with(ctx, &job.spec, job.version, job.logs, job.worlds)
                .map(|(p, t)| (Arc::new(p) as SharedPlanner, t));
            bar.inc(1);
            r
        })
    });
    bar.finish_and_clear();
    let mut out: Vec<Option<Trained>> = (0..jobs.len()).map(|_| None).collect();
    for (j, t) in mine.into_iter().zip(trained?) {
        out[j] = Some(t);
    }
    Ok(out)
}

/// The constant-velocity and linear-regression drivers of `spec` fitted on `logs`.
fn baseline_drivers(
    spec: &TrainSpec,
    logs: &[DrivingLog],
) -> Result<(SharedPlanner, SharedPlanner)> {
    let (windows, norm) = training_windows(spec, logs)?;
    Ok((
        Arc::new(ConstantVelocity { frame: spec.frame }),
        Arc::new(LinearRegression::fit(&windows, &norm)?),
    ))
}

/// Where the learned rows train: one set of training logs for all scenes, or one per fold.
struct Folds<'a> {
    /// (training logs, the scenes they drive)
    parts: Vec<(Vec<DrivingLog>, Vec<String>)>,
    version: String,
    describe: String,
    transfer: Option<&'a str>,
    /// highway-env demonstrations: the settings DAgger's highway-env rollouts are made from.
    highway: Option<HighwayRollouts>,
}

/// What eval knows of a highway-env training source, for [`HighwayWorlds`].
struct HighwayRollouts {
    py_env: crate::util::python::PythonEnv,
    cfg: crate::sim::highway::HighwayConfig,
}

fn folds<'a>(
    ctx: &RunContext,
    sc: &LoadedScenario,
    scenes: &[String],
    logs: &[DrivingLog],
    version: &'a str,
) -> Result<Folds<'a>> {
    let p = &sc.scenario.planner;
    if p.cv_folds == 0 {
        let (train_version, what, train_logs) = training_logs(ctx, sc)?;
        let transfer = (train_version != version).then_some(version);
        let highway = if p.train_source == HIGHWAY_ENV {
            Some(HighwayRollouts {
                py_env: ctx.python()?,
                cfg: sc.scenario.highway.clone().unwrap_or_default(),
            })
        } else {
            None
        };
        return Ok(Folds {
            parts: vec![(train_logs, scenes.to_vec())],
            version: train_version,
            describe: format!("trained on {what}"),
            transfer,
            highway,
        });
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
    let parts = folds
        .iter()
        .map(|fold| {
            let train: Vec<DrivingLog> = logs
                .iter()
                .filter(|l| !fold.contains(&l.name))
                .cloned()
                .collect();
            (train, fold.clone())
        })
        .collect();
    Ok(Folds {
        parts,
        version: version.to_string(),
        describe: format!(
            "{}-fold cross-validation by scene: each scene driven by a planner that never saw it",
            folds.len()
        ),
        transfer: None,
        highway: None,
    })
}

/// The learned variants of an inline spec: (row name, spec) — one per `rows` entry, or one
/// per encoding, or the spec alone.
fn variants(sc: &LoadedScenario, base: &TrainSpec) -> Result<Vec<(String, TrainSpec)>> {
    let p = &sc.scenario.planner;
    if let Some(rows) = &p.rows {
        return rows
            .iter()
            .map(|r| Ok((r.name.clone(), r.spec(base)?)))
            .collect::<Result<_>>()
            .with_context(|| sc.path.display().to_string());
    }
    let encodings = p.encodings.clone().unwrap_or_else(|| vec![base.encoding]);
    Ok(encodings
        .into_iter()
        .map(|encoding| {
            (
                encoding.to_string(),
                TrainSpec {
                    encoding,
                    ..base.clone()
                },
            )
        })
        .collect())
}

/// The source a scenario's data version drives: the nuScenes tables, a ScenarioNet
/// conversion, or highway-env.
pub fn driven_source(version: &str) -> crate::data::types::LogSource {
    use crate::data::types::LogSource;
    match version {
        HIGHWAY_ENV => LogSource::HighwayEnv,
        SCENARIONET_VERSION => LogSource::ScenarioNet,
        _ => LogSource::Nuscenes,
    }
}

/// How a variant was trained, for the report; a route input is named privileged, with what
/// the route is on the driven data (`version`).
fn describe_spec(s: &TrainSpec, version: &str) -> String {
    let mut d = format!(
        "{} {} {} epochs, mode {}, inputs {}",
        s.encoding, s.loss, s.epochs, s.mode, s.inputs
    );
    if s.inputs.has(crate::observation::InputGroup::Route) {
        d.push_str(&format!(
            " ({})",
            crate::observation::scene::route_privilege(driven_source(version))
        ));
    }
    if s.state_dropout > 0.0 {
        d.push_str(&format!(", state dropout {}", s.state_dropout));
    }
    d
}

/// The learned rows (one per variant, each with every seed) and the baseline rows of an
/// inline spec.
fn inline_rows(
    ctx: &RunContext,
    sc: &LoadedScenario,
    scenes: &[String],
    logs: &[DrivingLog],
    version: &str,
) -> Result<Vec<PlannerRow>> {
    let p = &sc.scenario.planner;
    let base = p
        .train
        .clone()
        .context("planner needs `checkpoint`, `train` or `expert`")?;
    let variants = variants(sc, &base)?;
    let main_seeds = p.seeds.clone().unwrap_or_else(|| vec![base.seed]);
    let replicate = p.replicate_seeds.clone().unwrap_or_default();
    let seeds: Vec<u64> = main_seeds.iter().chain(&replicate).copied().collect();
    let f = folds(ctx, sc, scenes, logs, version)?;
    // highway-env DAgger: one rollout world per dagger job (it carries the job's spec).
    let mut worlds: Vec<Option<HighwayWorlds>> = Vec::new();
    for (_, spec) in &variants {
        for &seed in &seeds {
            for _ in &f.parts {
                let spec = TrainSpec {
                    seed,
                    ..spec.clone()
                };
                worlds.push(match &f.highway {
                    Some(h) if spec.mode == TrainMode::Dagger => Some(
                        HighwayWorlds::new(
                            &spec,
                            h.py_env.clone(),
                            h.cfg.clone(),
                            sc.scenario.controller,
                            p.demo_seed,
                            p.demo_episodes,
                        )
                        .with_context(|| sc.path.display().to_string())?,
                    ),
                    _ => None,
                });
            }
        }
    }
    let mut jobs = Vec::new();
    for (_, spec) in &variants {
        for &seed in &seeds {
            for (train_logs, _) in &f.parts {
                jobs.push(Job {
                    spec: TrainSpec {
                        seed,
                        ..spec.clone()
                    },
                    version: &f.version,
                    logs: train_logs,
                    worlds: worlds[jobs.len()].as_ref().map(|w| w as &dyn DaggerWorlds),
                });
            }
        }
    }
    let trained = train_all(ctx, &jobs)?;
    let transfer = f
        .transfer
        .map_or(String::new(), |v| format!("; a transfer test to {v}"));
    let mut rows = Vec::new();
    let mut k = 0;
    for (name, spec) in &variants {
        let mut per_seed = Vec::new();
        let mut amounts = Vec::new();
        for (si, &seed) in seeds.iter().enumerate() {
            let mut by_scene = BTreeMap::new();
            for (_, driven) in &f.parts {
                let driver = match &trained[k] {
                    Some((p, amount)) => {
                        amounts.push(JobAmount {
                            job: k,
                            seed: si,
                            amount: *amount,
                        });
                        Driver::Planner(p.clone())
                    }
                    None => Driver::Elsewhere(k),
                };
                for n in driven {
                    by_scene.insert(n.clone(), driver.clone());
                }
                k += 1;
            }
            per_seed.push(SeedDrivers {
                seed: Some(seed),
                by_scene,
            });
        }
        rows.push(PlannerRow {
            name: name.clone(),
            kind: RowKind::Learned,
            encoding: Some(spec.encoding),
            inputs: Some(spec.inputs),
            origin: format!(
                "inline spec ({}, seeds {main_seeds:?}{}) {}{transfer}",
                describe_spec(spec, version),
                if replicate.is_empty() {
                    String::new()
                } else {
                    format!(", replicated with seeds {replicate:?}")
                },
                f.describe
            ),
            seeds: per_seed,
            replicate: replicate.len(),
            amounts,
        });
    }
    if p.baselines {
        rows.extend(baseline_rows(&baseline_spec(&base), &f.parts, &f.describe)?);
    }
    Ok(rows)
}

/// The spec the baseline rows are fitted with: the inline spec's frame and windows, but the
/// `ego` inputs and plain behaviour cloning, so that the two reference rows mean the same in
/// every table.
fn baseline_spec(base: &TrainSpec) -> TrainSpec {
    TrainSpec {
        inputs: crate::observation::InputSet::ego(),
        mode: crate::learn::train::TrainMode::Bc,
        state_dropout: 0.0,
        ..base.clone()
    }
}

/// Constant velocity and linear regression, fitted per part (fold) on its training logs.
fn baseline_rows(
    spec: &TrainSpec,
    parts: &[(Vec<DrivingLog>, Vec<String>)],
    describe: &str,
) -> Result<Vec<PlannerRow>> {
    let mut cv = BTreeMap::new();
    let mut lr = BTreeMap::new();
    for (train_logs, driven) in parts {
        let (c, l) = baseline_drivers(spec, train_logs)?;
        for n in driven {
            cv.insert(n.clone(), Driver::Planner(c.clone()));
            lr.insert(n.clone(), Driver::Planner(l.clone()));
        }
    }
    let row = |name: &str, origin: String, by_scene| PlannerRow {
        name: name.into(),
        kind: RowKind::Baseline,
        encoding: None,
        inputs: Some(crate::observation::InputSet::ego()),
        origin,
        seeds: vec![SeedDrivers {
            seed: None,
            by_scene,
        }],
        replicate: 0,
        amounts: Vec::new(),
    };
    Ok(vec![
        row(
            "constant-velocity",
            "constant velocity along the current heading at the current speed".into(),
            cv,
        ),
        row(
            "linear-regression",
            format!("least squares on the ego features ({describe})"),
            lr,
        ),
    ])
}

/// The row of a checkpoint, with the baselines fitted on its own training scenes when they
/// are nuScenes scenes under the data root.
fn checkpoint_rows(
    ctx: &RunContext,
    sc: &LoadedScenario,
    scenes: &[String],
    version: &str,
) -> Result<Vec<PlannerRow>> {
    let ck = sc
        .scenario
        .planner
        .checkpoint
        .as_ref()
        .expect("checked by the caller");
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
        "checkpoint {} ({}, seed {}; trained on {} {} scenes{}{})",
        ck.display(),
        describe_spec(&cfg.train, version),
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
    let driver = Driver::Planner(Arc::new(planner));
    let mut rows = vec![PlannerRow {
        name: cfg.train.encoding.to_string(),
        kind: RowKind::Learned,
        encoding: Some(cfg.train.encoding),
        inputs: Some(cfg.train.inputs),
        origin,
        seeds: vec![SeedDrivers {
            seed: Some(cfg.train.seed),
            by_scene: scenes.iter().map(|n| (n.clone(), driver.clone())).collect(),
        }],
        replicate: 0,
        amounts: vec![JobAmount {
            job: 0,
            seed: 0,
            amount: cfg.training,
        }],
    }];
    if sc.scenario.planner.baselines && cfg.data.version != HIGHWAY_ENV {
        let train_logs = load_logs(ctx, &cfg.data.version, &cfg.data.train_scenes, true)?;
        let parts = vec![(train_logs, scenes.to_vec())];
        rows.extend(baseline_rows(
            &baseline_spec(&cfg.train),
            &parts,
            &format!(
                "fitted on the checkpoint's {} training scenes",
                cfg.data.train_scenes.len()
            ),
        )?);
    }
    Ok(rows)
}

/// Every planner row of a scenario whose episodes come from the scenes `scenes`; `logs` are
/// the logs it drives (used by cross-validation; empty for highway-env), `version` their
/// data version.
pub fn build_planners(
    ctx: &RunContext,
    sc: &LoadedScenario,
    scenes: &[String],
    logs: &[DrivingLog],
    version: &str,
) -> Result<Vec<PlannerRow>> {
    let p = &sc.scenario.planner;
    // In highway-env `expert = true` adds the IDM expert's row beside the planners (run.rs);
    // on logs it adds the log expert's row after them (or is the only row).
    let expert_row = || PlannerRow {
        name: crate::planner::expert::EXPERT_NAME.into(),
        kind: RowKind::Expert,
        encoding: None,
        inputs: None,
        origin: "the log itself replayed through the controller and dynamics".into(),
        seeds: vec![SeedDrivers {
            seed: None,
            by_scene: scenes
                .iter()
                .map(|n| (n.clone(), Driver::LogExpert))
                .collect(),
        }],
        replicate: 0,
        amounts: Vec::new(),
    };
    let log_expert = p.expert && version != HIGHWAY_ENV;
    let mut rows = if p.checkpoint.is_some() {
        checkpoint_rows(ctx, sc, scenes, version)?
    } else if p.train.is_some() {
        inline_rows(ctx, sc, scenes, logs, version)?
    } else {
        Vec::new()
    };
    if log_expert {
        rows.push(expert_row());
    }
    Ok(rows)
}

/// A rough, deterministic estimate of a scenario's work (over `planner.seeds`), in seconds of
/// one core of the order of the 2-core CI machines: optimiser epochs over every learned job (a
/// DAgger job counts its rounds of rollouts and retraining), plus highway-env's episodes,
/// which step Python.
/// It only orders the scenarios of `check --processes` (the most expensive first, so that
/// no long scenario starts last); no result depends on it.
pub fn work_estimate(sc: &LoadedScenario) -> f64 {
    let p = &sc.scenario.planner;
    let highway = sc.scenario.dynamics.model == HIGHWAY_ENV;
    let seeds = p.seeds.as_ref().map_or(1, Vec::len) as f64;
    let folds = p.cv_folds.max(1) as f64;
    let variants = match &p.train {
        Some(base) => variants(sc, base).unwrap_or_default(),
        None => Vec::new(),
    };
    let mut epochs = 0.0;
    let mut dagger_rounds = 0.0;
    for (_, v) in &variants {
        let rounds = if v.mode == TrainMode::Dagger {
            v.dagger_iterations as f64
        } else {
            0.0
        };
        epochs += v.epochs as f64 * (1.0 + 2.0 * rounds);
        dagger_rounds += rounds;
    }
    // About 200 epochs a second over a mini-sized training set.
    let mut cost = epochs * seeds * folds / 200.0;
    if highway {
        let episode_seeds = sc.scenario.highway.as_ref().map_or(1, |h| h.seeds.len()) as f64;
        // Every row (learned ones per seed, the expert and baselines once) drives every
        // episode seed, about 0.6 s each; a DAgger round rolls out and labels the demos.
        let rows = variants.len() as f64 * seeds + 2.0;
        cost += rows * episode_seeds * 0.6 + dagger_rounds * seeds * p.demo_episodes as f64 * 6.0;
    }
    cost
}
