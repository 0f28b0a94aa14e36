//! `sim-eval run NAME`: resolve the scenario, build its planners (checkpoint, cached inline
//! training, or one per cross-validation fold), drive every episode closed loop next to its
//! open-loop counterpart, and aggregate.

use anyhow::{Context, Result, bail};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::eval::compare::scene_folds;
use crate::data::{LoadOptions, load_nuscenes, split_scenes};
use crate::data::types::{DrivingLog, NUSCENES_ATTRIBUTION};
use crate::sim::dynamics::{DynamicsKind, Limits};
use crate::planner::encoding::Encoding;
use crate::sim::log_replay::{LoopConfig, drive_log, episode_starts};
use crate::sim::rollout::NoiseConfig;
use crate::sim::trace::EpisodeTrace;
use crate::util::io::write_json;
use crate::metrics::{Aggregate, EpisodeMetrics, aggregate, episode_metrics};
use crate::planner::{LearnedPlanner, LogExpert};
use crate::eval::scenario::{HIGHWAY_ENV, LoadedScenario, hex};
use crate::util::stats::bootstrap_mean_ci;
use crate::learn::train::{DataSpec, TrainSpec, load_planner, train, write_checkpoint_files};

/// Data version recorded for planners trained on ScenarioNet logs.
pub const SCENARIONET_VERSION: &str = "scenarionet";

/// Report format tag.
pub const REPORT_FORMAT: &str = "sim-eval-run-v1";

/// Where a run finds its data and caches its planners.
#[derive(Clone, Debug)]
pub struct RunContext {
    pub dataroot: PathBuf,
    pub cache_dir: PathBuf,
    pub threads: usize,
    pub progress: bool,
}

/// The drivers of one row of the report: one planner, or one per CV fold.
pub struct PlannerGroup {
    pub name: String,
    pub encoding: Option<Encoding>,
    /// How the planner was obtained, for the report.
    pub origin: String,
    /// scene name → planner driving it (`None`: the expert).
    pub by_scene: BTreeMap<String, Option<LearnedPlanner>>,
}

/// Per-row results.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannerResult {
    pub name: String,
    pub encoding: Option<Encoding>,
    pub origin: String,
    pub aggregate: Aggregate,
    pub episodes: Vec<EpisodeMetrics>,
}

/// A paired difference between two rows on the same episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedEpisodes {
    pub planner: String,
    pub baseline: String,
    pub metric: String,
    pub n: usize,
    pub mean_diff: f64,
    pub ci95: [f64; 2],
}

/// `reports/NAME.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunReport {
    pub format: String,
    pub scenario: String,
    /// SHA-256 of the scenario file.
    pub scenario_hash: String,
    pub attribution: String,
    pub data: String,
    pub dynamics: String,
    pub horizon_s: f64,
    pub episodes_per_planner: usize,
    pub planners: Vec<PlannerResult>,
    pub paired: Vec<PairedEpisodes>,
}

/// A finished run: the report plus the traces (for recordings).
pub struct RunOutput {
    pub report: RunReport,
    /// Per planner row, the traces in episode order.
    pub traces: Vec<Vec<EpisodeTrace>>,
    pub logs: Vec<DrivingLog>,
    /// Per planner row and episode, a log that replaces the scene's for drawing: highway-env
    /// episodes, whose traffic reacts to each planner differently. Empty otherwise.
    pub episode_logs: Vec<Vec<DrivingLog>>,
}

/// Scene names of a nuScenes source.
pub fn source_scenes(sc: &LoadedScenario) -> Result<Vec<String>> {
    let src = &sc.scenario.source;
    match (&src.split, &src.scenes) {
        (Some(split), None) => split_scenes(&src.version, split),
        (None, Some(s)) => Ok(s.clone()),
        _ => bail!(
            "{}: source needs exactly one of `split` or `scenes`",
            sc.path.display()
        ),
    }
}

