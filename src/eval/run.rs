//! `sim-eval run NAME`: resolve the scenario, build its planner rows, drive every episode of
//! every row and training seed closed loop next to its open-loop counterpart, and aggregate:
//! per row, pooled over seeds; per episode, averaged over seeds; and the scenario's paired
//! comparisons ([`super::verdicts`]), on the scenario's seeds and on its replicate seeds.
//!
//! A run is collected ([`collect`]: the rows, then every batch of episodes this process
//! owns, driven on the context's thread pool) and then scored ([`finish`]); a sharded run
//! (`--shard k/N`) collects its share into a shard file, and `merge` finishes the union of
//! a complete set with the same code ([`super::shard`]). Batches are collected in a fixed
//! order, so neither the thread count nor the sharding can change a number.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

use super::RunContext;
use super::compare::scene_folds;
use super::planners::{Driver, JobAmount, PlannerRow, SeedDrivers, build_planners, driven_source};
use super::scenario::{HIGHWAY_ENV, LoadedScenario, VerdictSpec};
use super::shard::ShardHeader;
use super::sources::{SCENARIONET_VERSION, source_logs};
use super::verdicts::{RowEpisodes, paired_episodes};
use crate::data::types::{DrivingLog, LogSource, NUSCENES_ATTRIBUTION};
use crate::metrics::{EpisodeMetrics, Metric, aggregate, episode_means, episode_metrics};
use crate::observation::{InputGroup, InputSet, LogScene};
use crate::output::report::{
    PlannerResult, Privileged, REPORT_FORMAT, RowKind, RunOutput, RunReport, SeedValues,
    TrainingSummary, VerdictRules,
};
use crate::planner::encoding::Encoding;
use crate::planner::{LogExpert, Planner};
use crate::sim::dynamics::{DynamicsKind, Limits};
use crate::sim::highway::HighwayConfig;
use crate::sim::log_replay::{LoopConfig, drive_logs, episode_starts};
use crate::sim::rollout::NoiseConfig;
use crate::sim::trace::EpisodeTrace;
use crate::util::progress;

/// A report row as scoring needs it (and a shard file carries it).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RowInfo {
    pub name: String,
    pub kind: RowKind,
    pub encoding: Option<Encoding>,
    pub inputs: Option<InputSet>,
    pub origin: String,
    /// Every seed (`None` for untrained rows), the replicate seeds last.
    pub seeds: Vec<Option<u64>>,
    pub replicate: usize,
}

impl RowInfo {
    fn of(row: &PlannerRow) -> RowInfo {
        RowInfo {
            name: row.name.clone(),
            kind: row.kind,
            encoding: row.encoding,
            inputs: row.inputs,
            origin: row.origin.clone(),
            seeds: row.seeds.iter().map(|s| s.seed).collect(),
            replicate: row.replicate,
        }
    }
    fn main_seeds(&self) -> usize {
        self.seeds.len() - self.replicate
    }
    /// The scenario's training seeds (empty for untrained rows).
    fn seed_list(&self) -> Vec<u64> {
        self.seeds[..self.main_seeds()]
            .iter()
            .flatten()
            .copied()
            .collect()
    }
}

/// One batch of episodes driven: its row, seed, episode indices and their metrics (with the
/// traces and drawn logs of seed 0, for recordings; not in shard files).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BatchResult {
    pub batch: usize,
    pub row: usize,
    pub seed: usize,
    pub episodes: Vec<usize>,
    pub metrics: Vec<EpisodeMetrics>,
    #[serde(skip)]
    pub traces: Vec<EpisodeTrace>,
    /// highway-env: the expert's log of each episode, and the log to draw it with (the
    /// traffic of this run, which reacted to it).
    #[serde(skip)]
    pub logs: Vec<(DrivingLog, DrivingLog)>,
}

/// What a run, or one shard of it, collected before scoring: the report without its rows'
/// results, the rows, and the batches this process drove.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Collected {
    pub header: ShardHeader,
    /// The report's fields that do not depend on the episodes' metrics.
    pub skeleton: RunReport,
    pub rows: Vec<RowInfo>,
    /// Per row, the training amounts of the planners this process trained.
    pub amounts: Vec<Vec<JobAmount>>,
    /// Batches of the whole run.
    pub batches: usize,
    pub results: Vec<BatchResult>,
    /// Per episode: its scene and its cluster (the fold in cross-validation).
    pub episode_scenes: Vec<String>,
    pub clusters: Vec<String>,
    pub verdicts: VerdictSpec,
    pub replicate_seeds: Vec<u64>,
    /// The source logs (log replay; not in shard files).
    #[serde(skip)]
    pub logs: Vec<DrivingLog>,
}

