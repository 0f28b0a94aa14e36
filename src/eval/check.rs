//! `sim-eval check`: closed-loop regression gate for CI.
//!
//! Every scenario `NAME` can have a committed baseline `baselines/NAME.json` (format
//! [`BASELINE_FORMAT`]) holding, per planner row of the scenario's report, the means of the
//! drift metrics (`d_mean`, `d_final`, `time_to_divergence_s`), the collision and off-road
//! rates, and the episode count, together with the SHA-256 of the scenario file and the
//! tolerances copied from its `[thresholds]`.
//!
//! `check` re-runs the scenario and compares:
//! - drift metrics use a relative tolerance, `max(|baseline|·drift_rel, 1e-9)`; rates an
//!   absolute one, `rate_abs`;
//! - direction matters: `d_mean`, `d_final` and the rates are better lower,
//!   `time_to_divergence_s` higher. A change beyond the tolerance in the bad direction is
//!   [`Status::Fail`], in the good direction [`Status::Improved`] (passes, with a hint to
//!   refresh the baseline), anything within it [`Status::Pass`];
//! - a planner row that appears or disappears, a changed episode count, or a metric that
//!   becomes (or stops being) NaN or unavailable fails.
//!
//! Before anything is run, every baseline is read and checked: missing, malformed (file, line,
//! column), another format, another scenario, or a `scenario_hash` that no longer matches the
//! scenario file are errors. `update` re-runs and rewrites the baselines atomically instead.
//!
//! The whole scheme relies on determinism: on one machine the same scenario gives identical
//! numbers, so an unchanged tree checks with every change exactly 0. It is also why `check`
//! gates only the first [`CHECK_SEEDS`] of a scenario's `planner.seeds` (recorded in the
//! baseline as `seeds`) and none of its `replicate_seeds`: a change to the code or the data
//! moves a seed's numbers as surely as five seeds' mean, at two fifths of the training (the
//! five-seed figures are the reports', from `sim-eval run`).

use anyhow::{Context, Result, anyhow, bail};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::eval::RunContext;
use crate::eval::run::run_scenario;
use crate::eval::scenario::{self, LoadedScenario, Thresholds};
use crate::metrics::{Aggregate, Direction, Metric, Tolerance};
use crate::output::report::{PlannerResult, RunReport};
use crate::util::io::write_atomic;

/// Format tag of baseline files.
pub const BASELINE_FORMAT: &str = "sim-eval-baseline-v3";

/// How many of a scenario's training seeds (`planner.seeds`, in order) `check` gates.
pub const CHECK_SEEDS: usize = 2;

/// The training seeds `check` drives for a scenario: the first [`CHECK_SEEDS`] of
/// `planner.seeds`; `None` when it lists none (no learned row, or one seed from the spec).
pub fn gated_seeds(sc: &LoadedScenario) -> Option<Vec<u64>> {
    sc.scenario
        .planner
        .seeds
        .as_ref()
        .map(|s| s.iter().take(CHECK_SEEDS).copied().collect())
}
/// Format tag of [`render_json`]'s output.
pub const CHECK_FORMAT: &str = "sim-eval-check-v1";
/// Default folder of the baseline files, relative to the working directory.
pub const BASELINE_DIR: &str = "baselines";
/// Smallest relative tolerance band, so a zero baseline still has a (tiny) band.
pub const MIN_REL_TOLERANCE: f64 = 1e-9;

/// The metrics checked, in the order rows are reported.
pub const CHECKED: [Metric; 10] = [
    Metric::DMean,
    Metric::DFinal,
    Metric::DLatMean,
    Metric::DLatFinal,
    Metric::DLonMean,
    Metric::DLonFinal,
    Metric::TimeToDivergence,
    Metric::CollisionRate,
    Metric::OffroadRate,
    Metric::StallRate,
];
/// Pseudo-metric of the episode count row.
pub const EPISODES_ROW: &str = "episodes";
/// Pseudo-metric of a planner row that is in only one of baseline and run (1 = present).
pub const PRESENCE_ROW: &str = "row";

/// What `check` does.
#[derive(Clone, Debug)]
pub struct CheckOptions {
    /// Scenario names (`scenarios/NAME.toml`) or paths to `.toml` files.
    pub scenarios: Vec<String>,
    /// With no `scenarios`: every scenario in `scenarios/`.
    pub all: bool,
    /// Re-record the baselines instead of checking against them.
    pub update: bool,
    /// Folder of `NAME.json` baselines (default [`BASELINE_DIR`]).
    pub baselines_dir: PathBuf,
    /// Check only scenario i of the list when i ≡ k − 1 mod N (`--shard k/N`).
    pub shard: crate::eval::shard::Shard,
    /// A work queue shared by `check --processes`: instead of a fixed share, this process
    /// takes the scenarios, most expensive first, that no other process has claimed in this
    /// folder (one `claim-i` file each, created exclusively). The shard file is still
    /// numbered k of N, so the processes' files merge as one complete set.
    pub queue: Option<PathBuf>,
}

impl Default for CheckOptions {
    fn default() -> Self {
        CheckOptions {
            scenarios: Vec::new(),
            all: false,
            update: false,
            baselines_dir: PathBuf::from(BASELINE_DIR),
            shard: crate::eval::shard::Shard::ALL,
            queue: None,
        }
    }
}

/// A check shard's file: its outcome, each row and note with the index of its scenario in
/// the whole list, so `merge` restores the unsharded order.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckShard {
    pub header: crate::eval::shard::ShardHeader,
    /// Every scenario of the unsharded check, in order.
    pub scenarios: Vec<String>,
    pub rows: Vec<(usize, MetricCheck)>,
    pub notes: Vec<(usize, String)>,
    pub updated: Vec<(usize, PathBuf)>,
}

