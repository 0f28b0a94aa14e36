//! `sim-eval compare`: every input set × encoding × loss over K training seeds, on the
//! official val split and by scene-level cross-validation, beside the constant-velocity and
//! linear-regression baselines, with paired comparisons against `relative` (same inputs and
//! loss) and, with several input sets, against the first input set (same encoding and loss).
//!
//! Statistics (the project's standard, docs/metrics.md):
//! - a paired difference is computed per window and seed (row − reference), averaged into
//!   seed × cluster cells (clusters: folds in cross-validation, whose scenes share one
//!   network per seed; scenes on the val split), and tested with the two-way random-effects
//!   t-interval ([`pair_test`]), which carries both the scene and the training-seed noise;
//! - the primary family is each encoding against `relative` on the loss it was trained
//!   with (the paper's claim), Holm-adjusted; every other comparison is exploratory;
//! - a difference holds only with 6 scenes or more, p < 0.05 and at least 4 of 5 seeds
//!   agreeing in sign ([`Verdict::of_test`]); the val split's 2 mini scenes give none;
//! - with replicate seeds, every comparison is re-run on them and says whether it
//!   replicated.

use anyhow::{Context, Result, bail};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::fmt::Write as _;

use crate::data::types::{DrivingLog, NUSCENES_ATTRIBUTION};
use crate::learn::openloop::{OlMetric, WindowScore, aggregate, evaluate};
use crate::learn::train::{DataSpec, TrainSpec, train, training_windows};
use crate::observation::{InputSet, WindowOptions, build_windows};
use crate::output::report::{Family, seeds_text};
use crate::planner::encoding::{Encoding, Loss};
use crate::planner::{ConstantVelocity, LinearRegression, Planner};
use crate::util::stats::{PairTest, Verdict, decide_family, mean, pair_test, std};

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
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CompareOptions {
    pub base: TrainSpec,
    /// Input sets to train with (the first is the reference of the inputs comparison; the
    /// baselines read the base spec's inputs).
    pub inputs: Vec<InputSet>,
    pub encodings: Vec<Encoding>,
    pub losses: Vec<Loss>,
    /// Training seeds.
    pub seeds: Vec<u64>,
    /// A second, disjoint seed set every learned row is re-trained with (empty: none).
    pub replicate_seeds: Vec<u64>,
    /// Folds of the scene-level cross-validation; 0 turns it off.
    pub cv_folds: usize,
    /// Does not change a number (not part of a shard set's identity).
    #[serde(skip)]
    pub threads: usize,
    /// Train only the jobs j ≡ k − 1 mod N (`--shard k/N`; see [`collect_compare`]).
    #[serde(skip, default = "all_shards")]
    pub shard: crate::eval::shard::Shard,
    /// Data description for the report header.
    pub data_label: String,
    /// The command line, for the Markdown report.
    #[serde(default)]
    pub command: String,
    pub version: String,
}

/// Metrics compared pairwise (the trained loss first). L2@3s (ST-P3's mean over the 6
/// steps) is ADE itself, so it is not tested twice.
pub const PAIRED_METRICS: [Option<OlMetric>; 5] = [
    None, // the row's own trained loss
    Some(OlMetric::Ade),
    Some(OlMetric::Fde),
    Some(OlMetric::L2At1s),
    Some(OlMetric::L2At2s),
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
    pub family: Family,
    #[serde(flatten)]
    pub test: PairTest,
    /// mean_diff relative to the reference's mean, %, and its interval.
    pub change_pct: f64,
    pub change_pct_ci95: [f64; 2],
    /// The same comparison on the replicate seeds.
    pub replication: Option<OlReplication>,
}

/// A comparison re-run on the replicate seeds.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct OlReplication {
    pub seeds: Vec<u64>,
    #[serde(flatten)]
    pub test: PairTest,
    pub change_pct: f64,
    /// Its verdict equals the first seed set's.
    pub replicated: bool,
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
    pub replicate_seeds: Vec<u64>,
    /// The verdicts' method, in words.
    pub method: String,
    /// Inputs that read what a deployed planner would not have.
    pub privileged: Vec<crate::output::report::Privileged>,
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

