//! `sim-eval compare`: every encoding × loss over K seeds, on the official val split and by
//! scene-level cross-validation, with paired bootstrap comparisons against `relative`.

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
use crate::learn::openloop::{OpenLoopMetrics, WindowScore, aggregate, evaluate, window_metric};
use crate::learn::train::{DataSpec, TrainSpec, train, training_windows};
use crate::observation::{WindowOptions, build_windows};
use crate::planner::encoding::{Encoding, Loss};
use crate::planner::{ConstantVelocity, LinearRegression};
use crate::util::stats::{bootstrap_mean_ci, mean, std};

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
    pub encodings: Vec<Encoding>,
    pub losses: Vec<Loss>,
    pub seeds: usize,
    /// Folds of the scene-level cross-validation; 0 turns it off.
    pub cv_folds: usize,
    pub bootstrap: usize,
    pub threads: usize,
    /// Data description for the report header.
    pub data_label: String,
    pub version: String,
}

/// Test set of one job.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum Split {
    Val,
    Fold(usize),
}

#[derive(Clone, Debug)]
struct Job {
    split: Split,
    encoding: Encoding,
    loss: Loss,
    seed: u64,
}

/// Mean ± std over seeds of each headline metric, per (encoding, loss).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Row {
    pub planner: String,
    pub loss: String,
    pub mean: BTreeMap<String, f64>,
    pub std: BTreeMap<String, f64>,
    /// Change of the mean relative to `relative` with the same loss, %.
    pub change_vs_relative_pct: BTreeMap<String, f64>,
}

/// A paired difference e − relative on the same windows, pooled over seeds (and folds).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Paired {
    pub encoding: String,
    pub loss: String,
    pub metric: String,
    pub n_pairs: usize,
    pub mean_diff: f64,
    pub ci95: [f64; 2],
    /// mean_diff relative to relative's mean, %.
    pub change_pct: f64,
    pub change_pct_ci95: [f64; 2],
}

/// The whole comparison, as written to `reports/open-loop.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct CompareReport {
    pub attribution: String,
    pub data: String,
    pub seeds: usize,
    pub spec: TrainSpec,
    pub val_rows: Vec<Row>,
    pub val_paired: Vec<Paired>,
    pub cv_folds: Vec<Vec<String>>,
    pub cv_rows: Vec<Row>,
    pub cv_paired: Vec<Paired>,
    pub val_windows: usize,
    pub cv_windows: usize,
}

/// Metrics shown in tables.
pub const TABLE_METRICS: [&str; 9] = [
    "loss_l1",
    "loss_l2",
    "ade",
    "fde",
    "l2_1s",
    "l2_2s",
    "l2_3s",
    "l2_uniad_3s",
    "col_3s",
];
/// Metrics compared pairwise.
pub const PAIRED_METRICS: [&str; 3] = ["loss", "ade", "fde"];

fn paired_metric_name(metric: &str, loss: Loss) -> &str {
    if metric == "loss" {
        match loss {
            Loss::L1 => "loss_l1",
            Loss::L2 => "loss_l2",
        }
    } else {
        metric
    }
}