/// One closed-loop episode: the log, the start, and whether the start offset is mirrored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Episode {
    log: usize,
    t0: i64,
    mirrored: bool,
}

/// The episode starts of every log (each twice, as given and mirrored, when the scenario
/// perturbs its starts on both sides); scenes without one are named on stderr.
fn list_episodes(sc: &LoadedScenario, logs: &[DrivingLog]) -> Result<Vec<Episode>> {
    let s = &sc.scenario;
    let mut episodes = Vec::new();
    let mut skipped = Vec::new();
    for (i, log) in logs.iter().enumerate() {
        let starts = episode_starts(
            log,
            s.horizon_s,
            s.source.start_every_s,
            s.source.max_starts_per_scene,
        );
        if starts.is_empty() {
            let (a, b) = log.time_span();
            skipped.push(format!(
                "{} ({:.1} s long)",
                log.name,
                (b - a) as f64 * 1e-6
            ));
        }
        let q = &s.perturbation;
        let sides: &[bool] = if q.both_sides && (q.lateral_m != 0.0 || q.heading_deg != 0.0) {
            &[false, true]
        } else {
            &[false]
        };
        for t0 in starts {
            episodes.extend(sides.iter().map(|&mirrored| Episode {
                log: i,
                t0,
                mirrored,
            }));
        }
    }
    if episodes.is_empty() {
        bail!(
            "{}: no start in scenes {} has 2 s of history and {} s of log after it",
            sc.path.display(),
            logs.iter()
                .map(|l| l.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            s.horizon_s
        );
    }
    if !skipped.is_empty() {
        eprintln!(
            "warning: skipped {} of {} scenes: none has a start with 2 s of history and {} s of log after it: {}",
            skipped.len(),
            logs.len(),
            s.horizon_s,
            skipped.join(", ")
        );
    }
    Ok(episodes)
}

/// The closed-loop settings of a log-replay scenario.
fn loop_config(sc: &LoadedScenario, dynamics: DynamicsKind) -> LoopConfig {
    let s = &sc.scenario;
    let q = &s.perturbation;
    LoopConfig {
        horizon_s: s.horizon_s,
        dynamics,
        limits: Limits::default(),
        controller: s.controller,
        lateral_m: q.lateral_m,
        heading_rad: q.heading_deg.to_radians(),
        speed_scale: q.speed_scale,
        noise: NoiseConfig {
            accel_std: q.accel_noise_std,
            steer_std: q.steer_noise_std,
            seed: q.seed,
        },
        open_loop: true,
        ..LoopConfig::unperturbed(s.horizon_s, dynamics)
    }
}

/// Episodes of one (row, seed) that share a driver: the same planner (one fold's, or the
/// same baseline) or one scene's log expert, and a side. They run together in lockstep.
struct Batch {
    row: usize,
    seed: usize,
    /// Indices into the episode list.
    episodes: Vec<usize>,
    /// Whether this process drives it: its planner was trained here, or (untrained rows) its
    /// index is this shard's.
    owned: bool,
}

/// Split every (row, seed) into [`Batch`]es of episodes with the same driver and side (in
/// episode order; a batch of a cross-validated row is one fold's held-out scenes).
fn batches(
    ctx: &RunContext,
    rows: &[PlannerRow],
    logs: &[DrivingLog],
    episodes: &[Episode],
) -> Result<Vec<Batch>> {
    let mut out = Vec::new();
    for (r, row) in rows.iter().enumerate() {
        for (s, drivers) in row.seeds.iter().enumerate() {
            // Key: the planner's address or job, or the scene of a log expert; and the side.
            let mut groups: Vec<((usize, usize, bool), Vec<usize>)> = Vec::new();
            for (e, ep) in episodes.iter().enumerate() {
                let li = ep.log;
                let key = match drivers.by_scene.get(&logs[li].name) {
                    Some(Driver::Planner(p)) => (
                        0,
                        std::sync::Arc::as_ptr(p) as *const () as usize,
                        ep.mirrored,
                    ),
                    Some(Driver::LogExpert) => (1, li, ep.mirrored),
                    Some(Driver::Elsewhere(j)) => (2, *j, ep.mirrored),
                    None => bail!("row {}: no planner for scene {}", row.name, logs[li].name),
                };
                match groups.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, v)) => v.push(e),
                    None => groups.push((key, vec![e])),
                }
            }
            for (key, episodes) in groups {
                let owned =
                    key.0 != 2 && (row.kind == RowKind::Learned || ctx.shard.owns(out.len()));
                out.push(Batch {
                    row: r,
                    seed: s,
                    episodes,
                    owned,
                });
            }
        }
    }
    Ok(out)
}