fn all_shards() -> crate::eval::shard::Shard {
    crate::eval::shard::Shard::ALL
}

/// The window scores of one training job: (inputs, encoding, loss), seed, part, and its
/// index in the whole comparison's job list.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobScores {
    pub job: usize,
    pub variant: Variant,
    pub seed: u64,
    pub part: usize,
    pub scores: Vec<WindowScore>,
}

/// Train this shard's (inputs, encoding, loss, seed, part) jobs of `parts` on the worker
/// threads and score them; `first` is the index of this list's first job in the whole
/// comparison.
fn learned_scores(
    o: &CompareOptions,
    seeds: &[u64],
    parts: &Parts,
    first: usize,
    bar: &indicatif::ProgressBar,
) -> Result<Vec<JobScores>> {
    let mut jobs = Vec::new();
    for &inputs in &o.inputs {
        for &e in &o.encodings {
            for &l in &o.losses {
                for &seed in seeds {
                    for part in 0..parts.len() {
                        jobs.push(((inputs, e, l), seed, part));
                    }
                }
            }
        }
    }
    let jobs: Vec<(usize, (Variant, u64, usize))> = jobs
        .into_iter()
        .enumerate()
        .map(|(k, j)| (first + k, j))
        .filter(|(k, _)| o.shard.owns(*k))
        .collect();
    let windows: Vec<_> = parts
        .iter()
        .map(|(_, te)| build_windows(te, &eval_opts(o)))
        .collect::<Result<_>>()?;
    crate::util::par::with_threads(o.threads, || {
        crate::util::par::map(&jobs, |&(job, ((inputs, encoding, loss), seed, part))| {
            let (tr, te) = &parts[part];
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
            Ok(JobScores {
                job,
                variant: (inputs, encoding, loss),
                seed,
                part,
                scores: evaluate(&trained.planner, &windows[part], te),
            })
        })
    })
}

/// Jobs this many: `learned_scores`' list for `seeds` and `parts`.
fn job_count(o: &CompareOptions, seeds: &[u64], parts: usize) -> usize {
    o.inputs.len() * o.encodings.len() * o.losses.len() * seeds.len() * parts
}

/// Per variant, per seed, the window scores of every part in part order, from the jobs of
/// one list (any order, each once).
fn assemble(mut jobs: Vec<JobScores>, seeds: &[u64]) -> BTreeMap<Variant, SeedScores> {
    jobs.sort_by_key(|j| j.job);
    let mut out: BTreeMap<Variant, SeedScores> = BTreeMap::new();
    for JobScores {
        variant,
        seed,
        part,
        scores,
        ..
    } in jobs
    {
        let per_seed = out.entry(variant).or_default();
        let k = seeds
            .iter()
            .position(|s| *s == seed)
            .expect("a listed seed");
        if per_seed.len() <= k {
            per_seed.resize(k + 1, Vec::new());
        }
        debug_assert!(part == 0 || !per_seed[k].is_empty());
        per_seed[k].extend(scores);
    }
    out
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

/// Each seed's value of `m` for every window.
fn seed_values(per_seed: &SeedScores, m: OlMetric) -> Vec<Vec<Option<f64>>> {
    per_seed
        .iter()
        .map(|s| s.iter().map(|w| m.of_window(w)).collect())
        .collect()
}

/// Where a split's windows cluster: their scene's fold in cross-validation, else the scene.
struct WindowClusters {
    clusters: Vec<String>,
    scenes: Vec<String>,
}

impl WindowClusters {
    fn new(windows: &[WindowScore], folds: &[Vec<String>]) -> Self {
        let scenes: Vec<String> = windows.iter().map(|w| w.scene.clone()).collect();
        let clusters = scenes
            .iter()
            .map(|n| match folds.iter().position(|f| f.contains(n)) {
                Some(k) => format!("fold {}", k + 1),
                None => n.clone(),
            })
            .collect();
        WindowClusters { clusters, scenes }
    }
}

/// The paired test of `row` (per seed) against `rel` (per seed) for `m`, with the change
/// in % of the reference's mean.
fn test_pair(
    c: &WindowClusters,
    m: OlMetric,
    row: &SeedScores,
    rel: &SeedScores,
    seeded: bool,
) -> (PairTest, f64, [f64; 2]) {
    let t = pair_test(
        &seed_values(row, m),
        &seed_values(rel, m),
        &c.clusters,
        &c.scenes,
        seeded,
    );
    let base = mean(
        &seed_values(rel, m)
            .iter()
            .flatten()
            .filter_map(|v| *v)
            .collect::<Vec<_>>(),
    );
    let pct = 100.0 * t.mean_diff / base;
    let ci = [100.0 * t.ci95[0] / base, 100.0 * t.ci95[1] / base];
    (t, pct, ci)
}

/// The learned scores of one seed set (main or replicate).
struct SeedSet<'a> {
    learned: &'a BTreeMap<Variant, SeedScores>,
    baselines: &'a [(&'static str, SeedScores); 2],
}

