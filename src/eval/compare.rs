//! `sim-eval compare`: every input set × encoding × loss over K training seeds, on the
//! official val split and by scene-level cross-validation, beside the constant-velocity and
//! linear-regression baselines, with paired comparisons against `relative` (same inputs and
//! loss) and, with several input sets, against the first input set (same encoding and loss).
//!
//! Statistics (the project's standard):
//! - each window's figure for a row is its mean over the seeds;
//! - a paired difference is computed per window (row − relative, seed means) and
//!   bootstrapped **by scene** (all of a scene's overlapping windows resampled together);
//! - the same mean difference is also reported seed by seed, and a difference "holds" only if
//!   its 95% interval excludes 0 and at least 4 of 5 seeds agree in sign
//!   ([`Verdict::judge`]); otherwise it is "not distinguishable on this data".

use anyhow::Result;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::data::types::{DrivingLog, NUSCENES_ATTRIBUTION};
use crate::learn::openloop::{OlMetric, WindowScore, aggregate, evaluate};
use crate::learn::train::{DataSpec, TrainSpec, train, training_windows};
use crate::observation::{InputSet, WindowOptions, build_windows};
use crate::planner::encoding::{Encoding, Loss};
use crate::planner::{ConstantVelocity, LinearRegression, Planner};
use crate::util::stats::{Verdict, cluster_bootstrap_mean_ci, mean, std};

/// Scene folds for cross-validation: scene names sorted, shuffled with a fixed seed, dealt
/// round-robin into `k` folds. Fixed across training seeds, so comparisons stay paired.
pub fn scene_folds(names: &[String], k: usize) -> Vec<Vec<String>> {
    let mut sorted = names.to_vec();
    sorted.sort();
    sorted.shuffle(&mut StdRng::seed_from_u64(0xf01d));
    let mut folds = vec![Vec::new(); k];
    for (i, n) in sorted.into_iter().enumerate() {
        folds[i % k].push(n);
    }
    for f in folds.iter_mut() {
        f.sort();
    }
    folds
}

/// What to compare.
#[derive(Clone, Debug)]
pub struct CompareOptions {
    pub base: TrainSpec,
    /// Input sets to train with (the first is the reference of the inputs comparison; the
    /// baselines read the base spec's inputs).
    pub inputs: Vec<InputSet>,
    pub encodings: Vec<Encoding>,
    pub losses: Vec<Loss>,
    /// Training seeds.
    pub seeds: Vec<u64>,
    /// Folds of the scene-level cross-validation; 0 turns it off.
    pub cv_folds: usize,
    pub bootstrap: usize,
    pub threads: usize,
    /// Data description for the report header.
    pub data_label: String,
    pub version: String,
}

/// Metrics compared pairwise (the trained loss first).
pub const PAIRED_METRICS: [Option<OlMetric>; 6] = [
    None, // the row's own trained loss
    Some(OlMetric::Ade),
    Some(OlMetric::Fde),
    Some(OlMetric::L2At1s),
    Some(OlMetric::L2At2s),
    Some(OlMetric::L2At3s),
];

/// One row of a table: mean ± std over seeds of each metric.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    pub planner: String,
    /// The trained loss (`-` for the baselines).
    pub loss: String,
    pub seeds: usize,
    pub mean: BTreeMap<OlMetric, f64>,
    pub std: BTreeMap<OlMetric, f64>,
}

/// A paired difference row − reference row on the same windows.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Paired {
    pub planner: String,
    /// The reference row (relative with the same inputs, or the same encoding with the first
    /// input set).
    pub against: String,
    /// The loss both rows were trained with (the baselines are compared against `relative`
    /// trained with it).
    pub loss: String,
    pub metric: OlMetric,
    pub windows: usize,
    pub scenes: usize,
    pub mean_diff: f64,
    /// Scene-bootstrap 95% interval.
    pub ci95: [f64; 2],
    /// mean_diff relative to relative's mean, %.
    pub change_pct: f64,
    pub change_pct_ci95: [f64; 2],
    /// The mean difference seed by seed.
    pub per_seed: Vec<f64>,
    pub verdict: Verdict,
}

/// One test set: the official val split, or all scenes by cross-validation.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct SplitReport {
    pub windows: usize,
    pub scenes: usize,
    pub rows: Vec<Row>,
    pub paired: Vec<Paired>,
}

