//! `sim-eval run NAME`: resolve the scenario, build its planner rows, drive every episode
//! closed loop next to its open-loop counterpart, and aggregate.

use anyhow::{Context, Result, bail};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use super::RunContext;
use super::planners::{build_planner_rows, build_planners};
use super::scenario::{HIGHWAY_ENV, LoadedScenario};
use super::sources::{SCENARIONET_VERSION, source_logs};
use crate::data::types::{DrivingLog, NUSCENES_ATTRIBUTION};
use crate::metrics::{EpisodeMetrics, Metric, aggregate, episode_metrics};
use crate::output::report::{PairedEpisodes, PlannerResult, REPORT_FORMAT, RunOutput, RunReport};
use crate::planner::LogExpert;
use crate::sim::dynamics::{DynamicsKind, Limits};
use crate::sim::log_replay::{LoopConfig, drive_log, episode_starts};
use crate::sim::rollout::NoiseConfig;
use crate::sim::trace::EpisodeTrace;
use crate::util::progress;
use crate::util::stats::bootstrap_mean_ci;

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
    let bar = progress::bar(total, &sc.name, "episodes", ctx.progress);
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
    let env = ctx.python()?;
    let names: Vec<String> = cfg
        .seeds
        .iter()
        .map(|&seed| crate::sim::highway::episode_name(&cfg, seed))
        .collect();
    let groups = build_planner_rows(ctx, sc, &names, &[], HIGHWAY_ENV)?;
    let total = (names.len() * groups.len()) as u64;
    let bar = progress::bar(total, &sc.name, "highway-env episodes", ctx.progress);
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
pub const PAIRED_RUN_METRICS: [Metric; 4] = [
    Metric::DMean,
    Metric::DFinal,
    Metric::TimeToDivergence,
    Metric::GapFinal,
];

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
                .map(|(a, b)| {
                    m.of_episode(a).unwrap_or(f64::NAN) - m.of_episode(b).unwrap_or(f64::NAN)
                })
                .collect();
            let (mean, lo, hi) = bootstrap_mean_ci(&diffs, 2000, 0xc105ed, 0.95);
            out.push(PairedEpisodes {
                planner: r.name.clone(),
                baseline: base.name.clone(),
                metric: m,
                n: diffs.len(),
                mean_diff: mean,
                ci95: [lo, hi],
            });
        }
    }
    out
}