/// Run the comparison. `train_logs`/`val_logs` are the official splits; CV uses both.
pub fn run_compare(
    opts: &CompareOptions,
    train_logs: &[DrivingLog],
    val_logs: &[DrivingLog],
) -> Result<CompareReport> {
    let all_logs: Vec<DrivingLog> = train_logs.iter().chain(val_logs).cloned().collect();
    let names: Vec<String> = all_logs.iter().map(|l| l.name.clone()).collect();
    let folds = if opts.cv_folds > 0 {
        scene_folds(&names, opts.cv_folds)
    } else {
        Vec::new()
    };
    let mut jobs = Vec::new();
    let splits: Vec<Split> = std::iter::once(Split::Val)
        .chain((0..folds.len()).map(Split::Fold))
        .collect();
    for split in &splits {
        for &encoding in &opts.encodings {
            for &loss in &opts.losses {
                for s in 0..opts.seeds {
                    jobs.push(Job {
                        split: split.clone(),
                        encoding,
                        loss,
                        seed: opts.base.seed + s as u64,
                    });
                }
            }
        }
    }
    let subset = |names: &[String], keep: bool| -> Vec<DrivingLog> {
        all_logs
            .iter()
            .filter(|l| names.contains(&l.name) == keep)
            .cloned()
            .collect()
    };
    let val_names: Vec<String> = val_logs.iter().map(|l| l.name.clone()).collect();
    let split_data = |split: &Split| -> (Vec<DrivingLog>, Vec<DrivingLog>) {
        match split {
            Split::Val => (subset(&val_names, false), subset(&val_names, true)),
            Split::Fold(f) => (subset(&folds[*f], false), subset(&folds[*f], true)),
        }
    };
    let bar = crate::util::progress::bar(
        jobs.len() as u64 * opts.base.epochs as u64,
        "compare",
        "epochs",
        true,
    );
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<Option<Result<Vec<WindowScore>>>>> =
        Mutex::new((0..jobs.len()).map(|_| None).collect());
    let eval_opts = WindowOptions {
        agent_vehicles: false,
        ..opts.base.window_options()
    };
    std::thread::scope(|scope| {
        for _ in 0..opts.threads.max(1) {
            scope.spawn(|| {
                loop {
                    let i = next.fetch_add(1, Ordering::SeqCst);
                    if i >= jobs.len() {
                        break;
                    }
                    let job = &jobs[i];
                    let r = (|| {
                        let (tr, te) = split_data(&job.split);
                        let spec = TrainSpec {
                            encoding: job.encoding,
                            loss: job.loss,
                            seed: job.seed,
                            ..opts.base.clone()
                        };
                        let data = DataSpec {
                            version: opts.version.clone(),
                            train_scenes: tr.iter().map(|l| l.name.clone()).collect(),
                            val_scenes: te.iter().map(|l| l.name.clone()).collect(),
                        };
                        let trained = train(&spec, &tr, data, Some(&bar))?;
                        let windows = build_windows(&te, &eval_opts)?;
                        Ok(evaluate(&trained.planner, &windows, &te))
                    })();
                    results
                        .lock()
                        .expect("no worker panics while holding the lock")[i] = Some(r);
                }
            });
        }
    });
    bar.finish_and_clear();
    let mut scores: Vec<Vec<WindowScore>> = Vec::new();
    for r in results.into_inner().expect("workers finished") {
        scores.push(r.expect("every job ran")?);
    }
    // Baselines: deterministic, one run per split.
    let mut baseline_scores: BTreeMap<(Split, &str), Vec<WindowScore>> = BTreeMap::new();
    for split in &splits {
        let (tr, te) = split_data(split);
        let windows = build_windows(&te, &eval_opts)?;
        let (fit, norm) = training_windows(&opts.base, &tr)?;
        let lr = LinearRegression::fit(&fit, &norm)?;
        baseline_scores.insert(
            (split.clone(), "constant-velocity"),
            evaluate(
                &ConstantVelocity {
                    frame: opts.base.frame,
                },
                &windows,
                &te,
            ),
        );
        baseline_scores.insert(
            (split.clone(), "linear-regression"),
            evaluate(&lr, &windows, &te),
        );
    }

    // Group job scores: key (is_val, encoding, loss, seed) → pooled window scores (CV folds concatenated).
    let mut grouped: BTreeMap<(bool, Encoding, Loss, u64), Vec<WindowScore>> = BTreeMap::new();
    for (job, s) in jobs.iter().zip(scores) {
        grouped
            .entry((job.split == Split::Val, job.encoding, job.loss, job.seed))
            .or_default()
            .extend(s);
    }
    let mut report = CompareReport {
        attribution: NUSCENES_ATTRIBUTION.into(),
        data: opts.data_label.clone(),
        seeds: opts.seeds,
        spec: opts.base.clone(),
        val_rows: Vec::new(),
        val_paired: Vec::new(),
        cv_folds: folds.clone(),
        cv_rows: Vec::new(),
        cv_paired: Vec::new(),
        val_windows: 0,
        cv_windows: 0,
    };
    for is_val in [true, false] {
        if !is_val && folds.is_empty() {
            continue;
        }
        let mut rows = Vec::new();
        let mut paired = Vec::new();
        let metrics_of = |e: Encoding, l: Loss| -> Vec<OpenLoopMetrics> {
            (0..opts.seeds)
                .filter_map(|s| grouped.get(&(is_val, e, l, opts.base.seed + s as u64)))
                .map(|w| aggregate(w))
                .collect()
        };
        for &l in &opts.losses {
            let rel = metrics_of(Encoding::Relative, l);
            for &e in &opts.encodings {
                let ms = metrics_of(e, l);
                let mut row = Row {
                    planner: e.name().into(),
                    loss: l.name().into(),
                    mean: BTreeMap::new(),
                    std: BTreeMap::new(),
                    change_vs_relative_pct: BTreeMap::new(),
                };
                for name in TABLE_METRICS {
                    let v: Vec<f64> = ms.iter().filter_map(|m| m.get(name)).collect();
                    row.mean.insert(name.into(), mean(&v));
                    row.std.insert(name.into(), std(&v));
                    let r: Vec<f64> = rel.iter().filter_map(|m| m.get(name)).collect();
                    if !r.is_empty() && mean(&r) != 0.0 {
                        row.change_vs_relative_pct
                            .insert(name.into(), 100.0 * (mean(&v) - mean(&r)) / mean(&r));
                    }
                }
                rows.push(row);
                if e == Encoding::Relative || !opts.encodings.contains(&Encoding::Relative) {
                    continue;
                }
                for metric in PAIRED_METRICS {
                    let name = paired_metric_name(metric, l);
                    let mut diffs = Vec::new();
                    let mut base = Vec::new();
                    for s in 0..opts.seeds {
                        let seed = opts.base.seed + s as u64;
                        let (Some(a), Some(b)) = (
                            grouped.get(&(is_val, e, l, seed)),
                            grouped.get(&(is_val, Encoding::Relative, l, seed)),
                        ) else {
                            continue;
                        };
                        for (x, y) in a.iter().zip(b) {
                            debug_assert_eq!((x.t0_us, &x.scene), (y.t0_us, &y.scene));
                            let (vx, vy) = (
                                window_metric(x, name).unwrap_or(0.0),
                                window_metric(y, name).unwrap_or(0.0),
                            );
                            diffs.push(vx - vy);
                            base.push(vy);
                        }
                    }
                    let (md, lo, hi) = bootstrap_mean_ci(&diffs, opts.bootstrap, 0xb007, 0.95);
                    let bm = mean(&base);
                    paired.push(Paired {
                        encoding: e.name().into(),
                        loss: l.name().into(),
                        metric: name.into(),
                        n_pairs: diffs.len(),
                        mean_diff: md,
                        ci95: [lo, hi],
                        change_pct: 100.0 * md / bm,
                        change_pct_ci95: [100.0 * lo / bm, 100.0 * hi / bm],
                    });
                }
            }
        }
        for planner in ["constant-velocity", "linear-regression"] {
            let pooled: Vec<WindowScore> = baseline_scores
                .iter()
                .filter(|((split, p), _)| *p == planner && ((*split == Split::Val) == is_val))
                .flat_map(|(_, s)| s.clone())
                .collect();
            let m = aggregate(&pooled);
            let mut row = Row {
                planner: planner.into(),
                loss: "-".into(),
                mean: BTreeMap::new(),
                std: BTreeMap::new(),
                change_vs_relative_pct: BTreeMap::new(),
            };
            for name in TABLE_METRICS {
                row.mean
                    .insert(name.into(), m.get(name).unwrap_or(f64::NAN));
                row.std.insert(name.into(), 0.0);
            }
            rows.push(row);
            if is_val {
                report.val_windows = pooled.len();
            } else {
                report.cv_windows = pooled.len();
            }
        }
        if is_val {
            report.val_rows = rows;
            report.val_paired = paired;
        } else {
            report.cv_rows = rows;
            report.cv_paired = paired;
        }
    }
    Ok(report)
}

