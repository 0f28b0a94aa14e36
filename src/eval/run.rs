//! `sim-eval run NAME`: resolve the scenario, build its planner rows, drive every episode of
//! every row and training seed closed loop next to its open-loop counterpart, and aggregate:
//! per row, pooled over seeds; per episode, averaged over seeds; paired differences of every
//! row against the first with scene-bootstrap intervals and per-seed signs.
//!
//! Episodes run on the context's worker threads and are collected in a fixed order, so the
//! thread count cannot change a number.

use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::RunContext;
use super::planners::{Driver, PlannerRow, SeedDrivers, build_planners};
use super::scenario::{HIGHWAY_ENV, LoadedScenario};
use super::sources::{SCENARIONET_VERSION, source_logs};
use crate::data::types::{DrivingLog, NUSCENES_ATTRIBUTION};
use crate::metrics::{
    EpisodeMean, EpisodeMetrics, Metric, aggregate, episode_means, episode_metrics,
};
use crate::observation::LogScene;
use crate::output::report::{
    PairedEpisodes, PlannerResult, REPORT_FORMAT, RowKind, RunOutput, RunReport, SeedValues,
};
use crate::planner::{LogExpert, Planner};
use crate::sim::dynamics::{DynamicsKind, Limits};
use crate::sim::highway::HighwayConfig;
use crate::sim::log_replay::{LoopConfig, drive_logs, episode_starts};
use crate::sim::rollout::NoiseConfig;
use crate::sim::trace::EpisodeTrace;
use crate::util::progress;
use crate::util::stats::{Verdict, cluster_bootstrap_mean_ci};

/// Metrics compared pairwise between rows.
pub const PAIRED_RUN_METRICS: [Metric; 9] = [
    Metric::DMean,
    Metric::DFinal,
    Metric::DLatMean,
    Metric::DLatFinal,
    Metric::DLonMean,
    Metric::TimeToDivergence,
    Metric::GapFinal,
    Metric::CollisionRate,
    Metric::StallRate,
];
/// Bootstrap resamples of the paired intervals.
pub const BOOTSTRAP_RESAMPLES: usize = 2000;
/// Seed of the bootstrap resampling.
pub const BOOTSTRAP_SEED: u64 = 0xc105ed;

/// One row's results: per seed (in the row's seed order), per episode, the metrics; and the
/// traces of the first seed (for recordings).
struct RowRun {
    metrics: Vec<Vec<EpisodeMetrics>>,
    traces: Vec<EpisodeTrace>,
}

