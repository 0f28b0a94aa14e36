//! The report of a closed-loop run (`reports/NAME.json`) and its stdout table.

use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::data::types::DrivingLog;
use crate::learn::checkpoint::TrainingAmount;
use crate::learn::openloop::OpenLoopMetrics;
use crate::learn::train::{MetricsFile, SplitMetrics};
use crate::metrics::{Aggregate, EpisodeMean, Metric};
use crate::planner::encoding::Encoding;
use crate::sim::trace::EpisodeTrace;
use crate::util::io::write_json;
use crate::util::stats::PairTest;

/// Report format tag.
pub const REPORT_FORMAT: &str = "sim-eval-run-v3";

/// What drives a row.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum RowKind {
    /// A trained planner (one per training seed and fold).
    Learned,
    /// Constant velocity or linear regression on the same features: no seed.
    Baseline,
    /// The log itself.
    Expert,
}

/// A row's value of every metric for one training seed (means over the episodes).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SeedValues {
    pub seed: u64,
    pub values: BTreeMap<Metric, f64>,
}

/// Per-row results.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlannerResult {
    pub name: String,
    pub kind: RowKind,
    pub encoding: Option<Encoding>,
    pub origin: String,
    /// Training seeds averaged (empty for baselines and the expert).
    pub seeds: Vec<u64>,
    /// How much training its networks had, averaged over seeds and folds (learned rows).
    pub training: Option<TrainingSummary>,
    /// Over every episode of every seed.
    pub aggregate: Aggregate,
    /// Each seed's means (empty without seeds).
    pub per_seed: Vec<SeedValues>,
    /// Each episode, averaged over the seeds.
    pub episodes: Vec<EpisodeMean>,
}

/// Whether a comparison may carry a headline.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// A declared comparison on a declared primary metric: Holm-adjusted over the family.
    Primary,
    /// Everything else: the per-comparison test, never headlined.
    Exploratory,
}

impl Family {
    pub fn as_str(self) -> &'static str {
        match self {
            Family::Primary => "primary",
            Family::Exploratory => "exploratory",
        }
    }
}

/// How much training a learned row's networks had: means over its planners (seeds × folds)
/// of [`TrainingAmount`]'s counts.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    /// Planners averaged.
    pub planners: usize,
    pub dataset_size: f64,
    pub optimizer_steps: f64,
    pub samples_seen: f64,
    pub total_optimizer_steps: f64,
}

impl TrainingSummary {
    /// The means over `amounts`; `None` if any is unknown or there are none.
    pub fn of(amounts: &[Option<TrainingAmount>]) -> Option<TrainingSummary> {
        let known: Vec<TrainingAmount> = amounts.iter().copied().collect::<Option<_>>()?;
        if known.is_empty() {
            return None;
        }
        let n = known.len() as f64;
        let mean = |f: fn(&TrainingAmount) -> f64| known.iter().map(f).sum::<f64>() / n;
        Some(TrainingSummary {
            planners: known.len(),
            dataset_size: mean(|t| t.dataset_size as f64),
            optimizer_steps: mean(|t| t.optimizer_steps as f64),
            samples_seen: mean(|t| t.samples_seen as f64),
            total_optimizer_steps: mean(|t| t.total_optimizer_steps as f64),
        })
    }
}

/// A paired difference of a row against a reference row on the same episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedEpisodes {
    pub planner: String,
    pub baseline: String,
    pub metric: Metric,
    pub family: Family,
    #[serde(flatten)]
    pub test: PairTest,
    /// The same comparison on the replicate seeds (`planner.replicate_seeds`), when given.
    pub replication: Option<Replication>,
}

/// A comparison re-run on a second, disjoint set of training seeds.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Replication {
    pub seeds: Vec<u64>,
    #[serde(flatten)]
    pub test: PairTest,
    /// The replicate's verdict is the same as the first seed set's.
    pub replicated: bool,
}

/// An input that reads what a deployed planner would not have, and the rows that read it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Privileged {
    /// The input group (`route`).
    pub input: String,
    /// What it is on this source.
    pub what: String,
    /// The same in a few words (plot titles).
    pub short: String,
    pub rows: Vec<String>,
}