fn table(out: &mut String, rows: &[Row]) {
    let _ = writeln!(
        out,
        "| planner | loss | L1 loss | L2 loss | ADE | FDE | L2@1s | L2@2s | L2@3s | L2@3s (UniAD) | col@3s % | Δ loss vs relative |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|---|---|---|---|");
    for r in rows {
        let cell = |m: &str| {
            let (mu, sd) = (r.mean[m], r.std[m]);
            if sd > 0.0 {
                format!("{mu:.3} ± {sd:.3}")
            } else {
                format!("{mu:.3}")
            }
        };
        let own = match r.loss.as_str() {
            "l1" => "loss_l1",
            "l2" => "loss_l2",
            _ => "",
        };
        let change = r
            .change_vs_relative_pct
            .get(own)
            .map_or("-".to_string(), |c| format!("{c:+.1}%"));
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} | {} |",
            r.planner,
            r.loss,
            cell("loss_l1"),
            cell("loss_l2"),
            cell("ade"),
            cell("fde"),
            cell("l2_1s"),
            cell("l2_2s"),
            cell("l2_3s"),
            cell("l2_uniad_3s"),
            cell("col_3s"),
            change
        );
    }
}

fn paired_table(out: &mut String, rows: &[Paired]) {
    let _ = writeln!(
        out,
        "| encoding | trained loss | metric | pairs | mean diff (m or loss units) | 95% CI | change vs relative | 95% CI |"
    );
    let _ = writeln!(out, "|---|---|---|---|---|---|---|---|");
    for p in rows {
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {:+.4} | [{:+.4}, {:+.4}] | {:+.1}% | [{:+.1}%, {:+.1}%] |",
            p.encoding,
            p.loss,
            p.metric,
            p.n_pairs,
            p.mean_diff,
            p.ci95[0],
            p.ci95[1],
            p.change_pct,
            p.change_pct_ci95[0],
            p.change_pct_ci95[1]
        );
    }
}

