//! The report of a closed-loop run (`reports/NAME.json`) and its stdout table.

use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use crate::data::types::DrivingLog;
use crate::learn::openloop::OpenLoopMetrics;
use crate::learn::train::{MetricsFile, SplitMetrics};
use crate::metrics::{Aggregate, EpisodeMean, Metric};
use crate::planner::encoding::Encoding;
use crate::sim::trace::EpisodeTrace;
use crate::util::io::write_json;
use crate::util::stats::Verdict;

/// Report format tag.
pub const REPORT_FORMAT: &str = "sim-eval-run-v2";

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
    /// Over every episode of every seed.
    pub aggregate: Aggregate,
    /// Each seed's means (empty without seeds).
    pub per_seed: Vec<SeedValues>,
    /// Each episode, averaged over the seeds.
    pub episodes: Vec<EpisodeMean>,
}

/// A paired difference of a row against the reference row on the same episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedEpisodes {
    pub planner: String,
    pub baseline: String,
    pub metric: Metric,
    /// Paired episodes, and the scenes they come from (the bootstrap's clusters).
    pub n: usize,
    pub scenes: usize,
    /// Mean over episodes of (row − reference), each averaged over seeds.
    pub mean_diff: f64,
    /// Scene-bootstrap 95% interval.
    pub ci95: [f64; 2],
    /// The same mean difference seed by seed (empty when neither row has seeds).
    pub per_seed: Vec<f64>,
    pub verdict: Verdict,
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
    pub planners: Vec<PlannerResult>,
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
}

/// Write `reports/NAME.json`.
pub fn write_report(path: &Path, report: &RunReport) -> Result<()> {
    write_json(path, report)
}

fn pct(v: f64) -> String {
    format!("{:.1}", 100.0 * v)
}

/// The per-row metrics table (means over episodes and seeds; `prog~` and `route~` are
/// medians, since a ratio over a log that barely moves can be huge).
fn metrics_table(out: &mut String, r: &RunReport) {
    let _ = writeln!(
        out,
        "{:<26} {:>5} {:>7} {:>7} {:>7} {:>7} {:>7} {:>7} {:>6} {:>6} {:>6} {:>6} {:>6} {:>6}",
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
        "prog~",
        "route~",
        "comf%"
    );
    for p in &r.planners {
        let a = &p.aggregate;
        let _ = writeln!(
            out,
            "{:<26} {:>5} {:>7.3} {:>7.3} {:>7.3} {:>7.3} {:>7} {:>7.2} {:>6} {:>6} {:>6} {:>6.3} {:>6.3} {:>6}",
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
        "\nmatched-horizon compounding (same starts): open-loop error of the plan from the log state at T, closed-loop d(T), factor; d(t) ≈ c·t^α"
    );
    for p in &r.planners {
        let c = &p.aggregate.compounding;
        let cells: Vec<String> = c
            .horizons_s
            .iter()
            .enumerate()
            .map(|(k, t)| {
                format!(
                    "{t} s: {:.2} → {:.2} m (×{:.1})",
                    c.open_loop_err[k], c.closed_loop_d[k], c.factor[k]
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

fn paired_table(out: &mut String, r: &RunReport) {
    let Some(first) = r.paired.first() else {
        return;
    };
    let _ = writeln!(
        out,
        "\npaired differences vs {} on the same {} episodes from {} scenes (mean over seeds; scene-bootstrap 95% CI; per-seed means):",
        first.baseline, first.n, first.scenes
    );
    for p in &r.paired {
        let seeds = if p.per_seed.is_empty() {
            String::new()
        } else {
            let s: Vec<String> = p.per_seed.iter().map(|v| format!("{v:+.2}")).collect();
            format!(" seeds [{}]", s.join(" "))
        };
        let _ = writeln!(
            out,
            "  {:<24} {:<22} {:+.3} [{:+.3}, {:+.3}]{seeds} — {}",
            p.planner,
            p.metric.name(),
            p.mean_diff,
            p.ci95[0],
            p.ci95[1],
            p.verdict.as_str()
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
    metrics_table(&mut out, r);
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