/// The whole comparison, as written to `reports/open-loop.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CompareReport {
    pub attribution: String,
    pub data: String,
    pub seeds: Vec<u64>,
    pub spec: TrainSpec,
    pub inputs: Vec<InputSet>,
    pub val: SplitReport,
    pub cv_folds: Vec<Vec<String>>,
    pub cv: Option<SplitReport>,
}

/// Train/test parts of a test set: the val split, or one per fold.
type Parts = Vec<(Vec<DrivingLog>, Vec<DrivingLog>)>;

/// Window scores of one row on a test set, per seed (folds concatenated in fold order).
type SeedScores = Vec<Vec<WindowScore>>;

/// Test windows carry every group any row reads (each row reads only its own).
fn eval_opts(o: &CompareOptions) -> WindowOptions {
    let mut w = WindowOptions {
        agent_vehicles: false,
        ..o.base.window_options()
    };
    w.spec.inputs = o.inputs.iter().fold(o.base.inputs, |u, s| u.union(*s));
    w
}

/// One learned configuration of the comparison.
type Variant = (InputSet, Encoding, Loss);

impl CompareOptions {
    /// The table name of a learned row.
    fn row_name(&self, (inputs, e, _): Variant) -> String {
        if self.inputs.len() > 1 {
            format!("{e} [{inputs}]")
        } else {
            e.name().to_string()
        }
    }
}

/// Train every (inputs, encoding, loss, seed, part) of `parts` on the worker threads and
/// score it.
fn learned_scores(
    o: &CompareOptions,
    parts: &Parts,
    bar: &indicatif::ProgressBar,
) -> Result<BTreeMap<Variant, SeedScores>> {
    let mut jobs = Vec::new();
    for &inputs in &o.inputs {
        for &e in &o.encodings {
            for &l in &o.losses {
                for &seed in &o.seeds {
                    for part in 0..parts.len() {
                        jobs.push(((inputs, e, l), seed, part));
                    }
                }
            }
        }
    }
    let windows: Vec<_> = parts
        .iter()
        .map(|(_, te)| build_windows(te, &eval_opts(o)))
        .collect::<Result<_>>()?;
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<Vec<WindowScore>>>>> =
        Mutex::new((0..jobs.len()).map(|_| None).collect());
    std::thread::scope(|scope| {
        for _ in 0..o.threads.max(1) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= jobs.len() {
                        break;
                    }
                    let ((inputs, encoding, loss), seed, part) = jobs[i];
                    let (tr, te) = &parts[part];
                    let r = (|| {
                        let spec = TrainSpec {
                            inputs,
                            encoding,
                            loss,
                            seed,
                            ..o.base.clone()
                        };
                        let data = DataSpec {
                            version: o.version.clone(),
                            train_scenes: tr.iter().map(|l| l.name.clone()).collect(),
                            val_scenes: te.iter().map(|l| l.name.clone()).collect(),
                        };
                        let trained = train(&spec, tr, data, Some(bar))?;
                        Ok(evaluate(&trained.planner, &windows[part], te))
                    })();
                    results.lock().expect("no worker panics holding the lock")[i] = Some(r);
                }
            });
        }
    });
    let mut out: BTreeMap<Variant, SeedScores> = BTreeMap::new();
    for (&(variant, seed, part), r) in jobs
        .iter()
        .zip(results.into_inner().expect("workers finished"))
    {
        let scores = r.expect("every job ran")?;
        let per_seed = out.entry(variant).or_default();
        let k = o
            .seeds
            .iter()
            .position(|s| *s == seed)
            .expect("a listed seed");
        if per_seed.len() <= k {
            per_seed.resize(k + 1, Vec::new());
        }
        debug_assert!(part == 0 || !per_seed[k].is_empty());
        per_seed[k].extend(scores);
    }
    Ok(out)
}

/// The two baselines' scores on every part (fitted on its training logs).
fn baseline_scores(o: &CompareOptions, parts: &Parts) -> Result<[Vec<WindowScore>; 2]> {
    let mut cv = Vec::new();
    let mut lr = Vec::new();
    for (tr, te) in parts {
        let windows = build_windows(te, &eval_opts(o))?;
        let (fit, norm) = training_windows(&o.base, tr)?;
        let linear = LinearRegression::fit(&fit, &norm)?;
        let constant = ConstantVelocity {
            frame: o.base.frame,
        };
        cv.extend(evaluate(&constant as &dyn Planner, &windows, te));
        lr.extend(evaluate(&linear, &windows, te));
    }
    Ok([cv, lr])
}