/// What one test set's comparison is computed from: this process's learned jobs (the
/// scenario's seeds, and the replicate seeds), and the baselines' scores.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitScores {
    pub learned: Vec<JobScores>,
    pub replicate: Vec<JobScores>,
    pub baselines: [Vec<WindowScore>; 2],
    /// Jobs of the whole comparison in this test set (main, replicate).
    pub jobs: [usize; 2],
}

/// Train and score this shard's jobs of one test set; `first` is its first job's index.
fn split_scores(
    o: &CompareOptions,
    parts: &Parts,
    first: usize,
    bar: &indicatif::ProgressBar,
) -> Result<SplitScores> {
    let n_main = job_count(o, &o.seeds, parts.len());
    let n_rep = job_count(o, &o.replicate_seeds, parts.len());
    Ok(SplitScores {
        learned: learned_scores(o, &o.seeds, parts, first, bar)?,
        replicate: learned_scores(o, &o.replicate_seeds, parts, first + n_main, bar)?,
        baselines: baseline_scores(o, parts)?,
        jobs: [n_main, n_rep],
    })
}

/// Rows and paired differences of one test set from all its scores; `folds` are the
/// cross-validation folds (empty for the val split).
fn split_report(o: &CompareOptions, s: SplitScores, folds: &[Vec<String>]) -> Result<SplitReport> {
    for (list, n, what) in [
        (&s.learned, s.jobs[0], "seed"),
        (&s.replicate, s.jobs[1], "replicate seed"),
    ] {
        let mut ids: Vec<usize> = list.iter().map(|j| j.job).collect();
        ids.sort_unstable();
        ids.dedup();
        if ids.len() != n || ids.len() != list.len() {
            bail!(
                "merge: the comparison's {what} jobs are incomplete or doubled ({} of {n})",
                list.len()
            );
        }
    }
    let learned = assemble(s.learned, &o.seeds);
    let replicate = if o.replicate_seeds.is_empty() {
        None
    } else {
        Some(assemble(s.replicate, &o.replicate_seeds))
    };
    let [cv, lr] = s.baselines;
    let baselines = [
        ("constant-velocity", vec![cv.clone()]),
        ("linear-regression", vec![lr.clone()]),
    ];
    let clusters = WindowClusters::new(&cv, folds);
    // (planner, against, loss, metric, row, reference, primary), resolved per seed set.
    type Key = (String, String, Loss, OlMetric, Ref, Ref, bool);
    #[derive(Clone, Copy)]
    enum Ref {
        Learned(Variant),
        Baseline(usize),
    }
    let mut keys: Vec<Key> = Vec::new();
    let mut rows = Vec::new();
    for &l in &o.losses {
        let mut push = |name: String, against: String, row: Ref, rel: Ref, primary_pair: bool| {
            for m in PAIRED_METRICS {
                let trained = m.is_none();
                let m = m.unwrap_or(OlMetric::loss(l));
                keys.push((
                    name.clone(),
                    against.clone(),
                    l,
                    m,
                    row,
                    rel,
                    primary_pair && trained,
                ));
            }
        };
        for (k, &inputs) in o.inputs.iter().enumerate() {
            for &e in &o.encodings {
                let v = (inputs, e, l);
                rows.push(row(&o.row_name(v), l.name(), &learned[&v]));
            }
            let rel_v = (inputs, Encoding::Relative, l);
            if !learned.contains_key(&rel_v) {
                continue;
            }
            let rel_name = o.row_name(rel_v);
            for &e in o.encodings.iter().filter(|e| **e != Encoding::Relative) {
                let v = (inputs, e, l);
                push(
                    o.row_name(v),
                    rel_name.clone(),
                    Ref::Learned(v),
                    Ref::Learned(rel_v),
                    true,
                );
            }
            // The baselines against relative with the first (reference) input set.
            if k == 0 {
                for (b, (name, _)) in baselines.iter().enumerate() {
                    push(
                        name.to_string(),
                        rel_name.clone(),
                        Ref::Baseline(b),
                        Ref::Learned(rel_v),
                        false,
                    );
                }
            }
        }
        // Each input set against the first, encoding by encoding.
        for &inputs in o.inputs.iter().skip(1) {
            for &e in &o.encodings {
                let (v, r) = ((inputs, e, l), (o.inputs[0], e, l));
                push(
                    o.row_name(v),
                    o.row_name(r),
                    Ref::Learned(v),
                    Ref::Learned(r),
                    false,
                );
            }
        }
    }
    let run_set = |set: &SeedSet| -> Vec<(PairTest, f64, [f64; 2])> {
        let get = |r: Ref| match r {
            Ref::Learned(v) => &set.learned[&v],
            Ref::Baseline(b) => &set.baselines[b].1,
        };
        let mut tests: Vec<(PairTest, f64, [f64; 2])> = keys
            .iter()
            .map(|(_, _, _, m, row, rel, _)| {
                let seeded = matches!(row, Ref::Learned(_)) || matches!(rel, Ref::Learned(_));
                test_pair(&clusters, *m, get(*row), get(*rel), seeded)
            })
            .collect();
        let primary: Vec<bool> = keys.iter().map(|k| k.6).collect();
        decide_family(
            &mut tests.iter_mut().map(|t| &mut t.0).collect::<Vec<_>>(),
            &primary,
        );
        tests
    };
    let main = run_set(&SeedSet {
        learned: &learned,
        baselines: &baselines,
    });
    let rep = replicate.as_ref().map(|r| {
        run_set(&SeedSet {
            learned: r,
            baselines: &baselines,
        })
    });
    let pairs = keys
        .iter()
        .enumerate()
        .map(|(i, (name, against, l, m, _, _, primary))| {
            let (test, change_pct, change_pct_ci95) = main[i].clone();
            let replication = rep.as_ref().map(|r| {
                let (t, pct, _) = r[i].clone();
                OlReplication {
                    seeds: o.replicate_seeds.clone(),
                    replicated: t.verdict == test.verdict,
                    test: t,
                    change_pct: pct,
                }
            });
            Paired {
                planner: name.clone(),
                against: against.clone(),
                loss: l.name().into(),
                metric: *m,
                family: if *primary {
                    Family::Primary
                } else {
                    Family::Exploratory
                },
                test,
                change_pct,
                change_pct_ci95,
                replication,
            }
        })
        .collect();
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

/// The method of every open-loop verdict, as the report states it.
pub const METHOD: &str = "paired on the same windows; 95% t-intervals over clusters (folds in cross-validation, scenes on the val split) × training seeds, two-way random effects with Satterthwaite df; a verdict needs 6 scenes, p < 0.05 (Holm-adjusted in the primary family: each encoding against relative on its trained loss) and 4 of 5 seeds agreeing";

/// What a comparison, or one shard of it, collected.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CompareCollected {
    pub header: crate::eval::shard::ShardHeader,
    pub options: CompareOptions,
    pub folds: Vec<Vec<String>>,
    pub val: SplitScores,
    pub cv: Option<SplitScores>,
}

