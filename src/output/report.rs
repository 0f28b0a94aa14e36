//! The report of a closed-loop run (`reports/NAME.json`) and its stdout table.

use anyhow::Result;
use serde::{Deserialize, Serialize};
use std::path::Path;

use crate::data::types::DrivingLog;
use crate::learn::openloop::OpenLoopMetrics;
use crate::learn::train::{MetricsFile, SplitMetrics};
use crate::metrics::{Aggregate, EpisodeMetrics, Metric};
use crate::planner::encoding::Encoding;
use crate::sim::trace::EpisodeTrace;
use crate::util::io::write_json;

/// Report format tag.
pub const REPORT_FORMAT: &str = "sim-eval-run-v1";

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
    pub metric: Metric,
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
                p.planner,
                p.metric.name(),
                p.mean_diff,
                p.ci95[0],
                p.ci95[1],
                p.n
            );
        }
    }
    out
}

/// The open-loop metrics table of a checkpoint: the model and both baselines on its train
/// and val windows.
pub fn render_checkpoint_metrics(m: &MetricsFile) -> String {
    use std::fmt::Write as _;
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