/// The outcome of a complete set of check shards, in the unsharded order.
pub fn merge_check(shards: Vec<CheckShard>) -> Result<CheckOutcome> {
    let mut rows = Vec::new();
    let mut notes = Vec::new();
    let mut updated = Vec::new();
    let first = shards
        .first()
        .context("merge: no check shards")?
        .scenarios
        .clone();
    for s in shards {
        if s.scenarios != first {
            bail!("merge: check shards of different scenario lists");
        }
        rows.extend(s.rows);
        notes.extend(s.notes);
        updated.extend(s.updated);
    }
    rows.sort_by_key(|r| r.0);
    notes.sort_by_key(|n| n.0);
    updated.sort_by_key(|u| u.0);
    let rows: Vec<MetricCheck> = rows.into_iter().map(|r| r.1).collect();
    Ok(CheckOutcome {
        failed: rows.iter().any(|r| r.status == Status::Fail),
        rows,
        updated: updated.into_iter().map(|u| u.1).collect(),
        notes: notes.into_iter().map(|n| n.1).collect(),
    })
}

/// Verdict of one metric row.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "UPPERCASE")]
pub enum Status {
    /// Within tolerance.
    Pass,
    /// Worse than the baseline beyond tolerance (or a structural mismatch).
    Fail,
    /// Better than the baseline beyond tolerance: passes; refresh the baseline.
    Improved,
    /// `--update` rewrote this value.
    Updated,
}

impl Status {
    pub fn as_str(self) -> &'static str {
        match self {
            Status::Pass => "PASS",
            Status::Fail => "FAIL",
            Status::Improved => "IMPROVED",
            Status::Updated => "UPDATED",
        }
    }
}

impl std::fmt::Display for Status {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

fn nan_from_null<'de, D: serde::Deserializer<'de>>(d: D) -> std::result::Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// One compared value. NaN in `baseline` / `now` / `change` means "none" (a new baseline, a
/// missing row); JSON output writes it as `null`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricCheck {
    pub scenario: String,
    pub planner: String,
    pub metric: String,
    #[serde(deserialize_with = "nan_from_null")]
    pub baseline: f64,
    #[serde(deserialize_with = "nan_from_null")]
    pub now: f64,
    /// `now − baseline`.
    #[serde(deserialize_with = "nan_from_null")]
    pub change: f64,
    /// e.g. `rel 5%`, `abs 0.02`, `exact`.
    pub tolerance: String,
    pub status: Status,
}

/// Result of [`run_check`].
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct CheckOutcome {
    pub rows: Vec<MetricCheck>,
    /// Some row is [`Status::Fail`]: the CLI exits non-zero.
    pub failed: bool,
    /// Baseline files written (update mode).
    pub updated: Vec<PathBuf>,
    /// Human-readable explanations, hints and update summaries.
    pub notes: Vec<String>,
}

/// `baselines/NAME.json`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Baseline {
    pub format: String,
    pub scenario: String,
    /// SHA-256 of the scenario file the baseline was recorded from.
    pub scenario_hash: String,
    /// The scenario's `[thresholds]` at recording time.
    pub tolerances: Thresholds,
    /// The training seeds driven ([`gated_seeds`]); `null` without a seed list.
    pub seeds: Option<Vec<u64>>,
    /// Planner row name → recorded values.
    pub planners: BTreeMap<String, PlannerBaseline>,
}

/// Recorded values of one planner row (means over its episodes and seeds).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerBaseline {
    pub episodes: usize,
    /// Every checked metric the row has (off-road is absent without a map); `null` is NaN.
    pub metrics: BTreeMap<Metric, Option<f64>>,
}

impl PlannerBaseline {
    /// The recorded values of a row's aggregate.
    pub fn from_aggregate(a: &Aggregate) -> Self {
        let metrics = CHECKED
            .iter()
            .filter_map(|&m| {
                m.of_aggregate(a)
                    .map(|v| (m, if v.is_nan() { None } else { Some(v) }))
            })
            .collect();
        PlannerBaseline {
            episodes: a.episodes,
            metrics,
        }
    }
    /// Value of a checked metric; `None` when not recorded (off-road without maps).
    pub fn get(&self, metric: Metric) -> Option<f64> {
        self.metrics.get(&metric).map(|v| v.unwrap_or(f64::NAN))
    }
}

/// `dir/NAME.json`.
pub fn baseline_path(dir: &Path, name: &str) -> PathBuf {
    dir.join(format!("{name}.json"))
}

/// The baseline of a finished run.
pub fn baseline_from_report(
    report: &RunReport,
    tolerances: &Thresholds,
    seeds: Option<Vec<u64>>,
) -> Result<Baseline> {
    let mut planners = BTreeMap::new();
    for p in &report.planners {
        let b = PlannerBaseline::from_aggregate(&p.aggregate);
        if planners.insert(p.name.clone(), b).is_some() {
            bail!(
                "scenario {}: two planner rows are named {:?}; baselines key rows by name",
                report.scenario,
                p.name
            );
        }
    }
    Ok(Baseline {
        format: BASELINE_FORMAT.into(),
        scenario: report.scenario.clone(),
        scenario_hash: report.scenario_hash.clone(),
        tolerances: tolerances.clone(),
        seeds,
        planners,
    })
}

/// Pretty JSON with a trailing newline (floats are written shortest-round-trip).
pub fn baseline_json(b: &Baseline) -> Result<String> {
    let mut s = serde_json::to_string_pretty(b)?;
    s.push('\n');
    Ok(s)
}

/// Write a baseline atomically.
pub fn write_baseline(path: &Path, b: &Baseline) -> Result<()> {
    write_atomic(path, baseline_json(b)?.as_bytes())
}

fn json_error(path: &Path, what: &str, e: &serde_json::Error) -> anyhow::Error {
    let msg = e.to_string();
    let msg = msg
        .rsplit_once(" at line ")
        .map_or(msg.as_str(), |(m, _)| m)
        .to_string();
    anyhow!(
        "{}:{}:{}: {what}: {msg}",
        path.display(),
        e.line(),
        e.column()
    )
}