/// Mean ± std over seeds of every table metric.
fn row(planner: &str, loss: &str, per_seed: &SeedScores) -> Row {
    let aggs: Vec<_> = per_seed.iter().map(|s| aggregate(s)).collect();
    let mut r = Row {
        planner: planner.into(),
        loss: loss.into(),
        seeds: aggs.len(),
        mean: BTreeMap::new(),
        std: BTreeMap::new(),
    };
    for m in OlMetric::TABLE {
        let v: Vec<f64> = aggs.iter().map(|a| m.of_aggregate(a)).collect();
        r.mean.insert(m, mean(&v));
        r.std.insert(m, std(&v));
    }
    r
}

/// Each window's value of `m`, averaged over the seeds.
fn window_means(per_seed: &SeedScores, m: OlMetric) -> Vec<f64> {
    let n = per_seed.first().map_or(0, Vec::len);
    (0..n)
        .map(|w| {
            let v: Vec<f64> = per_seed.iter().filter_map(|s| m.of_window(&s[w])).collect();
            mean(&v)
        })
        .collect()
}

/// The paired comparison of `row` (per seed) against relative (per seed) for `m`.
fn paired(
    o: &CompareOptions,
    planner: &str,
    against: &str,
    loss: Loss,
    m: OlMetric,
    row: &SeedScores,
    rel: &SeedScores,
) -> Paired {
    let (a, b) = (window_means(row, m), window_means(rel, m));
    let diffs: Vec<f64> = a.iter().zip(&b).map(|(x, y)| x - y).collect();
    let scenes: Vec<&str> = rel[0].iter().map(|w| w.scene.as_str()).collect();
    let (md, lo, hi) = cluster_bootstrap_mean_ci(&diffs, &scenes, o.bootstrap, 0xb007, 0.95);
    let seed_mean =
        |s: &Vec<WindowScore>| mean(&s.iter().filter_map(|w| m.of_window(w)).collect::<Vec<_>>());
    let per_seed: Vec<f64> = if row.len() == rel.len() {
        row.iter()
            .zip(rel)
            .map(|(x, y)| seed_mean(x) - seed_mean(y))
            .collect()
    } else {
        // A deterministic baseline against each seed of relative.
        rel.iter()
            .map(|y| seed_mean(&row[0]) - seed_mean(y))
            .collect()
    };
    let base = mean(&b);
    let mut distinct = scenes.clone();
    distinct.sort_unstable();
    distinct.dedup();
    Paired {
        planner: planner.into(),
        against: against.into(),
        loss: loss.name().into(),
        metric: m,
        windows: diffs.len(),
        scenes: distinct.len(),
        mean_diff: md,
        ci95: [lo, hi],
        change_pct: 100.0 * md / base,
        change_pct_ci95: [100.0 * lo / base, 100.0 * hi / base],
        verdict: Verdict::judge([lo, hi], &per_seed),
        per_seed,
    }
}

/// Rows and paired differences of one test set.
fn split_report(
    o: &CompareOptions,
    parts: &Parts,
    bar: &indicatif::ProgressBar,
) -> Result<SplitReport> {
    let learned = learned_scores(o, parts, bar)?;
    let [cv, lr] = baseline_scores(o, parts)?;
    let mut rows = Vec::new();
    let mut pairs = Vec::new();
    let mut push_pairs =
        |name: &str, against: &str, l: Loss, row: &SeedScores, rel: &SeedScores| {
            for m in PAIRED_METRICS {
                let m = m.unwrap_or(OlMetric::loss(l));
                pairs.push(paired(o, name, against, l, m, row, rel));
            }
        };
    let baselines = [
        ("constant-velocity", vec![cv.clone()]),
        ("linear-regression", vec![lr.clone()]),
    ];
    for &l in &o.losses {
        for (k, &inputs) in o.inputs.iter().enumerate() {
            for &e in &o.encodings {
                let v = (inputs, e, l);
                rows.push(row(&o.row_name(v), l.name(), &learned[&v]));
            }
            let rel_v = (inputs, Encoding::Relative, l);
            let Some(rel) = learned.get(&rel_v) else {
                continue;
            };
            let rel_name = o.row_name(rel_v);
            for &e in o.encodings.iter().filter(|e| **e != Encoding::Relative) {
                let v = (inputs, e, l);
                push_pairs(&o.row_name(v), &rel_name, l, &learned[&v], rel);
            }
            // The baselines against relative with the first (reference) input set.
            if k == 0 {
                for (name, scores) in &baselines {
                    push_pairs(name, &rel_name, l, scores, rel);
                }
            }
        }
        // Each input set against the first, encoding by encoding.
        for &inputs in o.inputs.iter().skip(1) {
            for &e in &o.encodings {
                let (v, r) = ((inputs, e, l), (o.inputs[0], e, l));
                push_pairs(
                    &o.row_name(v),
                    &o.row_name(r),
                    l,
                    &learned[&v],
                    &learned[&r],
                );
            }
        }
    }
    rows.push(row("constant-velocity", "-", &vec![cv.clone()]));
    rows.push(row("linear-regression", "-", &vec![lr]));
    let mut scenes: Vec<&str> = cv.iter().map(|w| w.scene.as_str()).collect();
    scenes.sort_unstable();
    scenes.dedup();
    Ok(SplitReport {
        windows: cv.len(),
        scenes: scenes.len(),
        rows,
        paired: pairs,
    })
}