impl Privileged {
    /// The route read by `rows` on `source`; `None` when no row reads it.
    pub fn route(source: crate::data::types::LogSource, rows: Vec<String>) -> Option<Privileged> {
        (!rows.is_empty()).then(|| Privileged {
            input: "route".into(),
            what: crate::observation::scene::route_privilege(source).into(),
            short: crate::observation::scene::route_privilege_short(source).into(),
            rows,
        })
    }
    /// One line for tables.
    pub fn line(&self) -> String {
        format!("{} — read by {}", self.what, self.rows.join(", "))
    }
}

/// How a report's verdicts were reached.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VerdictRules {
    /// The interval and test, in words.
    pub method: String,
    /// The scenario's primary metrics (`[verdicts] primary`); empty: every verdict is
    /// exploratory.
    pub primary: Vec<Metric>,
    /// The compared row pairs, `[row, reference]`.
    pub comparisons: Vec<[String; 2]>,
    /// The second seed set the comparisons were replicated on (empty: none).
    pub replicate_seeds: Vec<u64>,
    /// Fewer scenes than this give no verdict.
    pub min_scenes: usize,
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
    /// Distinct scenes (or highway-env episodes) the episodes come from.
    pub scenes: usize,
    /// Inputs that read what a deployed planner would not have (e.g. the logged future path
    /// as the route), named wherever results are shown.
    pub privileged: Vec<Privileged>,
    pub planners: Vec<PlannerResult>,
    pub verdicts: VerdictRules,
    pub paired: Vec<PairedEpisodes>,
}

/// A finished run: the report plus the traces (for recordings).
pub struct RunOutput {
    pub report: RunReport,
    /// Per planner row, the traces of its first seed in episode order.
    pub traces: Vec<Vec<EpisodeTrace>>,
    pub logs: Vec<DrivingLog>,
    /// Per planner row and episode, a log that replaces the scene's for drawing: highway-env
    /// episodes, whose traffic reacts to each planner differently. Empty otherwise.
    pub episode_logs: Vec<Vec<DrivingLog>>,
    /// Per planner row, per seed (the replicate seeds last), per episode: the metrics the
    /// report's rows and comparisons were computed from.
    pub metrics: Vec<Vec<Vec<crate::metrics::EpisodeMetrics>>>,
    /// The scene of every episode, in episode order.
    pub episode_scenes: Vec<String>,
}

/// Write `reports/NAME.json`.
pub fn write_report(path: &Path, report: &RunReport) -> Result<()> {
    write_json(path, report)
}

fn pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

/// The per-row metrics table (means over episodes and seeds; `prog` is the progress ratio's
/// mean, `prog~` and `route~` medians).
fn metrics_table(out: &mut String, r: &RunReport) {
    let _ = writeln!(
        out,
        "{:<26} {:>5} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6}",
        "planner",
        "seeds",
        "d mean",
        "d p90",
        "d fin",
        "OL d",
        "OL ADE",
        "TTD s",
        "coll%",
        "offr%",
        "stall%",
        "prog",
        "prog~",
        "route~",
        "comf%"
    );
    for p in &r.planners {
        let a = &p.aggregate;
        let _ = writeln!(
            out,
            "{:<26} {:>5} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7} {:>7.2} {:>6} {:>6} {:>6} {:>6.3} {:>6.3} {:>6.3} {:>6}",
            p.name,
            if p.seeds.is_empty() {
                "-".into()
            } else {
                p.seeds.len().to_string()
            },
            a.d_mean.mean,
            a.d_mean.p90,
            a.d_final.mean,
            a.ol_d_mean.mean,
            a.ol_ade
                .as_ref()
                .map_or("-".to_string(), |s| format!("{:.3}", s.mean)),
            a.time_to_divergence_s.mean,
            pct(a.collision_rate),
            a.offroad_rate.map_or("-".to_string(), pct),
            pct(a.stall_rate),
            a.progress_ratio.mean,
            a.progress_ratio.median,
            a.route_progress.median,
            pct(a.comfortable_rate)
        );
    }
}