fn load_logs(
    ctx: &RunContext,
    version: &str,
    scenes: &[String],
    maps: bool,
) -> Result<Vec<DrivingLog>> {
    // An empty data root means none was given: let the resolver say how to give one.
    let root = if ctx.dataroot.as_os_str().is_empty() {
        crate::data::resolve_dataroot(None)?
    } else {
        ctx.dataroot.clone()
    };
    load_nuscenes(
        &root,
        &LoadOptions {
            version: version.to_string(),
            scenes: Some(scenes.to_vec()),
            load_maps: maps,
        },
    )
}

/// The logs a scenario drives: nuScenes tables, or a ScenarioNet file or folder (resolved
/// relative to the working directory), optionally restricted to `scenes`.
pub fn source_logs(ctx: &RunContext, sc: &LoadedScenario) -> Result<(String, Vec<DrivingLog>)> {
    let src = &sc.scenario.source;
    if let Some(raw) = &src.scenarionet {
        let path = &expand_env(raw)
            .with_context(|| format!("{}: source.scenarionet", sc.path.display()))?;
        let env = crate::util::python::resolve_python_env(None)?;
        let mut logs = crate::data::scenarionet::load_scenarionet(path, &env)
            .with_context(|| format!("{}: source.scenarionet", sc.path.display()))?;
        if let Some(names) = &src.scenes {
            if let Some(missing) = names.iter().find(|n| !logs.iter().any(|l| &l.name == *n)) {
                bail!(
                    "{}: scenario {missing:?} is not in {}",
                    sc.path.display(),
                    path.display()
                );
            }
            logs.retain(|l| names.contains(&l.name));
        }
        let label = format!(
            "ScenarioNet {} ({} scenarios; off-road from lane centre lines: > half lane width + 0.3 m)",
            raw.display(),
            logs.len()
        );
        return Ok((label, logs));
    }
    let scenes = source_scenes(sc)?;
    let logs = load_logs(ctx, &src.version, &scenes, true)?;
    Ok((
        format!("nuScenes {} ({})", src.version, scenes.join(", ")),
        logs,
    ))
}

