//! The commands: each turns parsed arguments into a call of the library and prints or writes
//! its result. No evaluation logic lives here.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

use super::args::{
    BenchArgs, CalibrateArgs, CheckArgs, CheckFormat, CompareArgs, EvalArgs, MergeArgs,
    RecordArtifactsArgs, RunArgs, SourceArg, TrainArgs,
};
use crate::data::resolve_dataroot;
use crate::eval::RunContext;
use crate::eval::check::{CheckOptions, CheckOutcome, Status, run_check};
use crate::eval::compare::{CompareOptions, render_markdown, run_compare};
use crate::eval::run::run_scenario;
use crate::eval::scenario::{self, LoadedScenario};
use crate::eval::train::{Demos, evaluate_checkpoint, load_split, train_checkpoint};
use crate::learn::train::TrainSpec;
use crate::output::recording::{RecordOptions, record_run};
use crate::output::report::{RunOutput, render_checkpoint_metrics, render_table, write_report};
use crate::planner::encoding::{Encoding, Loss};
use crate::util::io::{write_atomic, write_json};
use crate::util::python::resolve_python_env;

pub fn train(a: TrainArgs, python_env: Option<PathBuf>) -> Result<()> {
    let spec = TrainSpec {
        inputs: a.inputs,
        mode: a.mode,
        ..a.spec.spec(a.encoding, a.loss, a.seed)
    };
    let demos = match a.source {
        SourceArg::Nuscenes => Demos::Nuscenes {
            dataroot: resolve_dataroot(a.data.dataroot.as_deref())?,
            version: a.data.version.clone(),
            train_split: a.train_split.clone(),
            val_split: a.val_split.clone(),
        },
        SourceArg::HighwayEnv => Demos::HighwayEnv {
            python: resolve_python_env(python_env.as_deref())?,
            env_id: a.env_id.clone(),
            episodes: a.episodes,
            seed: a.seed,
        },
    };
    let bar = crate::util::progress::bar(spec.total_epochs() as u64, "train", "epochs", true);
    let metrics = train_checkpoint(&spec, &demos, &a.out, Some(&bar))?;
    bar.finish_and_clear();
    print!("{}", render_checkpoint_metrics(&metrics));
    println!(
        "wrote {}/{{model.safetensors,config.json,metrics.json,manifest.json}}",
        a.out.display()
    );
    Ok(())
}

pub fn eval(a: EvalArgs) -> Result<()> {
    let root = resolve_dataroot(a.data.dataroot.as_deref())?;
    let metrics = evaluate_checkpoint(&a.checkpoint, &root, &a.data.version)?;
    print!("{}", render_checkpoint_metrics(&metrics));
    Ok(())
}