/// The episodes of one batch with their shared driver and side, in lockstep
/// ([`drive_logs`]).
fn drive_batch(
    rows: &[PlannerRow],
    batch: &Batch,
    scenes: &[LogScene<'_>],
    episodes: &[Episode],
    cfg: &LoopConfig,
) -> Result<Vec<EpisodeTrace>> {
    let eps: Vec<(&LogScene, i64)> = batch
        .episodes
        .iter()
        .map(|&e| (&scenes[episodes[e].log], episodes[e].t0))
        .collect();
    let mirrored = episodes[batch.episodes[0]].mirrored;
    let mirror_cfg;
    let cfg = if mirrored {
        mirror_cfg = LoopConfig {
            lateral_m: -cfg.lateral_m,
            heading_rad: -cfg.heading_rad,
            ..cfg.clone()
        };
        &mirror_cfg
    } else {
        cfg
    };
    let log = eps[0].0.log;
    let expert = LogExpert { log };
    let planner: &dyn Planner = match rows[batch.row].seeds[batch.seed].by_scene.get(&log.name) {
        Some(Driver::Planner(p)) => p.as_ref(),
        Some(Driver::LogExpert) => &expert,
        Some(Driver::Elsewhere(_)) | None => bail!(
            "row {}: no planner for scene {} in this process",
            rows[batch.row].name,
            log.name
        ),
    };
    let mut traces = drive_logs(&eps, planner, cfg)?;
    for t in &mut traces {
        t.mirrored = mirrored;
    }
    Ok(traces)
}

/// Drive every batch this process owns on the context's thread pool; results in batch
/// order, the traces of seed 0 kept.
fn drive_all(
    ctx: &RunContext,
    sc: &LoadedScenario,
    rows: &[PlannerRow],
    logs: &[DrivingLog],
    episodes: &[Episode],
    cfg: &LoopConfig,
) -> Result<(usize, Vec<BatchResult>)> {
    let all = batches(ctx, rows, logs, episodes)?;
    let jobs: Vec<(usize, &Batch)> = all.iter().enumerate().filter(|(_, b)| b.owned).collect();
    let n_episodes: usize = jobs.iter().map(|(_, b)| b.episodes.len()).sum();
    let bar = progress::bar(n_episodes as u64, &sc.name, "episodes", ctx.progress);
    // One scene per log, shared by every job on it (its route and agent index are built once).
    let scenes: Vec<LogScene> = logs.iter().map(LogScene::new).collect();
    let results = crate::util::par::with_threads(ctx.threads, || {
        crate::util::par::map(&jobs, |&(k, job)| {
            let trs = drive_batch(rows, job, &scenes, episodes, cfg)?;
            bar.inc(job.episodes.len() as u64);
            let metrics = trs.iter().map(episode_metrics).collect();
            Ok(BatchResult {
                batch: k,
                row: job.row,
                seed: job.seed,
                episodes: job.episodes.clone(),
                metrics,
                traces: if job.seed == 0 { trs } else { Vec::new() },
                logs: Vec::new(),
            })
        })
    })?;
    bar.finish_and_clear();
    Ok((all.len(), results))
}

/// Each metric's mean over the episodes that have it.
fn seed_values(eps: &[EpisodeMetrics]) -> BTreeMap<Metric, f64> {
    let mut out = BTreeMap::new();
    for &m in Metric::ALL {
        let v: Vec<f64> = eps.iter().filter_map(|e| m.of_episode(e)).collect();
        if !v.is_empty() {
            out.insert(m, v.iter().sum::<f64>() / v.len() as f64);
        }
    }
    out
}

/// The report row of a planner row's metrics (over the scenario's seeds).
fn row_result(
    row: &RowInfo,
    training: Option<TrainingSummary>,
    metrics: &[Vec<EpisodeMetrics>],
) -> PlannerResult {
    let pooled: Vec<EpisodeMetrics> = metrics.iter().flatten().cloned().collect();
    let seeds = row.seed_list();
    let per_seed = if seeds.is_empty() {
        Vec::new()
    } else {
        seeds
            .iter()
            .zip(metrics)
            .map(|(&seed, eps)| SeedValues {
                seed,
                values: seed_values(eps),
            })
            .collect()
    };
    PlannerResult {
        name: row.name.clone(),
        kind: row.kind,
        encoding: row.encoding,
        origin: row.origin.clone(),
        seeds,
        training,
        aggregate: aggregate(&pooled),
        per_seed,
        episodes: episode_means(metrics),
    }
}

/// Each scene's cluster for the verdicts' intervals: its fold in cross-validation (the scenes
/// of a fold are driven by one network per seed), else the scene itself.
pub fn scene_clusters(sc: &LoadedScenario, scenes: &[String]) -> BTreeMap<String, String> {
    let k = sc.scenario.planner.cv_folds;
    if k == 0 || scenes.len() < k {
        return scenes.iter().map(|n| (n.clone(), n.clone())).collect();
    }
    let mut out = BTreeMap::new();
    for (i, fold) in scene_folds(scenes, k).iter().enumerate() {
        for n in fold {
            out.insert(n.clone(), format!("fold {}", i + 1));
        }
    }
    out
}

/// The cluster of every episode (`scenes[e]` is episode `e`'s scene).
fn episode_clusters(sc: &LoadedScenario, scenes: &[String]) -> Vec<String> {
    let mut distinct = scenes.to_vec();
    distinct.sort();
    distinct.dedup();
    let of = scene_clusters(sc, &distinct);
    scenes.iter().map(|n| of[n].clone()).collect()
}

/// The privileged inputs of a run's rows (the route, wherever a row reads it).
fn privileged(rows: &[PlannerRow], source: LogSource) -> Vec<Privileged> {
    let readers: Vec<String> = rows
        .iter()
        .filter(|r| r.inputs.is_some_and(|i| i.has(InputGroup::Route)))
        .map(|r| r.name.clone())
        .collect();
    Privileged::route(source, readers).into_iter().collect()
}

/// Distinct scenes of the episodes.
fn scene_count(scenes: &[String]) -> usize {
    let mut s: Vec<&str> = scenes.iter().map(String::as_str).collect();
    s.sort_unstable();
    s.dedup();
    s.len()
}

/// What every report of the scenario has before its rows are scored.
fn skeleton(
    sc: &LoadedScenario,
    attribution: String,
    data: String,
    dynamics: String,
    horizon_s: f64,
    episode_scenes: &[String],
    privileged: Vec<Privileged>,
) -> RunReport {
    RunReport {
        format: REPORT_FORMAT.into(),
        scenario: sc.name.clone(),
        scenario_hash: sc.hash.clone(),
        attribution,
        data,
        dynamics,
        horizon_s,
        episodes_per_planner: episode_scenes.len(),
        scenes: scene_count(episode_scenes),
        privileged,
        planners: Vec::new(),
        verdicts: VerdictRules {
            method: String::new(),
            primary: Vec::new(),
            comparisons: Vec::new(),
            replicate_seeds: Vec::new(),
            min_scenes: 0,
        },
        paired: Vec::new(),
    }
}

/// The parts of a [`Collected`] that come from the scenario.
#[allow(clippy::too_many_arguments)]
fn collected(
    ctx: &RunContext,
    sc: &LoadedScenario,
    skeleton: RunReport,
    rows: &[PlannerRow],
    batches: usize,
    results: Vec<BatchResult>,
    episode_scenes: Vec<String>,
    logs: Vec<DrivingLog>,
) -> Result<Collected> {
    Ok(Collected {
        header: ShardHeader::new("run", &sc.name, &sc.hash, ctx.shard)?,
        skeleton,
        rows: rows.iter().map(RowInfo::of).collect(),
        amounts: rows.iter().map(|r| r.amounts.clone()).collect(),
        batches,
        results,
        clusters: episode_clusters(sc, &episode_scenes),
        episode_scenes,
        verdicts: sc.scenario.verdicts.clone(),
        replicate_seeds: sc
            .scenario
            .planner
            .replicate_seeds
            .clone()
            .unwrap_or_default(),
        logs,
    })
}

/// Collect this process's share of a scenario (all of it with [`super::shard::Shard::ALL`]).
pub fn collect(ctx: &RunContext, sc: &LoadedScenario) -> Result<Collected> {
    let s = &sc.scenario;
    if s.dynamics.model == HIGHWAY_ENV {
        return collect_highway(ctx, sc);
    }
    let dynamics: DynamicsKind = s
        .dynamics
        .model
        .parse()
        .with_context(|| format!("{}: dynamics.model", sc.path.display()))?;
    let source = source_logs(ctx, sc)?;
    let logs = source.logs;
    let version = if s.source.scenarionet.is_some() {
        SCENARIONET_VERSION.to_string()
    } else {
        s.source.version.clone()
    };
    let episodes = list_episodes(sc, &logs)?;
    let scenes: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    let rows = build_planners(ctx, sc, &scenes, &logs, &version)?;
    let cfg = loop_config(sc, dynamics);
    let (n_batches, results) = drive_all(ctx, sc, &rows, &logs, &episodes, &cfg)?;
    let episode_scenes: Vec<String> = episodes.iter().map(|e| logs[e.log].name.clone()).collect();
    let skel = skeleton(
        sc,
        source.attribution,
        source.label,
        dynamics.to_string(),
        s.horizon_s,
        &episode_scenes,
        privileged(&rows, driven_source(&version)),
    );
    collected(
        ctx,
        sc,
        skel,
        &rows,
        n_batches,
        results,
        episode_scenes,
        logs,
    )
}

/// Run a loaded scenario (all of it: the context's shard must be the whole run).
pub fn run_scenario(ctx: &RunContext, sc: &LoadedScenario) -> Result<RunOutput> {
    if !ctx.shard.is_all() {
        bail!(
            "run_scenario runs a whole scenario; shard {} is collected with `collect` and merged",
            ctx.shard
        );
    }
    finish(vec![collect(ctx, sc)?])
}

/// Score the union of one complete set of collected parts (one part for an unsharded run):
/// every batch of the run exactly once, the training amounts of every planner. The report
/// equals the unsharded run's byte for byte.
pub fn finish(parts: Vec<Collected>) -> Result<RunOutput> {
    let mut parts = parts.into_iter();
    let mut first = parts.next().context("nothing to finish")?;
    let name = first.skeleton.scenario.clone();
    for p in parts {
        if p.skeleton != first.skeleton || p.rows != first.rows || p.batches != first.batches {
            bail!(
                "merge: shards of {name} disagree on the run they belong to (its rows or episodes differ)"
            );
        }
        for (a, b) in first.amounts.iter_mut().zip(p.amounts) {
            a.extend(b);
        }
        first.results.extend(p.results);
    }
    let c = first;
    let n_eps = c.episode_scenes.len();
    // Every batch once, then every (row, seed, episode) once.
    let mut seen = vec![false; c.batches];
    for b in &c.results {
        if b.batch >= c.batches || std::mem::replace(&mut seen[b.batch], true) {
            bail!(
                "merge: batch {} of {name} appears twice or is out of range",
                b.batch
            );
        }
    }
    if let Some(k) = seen.iter().position(|s| !s) {
        bail!("merge: batch {k} of {name} is in no shard");
    }
    let mut results = c.results;
    results.sort_by_key(|b| b.batch);
    let mut per: Vec<Vec<Vec<Option<EpisodeMetrics>>>> = c
        .rows
        .iter()
        .map(|r| (0..r.seeds.len()).map(|_| vec![None; n_eps]).collect())
        .collect();
    let mut traces: Vec<Vec<Option<EpisodeTrace>>> = c
        .rows
        .iter()
        .map(|_| (0..n_eps).map(|_| None).collect())
        .collect();
    let mut drawn: Vec<Vec<Option<(DrivingLog, DrivingLog)>>> = c
        .rows
        .iter()
        .map(|_| (0..n_eps).map(|_| None).collect())
        .collect();
    for b in results {
        let mut tr = b.traces.into_iter();
        let mut lg = b.logs.into_iter();
        for (&e, m) in b.episodes.iter().zip(b.metrics) {
            if e >= n_eps || b.row >= per.len() || b.seed >= per[b.row].len() {
                bail!(
                    "merge: batch {} of {name} names an episode it cannot have",
                    b.batch
                );
            }
            per[b.row][b.seed][e] = Some(m);
            if let Some(t) = tr.next() {
                traces[b.row][e] = Some(t);
            }
            if let Some(l) = lg.next() {
                drawn[b.row][e] = Some(l);
            }
        }
    }
    let metrics: Vec<Vec<Vec<EpisodeMetrics>>> = per
        .into_iter()
        .zip(&c.rows)
        .map(|(seeds, row)| {
            seeds
                .into_iter()
                .map(|eps| {
                    eps.into_iter()
                        .collect::<Option<Vec<_>>>()
                        .with_context(|| {
                            format!("merge: row {} of {name} misses episodes", row.name)
                        })
                })
                .collect::<Result<Vec<_>>>()
        })
        .collect::<Result<_>>()?;
    let planners: Vec<PlannerResult> = c
        .rows
        .iter()
        .zip(&metrics)
        .zip(&c.amounts)
        .map(|((row, m), amounts)| {
            let mut a = amounts.clone();
            a.sort_by_key(|x| x.job);
            let main: Vec<_> = a
                .iter()
                .filter(|x| x.seed < row.main_seeds())
                .map(|x| x.amount)
                .collect();
            row_result(row, TrainingSummary::of(&main), &m[..row.main_seeds()])
        })
        .collect();
    let episodes: Vec<RowEpisodes> = c
        .rows
        .iter()
        .zip(&metrics)
        .map(|(row, m)| RowEpisodes {
            name: &row.name,
            seeded: !row.seed_list().is_empty(),
            main: &m[..row.main_seeds()],
            replicate: &m[row.main_seeds()..],
        })
        .collect();
    let (paired, verdicts) = paired_episodes(
        &episodes,
        &c.clusters,
        &c.episode_scenes,
        &c.verdicts,
        &c.replicate_seeds,
    )
    .with_context(|| format!("scenario {name}"))?;
    drop(episodes);
    let report = RunReport {
        planners,
        verdicts,
        paired,
        ..c.skeleton
    };
    let traces: Vec<Vec<EpisodeTrace>> = traces
        .into_iter()
        .map(|t| t.into_iter().flatten().collect())
        .collect();
    let (mut logs, mut episode_logs) = (c.logs, Vec::new());
    if drawn.iter().flatten().any(Option::is_some) {
        for row in drawn {
            let mut v = Vec::new();
            for (expert, shown) in row.into_iter().flatten() {
                if !logs.iter().any(|l| l.name == expert.name) {
                    logs.push(expert);
                }
                v.push(shown);
            }
            episode_logs.push(v);
        }
    }
    Ok(RunOutput {
        report,
        traces,
        logs,
        episode_logs,
        metrics,
        episode_scenes: c.episode_scenes,
    })
}

/// A highway-env scenario's `[highway]` table, checked.
fn highway_config(sc: &LoadedScenario) -> Result<HighwayConfig> {
    let s = &sc.scenario;
    let cfg = s.highway.clone().with_context(|| {
        format!(
            "{}: dynamics.model = \"highway-env\" needs a [highway] table",
            sc.path.display()
        )
    })?;
    Ok(cfg)
}

/// A highway-env scenario: every row and training seed (one batch each) drives every
/// episode seed in highway-env, scored against the IDM expert of the same episode seed (one
/// after another: the environments share the embedded interpreter).
fn collect_highway(ctx: &RunContext, sc: &LoadedScenario) -> Result<Collected> {
    let cfg = highway_config(sc)?;
    let env = ctx.python()?;
    let names: Vec<String> = cfg
        .seeds
        .iter()
        .map(|&seed| crate::sim::highway::episode_name(&cfg, seed))
        .collect();
    let mut rows = build_planners(ctx, sc, &names, &[], HIGHWAY_ENV)?;
    if sc.scenario.planner.expert {
        rows.push(PlannerRow {
            name: crate::planner::expert::EXPERT_NAME.into(),
            kind: RowKind::Expert,
            encoding: None,
            inputs: None,
            origin: "the IDM/MOBIL expert's plan, queried from every visited state (on a copy of the environment) at every replan, tracked by the same controller".into(),
            seeds: vec![SeedDrivers {
                seed: None,
                by_scene: names.iter().map(|n| (n.clone(), Driver::LogExpert)).collect(),
            }],
            replicate: 0,
            amounts: Vec::new(),
        });
    }
    // One batch per (row, seed); owned as log-replay batches are.
    let mut all = Vec::new();
    for (r, row) in rows.iter().enumerate() {
        for (k, drivers) in row.seeds.iter().enumerate() {
            let elsewhere = drivers
                .by_scene
                .values()
                .any(|d| matches!(d, Driver::Elsewhere(_)));
            let owned = !elsewhere && (row.kind == RowKind::Learned || ctx.shard.owns(all.len()));
            all.push((r, k, owned));
        }
    }
    let total = all.iter().filter(|b| b.2).count() * names.len();
    let bar = progress::bar(total as u64, &sc.name, "highway-env episodes", ctx.progress);
    let mut results = Vec::new();
    for (batch, &(r, k, owned)) in all.iter().enumerate() {
        if !owned {
            continue;
        }
        let (row, drivers) = (&rows[r], &rows[r].seeds[k]);
        let mut res = BatchResult {
            batch,
            row: r,
            seed: k,
            episodes: (0..names.len()).collect(),
            metrics: Vec::new(),
            traces: Vec::new(),
            logs: Vec::new(),
        };
        for (&seed, name) in cfg.seeds.iter().zip(&names) {
            let ep = match drivers.by_scene.get(name) {
                Some(Driver::Planner(planner)) => crate::sim::highway::run_episode(
                    &env,
                    &cfg,
                    seed,
                    planner.as_ref(),
                    &sc.scenario.controller,
                )?,
                // The IDM expert drives every replan; the placeholder planner only names
                // the (ego) inputs and its plan is never tracked.
                Some(Driver::LogExpert) => crate::sim::highway::run_episode_mixed(
                    &env,
                    &cfg,
                    seed,
                    &crate::planner::ConstantVelocity {
                        frame: crate::observation::Frame::Ego,
                    },
                    &sc.scenario.controller,
                    crate::sim::rollout::ExpertMix {
                        label: false,
                        beta: 1.0,
                        seed: 0,
                    },
                )?,
                Some(Driver::Elsewhere(_)) | None => {
                    bail!("highway-env row {} has no planner for {name}", row.name)
                }
            };
            let mut m = episode_metrics(&ep.trace);
            m.lane_offset_mean = Some(ep.lane_offset_mean);
            m.lane_heading_err_mean = Some(ep.lane_heading_err_mean);
            res.metrics.push(m);
            if k == 0 {
                let log = ep.expert_log.clone();
                // For drawing: the traffic of this closed-loop run (it reacted to it).
                let shown = DrivingLog {
                    agents: ep.agents.clone(),
                    ..log.clone()
                };
                res.logs.push((log, shown));
                res.traces.push(ep.trace);
            }
            bar.inc(1);
        }
        results.push(res);
    }
    bar.finish_and_clear();
    let transfer = rows.iter().any(|p| p.origin.contains("nuScenes"));
    let skel = skeleton(
        sc,
        if transfer {
            format!("highway-env (MIT); planners trained on {NUSCENES_ATTRIBUTION}")
        } else {
            "highway-env (MIT); no nuScenes data".into()
        },
        format!(
            "highway-env {} ({} lanes, {} vehicles, {} Hz simulation), episode seeds {:?}; reference: the IDM/MOBIL expert of the same seed",
            cfg.env_id, cfg.lanes_count, cfg.vehicles_count, cfg.simulation_frequency, cfg.seeds
        ),
        HIGHWAY_ENV.into(),
        cfg.duration_s,
        &names,
        privileged(&rows, LogSource::HighwayEnv),
    );
    collected(ctx, sc, skel, &rows, all.len(), results, names, Vec::new())
}