/// The drift split: |d_lat| and |d_lon| (mean over the horizon, its p90 over episodes, the
/// final value), with the stall rate beside them (a planner that stops freezes its offset).
fn split_table(out: &mut String, r: &RunReport) {
    if r.planners.iter().all(|p| p.aggregate.d_lat_mean.is_none()) {
        return;
    }
    let _ = writeln!(
        out,
        "\ndrift split: |d_lat| cross-track, |d_lon| along-track (m; mean over the horizon, p90 over episodes, final)"
    );
    let _ = writeln!(
        out,
        "{:<26} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>6}",
        "planner", "lat mean", "lat p90", "lat fin", "lon mean", "lon p90", "lon fin", "stall%"
    );
    let f = |s: Option<crate::util::stats::Summary>, g: fn(&crate::util::stats::Summary) -> f64| {
        s.map_or("-".to_string(), |s| format!("{:.3}", g(&s)))
    };
    for p in &r.planners {
        let a = &p.aggregate;
        let _ = writeln!(
            out,
            "{:<26} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8} {:>6}",
            p.name,
            f(a.d_lat_mean, |s| s.mean),
            f(a.d_lat_mean, |s| s.p90),
            f(a.d_lat_final, |s| s.mean),
            f(a.d_lon_mean, |s| s.mean),
            f(a.d_lon_mean, |s| s.p90),
            f(a.d_lon_final, |s| s.mean),
            pct(a.stall_rate)
        );
    }
}

/// Closed-loop d(T) against the open-loop error at T of the plan from the same start.
fn compounding_table(out: &mut String, r: &RunReport) {
    let Some(first) = r.planners.first() else {
        return;
    };
    let hs = &first.aggregate.compounding.horizons_s;
    if hs.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "\ncompounding (same starts): the open-loop error at T of the plan from the log state (offline score); d(T) with the first plan kept (no replanning) → closed-loop d(T), factor (1: replans continue the first plan; a start offset is in both); d(t) ≈ c·t^α"
    );
    for p in &r.planners {
        let c = &p.aggregate.compounding;
        let cells: Vec<String> = c
            .horizons_s
            .iter()
            .enumerate()
            .map(|(k, t)| {
                format!(
                    "{t} s: OL {:.2}, kept {:.2} → {:.2} m (×{:.2})",
                    c.open_loop_err[k], c.kept_plan_d[k], c.closed_loop_d[k], c.factor[k]
                )
            })
            .collect();
        let _ = writeln!(
            out,
            "  {:<24} {}   α {:.2}",
            p.name,
            cells.join("  "),
            c.alpha
        );
    }
}

/// `[lo, hi]` of an interval, `[-, -]` where it is undefined.
fn ci_text(ci: [f64; 2]) -> String {
    if ci.iter().any(|v| v.is_nan()) {
        "[-, -]".into()
    } else {
        format!("[{:+.3}, {:+.3}]", ci[0], ci[1])
    }
}

/// A test's p-value (and the Holm-adjusted one in the primary family).
fn p_text(t: &PairTest) -> String {
    let f = |p: f64| {
        if p.is_nan() {
            "-".to_string()
        } else if p < 0.001 {
            "<0.001".to_string()
        } else {
            format!("{p:.3}")
        }
    };
    match t.p_holm {
        Some(h) => format!("p {} (Holm {})", f(t.p_value), f(h)),
        None => format!("p {}", f(t.p_value)),
    }
}

/// Seeds as `0–4` when consecutive, else listed.
pub fn seeds_text(seeds: &[u64]) -> String {
    match (seeds.first(), seeds.last()) {
        (Some(a), Some(b)) if seeds.len() > 2 && b - a + 1 == seeds.len() as u64 => {
            format!("{a}–{b}")
        }
        _ => seeds
            .iter()
            .map(u64::to_string)
            .collect::<Vec<_>>()
            .join(", "),
    }
}