/// Run the comparison. `train_logs`/`val_logs` are the official splits; CV uses both.
pub fn run_compare(
    opts: &CompareOptions,
    train_logs: &[DrivingLog],
    val_logs: &[DrivingLog],
) -> Result<CompareReport> {
    let all: Vec<DrivingLog> = train_logs.iter().chain(val_logs).cloned().collect();
    let names: Vec<String> = all.iter().map(|l| l.name.clone()).collect();
    let folds = if opts.cv_folds > 0 {
        scene_folds(&names, opts.cv_folds)
    } else {
        Vec::new()
    };
    let trainings = opts.inputs.len()
        * opts.encodings.len()
        * opts.losses.len()
        * opts.seeds.len()
        * (1 + folds.len());
    let bar = crate::util::progress::bar(
        (trainings * opts.base.epochs) as u64,
        "compare",
        "epochs",
        true,
    );
    let val = split_report(opts, &vec![(train_logs.to_vec(), val_logs.to_vec())], &bar)?;
    let cv = if folds.is_empty() {
        None
    } else {
        let parts: Parts = folds
            .iter()
            .map(|f| {
                let (te, tr): (Vec<DrivingLog>, Vec<DrivingLog>) =
                    all.iter().cloned().partition(|l| f.contains(&l.name));
                (tr, te)
            })
            .collect();
        Some(split_report(opts, &parts, &bar)?)
    };
    bar.finish_and_clear();
    Ok(CompareReport {
        attribution: NUSCENES_ATTRIBUTION.into(),
        data: opts.data_label.clone(),
        seeds: opts.seeds.clone(),
        spec: opts.base.clone(),
        inputs: opts.inputs.clone(),
        val,
        cv_folds: folds,
        cv,
    })
}

fn table(out: &mut String, rows: &[Row]) {
    let _ = writeln!(
        out,
        "| planner | loss | seeds | L1 loss | L2 loss | ADE | FDE | L2@1s | L2@2s | L2@3s | L2@3s (UniAD) | col@3s % |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let cell = |m: OlMetric| {
            let (mu, sd) = (r.mean[&m], r.std[&m]);
            if sd > 0.0 {
                format!("{mu:.3} ± {sd:.3}")
            } else {
                format!("{mu:.3}")
            }
        };
        let cells: Vec<String> = OlMetric::TABLE.iter().map(|m| cell(*m)).collect();
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} |",
            r.planner,
            r.loss,
            if r.loss == "-" {
                "-".to_string()
            } else {
                r.seeds.to_string()
            },
            cells.join(" | ")
        );
    }
}

fn paired_table(out: &mut String, rows: &[Paired]) {
    let _ = writeln!(
        out,
        "| row | vs | trained loss | metric | windows / scenes | mean diff | scene-bootstrap 95% CI | change | 95% CI | per-seed diffs | verdict |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|");
    for p in rows {
        let seeds: Vec<String> = p.per_seed.iter().map(|v| format!("{v:+.3}")).collect();
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} / {} | {:+.4} | [{:+.4}, {:+.4}] | {:+.1}% | [{:+.1}%, {:+.1}%] | {} | {} |",
            p.planner,
            p.against,
            p.loss,
            p.metric.name(),
            p.windows,
            p.scenes,
            p.mean_diff,
            p.ci95[0],
            p.ci95[1],
            p.change_pct,
            p.change_pct_ci95[0],
            p.change_pct_ci95[1],
            seeds.join(" "),
            p.verdict.as_str()
        );
    }
}