/// Read and parse a baseline file: format first, then the schema. Errors name the file (and
/// line and column for JSON errors); a missing file says how to create it (`name_arg` is what
/// the user passes to `sim-eval check`).
pub fn read_baseline(path: &Path, name_arg: &str) -> Result<Baseline> {
    let text = match std::fs::read_to_string(path) {
        Ok(t) => t,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => bail!(
            "no baseline {} for scenario {name_arg}; record one with `sim-eval check --update {name_arg}` and commit it",
            path.display()
        ),
        Err(e) => {
            return Err(e).with_context(|| format!("cannot read baseline {}", path.display()));
        }
    };
    let value: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| json_error(path, "malformed baseline JSON", &e))?;
    match value.get("format") {
        Some(serde_json::Value::String(f)) if f == BASELINE_FORMAT => {}
        Some(serde_json::Value::String(f)) => bail!(
            "{}: baseline format {f:?} is not {BASELINE_FORMAT:?} (written by another sim-eval version); \
             re-record it with `sim-eval check --update {name_arg}`",
            path.display()
        ),
        _ => bail!(
            "{}: not a sim-eval baseline (no \"format\": {BASELINE_FORMAT:?}); re-record it with `sim-eval check --update {name_arg}`",
            path.display()
        ),
    }
    serde_json::from_str(&text).map_err(|e| json_error(path, "invalid baseline", &e))
}

/// Check a baseline against its scenario (name, file hash, tolerances).
fn validate_baseline(b: &Baseline, path: &Path, sc: &LoadedScenario, name_arg: &str) -> Result<()> {
    if b.scenario != sc.name {
        bail!(
            "{}: baseline is for scenario {:?}, not {:?}; re-record it with `sim-eval check --update {name_arg}`",
            path.display(),
            b.scenario,
            sc.name
        );
    }
    if b.scenario_hash != sc.hash {
        bail!(
            "{}: scenario {} was edited since its baseline was recorded; review the change and run \
             `sim-eval check --update {name_arg}` ({} hashes to sha256 {}…, the baseline was recorded from {}…)",
            path.display(),
            sc.name,
            sc.path.display(),
            short(&sc.hash),
            short(&b.scenario_hash)
        );
    }
    if b.tolerances != sc.scenario.thresholds {
        bail!(
            "{}: tolerances (drift_rel {}, rate_abs {}) differ from the [thresholds] of {} (drift_rel {}, rate_abs {}); \
             baselines are recorded, not edited: run `sim-eval check --update {name_arg}`",
            path.display(),
            b.tolerances.drift_rel,
            b.tolerances.rate_abs,
            sc.path.display(),
            sc.scenario.thresholds.drift_rel,
            sc.scenario.thresholds.rate_abs
        );
    }
    let gated = gated_seeds(sc);
    if b.seeds != gated {
        bail!(
            "{}: recorded with training seeds {:?}, but check gates {:?} (the first {CHECK_SEEDS} of \
             planner.seeds in {}); run `sim-eval check --update {name_arg}`",
            path.display(),
            b.seeds,
            gated,
            sc.path.display()
        );
    }
    Ok(())
}

fn short(h: &str) -> &str {
    &h[..h.len().min(12)]
}

fn validate_thresholds(sc: &LoadedScenario) -> Result<()> {
    let t = &sc.scenario.thresholds;
    for (k, v) in [("drift_rel", t.drift_rel), ("rate_abs", t.rate_abs)] {
        if !(v.is_finite() && v >= 0.0) {
            bail!(
                "{}: thresholds.{k} must be a finite number ≥ 0, got {v}",
                sc.path.display()
            );
        }
    }
    Ok(())
}