/// A hash of what decides a comparison's numbers: its options (not threads or shard).
fn options_hash(o: &CompareOptions) -> String {
    use sha2::Digest;
    let bytes = serde_json::to_vec(o).expect("options serialise");
    crate::util::hash::hex(&sha2::Sha256::digest(&bytes))
}

/// Train and score this shard's share (`opts.shard`) of the comparison.
/// `train_logs`/`val_logs` are the official splits; CV uses both.
pub fn collect_compare(
    opts: &CompareOptions,
    train_logs: &[DrivingLog],
    val_logs: &[DrivingLog],
) -> Result<CompareCollected> {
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
        * (opts.seeds.len() + opts.replicate_seeds.len())
        * (1 + folds.len());
    let mine = (0..trainings).filter(|&k| opts.shard.owns(k)).count();
    let bar =
        crate::util::progress::bar((mine * opts.base.epochs) as u64, "compare", "epochs", true);
    let val_parts = vec![(train_logs.to_vec(), val_logs.to_vec())];
    let val = split_scores(opts, &val_parts, 0, &bar)?;
    let first_cv = val.jobs[0] + val.jobs[1];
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
        Some(split_scores(opts, &parts, first_cv, &bar)?)
    };
    bar.finish_and_clear();
    Ok(CompareCollected {
        header: crate::eval::shard::ShardHeader::new(
            "compare",
            "open-loop",
            &options_hash(opts),
            opts.shard,
        )?,
        options: opts.clone(),
        folds,
        val,
        cv,
    })
}

