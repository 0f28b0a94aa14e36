//! `sim-eval run NAME`: resolve the scenario, build its planner rows, drive every episode of
//! every row and training seed closed loop next to its open-loop counterpart, and aggregate:
//! per row, pooled over seeds; per episode, averaged over seeds; and the scenario's paired
//! comparisons ([`super::verdicts`]), on the scenario's seeds and on its replicate seeds.
//!
//! Episodes run on the context's worker threads and are collected in a fixed order, so the
//! thread count cannot change a number.

use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;

use super::RunContext;
use super::compare::scene_folds;
use super::planners::{Driver, PlannerRow, SeedDrivers, build_planners, driven_source};
use super::scenario::{HIGHWAY_ENV, LoadedScenario};
use super::sources::{SCENARIONET_VERSION, source_logs};
use super::verdicts::{RowEpisodes, paired_episodes};
use crate::data::types::{DrivingLog, LogSource, NUSCENES_ATTRIBUTION};
use crate::metrics::{EpisodeMetrics, Metric, aggregate, episode_means, episode_metrics};
use crate::observation::{InputGroup, LogScene};
use crate::output::report::{
    PairedEpisodes, PlannerResult, Privileged, REPORT_FORMAT, RowKind, RunOutput, RunReport,
    SeedValues, VerdictRules,
};
use crate::planner::{LogExpert, Planner};
use crate::sim::dynamics::{DynamicsKind, Limits};
use crate::sim::highway::HighwayConfig;
use crate::sim::log_replay::{LoopConfig, drive_logs, episode_starts};
use crate::sim::rollout::NoiseConfig;
use crate::sim::trace::EpisodeTrace;
use crate::util::progress;