pub fn compare(a: CompareArgs) -> Result<()> {
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    if a.cv == 1 {
        bail!("--cv needs at least 2 folds (or 0 to turn it off)");
    }
    let last_seed = a
        .seed
        .checked_add((a.seeds as u64).saturating_add(a.replicate_seeds as u64))
        .with_context(|| {
            format!(
                "--seed {} with {} seeds and {} replicate seeds runs past the largest seed",
                a.seed, a.seeds, a.replicate_seeds
            )
        })?;
    let base = TrainSpec {
        inputs: a.inputs[0],
        ..a.spec.spec(Encoding::Relative, Loss::L1, a.seed)
    };
    base.validate()?;
    for &inputs in &a.inputs {
        TrainSpec {
            inputs,
            ..base.clone()
        }
        .validate()
        .with_context(|| format!("--inputs {inputs}"))?;
    }
    let root = resolve_dataroot(a.data.dataroot.as_deref())?;
    let train_logs = load_split(&root, &a.data.version, "train")?;
    let val_logs = load_split(&root, &a.data.version, "val")?;
    let names = |logs: &[crate::data::types::DrivingLog]| {
        logs.iter()
            .map(|l| l.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let opts = CompareOptions {
        base,
        inputs: a.inputs.clone(),
        encodings: a.encodings.clone(),
        losses: a.losses.clone(),
        seeds: (a.seed..a.seed + a.seeds as u64).collect(),
        replicate_seeds: (a.seed + a.seeds as u64..last_seed).collect(),
        cv_folds: a.cv,
        threads: a.threads,
        data_label: format!(
            "nuScenes {} ({} train scenes: {}; {} val scenes: {})",
            a.data.version,
            train_logs.len(),
            names(&train_logs),
            val_logs.len(),
            names(&val_logs)
        ),
        version: a.data.version.clone(),
        command: {
            let mut command = format!("sim-eval compare --seeds {} --cv {}", a.seeds, a.cv);
            if a.inputs != [crate::observation::InputSet::ego()] {
                let sets: Vec<String> = a.inputs.iter().map(|i| i.label()).collect();
                command.push_str(&format!(" --inputs {}", sets.join(" ")));
            }
            command
        },
        shard: a.shard.unwrap_or(crate::eval::shard::Shard::ALL),
    };
    let started = std::time::Instant::now();
    if !opts.shard.is_all() {
        let part = crate::eval::compare::collect_compare(&opts, &train_logs, &val_logs)?;
        let path = crate::eval::shard::shard_path(&a.shard_dir, "open-loop", opts.shard);
        write_json(&path, &part).with_context(|| format!("writing {}", path.display()))?;
        eprintln!(
            "compare shard {} took {:.1} s; wrote {}",
            opts.shard,
            started.elapsed().as_secs_f64(),
            path.display()
        );
        return Ok(());
    }
    let report = run_compare(&opts, &train_logs, &val_logs)?;
    write_compare(&a.report, &report, &opts.command)?;
    eprintln!("compare took {:.1} s", started.elapsed().as_secs_f64());
    Ok(())
}

/// Write the comparison's Markdown report at `md_path` and its JSON twin, and print it.
fn write_compare(
    md_path: &Path,
    report: &crate::eval::compare::CompareReport,
    command: &str,
) -> Result<()> {
    let md = render_markdown(report, command);
    let json_path = md_path.with_extension("json");
    write_json(&json_path, report).with_context(|| format!("writing {}", json_path.display()))?;
    write_atomic(md_path, md.as_bytes())?;
    print!("{md}");
    eprintln!("wrote {} and {}", md_path.display(), json_path.display());
    Ok(())
}

pub fn calibrate(a: CalibrateArgs, python_env: Option<PathBuf>) -> Result<()> {
    let names: Vec<String> = if a.scenarios.is_empty() {
        crate::eval::calibrate::DEFAULT_SCENARIOS
            .iter()
            .map(|s| s.to_string())
            .collect()
    } else {
        a.scenarios.clone()
    };
    let scenarios: Vec<LoadedScenario> = names
        .iter()
        .map(|n| scenario::load(n))
        .collect::<Result<_>>()?;
    let mut ctx = a.common.context(python_env);
    ctx.progress = false;
    let started = std::time::Instant::now();
    let report = crate::eval::calibrate::run_calibration(&ctx, &scenarios, a.seed_sets)?;
    write_json(&a.out, &report).with_context(|| format!("writing {}", a.out.display()))?;
    print!("{}", crate::eval::calibrate::render_calibration(&report));
    eprintln!(
        "calibrate took {:.1} s; wrote {}",
        started.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

pub fn list() -> Result<()> {
    for (name, desc) in scenario::list()? {
        println!("{name:<36} {desc}");
    }
    Ok(())
}

pub fn run(a: RunArgs, python_env: Option<PathBuf>) -> Result<()> {
    let sc = scenario::load(&a.scenario)?;
    let ctx = a.common.context(python_env);
    let started = std::time::Instant::now();
    if !ctx.shard.is_all() {
        let part = crate::eval::run::collect(&ctx, &sc)?;
        let path = crate::eval::shard::shard_path(&a.shard_dir, &sc.name, ctx.shard);
        write_json(&path, &part).with_context(|| format!("writing {}", path.display()))?;
        eprintln!(
            "{} shard {} in {:.2} s ({} of {} batches); wrote {}",
            sc.name,
            ctx.shard,
            started.elapsed().as_secs_f64(),
            part.results.len(),
            part.batches,
            path.display()
        );
        return Ok(());
    }
    if a.processes == 0 {
        bail!("--processes must be at least 1");
    }
    let out = if a.processes > 1 {
        run_in_processes(&a, &sc, ctx.python_env.as_deref())?
    } else {
        run_scenario(&ctx, &sc)?
    };
    let elapsed = started.elapsed().as_secs_f64();
    write_outputs(&a.reports, &sc.name, &out)?;
    eprintln!("{} in {elapsed:.2} s", sc.name);
    if let Some(rrd) = a.rrd {
        let path =
            rrd.unwrap_or_else(|| PathBuf::from("artifacts").join(format!("{}.rrd", sc.name)));
        record(&sc, &out, &path)?;
    }
    Ok(())
}

/// `run --processes N`: shards 1/N … N/N in child processes, merged.
fn run_in_processes(
    a: &RunArgs,
    sc: &LoadedScenario,
    python_env: Option<&Path>,
) -> Result<RunOutput> {
    let n = a.processes;
    let dir = tempfile_dir("run-shards")?;
    let statuses = run_shard_processes(&a.common, python_env, n, &dir, |cmd| {
        cmd.args(["run", &a.scenario]);
    })?;
    if let Some(status) = statuses.iter().find(|s| !s.success()) {
        bail!(
            "a run process of {} failed ({status}); its error is above",
            sc.name
        );
    }
    let paths: Vec<PathBuf> = (1..=n)
        .map(|k| {
            crate::eval::shard::shard_path(
                &dir,
                &sc.name,
                crate::eval::shard::Shard { index: k, count: n },
            )
        })
        .collect();
    let parts: Vec<crate::eval::run::Collected> =
        crate::eval::shard::read_set(&paths, |c: &crate::eval::run::Collected| &c.header)?;
    let out = crate::eval::run::finish(parts);
    let _ = std::fs::remove_dir_all(&dir);
    out
}

/// `merge`: every complete set of shard files among the inputs, merged into its report.
pub fn merge(a: MergeArgs) -> Result<()> {
    let mut files = Vec::new();
    for p in &a.inputs {
        if p.is_dir() {
            let mut inside: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("cannot list {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| {
                    f.file_name()
                        .and_then(|n| n.to_str())
                        .is_some_and(|n| n.contains(".shard-") && n.ends_with(".json"))
                })
                .collect();
            inside.sort();
            files.extend(inside);
        } else {
            files.push(p.clone());
        }
    }
    if files.is_empty() {
        bail!("merge: no shard files in {:?}", a.inputs);
    }
    // Group by scenario (the file name's stem before `.shard-`).
    let mut groups: std::collections::BTreeMap<String, Vec<PathBuf>> = Default::default();
    for f in files {
        let name = f
            .file_name()
            .and_then(|n| n.to_str())
            .and_then(|n| n.split(".shard-").next())
            .unwrap_or_default()
            .to_string();
        groups.entry(name).or_default().push(f);
    }
    let mut failed = false;
    for (name, paths) in groups {
        if name == "open-loop" {
            let parts: Vec<crate::eval::compare::CompareCollected> = crate::eval::shard::read_set(
                &paths,
                |c: &crate::eval::compare::CompareCollected| &c.header,
            )?;
            let command = parts[0].options.command.clone();
            let report = crate::eval::compare::finish_compare(parts)?;
            write_compare(&a.reports.join("open-loop.md"), &report, &command)?;
            continue;
        }
        if name == "check" {
            let shards: Vec<crate::eval::check::CheckShard> =
                crate::eval::shard::read_set(&paths, |c: &crate::eval::check::CheckShard| {
                    &c.header
                })?;
            let outcome = crate::eval::check::merge_check(shards)?;
            print!("{}", crate::eval::check::render_table(&outcome));
            failed |= outcome.failed;
            continue;
        }
        let parts: Vec<crate::eval::run::Collected> =
            crate::eval::shard::read_set(&paths, |c: &crate::eval::run::Collected| &c.header)?;
        if parts[0].header.kind != "run" {
            bail!(
                "merge: {} holds {} shards, not run shards",
                name,
                parts[0].header.kind
            );
        }
        let n = parts.len();
        let out = crate::eval::run::finish(parts)?;
        write_outputs(&a.reports, &out.report.scenario.clone(), &out)?;
        eprintln!("merged {n} shard(s) of {name}");
    }
    if failed {
        bail!("the merged check found drift regressions");
    }
    Ok(())
}

/// Write `NAME.json` and its plots under `reports`, and print the table.
fn write_outputs(reports: &Path, name: &str, out: &RunOutput) -> Result<()> {
    let json = reports.join(format!("{name}.json"));
    let png = reports.join(format!("{name}.png"));
    crate::output::plot::plot_drift(&out.report, &png)?;
    let split = reports.join(format!("{name}-split.png"));
    let wrote_split = crate::output::plot::has_split(&out.report);
    if wrote_split {
        crate::output::plot::plot_split(&out.report, &split)?;
    }
    write_report(&json, &out.report)?;
    print!("{}", render_table(&out.report));
    eprintln!(
        "wrote {}, {}{}",
        json.display(),
        png.display(),
        if wrote_split {
            format!(" and {}", split.display())
        } else {
            String::new()
        }
    );
    Ok(())
}

fn record(sc: &LoadedScenario, out: &RunOutput, path: &Path) -> Result<()> {
    let opts = RecordOptions {
        max_episodes: sc.scenario.record.max_episodes,
    };
    let n = record_run(path, &format!("sim-eval/{}", sc.name), out, &opts)?;
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    eprintln!(
        "recorded {n} episode(s) of {} into {} ({:.2} MB)",
        sc.name,
        path.display(),
        size as f64 / 1e6
    );
    Ok(())
}

pub fn record_artifacts(a: RecordArtifactsArgs, python_env: Option<PathBuf>) -> Result<()> {
    let names = if a.scenarios.is_empty() {
        scenario::list()?.into_iter().map(|(n, _)| n).collect()
    } else {
        a.scenarios.clone()
    };
    let ctx = a.common.context(python_env);
    for name in names {
        let sc = scenario::load(&name)?;
        let out = run_scenario(&ctx, &sc)?;
        record(&sc, &out, &a.out.join(format!("{}.rrd", sc.name)))?;
    }
    Ok(())
}

/// Run the benchmark binary `sim-eval-bench` that is built beside this one.
pub fn bench(a: BenchArgs, python_env: Option<PathBuf>) -> Result<()> {
    let exe = std::env::current_exe().context("cannot locate the sim-eval binary")?;
    let bench = exe.with_file_name(format!("sim-eval-bench{}", std::env::consts::EXE_SUFFIX));
    if !bench.is_file() {
        bail!(
            "the benchmark binary {} is not built; build it with `cargo build --release --bin sim-eval-bench`",
            bench.display()
        );
    }
    let mut cmd = std::process::Command::new(&bench);
    cmd.args(&a.args);
    if let Some(p) = python_env {
        cmd.arg("--python-env").arg(p);
    }
    let status = cmd
        .status()
        .with_context(|| format!("cannot run {}", bench.display()))?;
    if !status.success() {
        bail!("{} failed ({status})", bench.display());
    }
    Ok(())
}

/// `check`: `Ok(true)` when every metric passes, `Ok(false)` on a regression.
/// `check --processes N`: N child processes (shards 1/N … N/N) sharing one work queue of the
/// scenarios, the most expensive first, so that a long scenario does not leave a core idle
/// at the end as a fixed every-N-th share did; their shard files merge into one outcome.
fn check_in_processes(a: &CheckArgs, python_env: Option<&Path>) -> Result<CheckOutcome> {
    let n = a.processes;
    crate::eval::check::preflight(&CheckOptions {
        scenarios: a.scenarios.clone(),
        all: a.all,
        update: a.update,
        baselines_dir: a.baselines.clone(),
        ..Default::default()
    })?;
    let dir = tempfile_dir("check-shards")?;
    let queue = dir.join("queue");
    std::fs::create_dir_all(&queue).with_context(|| format!("creating {}", queue.display()))?;
    let statuses = run_shard_processes(&a.common, python_env, n, &dir, |cmd| {
        cmd.arg("check").args(&a.scenarios);
        if a.all {
            cmd.arg("--all");
        }
        if a.update {
            cmd.arg("--update");
        }
        cmd.arg("--baselines").arg(&a.baselines);
        cmd.arg("--queue").arg(&queue);
    })?;
    // A child's exit status 1 is a regression, which the merged outcome carries.
    if let Some(status) = statuses
        .iter()
        .find(|s| !s.success() && s.code() != Some(crate::cli::EXIT_FAILURE as i32))
    {
        bail!("a check process failed ({status}); its error is above");
    }
    let paths: Vec<PathBuf> = (1..=n)
        .map(|k| {
            crate::eval::shard::shard_path(
                &dir,
                "check",
                crate::eval::shard::Shard { index: k, count: n },
            )
        })
        .collect();
    let shards: Vec<crate::eval::check::CheckShard> =
        crate::eval::shard::read_set(&paths, |c: &crate::eval::check::CheckShard| &c.header)?;
    let out = crate::eval::check::merge_check(shards);
    let _ = std::fs::remove_dir_all(&dir);
    out
}

/// Start shards 1/N … N/N of a command as N child processes of this binary and wait for all
/// of them: `command` adds the subcommand and its own arguments; the options every shard
/// shares (Python env, cache, data root, threads split N ways, shard, shard folder) are added
/// here. Returns the exit statuses in shard order.
fn run_shard_processes(
    common: &super::args::RunCommon,
    python_env: Option<&Path>,
    n: usize,
    shard_dir: &Path,
    command: impl Fn(&mut std::process::Command),
) -> Result<Vec<std::process::ExitStatus>> {
    let exe = std::env::current_exe().context("cannot locate the sim-eval binary")?;
    let threads = (common.threads / n).max(1);
    let mut children = Vec::new();
    for k in 1..=n {
        let mut cmd = std::process::Command::new(&exe);
        if let Some(p) = python_env {
            cmd.arg("--python-env").arg(p);
        }
        command(&mut cmd);
        cmd.arg("--cache-dir").arg(&common.cache_dir);
        if let Some(d) = &common.dataroot {
            cmd.arg("--dataroot").arg(d);
        }
        cmd.args([
            "--threads",
            &threads.to_string(),
            "--shard",
            &format!("{k}/{n}"),
        ]);
        cmd.arg("--shard-dir").arg(shard_dir);
        cmd.stdout(std::process::Stdio::null());
        children.push(
            cmd.spawn()
                .with_context(|| format!("cannot start {}", exe.display()))?,
        );
    }
    children
        .into_iter()
        .map(|mut c| c.wait().context("waiting for a shard process"))
        .collect()
}

/// A fresh folder under the system's temporary directory.
fn tempfile_dir(what: &str) -> Result<PathBuf> {
    let nanos = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos());
    let p = std::env::temp_dir().join(format!("sim-eval-{what}-{}-{nanos}", std::process::id()));
    std::fs::create_dir_all(&p).with_context(|| format!("creating {}", p.display()))?;
    Ok(p)
}

pub fn check(a: CheckArgs, python_env: Option<PathBuf>) -> Result<bool> {
    if a.processes == 0 {
        bail!("--processes must be at least 1");
    }
    if a.processes > 1 {
        let outcome = check_in_processes(&a, python_env.as_deref())?;
        return report_check(&a, outcome);
    }
    let mut ctx: RunContext = a.common.context(python_env);
    ctx.progress = a.format == CheckFormat::Table;
    let opts = CheckOptions {
        scenarios: a.scenarios.clone(),
        all: a.all,
        update: a.update,
        baselines_dir: a.baselines.clone(),
        shard: ctx.shard,
        queue: a.queue.clone(),
    };
    ctx.shard = crate::eval::shard::Shard::ALL;
    let outcome: CheckOutcome = if opts.shard.is_all() {
        run_check(&ctx, &opts)?
    } else {
        let shard = crate::eval::check::run_check_shard(&ctx, &opts)?;
        let path = crate::eval::shard::shard_path(&a.shard_dir, "check", opts.shard);
        write_json(&path, &shard).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("check shard {} wrote {}", opts.shard, path.display());
        crate::eval::check::merge_check(vec![shard])?
    };
    report_check(&a, outcome)
}

/// Print a check's outcome as asked, and whether it passed.
fn report_check(a: &CheckArgs, outcome: CheckOutcome) -> Result<bool> {
    match a.format {
        CheckFormat::Table => print!("{}", crate::eval::check::render_table(&outcome)),
        CheckFormat::Json => println!("{}", crate::eval::check::render_json(&outcome)),
    }
    if let Some(path) = &a.summary {
        write_atomic(
            path,
            crate::eval::check::render_markdown_summary(&outcome).as_bytes(),
        )?;
    }
    if outcome.failed {
        eprintln!(
            "drift regression: {} metric(s) failed their tolerance",
            outcome
                .rows
                .iter()
                .filter(|r| r.status == Status::Fail)
                .count()
        );
    }
    Ok(!outcome.failed)
}