/// Trim a number to at most 4 decimals without trailing zeros.
fn trim_num(v: f64) -> String {
    let s = format!("{v:.4}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if s == "-0" { "0".into() } else { s }
}

fn tolerance_text(kind: Tolerance, t: &Thresholds) -> String {
    match kind {
        Tolerance::Relative => format!("rel {}%", trim_num(t.drift_rel * 100.0)),
        Tolerance::Absolute => format!("abs {}", trim_num(t.rate_abs)),
    }
}

/// Compare one value. `lower_better` picks the good direction.
fn judge(baseline: f64, now: f64, metric: Metric, t: &Thresholds) -> (f64, Status) {
    let lower_better = metric.direction() == Direction::LowerIsBetter;
    match (baseline.is_nan(), now.is_nan()) {
        (true, true) => return (0.0, Status::Pass),
        (false, false) => {}
        _ => return (f64::NAN, Status::Fail),
    }
    let change = now - baseline;
    let tol = match metric.tolerance() {
        Tolerance::Relative => (baseline.abs() * t.drift_rel).max(MIN_REL_TOLERANCE),
        Tolerance::Absolute => t.rate_abs,
    };
    let worse = if lower_better { change } else { -change };
    let status = if worse > tol || worse.is_nan() {
        Status::Fail
    } else if -worse > tol {
        Status::Improved
    } else {
        Status::Pass
    };
    (change, status)
}

/// A scenario to check: the user's argument, the loaded file, its baseline path.
#[derive(Clone)]
struct Target {
    arg: String,
    sc: LoadedScenario,
    path: PathBuf,
}

fn targets(opts: &CheckOptions) -> Result<Vec<Target>> {
    let names: Vec<String> = match (opts.scenarios.is_empty(), opts.all) {
        (false, false) => opts.scenarios.clone(),
        (true, true) => {
            let l = scenario::list()?;
            if l.is_empty() {
                bail!("--all: no scenarios in {}/", scenario::SCENARIO_DIR);
            }
            l.into_iter().map(|(n, _)| n).collect()
        }
        (true, false) => {
            bail!("name the scenarios to check (NAME or path/to/NAME.toml), or pass --all")
        }
        (false, true) => bail!("give scenario names or --all, not both"),
    };
    let mut out: Vec<Target> = Vec::new();
    let mut seen = BTreeSet::new();
    for arg in names {
        let sc = scenario::load(&arg)?;
        validate_thresholds(&sc)?;
        if !seen.insert(sc.name.clone()) {
            if out.iter().any(|t| t.sc.path == sc.path) {
                continue;
            }
            bail!(
                "two scenarios named {:?} would share the baseline {}",
                sc.name,
                baseline_path(&opts.baselines_dir, &sc.name).display()
            );
        }
        let path = baseline_path(&opts.baselines_dir, &sc.name);
        out.push(Target { arg, sc, path });
    }
    Ok(out)
}

/// Join several errors into one (one error is returned as it is).
fn combine(mut errs: Vec<anyhow::Error>) -> anyhow::Error {
    if errs.len() == 1 {
        return errs.remove(0);
    }
    let mut msg = format!("{} baselines cannot be used:", errs.len());
    for e in &errs {
        let _ = write!(msg, "\n  - {e:#}");
    }
    anyhow!(msg)
}

/// Run `check` (or `check --update`).
pub fn run_check(ctx: &RunContext, opts: &CheckOptions) -> Result<CheckOutcome> {
    Ok(run_check_tagged(ctx, opts)?.0)
}

/// [`run_check`] on this shard's share of the scenarios, with every row, note and updated
/// file tagged by its scenario's index in the whole list, and the whole list.
pub fn run_check_shard(ctx: &RunContext, opts: &CheckOptions) -> Result<CheckShard> {
    let (_, tags, names) = run_check_tagged(ctx, opts)?;
    let spec = names.join("\n");
    use sha2::Digest;
    Ok(CheckShard {
        header: crate::eval::shard::ShardHeader::new(
            "check",
            "check",
            &crate::util::hash::hex(&sha2::Sha256::digest(spec.as_bytes())),
            opts.shard,
        )?,
        scenarios: names,
        rows: tags.0,
        notes: tags.1,
        updated: tags.2,
    })
}

type Tagged = (
    Vec<(usize, MetricCheck)>,
    Vec<(usize, String)>,
    Vec<(usize, PathBuf)>,
);

fn run_check_tagged(
    ctx: &RunContext,
    opts: &CheckOptions,
) -> Result<(CheckOutcome, Tagged, Vec<String>)> {
    let all = targets(opts)?;
    let names: Vec<String> = all.iter().map(|t| t.sc.name.clone()).collect();
    // The scenarios this process may take, in the order it takes them.
    let order: Vec<usize> = match &opts.queue {
        None => (0..all.len()).filter(|&i| opts.shard.owns(i)).collect(),
        Some(_) => queue_order(&all),
    };
    let mut out = CheckOutcome::default();
    let mut tags: Tagged = (Vec::new(), Vec::new(), Vec::new());
    // What scenario i added to `out` since `mark`, tagged with its index in the whole list.
    let tag = |out: &CheckOutcome, mark: (usize, usize, usize), i: usize, tags: &mut Tagged| {
        tags.0
            .extend(out.rows[mark.0..].iter().map(|r| (i, r.clone())));
        tags.1
            .extend(out.notes[mark.1..].iter().map(|r| (i, r.clone())));
        tags.2
            .extend(out.updated[mark.2..].iter().map(|r| (i, r.clone())));
    };
    let mark = |out: &CheckOutcome| (out.rows.len(), out.notes.len(), out.updated.len());
    let started = std::time::Instant::now();
    let mut finished = 0;
    let mut done = |name: &str| {
        finished += 1;
        if ctx.progress {
            let line = match &opts.queue {
                None => scenario_done(finished, order.len(), name, started.elapsed()),
                Some(_) => format!(
                    "check {}: {name} done after {:.0} s ({finished} by this process; {} scenarios shared by {} processes)",
                    opts.shard,
                    started.elapsed().as_secs_f64(),
                    all.len(),
                    opts.shard.count
                ),
            };
            crate::util::progress::line(&line);
        }
    };
    // Every baseline must be usable before anything runs (a queue's process may take any).
    let baselines = if opts.update {
        BTreeMap::new()
    } else {
        usable_baselines(&all, &order)?
    };
    for &i in &order {
        if let Some(dir) = &opts.queue
            && !claim(dir, i)?
        {
            continue;
        }
        let t = &all[i];
        let m = mark(&out);
        if opts.update {
            update_one(ctx, t, &mut out)?;
        } else {
            let run =
                gated_run(ctx, &t.sc).with_context(|| format!("running scenario {}", t.sc.name))?;
            compare(t, &baselines[&i], &run.report, &mut out);
        }
        tag(&out, m, i, &mut tags);
        done(&t.sc.name);
    }
    // Tags in list order, as an unsharded check reports them.
    tags.0.sort_by_key(|r| r.0);
    tags.1.sort_by_key(|r| r.0);
    tags.2.sort_by_key(|r| r.0);
    out.rows = tags.0.iter().map(|r| r.1.clone()).collect();
    out.notes = tags.1.iter().map(|r| r.1.clone()).collect();
    out.updated = tags.2.iter().map(|r| r.1.clone()).collect();
    out.failed = out.rows.iter().any(|r| r.status == Status::Fail);
    Ok((out, tags, names))
}

/// The baselines of scenarios `which`, read and validated, or every reason they cannot be
/// used.
fn usable_baselines(all: &[Target], which: &[usize]) -> Result<BTreeMap<usize, Baseline>> {
    let mut baselines = BTreeMap::new();
    let mut errs = Vec::new();
    for &i in which {
        let t = &all[i];
        match read_baseline(&t.path, &t.arg)
            .and_then(|b| validate_baseline(&b, &t.path, &t.sc, &t.arg).map(|_| b))
        {
            Ok(b) => {
                baselines.insert(i, b);
            }
            Err(e) => errs.push(e),
        }
    }
    if !errs.is_empty() {
        return Err(combine(errs));
    }
    Ok(baselines)
}

/// What a check would refuse before running anything (the scenarios, and without
/// `update` their baselines), so that `check --processes` reports it once, not per process.
pub fn preflight(opts: &CheckOptions) -> Result<()> {
    let all = targets(opts)?;
    if !opts.update {
        usable_baselines(&all, &(0..all.len()).collect::<Vec<_>>())?;
    }
    Ok(())
}

/// Every scenario of the list, the most expensive first (by
/// [`crate::eval::planners::work_estimate`]; ties in list order), so that the processes
/// sharing a queue do not end waiting on one long scenario taken last.
fn queue_order(all: &[Target]) -> Vec<usize> {
    let cost: Vec<f64> = all
        .iter()
        .map(|t| crate::eval::planners::work_estimate(&t.sc))
        .collect();
    let mut order: Vec<usize> = (0..all.len()).collect();
    order.sort_by(|&a, &b| cost[b].total_cmp(&cost[a]).then(a.cmp(&b)));
    order
}

/// Claim scenario `i` of a shared queue: whether this process created `dir/claim-i` (and so
/// checks it); false when another process already has.
fn claim(dir: &Path, i: usize) -> Result<bool> {
    let path = dir.join(format!("claim-{i}"));
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&path)
    {
        Ok(_) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
        Err(e) => Err(anyhow!("cannot claim {}: {e}", path.display())),
    }
}