/// Verdict on the paper's claim (15 % lower loss than relative) from paired CV results.
pub fn claim_verdict(paired: &[Paired]) -> String {
    let mut out = String::new();
    for p in paired
        .iter()
        .filter(|p| p.encoding == "residual-chain" && p.metric.starts_with("loss_"))
    {
        let verdict = if p.change_pct_ci95[1] <= -15.0 {
            "holds: the whole 95% interval is at or below −15%"
        } else if p.change_pct_ci95[1] < 0.0 {
            "partly holds: the loss is lower with 95% confidence, but by less than the claimed 15%"
        } else if p.change_pct_ci95[0] > 0.0 {
            "does not hold: the loss is higher than relative's, with 95% confidence"
        } else {
            "does not hold: the difference from relative is within noise (the 95% interval contains 0)"
        };
        let _ = writeln!(
            out,
            "- {} loss: residual-chain vs relative {:+.1}% (95% CI [{:+.1}%, {:+.1}%], {} paired windows). The paper claims −15%. Verdict: {verdict}.",
            p.loss.to_uppercase(),
            p.change_pct,
            p.change_pct_ci95[0],
            p.change_pct_ci95[1],
            p.n_pairs
        );
    }
    out
}

/// The Markdown report (`reports/open-loop.md`).
pub fn render_markdown(r: &CompareReport, command: &str) -> String {
    let mut out = String::new();
    let s = &r.spec;
    let _ = writeln!(out, "# Open-loop comparison of target encodings\n");
    let _ = writeln!(out, "Data: {}. Attribution: {}.\n", r.data, r.attribution);
    let _ = writeln!(
        out,
        "This is nuScenes **mini**: 8 train scenes and 2 val scenes ({} val windows). The numbers are not comparable with tables on the full nuScenes val split.\n",
        r.val_windows
    );
    let _ = writeln!(out, "Produced by `{command}`.\n");
    let _ = writeln!(
        out,
        "Training: MLP {:?} ReLU, AdamW lr {} weight decay {}, batch {}, {} epochs, frame {:?}, stride {}, mirror augmentation {}, agent vehicles {}, early stopping {:?}; {} seeds (mean ± std over seeds).\n",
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
        r.seeds
    );
    let _ = writeln!(out, "## The paper's claim\n");
    let _ = writeln!(
        out,
        "Zhou et al. claim residual-chain training gives about 15% lower loss than plain relative coordinates. Measured here (5-fold scene cross-validation, paired on the same windows, bootstrap over windows pooled over seeds and folds):\n"
    );
    let verdict = claim_verdict(if r.cv_paired.is_empty() {
        &r.val_paired
    } else {
        &r.cv_paired
    });
    let _ = writeln!(out, "{verdict}");
    let _ = writeln!(out, "## Official mini_val ({} windows)\n", r.val_windows);
    let _ = writeln!(
        out,
        "L2 in metres; L2@T is the ST-P3/AD-MLP/VAD convention (mean over steps up to T), L2@3s (UniAD) the error at 3 s. Losses are on recovered positions (Eq. 1 and Eq. 2). Δ loss is the change of the row's own trained loss vs `relative` with the same loss.\n"
    );
    table(&mut out, &r.val_rows);
    let _ = writeln!(out, "\nPaired differences vs `relative` on mini_val:\n");
    paired_table(&mut out, &r.val_paired);
    if !r.cv_rows.is_empty() {
        let _ = writeln!(
            out,
            "\n## 5-fold cross-validation by scene ({} windows over all 10 scenes)\n",
            r.cv_windows
        );
        let folds: Vec<String> = r.cv_folds.iter().map(|f| f.join(" + ")).collect();
        let _ = writeln!(out, "Folds: {}.\n", folds.join("; "));
        table(&mut out, &r.cv_rows);
        let _ = writeln!(
            out,
            "\nPaired differences vs `relative`, pooled over seeds and folds:\n"
        );
        paired_table(&mut out, &r.cv_paired);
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