/// The paper's claim (15% lower loss than relative) against the paired results.
pub fn claim_verdict(paired: &[Paired]) -> String {
    let mut out = String::new();
    for p in paired.iter().filter(|p| {
        p.planner.split(' ').next() == Some("residual-chain")
            && p.against.starts_with("relative")
            && matches!(p.metric, OlMetric::LossL1 | OlMetric::LossL2)
    }) {
        let claim = if p.verdict == Verdict::HoldsLower && p.change_pct_ci95[1] <= -15.0 {
            "the claim holds: 15% or more lower, with 95% confidence and the seeds agreeing"
        } else if p.verdict == Verdict::HoldsLower {
            "lower, but by less than the claimed 15%"
        } else if p.verdict == Verdict::HoldsHigher {
            "the claim does not hold: the loss is higher than relative's"
        } else {
            "the claim does not hold: residual-chain and relative are not distinguishable on this data"
        };
        let seeds: Vec<String> = p.per_seed.iter().map(|v| format!("{v:+.4}")).collect();
        let _ = writeln!(
            out,
            "- {} loss: {} vs {} {:+.1}% (scene-bootstrap 95% CI [{:+.1}%, {:+.1}%]; {} windows from {} scenes; per-seed differences {}). The paper claims −15%: {claim}.",
            p.loss.to_uppercase(),
            p.planner,
            p.against,
            p.change_pct,
            p.change_pct_ci95[0],
            p.change_pct_ci95[1],
            p.windows,
            p.scenes,
            seeds.join(", ")
        );
    }
    out
}

fn split_section(out: &mut String, title: &str, s: &SplitReport) {
    let _ = writeln!(
        out,
        "\n## {title} ({} windows from {} scenes)\n",
        s.windows, s.scenes
    );
    table(out, &s.rows);
    let _ = writeln!(out, "\nPaired differences on the same windows:\n");
    paired_table(out, &s.paired);
}

/// The Markdown report (`reports/open-loop.md`).
pub fn render_markdown(r: &CompareReport, command: &str) -> String {
    let mut out = String::new();
    let s = &r.spec;
    let _ = writeln!(out, "# Open-loop comparison of target encodings\n");
    let _ = writeln!(out, "Data: {}. Attribution: {}.\n", r.data, r.attribution);
    let _ = writeln!(
        out,
        "This is nuScenes **mini** (10 scenes): the numbers are not comparable with tables on the full val split. Produced by `{command}`.\n"
    );
    let _ = writeln!(
        out,
        "Training: MLP {:?} ReLU, AdamW lr {} weight decay {}, batch {}, {} epochs, frame {:?}, stride {}, mirror augmentation {}, agent vehicles {}, early stopping {:?}; seeds {:?} (tables: mean ± std over seeds). Inputs {} (docs/inputs.md; causal kinematics, backward differences); the baselines read {}.\n",
        s.hidden,
        s.lr,
        s.weight_decay,
        s.batch_size,
        s.epochs,
        s.frame,
        s.stride_s.map_or("keyframes".into(), |v| format!("{v} s")),
        s.augment_mirror,
        s.agents_vehicles,
        s.early_stopping,
        r.seeds,
        r.inputs
            .iter()
            .map(|i| format!("[{i}]"))
            .collect::<Vec<_>>()
            .join(", "),
        s.inputs
    );
    let _ = writeln!(
        out,
        "Statistics: each window's figure is its mean over the seeds; paired differences are bootstrapped by scene (a scene's overlapping windows are resampled together); a difference holds only if its 95% interval excludes 0 and at least 4 of 5 seeds agree in sign.\n"
    );
    let _ = writeln!(out, "## The paper's claim\n");
    let source = r.cv.as_ref().unwrap_or(&r.val);
    let _ = writeln!(out, "{}", claim_verdict(&source.paired));
    split_section(&mut out, "Official mini_val", &r.val);
    if let Some(cv) = &r.cv {
        let folds: Vec<String> = r.cv_folds.iter().map(|f| f.join(" + ")).collect();
        split_section(&mut out, "5-fold cross-validation by scene", cv);
        let _ = writeln!(out, "\nFolds: {}.", folds.join("; "));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn folds_partition_the_scenes() {
        let names: Vec<String> = (0..10).map(|i| format!("scene-{i:04}")).collect();
        let f = scene_folds(&names, 5);
        assert_eq!(f.len(), 5);
        let mut all: Vec<String> = f.iter().flatten().cloned().collect();
        all.sort();
        assert_eq!(all, names);
        assert!(f.iter().all(|x| x.len() == 2));
        assert_eq!(f, scene_folds(&names, 5));
    }
}