/// The episode starts of every log; scenes without one are named on stderr.
fn list_episodes(sc: &LoadedScenario, logs: &[DrivingLog]) -> Result<Vec<(usize, i64)>> {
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
        episodes.extend(starts.into_iter().map(|t0| (i, t0)));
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
/// same baseline) or one scene's log expert. They run together in lockstep.
struct Batch {
    row: usize,
    seed: usize,
    /// Indices into the episode list.
    episodes: Vec<usize>,
}

/// Split every (row, seed) into [`Batch`]es of episodes with the same driver (in episode
/// order; a batch of a cross-validated row is one fold's held-out scenes).
fn batches(
    rows: &[PlannerRow],
    logs: &[DrivingLog],
    episodes: &[(usize, i64)],
) -> Result<Vec<Batch>> {
    let mut out = Vec::new();
    for (r, row) in rows.iter().enumerate() {
        for (s, drivers) in row.seeds.iter().enumerate() {
            // Key: the planner's address, or the scene of a log expert.
            let mut groups: Vec<((usize, usize), Vec<usize>)> = Vec::new();
            for (e, &(li, _)) in episodes.iter().enumerate() {
                let key = match drivers.by_scene.get(&logs[li].name) {
                    Some(Driver::Planner(p)) => {
                        (0, std::sync::Arc::as_ptr(p) as *const () as usize)
                    }
                    Some(Driver::LogExpert) => (1, li),
                    None => bail!("row {}: no planner for scene {}", row.name, logs[li].name),
                };
                match groups.iter_mut().find(|(k, _)| *k == key) {
                    Some((_, v)) => v.push(e),
                    None => groups.push((key, vec![e])),
                }
            }
            out.extend(groups.into_iter().map(|(_, episodes)| Batch {
                row: r,
                seed: s,
                episodes,
            }));
        }
    }
    Ok(out)
}

/// The episodes of one batch with their shared driver, in lockstep ([`drive_logs`]).
fn drive_batch(
    rows: &[PlannerRow],
    batch: &Batch,
    scenes: &[LogScene<'_>],
    episodes: &[(usize, i64)],
    cfg: &LoopConfig,
) -> Result<Vec<EpisodeTrace>> {
    let eps: Vec<(&LogScene, i64)> = batch
        .episodes
        .iter()
        .map(|&e| (&scenes[episodes[e].0], episodes[e].1))
        .collect();
    let log = eps[0].0.log;
    let expert = LogExpert { log };
    let planner: &dyn Planner = match rows[batch.row].seeds[batch.seed].by_scene.get(&log.name) {
        Some(Driver::Planner(p)) => p.as_ref(),
        Some(Driver::LogExpert) => &expert,
        None => bail!(
            "row {}: no planner for scene {}",
            rows[batch.row].name,
            log.name
        ),
    };
    drive_logs(&eps, planner, cfg)
}

/// Drive every (row, seed, episode) on the context's threads, a batch of episodes with the
/// same driver at a time.
fn drive_all(
    ctx: &RunContext,
    sc: &LoadedScenario,
    rows: &[PlannerRow],
    logs: &[DrivingLog],
    episodes: &[(usize, i64)],
    cfg: &LoopConfig,
) -> Result<Vec<RowRun>> {
    let jobs = batches(rows, logs, episodes)?;
    let n_episodes: usize = jobs.iter().map(|b| b.episodes.len()).sum();
    let bar = progress::bar(n_episodes as u64, &sc.name, "episodes", ctx.progress);
    // One scene per log, shared by every job on it (its route and agent index are built once).
    let scenes: Vec<LogScene> = logs.iter().map(LogScene::new).collect();
    let next = AtomicUsize::new(0);
    type Out = Result<Vec<(EpisodeMetrics, Option<EpisodeTrace>)>>;
    let results: Mutex<Vec<Option<Out>>> = Mutex::new((0..jobs.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..ctx.threads.max(1) {
            scope.spawn(|| {
                loop {
                    let j = next.fetch_add(1, Ordering::SeqCst);
                    if j >= jobs.len() {
                        break;
                    }
                    let keep = jobs[j].seed == 0;
                    let out = drive_batch(rows, &jobs[j], &scenes, episodes, cfg).map(|trs| {
                        trs.into_iter()
                            .map(|tr| (episode_metrics(&tr), keep.then_some(tr)))
                            .collect()
                    });
                    results.lock().expect("no worker panics holding the lock")[j] = Some(out);
                    bar.inc(jobs[j].episodes.len() as u64);
                }
            });
        }
    });
    bar.finish_and_clear();
    // Back into (row, seed, episode) order.
    type Done = (EpisodeMetrics, Option<EpisodeTrace>);
    let mut per: Vec<Vec<Vec<Option<Done>>>> = rows
        .iter()
        .map(|row| {
            (0..row.seeds.len())
                .map(|_| (0..episodes.len()).map(|_| None).collect())
                .collect()
        })
        .collect();
    for (b, out) in jobs
        .iter()
        .zip(results.into_inner().expect("workers finished"))
    {
        for (&e, done) in b.episodes.iter().zip(out.expect("every job ran")?) {
            per[b.row][b.seed][e] = Some(done);
        }
    }
    let mut runs = Vec::with_capacity(rows.len());
    for seeds in per {
        let mut run = RowRun {
            metrics: Vec::with_capacity(seeds.len()),
            traces: Vec::new(),
        };
        for eps in seeds {
            let mut metrics = Vec::with_capacity(eps.len());
            for (m, tr) in eps
                .into_iter()
                .map(|d| d.expect("every episode of every seed ran"))
            {
                metrics.push(m);
                run.traces.extend(tr);
            }
            run.metrics.push(metrics);
        }
        runs.push(run);
    }
    Ok(runs)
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

/// The report row of a planner row's metrics.
fn row_result(row: &PlannerRow, metrics: &[Vec<EpisodeMetrics>]) -> PlannerResult {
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
        aggregate: aggregate(&pooled),
        per_seed,
        episodes: episode_means(metrics),
    }
}

/// Per-seed mean differences of `row` against `base` for `m`: seed by seed when both have
/// seeds, against the other's only value when one has none, empty when neither has.
fn per_seed_diffs(row: &PlannerResult, base: &PlannerResult, m: Metric) -> Vec<f64> {
    let mean = |r: &PlannerResult| Metric::of_aggregate(m, &r.aggregate);
    let at =
        |r: &PlannerResult, k: usize| r.per_seed.get(k).and_then(|s| s.values.get(&m).copied());
    match (row.per_seed.is_empty(), base.per_seed.is_empty()) {
        (true, true) => Vec::new(),
        (false, true) => (0..row.per_seed.len())
            .filter_map(|k| Some(at(row, k)? - mean(base)?))
            .collect(),
        (true, false) => (0..base.per_seed.len())
            .filter_map(|k| Some(mean(row)? - at(base, k)?))
            .collect(),
        (false, false) => (0..row.per_seed.len().min(base.per_seed.len()))
            .filter_map(|k| Some(at(row, k)? - at(base, k)?))
            .collect(),
    }
}

/// The paired difference of two rows' episodes for `m`.
fn paired(row: &PlannerResult, base: &PlannerResult, m: Metric) -> PairedEpisodes {
    let pairs: Vec<(f64, &str)> = row
        .episodes
        .iter()
        .zip(&base.episodes)
        .filter_map(|(a, b): (&EpisodeMean, &EpisodeMean)| {
            Some((a.values.get(&m)? - b.values.get(&m)?, a.scene.as_str()))
        })
        .collect();
    let diffs: Vec<f64> = pairs.iter().map(|p| p.0).collect();
    let scenes: Vec<&str> = pairs.iter().map(|p| p.1).collect();
    let (mean, lo, hi) =
        cluster_bootstrap_mean_ci(&diffs, &scenes, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED, 0.95);
    let mut distinct = scenes.clone();
    distinct.sort_unstable();
    distinct.dedup();
    let per_seed = per_seed_diffs(row, base, m);
    PairedEpisodes {
        planner: row.name.clone(),
        baseline: base.name.clone(),
        metric: m,
        n: diffs.len(),
        scenes: distinct.len(),
        mean_diff: mean,
        ci95: [lo, hi],
        verdict: Verdict::judge([lo, hi], &per_seed),
        per_seed,
    }
}

/// Paired differences of every row against the first.
pub fn paired_vs_first(rows: &[PlannerResult]) -> Vec<PairedEpisodes> {
    let Some(base) = rows.first() else {
        return Vec::new();
    };
    rows.iter()
        .skip(1)
        .flat_map(|r| PAIRED_RUN_METRICS.iter().map(move |&m| paired(r, base, m)))
        .filter(|p| p.n > 0)
        .collect()
}

/// Distinct scenes of the episodes.
fn scene_count(rows: &[PlannerResult]) -> usize {
    let mut s: Vec<&str> = rows
        .first()
        .map(|r| r.episodes.iter().map(|e| e.scene.as_str()).collect())
        .unwrap_or_default();
    s.sort_unstable();
    s.dedup();
    s.len()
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
    let runs = drive_all(ctx, sc, &rows, &logs, &episodes, &cfg)?;
    let planners: Vec<PlannerResult> = rows
        .iter()
        .zip(&runs)
        .map(|(row, run)| row_result(row, &run.metrics))
        .collect();
    let report = RunReport {
        format: REPORT_FORMAT.into(),
        scenario: sc.name.clone(),
        scenario_hash: sc.hash.clone(),
        attribution: source.attribution,
        data: source.label,
        dynamics: dynamics.to_string(),
        horizon_s: s.horizon_s,
        episodes_per_planner: episodes.len(),
        scenes: scene_count(&planners),
        paired: paired_vs_first(&planners),
        planners,
    };
    Ok(RunOutput {
        report,
        traces: runs.into_iter().map(|r| r.traces).collect(),
        logs,
        episode_logs: Vec::new(),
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

/// A highway-env scenario: every row and training seed drives every episode seed in
/// highway-env, scored against the IDM expert of the same episode seed (sequentially: the
/// environments share the embedded interpreter).
fn run_highway(ctx: &RunContext, sc: &LoadedScenario) -> Result<RunOutput> {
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
            origin: "the IDM/MOBIL expert's plan, queried from every visited state (on a copy of the environment) at every replan, tracked by the same controller".into(),
            seeds: vec![SeedDrivers {
                seed: None,
                by_scene: names.iter().map(|n| (n.clone(), Driver::LogExpert)).collect(),
            }],
        });
    }
    let total: usize = rows.iter().map(|r| r.seeds.len() * names.len()).sum();
    let bar = progress::bar(total as u64, &sc.name, "highway-env episodes", ctx.progress);
    let (mut planners, mut traces, mut logs, mut episode_logs) =
        (Vec::new(), Vec::new(), Vec::<DrivingLog>::new(), Vec::new());
    for row in &rows {
        let mut metrics = vec![Vec::new(); row.seeds.len()];
        let (mut row_traces, mut row_logs) = (Vec::new(), Vec::new());
        for (k, drivers) in row.seeds.iter().enumerate() {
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
                    None => bail!("highway-env row {} has no planner for {name}", row.name),
                };
                let mut m = episode_metrics(&ep.trace);
                m.lane_offset_mean = Some(ep.lane_offset_mean);
                m.lane_heading_err_mean = Some(ep.lane_heading_err_mean);
                metrics[k].push(m);
                if k == 0 {
                    let log = ep.expert_log.clone();
                    // For drawing: the traffic of this closed-loop run (it reacted to it).
                    row_logs.push(DrivingLog {
                        agents: ep.agents.clone(),
                        ..log.clone()
                    });
                    if !logs.iter().any(|l| l.name == log.name) {
                        logs.push(log);
                    }
                    row_traces.push(ep.trace);
                }
                bar.inc(1);
            }
        }
        planners.push(row_result(row, &metrics));
        traces.push(row_traces);
        episode_logs.push(row_logs);
    }
    bar.finish_and_clear();
    let transfer = planners.iter().any(|p| p.origin.contains("nuScenes"));
    let report = RunReport {
        format: REPORT_FORMAT.into(),
        scenario: sc.name.clone(),
        scenario_hash: sc.hash.clone(),
        attribution: if transfer {
            format!("highway-env (MIT); planners trained on {NUSCENES_ATTRIBUTION}")
        } else {
            "highway-env (MIT); no nuScenes data".into()
        },
        data: format!(
            "highway-env {} ({} lanes, {} vehicles, {} Hz simulation), episode seeds {:?}; reference: the IDM/MOBIL expert of the same seed",
            cfg.env_id, cfg.lanes_count, cfg.vehicles_count, cfg.simulation_frequency, cfg.seeds
        ),
        dynamics: HIGHWAY_ENV.into(),
        horizon_s: cfg.duration_s,
        episodes_per_planner: names.len(),
        scenes: names.len(),
        paired: paired_vs_first(&planners),
        planners,
    };
    Ok(RunOutput {
        report,
        traces,
        logs,
        episode_logs,
    })
}