/// The report of one complete set of collected parts (one for an unsharded comparison).
pub fn finish_compare(parts: Vec<CompareCollected>) -> Result<CompareReport> {
    let mut parts = parts.into_iter();
    let mut c = parts.next().context("nothing to finish")?;
    for p in parts {
        if p.options != c.options || p.folds != c.folds {
            bail!("merge: compare shards of different comparisons");
        }
        c.val.learned.extend(p.val.learned);
        c.val.replicate.extend(p.val.replicate);
        if let (Some(a), Some(b)) = (c.cv.as_mut(), p.cv) {
            a.learned.extend(b.learned);
            a.replicate.extend(b.replicate);
        }
    }
    let opts = &c.options;
    let val = split_report(opts, c.val, &[])?;
    let cv = match c.cv {
        Some(s) => Some(split_report(opts, s, &c.folds)?),
        None => None,
    };
    let route_readers: Vec<String> = opts
        .inputs
        .iter()
        .filter(|i| i.has(crate::observation::InputGroup::Route))
        .map(|i| format!("the rows with inputs [{i}]"))
        .collect();
    let privileged = crate::output::report::Privileged::route(
        crate::data::types::LogSource::Nuscenes,
        route_readers,
    )
    .into_iter()
    .collect();
    Ok(CompareReport {
        attribution: NUSCENES_ATTRIBUTION.into(),
        data: opts.data_label.clone(),
        seeds: opts.seeds.clone(),
        replicate_seeds: opts.replicate_seeds.clone(),
        method: METHOD.into(),
        privileged,
        spec: opts.base.clone(),
        inputs: opts.inputs.clone(),
        val,
        cv_folds: c.folds,
        cv,
    })
}

/// Run the whole comparison. `train_logs`/`val_logs` are the official splits; CV uses both.
pub fn run_compare(
    opts: &CompareOptions,
    train_logs: &[DrivingLog],
    val_logs: &[DrivingLog],
) -> Result<CompareReport> {
    if !opts.shard.is_all() {
        bail!(
            "run_compare runs the whole comparison; shard {} is collected with collect_compare",
            opts.shard
        );
    }
    finish_compare(vec![collect_compare(opts, train_logs, val_logs)?])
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

fn ci_pct(ci: [f64; 2]) -> String {
    if ci.iter().any(|v| v.is_nan()) {
        "[-, -]".into()
    } else {
        format!("[{:+.1}%, {:+.1}%]", ci[0], ci[1])
    }
}

fn p_cell(t: &PairTest) -> String {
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
        Some(h) => format!("{} (Holm {})", f(t.p_value), f(h)),
        None => f(t.p_value),
    }
}