/// `check: 3/21 scenarios done (NAME) after 95 s, about 570 s left`: the rest estimated
/// at the mean time per scenario so far.
fn scenario_done(k: usize, n: usize, name: &str, elapsed: std::time::Duration) -> String {
    let s = elapsed.as_secs_f64();
    let left = s / k.max(1) as f64 * (n - k) as f64;
    format!("check: {k}/{n} scenarios done ({name}) after {s:.0} s, about {left:.0} s left")
}

/// The run `check` gates: the scenario on its [`gated_seeds`] and without its replicate
/// seeds, which decide only whether verdicts replicate, never a checked metric.
fn gated_run(ctx: &RunContext, sc: &LoadedScenario) -> Result<crate::output::report::RunOutput> {
    let mut sc = sc.clone();
    sc.scenario.planner.seeds = gated_seeds(&sc);
    sc.scenario.planner.replicate_seeds = None;
    let ctx = RunContext {
        shard: crate::eval::shard::Shard::ALL,
        ..ctx.clone()
    };
    run_scenario(&ctx, &sc)
}

/// One check row of a scenario.
#[allow(clippy::too_many_arguments)]
fn row(
    scenario: &str,
    planner: &str,
    metric: &str,
    baseline: f64,
    now: f64,
    change: f64,
    tolerance: String,
    status: Status,
) -> MetricCheck {
    MetricCheck {
        scenario: scenario.to_string(),
        planner: planner.to_string(),
        metric: metric.to_string(),
        baseline,
        now,
        change,
        tolerance,
        status,
    }
}