/// `${VAR}` at the start of a path is replaced by the environment variable (so scenario
/// files need not name a machine's data folder).
pub fn expand_env(p: &Path) -> Result<PathBuf> {
    let s = p.to_string_lossy();
    let Some(rest) = s.strip_prefix("${") else {
        return Ok(p.to_path_buf());
    };
    let Some((var, tail)) = rest.split_once('}') else {
        bail!("unterminated ${{…}} in {s:?}")
    };
    let value = std::env::var_os(var)
        .with_context(|| format!("{s:?} needs the environment variable {var}"))?;
    Ok(PathBuf::from(format!(
        "{}{tail}",
        PathBuf::from(value).display()
    )))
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

/// Logs an inline spec trains on when it does not cross-validate: the nuScenes
/// `train_split`, or highway-env expert demonstrations.
fn training_logs(
    ctx: &RunContext,
    sc: &LoadedScenario,
) -> Result<(String, String, Vec<DrivingLog>)> {
    let s = &sc.scenario;
    let p = &s.planner;
    if p.train_source == HIGHWAY_ENV {
        let cfg = s.highway.clone().unwrap_or_default();
        let env = crate::util::python::resolve_python_env(None)?;
        let logs = crate::sim::highway::collect_demos(&env, &cfg, p.demo_episodes, p.demo_seed)?;
        let what = format!(
            "{} highway-env {} IDM expert episodes (seeds {}…)",
            p.demo_episodes, cfg.env_id, p.demo_seed
        );
        return Ok((HIGHWAY_ENV.to_string(), what, logs));
    }
    let version = &s.source.version;
    let names = split_scenes(version, &p.train_split)?;
    let logs = load_logs(ctx, version, &names, false)?;
    let what = format!(
        "nuScenes {version} {} ({} scenes)",
        p.train_split,
        logs.len()
    );
    Ok((version.clone(), what, logs))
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
fn build_planner_rows(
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

/// Run a loaded scenario.
pub fn run_scenario(ctx: &RunContext, sc: &LoadedScenario) -> Result<RunOutput> {
    let s = &sc.scenario;
    if s.dynamics.model == HIGHWAY_ENV {
        return run_highway(ctx, sc);
    }
    let dynamics: DynamicsKind = s
        .dynamics
        .model
        .parse()
        .with_context(|| format!("{}: dynamics.model", sc.path.display()))?;
    let (data_label, logs) = source_logs(ctx, sc)?;
    let version = if s.source.scenarionet.is_some() {
        SCENARIONET_VERSION.to_string()
    } else {
        s.source.version.clone()
    };
    let scenes: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    let mut episodes: Vec<(usize, i64)> = Vec::new();
    for (i, log) in logs.iter().enumerate() {
        for t0 in episode_starts(
            log,
            s.horizon_s,
            s.source.start_every_s,
            s.source.max_starts_per_scene,
        ) {
            episodes.push((i, t0));
        }
    }
    if episodes.is_empty() {
        bail!(
            "{}: no start in scenes {} has 2 s of history and {} s of log after it",
            sc.path.display(),
            scenes.join(", "),
            s.horizon_s
        );
    }
    let groups = build_planners(ctx, sc, &logs, &version)?;
    let q = &s.perturbation;
    let cfg = LoopConfig {
        horizon_s: s.horizon_s,
        dynamics,
        limits: Limits::default(),
        controller: s.controller.clone(),
        lateral_m: q.lateral_m,
        heading_rad: q.heading_deg.to_radians(),
        speed_scale: q.speed_scale,
        noise: NoiseConfig {
            accel_std: q.accel_noise_std,
            steer_std: q.steer_noise_std,
            seed: q.seed,
        },
        open_loop: true,
    };
    let total = (episodes.len() * groups.len()) as u64;
    let bar = if ctx.progress {
        ProgressBar::new(total)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>9} [{bar:40}] {pos}/{len} episodes ({elapsed}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar.set_prefix(sc.name.chars().take(9).collect::<String>());
    let jobs: Vec<(usize, usize)> = (0..groups.len())
        .flat_map(|g| (0..episodes.len()).map(move |e| (g, e)))
        .collect();
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<EpisodeTrace>>>> =
        Mutex::new((0..jobs.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..ctx.threads.max(1) {
            scope.spawn(|| {
                loop {
                    let j = next.fetch_add(1, Ordering::SeqCst);
                    if j >= jobs.len() {
                        break;
                    }
                    let (g, e) = jobs[j];
                    let (li, t0) = episodes[e];
                    let log = &logs[li];
                    let r = match groups[g].by_scene.get(&log.name) {
                        Some(Some(p)) => drive_log(log, t0, p, &cfg),
                        Some(None) => drive_log(log, t0, &LogExpert { log }, &cfg),
                        None => Err(anyhow::anyhow!("no planner for scene {}", log.name)),
                    };
                    results
                        .lock()
                        .expect("no worker panics while holding the lock")[j] = Some(r);
                    bar.inc(1);
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut traces: Vec<Vec<EpisodeTrace>> = (0..groups.len()).map(|_| Vec::new()).collect();
    for ((g, _), r) in jobs
        .iter()
        .zip(results.into_inner().expect("workers finished"))
    {
        traces[*g].push(r.expect("every job ran")?);
    }
    let planners: Vec<PlannerResult> = groups
        .iter()
        .zip(&traces)
        .map(|(g, tr)| {
            let eps: Vec<EpisodeMetrics> = tr.iter().map(episode_metrics).collect();
            PlannerResult {
                name: g.name.clone(),
                encoding: g.encoding,
                origin: g.origin.clone(),
                aggregate: aggregate(&eps),
                episodes: eps,
            }
        })
        .collect();
    let paired = paired_vs_first(&planners);
    let report = RunReport {
        format: REPORT_FORMAT.into(),
        scenario: sc.name.clone(),
        scenario_hash: sc.hash.clone(),
        attribution: NUSCENES_ATTRIBUTION.into(),
        data: data_label,
        dynamics: dynamics.to_string(),
        horizon_s: s.horizon_s,
        episodes_per_planner: episodes.len(),
        planners,
        paired,
    };
    Ok(RunOutput {
        report,
        traces,
        logs,
        episode_logs: Vec::new(),
    })
}

/// A highway-env scenario: every planner row drives every seed in highway-env, scored
/// against the IDM expert of the same seed.
fn run_highway(ctx: &RunContext, sc: &LoadedScenario) -> Result<RunOutput> {
    let s = &sc.scenario;
    let cfg = s.highway.clone().with_context(|| {
        format!(
            "{}: dynamics.model = \"highway-env\" needs a [highway] table",
            sc.path.display()
        )
    })?;
    if s.planner.expert {
        bail!(
            "{}: `expert = true` is the reference itself in highway-env; drive a planner instead",
            sc.path.display()
        );
    }
    let env = crate::util::python::resolve_python_env(None)?;
    let names: Vec<String> = cfg
        .seeds
        .iter()
        .map(|&seed| crate::sim::highway::episode_name(&cfg, seed))
        .collect();
    let groups = build_planner_rows(ctx, sc, &names, &[], HIGHWAY_ENV)?;
    let bar = if ctx.progress {
        ProgressBar::new((names.len() * groups.len()) as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>9} [{bar:40}] {pos}/{len} highway-env episodes ({elapsed}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar.set_prefix(sc.name.chars().take(9).collect::<String>());
    let mut traces = Vec::new();
    let mut planners = Vec::new();
    let mut logs: Vec<DrivingLog> = Vec::new();
    let mut episode_logs = Vec::new();
    for g in &groups {
        let mut row_traces = Vec::new();
        let mut row_logs = Vec::new();
        let mut eps = Vec::new();
        for (&seed, name) in cfg.seeds.iter().zip(&names) {
            let planner = g
                .by_scene
                .get(name)
                .and_then(|p| p.as_ref())
                .context("highway-env rows need a planner")?;
            let ep = crate::sim::highway::run_episode(&env, &cfg, seed, planner, &s.controller)?;
            let mut m = episode_metrics(&ep.trace);
            m.lane_offset_mean = Some(ep.lane_offset_mean);
            m.lane_heading_err_mean = Some(ep.lane_heading_err_mean);
            eps.push(m);
            let lanes: Vec<crate::map::lanes::Lane> = ep
                .lanes
                .iter()
                .enumerate()
                .map(|(i, c)| crate::map::lanes::Lane {
                    id: i.to_string(),
                    kind: "highway-env lane".into(),
                    centreline: c.clone(),
                    width: None,
                })
                .collect();
            let mut log = ep.expert_log.clone();
            log.lanes = Some(std::sync::Arc::new(crate::map::lanes::LaneMap::from_lanes(
                lanes,
                Vec::new(),
            )?));
            // For drawing: the traffic of this closed-loop run (it reacted to this planner).
            row_logs.push(DrivingLog {
                agents: ep.agents.clone(),
                ..log.clone()
            });
            if !logs.iter().any(|l| l.name == log.name) {
                logs.push(log);
            }
            row_traces.push(ep.trace);
            bar.inc(1);
        }
        planners.push(PlannerResult {
            name: g.name.clone(),
            encoding: g.encoding,
            origin: g.origin.clone(),
            aggregate: aggregate(&eps),
            episodes: eps,
        });
        traces.push(row_traces);
        episode_logs.push(row_logs);
    }
    bar.finish_and_clear();
    let paired = paired_vs_first(&planners);
    let report = RunReport {
        format: REPORT_FORMAT.into(),
        scenario: sc.name.clone(),
        scenario_hash: sc.hash.clone(),
        attribution: if planners.iter().any(|p| p.origin.contains("nuScenes")) {
            NUSCENES_ATTRIBUTION.into()
        } else {
            "highway-env (MIT)".into()
        },
        data: format!(
            "highway-env {} ({} lanes, {} vehicles, {} Hz simulation), seeds {:?}; reference: the IDM/MOBIL expert of the same seed",
            cfg.env_id, cfg.lanes_count, cfg.vehicles_count, cfg.simulation_frequency, cfg.seeds
        ),
        dynamics: HIGHWAY_ENV.into(),
        horizon_s: cfg.duration_s,
        episodes_per_planner: names.len(),
        planners,
        paired,
    };
    Ok(RunOutput {
        report,
        traces,
        logs,
        episode_logs,
    })
}

/// Metrics compared pairwise between rows.
pub const PAIRED_RUN_METRICS: [&str; 4] =
    ["d_mean", "d_final", "time_to_divergence_s", "gap_final"];

fn episode_value(e: &EpisodeMetrics, metric: &str) -> f64 {
    match metric {
        "d_mean" => e.d_mean,
        "d_final" => e.d_final,
        "time_to_divergence_s" => e.time_to_divergence_s,
        "gap_final" => e.d_final - e.ol_d_final,
        _ => f64::NAN,
    }
}

/// Paired differences of every row against the first (`relative` in comparisons), with
/// bootstrap 95% intervals over episodes.
fn paired_vs_first(rows: &[PlannerResult]) -> Vec<PairedEpisodes> {
    let Some(base) = rows.first() else {
        return Vec::new();
    };
    let mut out = Vec::new();
    for r in rows.iter().skip(1) {
        for m in PAIRED_RUN_METRICS {
            let diffs: Vec<f64> = r
                .episodes
                .iter()
                .zip(&base.episodes)
                .map(|(a, b)| episode_value(a, m) - episode_value(b, m))
                .collect();
            let (mean, lo, hi) = bootstrap_mean_ci(&diffs, 2000, 0xc105ed, 0.95);
            out.push(PairedEpisodes {
                planner: r.name.clone(),
                baseline: base.name.clone(),
                metric: m.into(),
                n: diffs.len(),
                mean_diff: mean,
                ci95: [lo, hi],
            });
        }
    }
    out
}

/// Write `reports/NAME.json`.
pub fn write_report(path: &Path, report: &RunReport) -> Result<()> {
    write_json(path, report)
}

/// Render the stdout table.
pub fn render_table(r: &RunReport) -> String {
    use std::fmt::Write as _;
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{} — {} dynamics, horizon {} s, {} episodes per planner — {} — {}",
        r.scenario, r.dynamics, r.horizon_s, r.episodes_per_planner, r.data, r.attribution
    );
    let _ = writeln!(
        out,
        "{:<24} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7}",
        "planner",
        "d mean",
        "d med",
        "d p90",
        "d final",
        "OL d",
        "gap@H",
        "TTD s",
        "coll %",
        "offrd %",
        "prog",
        "comf %"
    );
    for p in &r.planners {
        let a = &p.aggregate;
        let gap = a.gap_curve.last().copied().unwrap_or(f64::NAN);
        let _ = writeln!(
            out,
            "{:<24} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>8.3} {:>7.2} {:>7.1} {:>7} {:>7.3} {:>7.1}",
            p.name,
            a.d_mean.mean,
            a.d_mean.median,
            a.d_mean.p90,
            a.d_final.mean,
            a.ol_d_mean.mean,
            gap,
            a.time_to_divergence_s.mean,
            100.0 * a.collision_rate,
            a.offroad_rate
                .map_or("-".to_string(), |v| format!("{:.1}", 100.0 * v)),
            a.progress_ratio.mean,
            100.0 * a.comfortable_rate
        );
    }
    if !r.paired.is_empty() {
        let _ = writeln!(
            out,
            "\npaired differences vs {} on the same episodes (mean, bootstrap 95% CI):",
            r.paired[0].baseline
        );
        for p in &r.paired {
            let _ = writeln!(
                out,
                "  {:<24} {:<22} {:+.3} [{:+.3}, {:+.3}] (n = {})",
                p.planner, p.metric, p.mean_diff, p.ci95[0], p.ci95[1], p.n
            );
        }
    }
    out
}