fn replication_cell(q: &OlReplication) -> String {
    format!(
        "seeds {}: {:+.1}%, {} ({})",
        seeds_text(&q.seeds),
        q.change_pct,
        q.test.verdict.text(q.test.scenes),
        if q.replicated {
            "replicated"
        } else {
            "not replicated"
        }
    )
}

fn paired_table(out: &mut String, rows: &[Paired]) {
    let _ = writeln!(
        out,
        "| row | vs | trained loss | metric | family | windows / scenes / clusters | mean diff | 95% CI | change | 95% CI | p | per-seed diffs | verdict | replication |"
    );
    let _ = writeln!(
        out,
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for p in rows {
        let t = &p.test;
        let seeds: Vec<String> = t.per_seed.iter().map(|v| format!("{v:+.3}")).collect();
        let rep = p
            .replication
            .as_ref()
            .map_or("-".to_string(), replication_cell);
        let ci = if t.ci95.iter().any(|v| v.is_nan()) {
            "[-, -]".to_string()
        } else {
            format!("[{:+.4}, {:+.4}]", t.ci95[0], t.ci95[1])
        };
        let _ = writeln!(
            out,
            "| {} | {} | {} | {} | {} | {} / {} / {} | {:+.4} | {} | {:+.1}% | {} | {} | {} | {} | {} |",
            p.planner,
            p.against,
            p.loss,
            p.metric.name(),
            p.family.as_str(),
            t.n,
            t.scenes,
            t.clusters,
            t.mean_diff,
            ci,
            p.change_pct,
            ci_pct(p.change_pct_ci95),
            p_cell(t),
            seeds.join(" "),
            t.verdict.text(t.scenes),
            rep
        );
    }
}

/// The paper's claim (15% lower loss than relative) against the paired results (the
/// primary family).
pub fn claim_verdict(paired: &[Paired]) -> String {
    let mut out = String::new();
    for p in paired.iter().filter(|p| {
        p.planner.split(' ').next() == Some("residual-chain")
            && p.against.starts_with("relative")
            && matches!(p.metric, OlMetric::LossL1 | OlMetric::LossL2)
    }) {
        let t = &p.test;
        let claim = match t.verdict {
            Verdict::HoldsLower if p.change_pct_ci95[1] <= -15.0 => {
                "the claim holds: 15% or more lower, with 95% confidence and the seeds agreeing"
            }
            Verdict::HoldsLower => "lower, but by less than the claimed 15%",
            Verdict::HoldsHigher => "the claim does not hold: the loss is higher than relative's",
            Verdict::TooFewScenes => "too few scenes for a verdict",
            Verdict::NotDistinguishable => {
                "the claim does not hold: residual-chain and relative are not distinguishable on this data"
            }
        };
        let seeds: Vec<String> = t.per_seed.iter().map(|v| format!("{v:+.4}")).collect();
        let rep = p.replication.as_ref().map_or(String::new(), |q| {
            format!(" Replicate {}.", replication_cell(q))
        });
        let _ = writeln!(
            out,
            "- {} loss: {} vs {} {:+.1}% (95% CI {}; {} windows from {} scenes in {} clusters; p {}; per-seed differences {}). The paper claims −15%: {claim}.{rep}",
            p.loss.to_uppercase(),
            p.planner,
            p.against,
            p.change_pct,
            ci_pct(p.change_pct_ci95),
            t.n,
            t.scenes,
            t.clusters,
            p_cell(t),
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
    let _ = writeln!(out, "Statistics: {}.\n", r.method);
    if !r.replicate_seeds.is_empty() {
        let _ = writeln!(
            out,
            "Every comparison was re-run with the replicate seeds {}; the replication column says whether its verdict was the same.\n",
            seeds_text(&r.replicate_seeds)
        );
    }
    for p in &r.privileged {
        let _ = writeln!(out, "Privileged input: {}.\n", p.line());
    }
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