fn paired_table(out: &mut String, r: &RunReport) {
    let Some(first) = r.paired.first() else {
        return;
    };
    let _ = writeln!(
        out,
        "\npaired differences on the same {} episodes from {} scenes ({}); primary: {}",
        first.test.n,
        first.test.scenes,
        r.verdicts.method,
        if r.verdicts.primary.is_empty() {
            "none declared, so every verdict is exploratory".to_string()
        } else {
            r.verdicts
                .primary
                .iter()
                .map(|m| m.name())
                .collect::<Vec<_>>()
                .join(", ")
        }
    );
    for family in [Family::Primary, Family::Exploratory] {
        let rows: Vec<&PairedEpisodes> = r.paired.iter().filter(|p| p.family == family).collect();
        if rows.is_empty() {
            continue;
        }
        let _ = writeln!(out, "  {}:", family.as_str());
        for p in rows {
            let t = &p.test;
            let seeds = if t.per_seed.is_empty() {
                String::new()
            } else {
                let s: Vec<String> = t.per_seed.iter().map(|v| format!("{v:+.2}")).collect();
                format!(" seeds [{}]", s.join(" "))
            };
            let rep = p.replication.as_ref().map_or(String::new(), |q| {
                format!(
                    "; seeds {}: {:+.3} {} {} — {}",
                    seeds_text(&q.seeds),
                    q.test.mean_diff,
                    ci_text(q.test.ci95),
                    q.test.verdict.text(q.test.scenes),
                    if q.replicated {
                        "replicated"
                    } else {
                        "not replicated"
                    }
                )
            });
            let _ = writeln!(
                out,
                "    {:<40} {:<20} {:+.3} {} {}{seeds} — {}{rep}",
                format!("{} − {}", p.planner, p.baseline),
                p.metric.name(),
                t.mean_diff,
                ci_text(t.ci95),
                p_text(t),
                t.verdict.text(t.scenes)
            );
        }
    }
}

/// How much training each learned row had (so the amount is not mistaken for the method).
fn training_table(out: &mut String, r: &RunReport) {
    let rows: Vec<(&str, &TrainingSummary)> = r
        .planners
        .iter()
        .filter_map(|p| p.training.as_ref().map(|t| (p.name.as_str(), t)))
        .collect();
    if rows.is_empty() {
        return;
    }
    let _ = writeln!(
        out,
        "\ntraining of the kept networks (means over seeds × folds): data set, optimiser steps, samples seen; steps over every fit (DAgger's iterations included)"
    );
    for (name, t) in rows {
        let _ = writeln!(
            out,
            "  {:<24} {:>9.0} samples {:>9.0} steps {:>11.0} seen {:>9.0} steps in all",
            name, t.dataset_size, t.optimizer_steps, t.samples_seen, t.total_optimizer_steps
        );
    }
}

/// Render the stdout table.
pub fn render_table(r: &RunReport) -> String {
    let mut out = String::new();
    let _ = writeln!(
        out,
        "{} — {} dynamics, horizon {} s, {} episodes from {} scenes per planner — {} — {}",
        r.scenario,
        r.dynamics,
        r.horizon_s,
        r.episodes_per_planner,
        r.scenes,
        r.data,
        r.attribution
    );
    for p in &r.privileged {
        let _ = writeln!(out, "privileged input: {}", p.line());
    }
    metrics_table(&mut out, r);
    training_table(&mut out, r);
    split_table(&mut out, r);
    compounding_table(&mut out, r);
    paired_table(&mut out, r);
    out
}

/// The open-loop metrics table of a checkpoint: the model and both baselines on its train
/// and val windows.
pub fn render_checkpoint_metrics(m: &MetricsFile) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "{} — {} loss, seed {}, best epoch {} — {}",
        m.encoding, m.loss, m.seed, m.best_epoch, m.data
    );
    let _ = writeln!(
        o,
        "{:<20} {:>5} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>8}",
        "planner",
        "split",
        "L1 loss",
        "L2 loss",
        "ADE",
        "FDE",
        "L2@1s",
        "L2@2s",
        "L2@3s",
        "col@3s%"
    );
    let mut row = |name: &str, split: &str, x: &OpenLoopMetrics| {
        let _ = writeln!(
            o,
            "{:<20} {:>5} {:>8.3} {:>8.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>8.2}",
            name,
            split,
            x.loss_l1,
            x.loss_l2,
            x.ade,
            x.fde,
            x.l2_stp3[0],
            x.l2_stp3[1],
            x.l2_stp3[2],
            x.collision_stp3[2]
        );
    };
    let rows: [(&str, &SplitMetrics); 3] = [
        (m.encoding.name(), &m.model),
        ("constant-velocity", &m.constant_velocity),
        ("linear-regression", &m.linear_regression),
    ];
    for (name, s) in rows {
        row(name, "train", &s.train);
        row(name, "val", &s.val);
    }
    let _ = writeln!(
        o,
        "({} windows train, {} val; data: {})",
        m.model.train.windows, m.model.val.windows, m.attribution
    );
    o
}