/// A planner row in only one of baseline and run: a failed presence row with a note.
fn missing_row(
    t: &Target,
    report: &RunReport,
    planner: &str,
    in_run: bool,
    out: &mut CheckOutcome,
) {
    let name = &t.sc.name;
    let (b, n) = if in_run { (0.0, 1.0) } else { (1.0, 0.0) };
    out.rows.push(row(
        name,
        planner,
        PRESENCE_ROW,
        b,
        n,
        n - b,
        "exact".into(),
        Status::Fail,
    ));
    out.notes.push(if in_run {
        format!(
            "scenario {name}: the run has planner row {planner:?} that {} does not record; \
             if intended, run `sim-eval check --update {}`",
            t.path.display(),
            t.arg
        )
    } else {
        format!(
            "scenario {name}: planner row {planner:?} is in {} but the run has no such row (rows now: {})",
            t.path.display(),
            report
                .planners
                .iter()
                .map(|p| p.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        )
    });
}

/// Compare one planner row present in both; returns how many metrics improved.
fn compare_row(
    t: &Target,
    planner: &str,
    old: &PlannerBaseline,
    cur: &PlannerResult,
    out: &mut CheckOutcome,
) -> usize {
    let name = &t.sc.name;
    let tol = &t.sc.scenario.thresholds;
    let a = &cur.aggregate;
    let (eb, en) = (old.episodes as f64, a.episodes as f64);
    let ep_status = if old.episodes == a.episodes {
        Status::Pass
    } else {
        Status::Fail
    };
    out.rows.push(row(
        name,
        planner,
        EPISODES_ROW,
        eb,
        en,
        en - eb,
        "exact".into(),
        ep_status,
    ));
    if ep_status == Status::Fail {
        out.notes.push(format!(
            "scenario {name}, {planner}: {} episodes now, the baseline has {}; the metrics are over different episodes",
            a.episodes, old.episodes
        ));
    }
    let cur_b = PlannerBaseline::from_aggregate(a);
    let mut improved = 0;
    for m in CHECKED {
        let tt = tolerance_text(m.tolerance(), tol);
        let mn = m.name();
        match (old.get(m), cur_b.get(m)) {
            (None, None) => {}
            (Some(bv), Some(nv)) => {
                let (change, status) = judge(bv, nv, m, tol);
                improved += (status == Status::Improved) as usize;
                if status == Status::Fail && (bv.is_nan() != nv.is_nan()) {
                    out.notes.push(format!(
                        "scenario {name}, {planner}: {mn} is {} now, {} in the baseline",
                        fmt_val(nv),
                        fmt_val(bv)
                    ));
                }
                out.rows
                    .push(row(name, planner, mn, bv, nv, change, tt, status));
            }
            (bv, nv) => {
                out.rows.push(row(
                    name,
                    planner,
                    mn,
                    bv.unwrap_or(f64::NAN),
                    nv.unwrap_or(f64::NAN),
                    f64::NAN,
                    tt,
                    Status::Fail,
                ));
                out.notes.push(format!(
                    "scenario {name}, {planner}: {mn} is {} now but {} in the baseline (map availability changed?)",
                    if nv.is_some() { "measured" } else { "unavailable" },
                    if bv.is_some() { "recorded" } else { "absent" }
                ));
            }
        }
    }
    improved
}

fn compare(t: &Target, b: &Baseline, report: &RunReport, out: &mut CheckOutcome) {
    let name = &t.sc.name;
    let now: BTreeMap<&str, &PlannerResult> = report
        .planners
        .iter()
        .map(|p| (p.name.as_str(), p))
        .collect();
    let mut order: Vec<&str> = report.planners.iter().map(|p| p.name.as_str()).collect();
    order.extend(
        b.planners
            .keys()
            .map(String::as_str)
            .filter(|k| !now.contains_key(k)),
    );
    let mut improved = 0;
    for planner in order {
        match (b.planners.get(planner), now.get(planner)) {
            (Some(o), Some(c)) => improved += compare_row(t, planner, o, c, out),
            (Some(_), None) => missing_row(t, report, planner, false, out),
            (None, Some(_)) => missing_row(t, report, planner, true, out),
            (None, None) => {}
        }
    }
    if improved > 0 {
        out.notes.push(format!(
            "scenario {name}: {improved} metric(s) improved beyond tolerance; refresh the baseline with `sim-eval check --update {}` and commit {}",
            t.arg,
            t.path.display()
        ));
    }
}

fn update_one(ctx: &RunContext, t: &Target, out: &mut CheckOutcome) -> Result<()> {
    let name = &t.sc.name;
    let previous = if t.path.exists() {
        match read_baseline(&t.path, &t.arg) {
            Ok(b) => Some(b),
            Err(e) => {
                out.notes
                    .push(format!("replacing unreadable baseline: {e:#}"));
                None
            }
        }
    } else {
        None
    };
    let run = gated_run(ctx, &t.sc).with_context(|| format!("running scenario {name}"))?;
    let new = baseline_from_report(&run.report, &t.sc.scenario.thresholds, gated_seeds(&t.sc))?;
    let tol = &t.sc.scenario.thresholds;
    let mut changed = Vec::new();
    for (planner, nb) in &new.planners {
        let ob = previous.as_ref().and_then(|p| p.planners.get(planner));
        let ep_old = ob.map_or(f64::NAN, |o| o.episodes as f64);
        let ep_new = nb.episodes as f64;
        if ob.is_some_and(|o| o.episodes != nb.episodes) {
            changed.push(format!(
                "{planner} episodes {} → {}",
                fmt_val(ep_old),
                nb.episodes
            ));
        }
        out.rows.push(MetricCheck {
            scenario: name.clone(),
            planner: planner.clone(),
            metric: EPISODES_ROW.into(),
            baseline: ep_old,
            now: ep_new,
            change: ep_new - ep_old,
            tolerance: "exact".into(),
            status: Status::Updated,
        });
        for m in CHECKED {
            let (ov, nv) = (ob.and_then(|o| o.get(m)), nb.get(m));
            if ov.is_none() && nv.is_none() {
                continue;
            }
            let (ov, nv) = (ov.unwrap_or(f64::NAN), nv.unwrap_or(f64::NAN));
            if ob.is_some() && ov.to_bits() != nv.to_bits() {
                changed.push(format!(
                    "{planner} {} {} → {}",
                    m.name(),
                    fmt_val(ov),
                    fmt_val(nv)
                ));
            }
            out.rows.push(MetricCheck {
                scenario: name.clone(),
                planner: planner.clone(),
                metric: m.name().into(),
                baseline: ov,
                now: nv,
                change: nv - ov,
                tolerance: tolerance_text(m.tolerance(), tol),
                status: Status::Updated,
            });
        }
    }
    let text = baseline_json(&new)?;
    let same_bytes = std::fs::read(&t.path).is_ok_and(|b| b == text.as_bytes());
    if !same_bytes {
        write_atomic(&t.path, text.as_bytes())
            .with_context(|| format!("writing baseline {}", t.path.display()))?;
        out.updated.push(t.path.clone());
    }
    let note = match &previous {
        None => format!(
            "{}: new baseline for scenario {name} ({} planner row(s)); commit it",
            t.path.display(),
            new.planners.len()
        ),
        Some(p) => {
            let mut parts = changed;
            if p.scenario_hash != new.scenario_hash {
                parts.insert(0, "scenario file hash".into());
            }
            if p.tolerances != new.tolerances {
                parts.insert(0, "tolerances".into());
            }
            for gone in p.planners.keys().filter(|k| !new.planners.contains_key(*k)) {
                parts.push(format!("planner row {gone} removed"));
            }
            for added in new.planners.keys().filter(|k| !p.planners.contains_key(*k)) {
                parts.push(format!("planner row {added} added"));
            }
            if parts.is_empty() {
                format!("{}: unchanged (identical numbers)", t.path.display())
            } else {
                format!("{}: updated: {}", t.path.display(), parts.join("; "))
            }
        }
    };
    out.notes.push(note);
    Ok(())
}

fn fmt_val(v: f64) -> String {
    if v.is_nan() {
        "-".into()
    } else {
        format!("{v:.4}")
    }
}

fn fmt_cell(r: &MetricCheck, v: f64) -> String {
    if r.metric == PRESENCE_ROW {
        return if v == 1.0 {
            "present".into()
        } else {
            "absent".into()
        };
    }
    if r.metric == EPISODES_ROW {
        return if v.is_nan() {
            "-".into()
        } else {
            format!("{v}")
        };
    }
    fmt_val(v)
}

fn fmt_change(r: &MetricCheck) -> String {
    if r.change.is_nan() || r.metric == PRESENCE_ROW {
        return "-".into();
    }
    if r.metric == EPISODES_ROW {
        return format!("{:+}", r.change);
    }
    let mut s = format!("{:+.4}", r.change);
    if r.tolerance.starts_with("rel") && r.baseline.is_finite() && r.baseline != 0.0 {
        let _ = write!(s, " ({:+.1}%)", 100.0 * r.change / r.baseline.abs());
    }
    s
}

fn counts(o: &CheckOutcome) -> [usize; 4] {
    let c = |s: Status| o.rows.iter().filter(|r| r.status == s).count();
    [
        c(Status::Pass),
        c(Status::Fail),
        c(Status::Improved),
        c(Status::Updated),
    ]
}

fn verdict(o: &CheckOutcome) -> String {
    let [pass, fail, improved, updated] = counts(o);
    if updated > 0 || !o.updated.is_empty() {
        return format!("updated {} baseline file(s)", o.updated.len());
    }
    format!(
        "{}: {} metric rows, {fail} failed, {improved} improved, {pass} passed",
        if o.failed {
            "check FAILED"
        } else {
            "check passed"
        },
        o.rows.len()
    )
}

/// Plain-text table, one row per metric, then the notes and a verdict line.
pub fn render_table(o: &CheckOutcome) -> String {
    let header = [
        "scenario",
        "planner",
        "metric",
        "baseline",
        "now",
        "change",
        "tolerance",
        "status",
    ];
    let cells: Vec<[String; 8]> = o
        .rows
        .iter()
        .map(|r| {
            [
                r.scenario.clone(),
                r.planner.clone(),
                r.metric.clone(),
                fmt_cell(r, r.baseline),
                fmt_cell(r, r.now),
                fmt_change(r),
                r.tolerance.clone(),
                r.status.to_string(),
            ]
        })
        .collect();
    let mut w = header.map(|h| h.chars().count());
    for c in &cells {
        for (i, s) in c.iter().enumerate() {
            w[i] = w[i].max(s.chars().count());
        }
    }
    let line = |c: &[String]| -> String {
        let mut s = String::new();
        for (i, v) in c.iter().enumerate() {
            let pad = w[i] - v.chars().count();
            // Text columns left-aligned, numbers right-aligned.
            if (3..=5).contains(&i) {
                let _ = write!(s, "{}{v}", " ".repeat(pad));
            } else {
                let _ = write!(s, "{v}{}", " ".repeat(pad));
            }
            if i + 1 < c.len() {
                s.push_str("  ");
            }
        }
        s.trim_end().to_string()
    };
    let mut out = String::new();
    let _ = writeln!(out, "{}", line(&header.map(String::from)));
    for c in &cells {
        let _ = writeln!(out, "{}", line(c));
    }
    if !o.notes.is_empty() {
        out.push('\n');
        for n in &o.notes {
            let _ = writeln!(out, "note: {n}");
        }
    }
    let _ = writeln!(out, "\n{}", verdict(o));
    out
}

/// Machine-readable outcome (`--format json`): `{format, failed, counts, rows, updated, notes}`;
/// unavailable numbers are `null`.
pub fn render_json(o: &CheckOutcome) -> String {
    #[derive(Serialize)]
    struct Counts {
        pass: usize,
        fail: usize,
        improved: usize,
        updated: usize,
    }
    #[derive(Serialize)]
    struct Doc<'a> {
        format: &'a str,
        failed: bool,
        counts: Counts,
        rows: &'a [MetricCheck],
        updated: Vec<String>,
        notes: &'a [String],
    }
    let [pass, fail, improved, updated] = counts(o);
    let doc = Doc {
        format: CHECK_FORMAT,
        failed: o.failed,
        counts: Counts {
            pass,
            fail,
            improved,
            updated,
        },
        rows: &o.rows,
        updated: o.updated.iter().map(|p| p.display().to_string()).collect(),
        notes: &o.notes,
    };
    let mut s = serde_json::to_string_pretty(&doc).expect("check outcome serialises");
    s.push('\n');
    s
}