/// One row's results: per seed (in the row's seed order, replicate seeds last), per episode,
/// the metrics; and the traces of the first seed (for recordings).
pub struct RowRun {
    pub metrics: Vec<Vec<EpisodeMetrics>>,
    pub traces: Vec<EpisodeTrace>,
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
/// same baseline) or one scene's log expert. They run together in lockstep.
struct Batch {
    row: usize,
    seed: usize,
    /// Indices into the episode list.
    episodes: Vec<usize>,
}

/// Split every (row, seed) into [`Batch`]es of episodes with the same driver (in episode
/// order; a batch of a cross-validated row is one fold's held-out scenes).
fn batches(rows: &[PlannerRow], logs: &[DrivingLog], episodes: &[Episode]) -> Result<Vec<Batch>> {
    let mut out = Vec::new();
    for (r, row) in rows.iter().enumerate() {
        for (s, drivers) in row.seeds.iter().enumerate() {
            // Key: the planner's address, or the scene of a log expert; and the side.
            let mut groups: Vec<((usize, usize, bool), Vec<usize>)> = Vec::new();
            for (e, ep) in episodes.iter().enumerate() {
                let li = ep.log;
                let key = match drivers.by_scene.get(&logs[li].name) {
                    Some(Driver::Planner(p)) => {
                        (0, std::sync::Arc::as_ptr(p) as *const () as usize, ep.mirrored)
                    }
                    Some(Driver::LogExpert) => (1, li, ep.mirrored),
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
        None => bail!(
            "row {}: no planner for scene {}",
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

/// Drive every (row, seed, episode) on the context's threads, a batch of episodes with the
/// same driver at a time.
fn drive_all(
    ctx: &RunContext,
    sc: &LoadedScenario,
    rows: &[PlannerRow],
    logs: &[DrivingLog],
    episodes: &[Episode],
    cfg: &LoopConfig,
) -> Result<Vec<RowRun>> {
    let jobs = batches(rows, logs, episodes)?;
    let n_episodes: usize = jobs.iter().map(|b| b.episodes.len()).sum();
    let bar = progress::bar(n_episodes as u64, &sc.name, "episodes", ctx.progress);
    // One scene per log, shared by every job on it (its route and agent index are built once).
    let scenes: Vec<LogScene> = logs.iter().map(LogScene::new).collect();
    let results = crate::util::par::with_threads(ctx.threads, || {
        crate::util::par::map(&jobs, |job| {
            let keep = job.seed == 0;
            let trs = drive_batch(rows, job, &scenes, episodes, cfg)?;
            bar.inc(job.episodes.len() as u64);
            Ok(trs
                .into_iter()
                .map(|tr| (episode_metrics(&tr), keep.then_some(tr)))
                .collect::<Vec<_>>())
        })
    })?;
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
    for (b, out) in jobs.iter().zip(results) {
        for (&e, done) in b.episodes.iter().zip(out) {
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
        training: row.training,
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

/// The privileged inputs of a run's rows (the route, wherever a row reads it).
fn privileged(rows: &[PlannerRow], source: LogSource) -> Vec<Privileged> {
    let readers: Vec<String> = rows
        .iter()
        .filter(|r| r.inputs.is_some_and(|i| i.has(InputGroup::Route)))
        .map(|r| r.name.clone())
        .collect();
    Privileged::route(source, readers).into_iter().collect()
}

/// The report rows (over the scenario's seeds), their comparisons and the rules, from every
/// row's per-seed episode metrics; `scenes[e]` is episode `e`'s scene.
fn score(
    sc: &LoadedScenario,
    rows: &[PlannerRow],
    runs: &[RowRun],
    scenes: &[String],
) -> Result<(Vec<PlannerResult>, Vec<PairedEpisodes>, VerdictRules)> {
    let planners: Vec<PlannerResult> = rows
        .iter()
        .zip(runs)
        .map(|(row, run)| row_result(row, &run.metrics[..row.main_seeds()]))
        .collect();
    let episodes: Vec<RowEpisodes> = rows
        .iter()
        .zip(runs)
        .map(|(row, run)| RowEpisodes {
            name: &row.name,
            seeded: !row.seed_list().is_empty(),
            main: &run.metrics[..row.main_seeds()],
            replicate: &run.metrics[row.main_seeds()..],
        })
        .collect();
    let mut distinct = scenes.to_vec();
    distinct.sort();
    distinct.dedup();
    let of = scene_clusters(sc, &distinct);
    let clusters: Vec<String> = scenes.iter().map(|n| of[n].clone()).collect();
    let replicate = sc
        .scenario
        .planner
        .replicate_seeds
        .clone()
        .unwrap_or_default();
    let (paired, rules) = paired_episodes(
        &episodes,
        &clusters,
        scenes,
        &sc.scenario.verdicts,
        &replicate,
    )
    .with_context(|| sc.path.display().to_string())?;
    Ok((planners, paired, rules))
}

/// Distinct scenes of the episodes.
fn scene_count(scenes: &[String]) -> usize {
    let mut s: Vec<&str> = scenes.iter().map(String::as_str).collect();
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
    let episode_scenes: Vec<String> = episodes.iter().map(|e| logs[e.log].name.clone()).collect();
    let (planners, paired, verdicts) = score(sc, &rows, &runs, &episode_scenes)?;
    let source_kind = driven_source(&version);
    let report = RunReport {
        format: REPORT_FORMAT.into(),
        scenario: sc.name.clone(),
        scenario_hash: sc.hash.clone(),
        attribution: source.attribution,
        data: source.label,
        dynamics: dynamics.to_string(),
        horizon_s: s.horizon_s,
        episodes_per_planner: episodes.len(),
        scenes: scene_count(&episode_scenes),
        privileged: privileged(&rows, source_kind),
        planners,
        verdicts,
        paired,
    };
    Ok(finish(report, runs, logs, Vec::new(), episode_scenes))
}

/// The run's output, keeping every row's per-seed episode metrics (replicate seeds
/// included) beside the report.
fn finish(
    report: RunReport,
    runs: Vec<RowRun>,
    logs: Vec<DrivingLog>,
    episode_logs: Vec<Vec<DrivingLog>>,
    episode_scenes: Vec<String>,
) -> RunOutput {
    let (metrics, traces) = runs.into_iter().map(|r| (r.metrics, r.traces)).unzip();
    RunOutput {
        report,
        traces,
        logs,
        episode_logs,
        metrics,
        episode_scenes,
    }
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
            inputs: None,
            origin: "the IDM/MOBIL expert's plan, queried from every visited state (on a copy of the environment) at every replan, tracked by the same controller".into(),
            seeds: vec![SeedDrivers {
                seed: None,
                by_scene: names.iter().map(|n| (n.clone(), Driver::LogExpert)).collect(),
            }],
            replicate: 0,
            training: None,
        });
    }
    let total: usize = rows.iter().map(|r| r.seeds.len() * names.len()).sum();
    let bar = progress::bar(total as u64, &sc.name, "highway-env episodes", ctx.progress);
    let (mut runs, mut logs, mut episode_logs) =
        (Vec::new(), Vec::<DrivingLog>::new(), Vec::new());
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
        runs.push(RowRun {
            metrics,
            traces: row_traces,
        });
        episode_logs.push(row_logs);
    }
    bar.finish_and_clear();
    let (planners, paired, verdicts) = score(sc, &rows, &runs, &names)?;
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
        privileged: privileged(&rows, LogSource::HighwayEnv),
        planners,
        verdicts,
        paired,
    };
    Ok(finish(report, runs, logs, episode_logs, names))
}