fn md_escape(s: &str) -> String {
    s.replace('|', "\\|")
}

/// GitHub Actions job-summary markdown (`--summary PATH`, e.g. `$GITHUB_STEP_SUMMARY`):
/// a verdict heading, failures first, then the full table and the notes.
pub fn render_markdown_summary(o: &CheckOutcome) -> String {
    let [pass, fail, improved, updated] = counts(o);
    let mut out = String::new();
    let head = if updated > 0 || !o.updated.is_empty() {
        "## 📝 sim-eval check: baselines updated".to_string()
    } else if o.failed {
        "## ❌ sim-eval check failed".to_string()
    } else {
        "## ✅ sim-eval check passed".to_string()
    };
    let _ = writeln!(out, "{head}\n");
    let scenarios: BTreeSet<&str> = o.rows.iter().map(|r| r.scenario.as_str()).collect();
    let _ = writeln!(
        out,
        "{} scenario(s), {} rows: **{fail} failed**, {improved} improved, {pass} passed{}.\n",
        scenarios.len(),
        o.rows.len(),
        if updated > 0 {
            format!(", {updated} updated")
        } else {
            String::new()
        }
    );
    let table = |rows: &[&MetricCheck]| -> String {
        let mut t = String::from(
            "| scenario | planner | metric | baseline | now | change | tolerance | status |\n",
        );
        t.push_str("|---|---|---|---:|---:|---:|---|---|\n");
        for r in rows {
            let status = match r.status {
                Status::Fail => "❌ FAIL",
                Status::Improved => "🎉 IMPROVED",
                Status::Pass => "✅ PASS",
                Status::Updated => "📝 UPDATED",
            };
            let _ = writeln!(
                t,
                "| {} | {} | `{}` | {} | {} | {} | {} | {status} |",
                md_escape(&r.scenario),
                md_escape(&r.planner),
                r.metric,
                fmt_cell(r, r.baseline),
                fmt_cell(r, r.now),
                fmt_change(r),
                r.tolerance
            );
        }
        t
    };
    let failing: Vec<&MetricCheck> = o.rows.iter().filter(|r| r.status == Status::Fail).collect();
    if !failing.is_empty() {
        let _ = writeln!(out, "### Failures\n\n{}", table(&failing));
    }
    if !o.notes.is_empty() {
        let _ = writeln!(out, "### Notes\n");
        for n in &o.notes {
            let _ = writeln!(out, "- {}", md_escape(n));
        }
        out.push('\n');
    }
    let all: Vec<&MetricCheck> = o.rows.iter().collect();
    if !all.is_empty() {
        let _ = writeln!(
            out,
            "<details{}><summary>All rows</summary>\n\n{}\n</details>",
            if failing.is_empty() { " open" } else { "" },
            table(&all)
        );
    }
    if !o.updated.is_empty() {
        let _ = writeln!(
            out,
            "\nWritten: {}",
            o.updated
                .iter()
                .map(|p| format!("`{}`", p.display()))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t() -> Thresholds {
        Thresholds {
            drift_rel: 0.05,
            rate_abs: 0.02,
        }
    }

    #[test]
    fn direction_and_tolerance() {
        // Lower is better, relative 5% of 1.0.
        assert_eq!(judge(1.0, 1.04, Metric::DMean, &t()).1, Status::Pass);
        assert_eq!(judge(1.0, 1.06, Metric::DMean, &t()).1, Status::Fail);
        assert_eq!(judge(1.0, 0.90, Metric::DMean, &t()).1, Status::Improved);
        // Higher is better.
        assert_eq!(
            judge(4.0, 3.0, Metric::TimeToDivergence, &t()).1,
            Status::Fail
        );
        assert_eq!(
            judge(4.0, 4.5, Metric::TimeToDivergence, &t()).1,
            Status::Improved
        );
        assert_eq!(
            judge(4.0, 4.1, Metric::TimeToDivergence, &t()).1,
            Status::Pass
        );
        // Rates: absolute.
        assert_eq!(
            judge(0.0, 0.02, Metric::CollisionRate, &t()).1,
            Status::Pass
        );
        assert_eq!(
            judge(0.0, 0.03, Metric::CollisionRate, &t()).1,
            Status::Fail
        );
        assert_eq!(
            judge(0.5, 0.4, Metric::CollisionRate, &t()).1,
            Status::Improved
        );
        // A zero baseline keeps a tiny band.
        assert_eq!(judge(0.0, 0.0, Metric::DMean, &t()), (0.0, Status::Pass));
        assert_eq!(judge(0.0, 1e-6, Metric::DMean, &t()).1, Status::Fail);
        // NaN.
        assert_eq!(
            judge(f64::NAN, f64::NAN, Metric::DMean, &t()),
            (0.0, Status::Pass)
        );
        assert_eq!(judge(1.0, f64::NAN, Metric::DMean, &t()).1, Status::Fail);
        assert_eq!(judge(f64::NAN, 1.0, Metric::DMean, &t()).1, Status::Fail);
    }

    #[test]
    fn tolerance_texts() {
        assert_eq!(tolerance_text(Tolerance::Relative, &t()), "rel 5%");
        assert_eq!(tolerance_text(Tolerance::Absolute, &t()), "abs 0.02");
        assert_eq!(
            tolerance_text(
                Tolerance::Relative,
                &Thresholds {
                    drift_rel: 0.125,
                    rate_abs: 0.0
                }
            ),
            "rel 12.5%"
        );
    }

    fn sample() -> Baseline {
        let mut planners = BTreeMap::new();
        planners.insert(
            "relative".to_string(),
            PlannerBaseline {
                episodes: 12,
                metrics: [
                    (Metric::DMean, Some(0.1 + 0.2)),
                    (Metric::DFinal, Some(1.0 / 3.0)),
                    (Metric::TimeToDivergence, Some(3.9)),
                    (Metric::CollisionRate, Some(0.0)),
                    (Metric::StallRate, None),
                ]
                .into_iter()
                .collect(),
            },
        );
        Baseline {
            format: BASELINE_FORMAT.into(),
            scenario: "x".into(),
            scenario_hash: "ab".into(),
            tolerances: t(),
            seeds: Some(vec![0, 1]),
            planners,
        }
    }

    #[test]
    fn baseline_round_trips_exactly_and_omits_missing_offroad() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b/x.json");
        let b = sample();
        write_baseline(&p, &b).unwrap();
        let text = std::fs::read_to_string(&p).unwrap();
        assert!(!text.contains("offroad_rate"), "{text}");
        assert!(text.contains("\n  \"format\""), "pretty: {text}");
        let back = read_baseline(&p, "x").unwrap();
        assert_eq!(back, b);
        assert_eq!(
            back.planners["relative"]
                .get(Metric::DMean)
                .unwrap()
                .to_bits(),
            (0.1f64 + 0.2).to_bits()
        );
    }

    #[test]
    fn baseline_errors_name_file_line_and_fix() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.json");
        let e = format!("{:#}", read_baseline(&p, "x").unwrap_err());
        assert!(
            e.contains("x.json") && e.contains("sim-eval check --update x"),
            "{e}"
        );

        std::fs::write(
            &p,
            "{\n  \"format\": \"sim-eval-baseline-v1\",\n  \"scenario\": ",
        )
        .unwrap();
        let e = format!("{:#}", read_baseline(&p, "x").unwrap_err());
        assert!(e.contains("x.json:3:"), "{e}");

        let mut v = serde_json::to_value(sample()).unwrap();
        v["format"] = "sim-eval-baseline-v0".into();
        std::fs::write(&p, v.to_string()).unwrap();
        let e = format!("{:#}", read_baseline(&p, "x").unwrap_err());
        assert!(
            e.contains("sim-eval-baseline-v0") && e.contains(BASELINE_FORMAT),
            "{e}"
        );

        let mut v = serde_json::to_value(sample()).unwrap();
        v["planners"]["relative"]["d_mea"] = 1.0.into();
        std::fs::write(&p, serde_json::to_string_pretty(&v).unwrap()).unwrap();
        let e = format!("{:#}", read_baseline(&p, "x").unwrap_err());
        assert!(e.contains("x.json:") && e.contains("d_mea"), "{e}");
    }

    #[test]
    fn renderers_show_rows_and_hints() {
        let o = CheckOutcome {
            rows: vec![MetricCheck {
                scenario: "s".into(),
                planner: "p|q".into(),
                metric: "d_mean".into(),
                baseline: 1.0,
                now: 2.0,
                change: 1.0,
                tolerance: "rel 5%".into(),
                status: Status::Fail,
            }],
            failed: true,
            updated: vec![],
            notes: vec!["a note".into()],
        };
        let t = render_table(&o);
        assert!(
            t.contains("d_mean")
                && t.contains("FAIL")
                && t.contains("+100.0%")
                && t.contains("note: a note"),
            "{t}"
        );
        let j: serde_json::Value = serde_json::from_str(&render_json(&o)).unwrap();
        assert_eq!(j["rows"][0]["status"], "FAIL");
        assert_eq!(j["failed"], true);
        let m = render_markdown_summary(&o);
        assert!(
            m.contains("failed") && m.contains("p\\|q") && m.contains("| `d_mean` |"),
            "{m}"
        );
    }
}
