//! Command-line interface: argument definitions (clap derive) and the commands they run.
//! `main.rs` only parses and calls [`run`].

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::PathBuf;

use crate::eval::compare::{CompareOptions, render_markdown, run_compare};
use crate::data::{LoadOptions, load_nuscenes, resolve_dataroot, split_scenes};
use crate::data::types::DrivingLog;
use crate::planner::encoding::{Encoding, Loss};
use crate::util::io::{write_atomic, write_json};
use crate::learn::openloop::OpenLoopMetrics;
use crate::eval::run::{RunContext, render_table, run_scenario, write_report};
use crate::observation::Frame;
use crate::eval::scenario;
use crate::learn::train::{
    DataSpec, MetricsFile, SplitMetrics, TrainSpec, load_planner, read_config, split_metrics,
    train, write_checkpoint,
};

#[derive(Parser, Debug)]
#[command(
    name = "sim-eval",
    version,
    about = "Closed-loop evaluator for learned driving planners (nuScenes, kinematic/rapier2d, highway-env)"
)]
pub struct Cli {
    /// Python venv for highway-env and ScenarioNet (holds lib/python3.X/site-packages)
    /// [default: $VIRTUAL_ENV]
    #[arg(long, global = true)]
    pub python_env: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Train a planner open loop (behaviour cloning) and write a checkpoint folder.
    Train(TrainArgs),
    /// Print the open-loop metrics table of a checkpoint on its train and val splits.
    Eval(EvalArgs),
    /// Train every encoding × loss over K seeds (val split and scene cross-validation) and
    /// write reports/open-loop.md and reports/open-loop.json.
    Compare(CompareArgs),
    /// Run a named scenario closed loop (scenarios/NAME.toml, or a path to a .toml file):
    /// prints the metrics table, writes reports/NAME.json and reports/NAME.png.
    Run(RunArgs),
    /// List the shipped scenarios with their descriptions.
    List,
    /// Regenerate the rerun recording of every shipped scenario (or the named ones) into
    /// artifacts/NAME.rrd.
    RecordArtifacts(RecordArtifactsArgs),
    /// Benchmarks: training throughput vs PyTorch, FLOP/s vs the matmul rate, closed-loop
    /// sim steps/s, and the run wall time.
    Bench(BenchArgs),
    /// Run scenarios headless and compare their aggregate drift and safety metrics against
    /// baselines/NAME.json; exits non-zero on any regression beyond tolerance.
    Check(CheckArgs),
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum CheckFormat {
    Table,
    Json,
}

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// Scenario names (or .toml paths) to check.
    pub scenarios: Vec<String>,
    /// Check every scenario in scenarios/.
    #[arg(long, conflicts_with = "scenarios")]
    pub all: bool,
    /// Rewrite the baselines from this run (atomically) and print what changed.
    #[arg(long)]
    pub update: bool,
    /// Output format on stdout.
    #[arg(long, value_enum, default_value_t = CheckFormat::Table)]
    pub format: CheckFormat,
    /// Also write a GitHub-Actions-style markdown job summary here (e.g. $GITHUB_STEP_SUMMARY).
    #[arg(long)]
    pub summary: Option<PathBuf>,
    /// Folder of the committed baselines.
    #[arg(long, default_value = "baselines")]
    pub baselines: PathBuf,
    #[command(flatten)]
    pub common: RunCommon,
}

/// Options shared by commands that run scenarios.
#[derive(Args, Debug, Clone)]
pub struct RunCommon {
    /// Folder holding `<version>/` and `maps/` [default: $NUSCENES_DATAROOT]
    #[arg(long)]
    pub dataroot: Option<PathBuf>,
    /// Cache of planners trained from inline specs (keyed by a hash of spec and data).
    #[arg(long, env = "SIM_EVAL_CACHE", default_value = "cache/planners")]
    pub cache_dir: PathBuf,
    /// Worker threads for episodes (results do not depend on it).
    #[arg(long, default_value_t = default_threads())]
    pub threads: usize,
}

impl RunCommon {
    pub fn context(&self) -> Result<RunContext> {
        Ok(RunContext {
            // Unresolved stays empty; the loader then names --dataroot and NUSCENES_DATAROOT
            // (highway-env scenarios need no data root).
            dataroot: resolve_dataroot(self.dataroot.as_deref()).unwrap_or_default(),
            cache_dir: self.cache_dir.clone(),
            threads: self.threads,
            progress: true,
        })
    }
}

#[derive(Args, Debug)]
pub struct RunArgs {
    /// Scenario name (scenarios/NAME.toml) or path to a .toml file.
    pub scenario: String,
    #[command(flatten)]
    pub common: RunCommon,
    /// Report folder (NAME.json and NAME.png are written there).
    #[arg(long, default_value = "reports")]
    pub reports: PathBuf,
    /// Also write a rerun recording (default path: artifacts/NAME.rrd).
    #[arg(long, num_args = 0..=1, default_missing_value = "", value_name = "PATH")]
    pub rrd: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct RecordArtifactsArgs {
    /// Scenarios to record (default: every scenario in scenarios/).
    pub scenarios: Vec<String>,
    /// Output folder.
    #[arg(long, default_value = "artifacts")]
    pub out: PathBuf,
    #[command(flatten)]
    pub common: RunCommon,
}

#[derive(Args, Debug)]
pub struct BenchArgs {
    /// Folder holding `<version>/` and `maps/` [default: $NUSCENES_DATAROOT]
    #[arg(long)]
    pub dataroot: Option<PathBuf>,
    /// Planner cache.
    #[arg(long, env = "SIM_EVAL_CACHE", default_value = "cache/planners")]
    pub cache_dir: PathBuf,
    /// Python with torch for the side-by-side PyTorch run (a venv from
    /// python/bench-requirements.txt); without it PyTorch is reported as not available.
    #[arg(long, env = "SIM_EVAL_TORCH_PYTHON")]
    pub torch_python: Option<PathBuf>,
    /// Write the report as JSON here too.
    #[arg(long, default_value = "reports/bench.json")]
    pub out: PathBuf,
}

/// Where the nuScenes tables are.
#[derive(Args, Debug, Clone)]
pub struct DataArgs {
    /// Folder holding `<version>/` and `maps/` [default: $NUSCENES_DATAROOT]
    #[arg(long)]
    pub dataroot: Option<PathBuf>,
    /// nuScenes version folder.
    #[arg(long, default_value = "v1.0-mini")]
    pub version: String,
}

/// Options shared by `train` and `compare`.
#[derive(Args, Debug, Clone)]
pub struct SpecArgs {
    /// Training epochs.
    #[arg(long, default_value_t = TrainSpec::default().epochs)]
    pub epochs: usize,
    /// Mini-batch size.
    #[arg(long, default_value_t = TrainSpec::default().batch_size)]
    pub batch_size: usize,
    /// AdamW learning rate.
    #[arg(long, default_value_t = TrainSpec::default().lr)]
    pub lr: f64,
    /// AdamW (decoupled) weight decay.
    #[arg(long, default_value_t = TrainSpec::default().weight_decay)]
    pub weight_decay: f64,
    /// Hidden layer widths, comma separated.
    #[arg(long, value_delimiter = ',', default_value = "256,256")]
    pub hidden: Vec<usize>,
    /// Frame of positions: `ego` (translate, then rotate by the current yaw) or `translate`
    /// (the paper's Eq. 3).
    #[arg(long, value_enum, default_value_t = Frame::Ego)]
    pub frame: Frame,
    /// Spacing of current times, e.g. `0.1s` (10 Hz ego poses, history and future
    /// interpolated at exact 0.5 s offsets). Default: keyframes (2 Hz).
    #[arg(long, value_parser = parse_seconds)]
    pub stride: Option<f64>,
    /// `vehicles`: add moving annotated vehicles' tracks as extra training trajectories.
    #[arg(long, value_enum)]
    pub agents: Option<AgentsArg>,
    /// Augmentation: `mirror` (flip the lateral axis, negate yaw rate, swap LEFT/RIGHT) or `none`.
    #[arg(long, value_enum, default_value_t = AugmentArg::Mirror)]
    pub augment: AugmentArg,
    /// Early stopping patience in epochs, on train scenes held out from fitting (never val).
    #[arg(long)]
    pub early_stopping: Option<usize>,
    /// Train scenes held out for early stopping.
    #[arg(long, default_value_t = 1)]
    pub holdout_scenes: usize,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum AgentsArg {
    Vehicles,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum AugmentArg {
    Mirror,
    None,
}

fn parse_seconds(s: &str) -> Result<f64, String> {
    let v = s.strip_suffix('s').unwrap_or(s);
    v.parse::<f64>()
        .map_err(|_| format!("expected seconds like `0.1s`, got {s:?}"))
}

impl SpecArgs {
    fn spec(&self, encoding: Encoding, loss: Loss, seed: u64) -> TrainSpec {
        TrainSpec {
            encoding,
            loss,
            epochs: self.epochs,
            seed,
            batch_size: self.batch_size,
            lr: self.lr,
            weight_decay: self.weight_decay,
            hidden: self.hidden.clone(),
            frame: self.frame,
            stride_s: self.stride,
            agents_vehicles: self.agents == Some(AgentsArg::Vehicles),
            augment_mirror: self.augment == AugmentArg::Mirror,
            early_stopping: self.early_stopping,
            holdout_scenes: self.holdout_scenes,
        }
    }
}

#[derive(Args, Debug)]
pub struct TrainArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Target encoding.
    #[arg(long, value_enum, default_value_t = Encoding::ResidualChain)]
    pub encoding: Encoding,
    /// Loss on the encoding's targets: Eq. 1 (l1) or Eq. 2 (l2).
    #[arg(long, value_enum, default_value_t = Loss::L1)]
    pub loss: Loss,
    /// Seed for weight initialisation and batch order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub spec: SpecArgs,
    /// Train split (`mini_train`, or `train` for v1.0-trainval).
    #[arg(long, default_value = "train")]
    pub train_split: String,
    /// Validation split (`mini_val`, or `val`).
    #[arg(long, default_value = "val")]
    pub val_split: String,
    /// Output checkpoint folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Demonstrations: nuScenes logs, or IDM/MOBIL expert episodes collected in highway-env.
    #[arg(long, value_enum, default_value_t = SourceArg::Nuscenes)]
    pub source: SourceArg,
    /// highway-env expert episodes to train on (seeds S, S+1, …); validation uses as many
    /// again from seed S + 10000, at least 2.
    #[arg(long, default_value_t = 20)]
    pub episodes: usize,
    /// highway-env environment id for `--source highway-env`.
    #[arg(long, default_value = "highway-fast-v0")]
    pub env_id: String,
}

#[derive(ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum SourceArg {
    Nuscenes,
    #[value(name = "highway-env")]
    HighwayEnv,
}

#[derive(Args, Debug)]
pub struct EvalArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Checkpoint folder written by `train`.
    #[arg(long)]
    pub checkpoint: PathBuf,
}

#[derive(Args, Debug)]
pub struct CompareArgs {
    #[command(flatten)]
    pub data: DataArgs,
    /// Seeds per encoding × loss.
    #[arg(long, default_value_t = 5)]
    pub seeds: usize,
    /// First seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Scene-level cross-validation folds over all scenes of the version (0: off).
    #[arg(long, default_value_t = 5)]
    pub cv: usize,
    /// Encodings to compare (comma separated).
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "relative,delta,residual-chain,residual-chain-detached"
    )]
    pub encodings: Vec<Encoding>,
    /// Losses to compare (comma separated).
    #[arg(long, value_enum, value_delimiter = ',', default_value = "l1,l2")]
    pub losses: Vec<Loss>,
    #[command(flatten)]
    pub spec: SpecArgs,
    /// Bootstrap resamples for the paired 95% intervals.
    #[arg(long, default_value_t = 2000)]
    pub bootstrap: usize,
    /// Worker threads (each trains one model at a time).
    #[arg(long, default_value_t = default_threads())]
    pub threads: usize,
    /// Markdown report path (a JSON twin is written beside it).
    #[arg(long, default_value = "reports/open-loop.md")]
    pub report: PathBuf,
}

fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    if let Some(p) = cli.python_env {
        crate::util::python::set_python_env_flag(p);
    }
    match cli.command {
        Command::Train(a) => cmd_train(a),
        Command::Eval(a) => cmd_eval(a),
        Command::Compare(a) => cmd_compare(a),
        Command::Run(a) => cmd_run(a),
        Command::List => cmd_list(),
        Command::Check(a) => cmd_check(a),
        Command::RecordArtifacts(a) => cmd_record_artifacts(a),
        Command::Bench(a) => cmd_bench(a),
    }
}

/// Load the logs of a named split.
pub fn load_split(data: &DataArgs, split: &str) -> Result<Vec<DrivingLog>> {
    let root = resolve_dataroot(data.dataroot.as_deref())?;
    let scenes = split_scenes(&data.version, split)?;
    load_nuscenes(
        &root,
        &LoadOptions {
            version: data.version.clone(),
            scenes: Some(scenes),
            load_maps: false,
        },
    )
}

fn progress_bar(len: u64, prefix: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(
            "{prefix:>9} [{bar:40}] {pos}/{len} {msg} ({elapsed}, eta {eta})",
        )
        .expect("static template")
        .progress_chars("=> "),
    );
    bar.set_prefix(prefix.to_string());
    bar
}

fn cmd_train(a: TrainArgs) -> Result<()> {
    let spec = a.spec.spec(a.encoding, a.loss, a.seed);
    spec.validate()?;
    let (version, train_logs, val_logs) = match a.source {
        SourceArg::Nuscenes => (
            a.data.version.clone(),
            load_split(&a.data, &a.train_split)?,
            load_split(&a.data, &a.val_split)?,
        ),
        SourceArg::HighwayEnv => {
            if a.episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let env = crate::util::python::resolve_python_env(None)?;
            let cfg = crate::sim::highway::HighwayConfig {
                env_id: a.env_id.clone(),
                ..Default::default()
            };
            cfg.validate()?;
            eprintln!(
                "collecting {} + {} highway-env expert episodes ({})",
                a.episodes,
                (a.episodes / 4).max(2),
                cfg.env_id
            );
            let tr = crate::sim::highway::collect_demos(&env, &cfg, a.episodes, a.seed)?;
            let va = crate::sim::highway::collect_demos(
                &env,
                &cfg,
                (a.episodes / 4).max(2),
                a.seed + 10_000,
            )?;
            (crate::eval::scenario::HIGHWAY_ENV.to_string(), tr, va)
        }
    };
    let data = DataSpec {
        version: version.clone(),
        train_scenes: train_logs.iter().map(|l| l.name.clone()).collect(),
        val_scenes: val_logs.iter().map(|l| l.name.clone()).collect(),
    };
    let bar = progress_bar(spec.epochs as u64, "train");
    bar.set_message("epochs");
    let trained = train(&spec, &train_logs, data, Some(&bar))?;
    bar.finish_and_clear();
    let (model, cv, lr) = split_metrics(&spec, &trained.planner, &train_logs, &val_logs)?;
    let metrics = MetricsFile {
        attribution: trained.config.attribution.clone(),
        data: format!(
            "{} ({} train scenes, {} val scenes)",
            data_name(&version),
            train_logs.len(),
            val_logs.len()
        ),
        encoding: spec.encoding,
        loss: spec.loss,
        seed: spec.seed,
        best_epoch: trained.config.best_epoch,
        model,
        constant_velocity: cv,
        linear_regression: lr,
        history: trained.history.clone(),
    };
    write_checkpoint(&a.out, &trained, &metrics)?;
    print_metrics_table(&metrics);
    println!(
        "wrote {}/{{model.safetensors,config.json,metrics.json}}",
        a.out.display()
    );
    Ok(())
}

fn data_name(version: &str) -> String {
    if version == crate::eval::scenario::HIGHWAY_ENV {
        "highway-env IDM/MOBIL expert episodes".into()
    } else {
        format!("nuScenes {version}")
    }
}

fn print_metrics_table(m: &MetricsFile) {
    println!(
        "{} — {} loss, seed {}, best epoch {} — {}",
        m.encoding, m.loss, m.seed, m.best_epoch, m.data
    );
    println!(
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
    let row = |name: &str, split: &str, x: &OpenLoopMetrics| {
        println!(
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
        )
    };
    let both = |name: &str, s: &SplitMetrics| {
        row(name, "train", &s.train);
        row(name, "val", &s.val);
    };
    both(&m.encoding.to_string(), &m.model);
    both("constant-velocity", &m.constant_velocity);
    both("linear-regression", &m.linear_regression);
    println!(
        "({} windows train, {} val; data: {})",
        m.model.train.windows, m.model.val.windows, m.attribution
    );
}

fn cmd_eval(a: EvalArgs) -> Result<()> {
    let cfg = read_config(&a.checkpoint)?;
    let (_, planner) = load_planner(&a.checkpoint)?;
    if cfg.data.version != a.data.version {
        bail!(
            "checkpoint {} was trained on {} but --version is {}",
            a.checkpoint.display(),
            cfg.data.version,
            a.data.version
        );
    }
    let root = resolve_dataroot(a.data.dataroot.as_deref())?;
    let load = |names: &[String]| {
        load_nuscenes(
            &root,
            &LoadOptions {
                version: a.data.version.clone(),
                scenes: Some(names.to_vec()),
                load_maps: false,
            },
        )
    };
    let train_logs = load(&cfg.data.train_scenes)?;
    let val_logs = load(&cfg.data.val_scenes)?;
    let (model, cv, lr) = split_metrics(&cfg.train, &planner, &train_logs, &val_logs)?;
    let metrics = MetricsFile {
        attribution: cfg.attribution.clone(),
        data: format!(
            "nuScenes {} ({} train scenes, {} val scenes)",
            a.data.version,
            train_logs.len(),
            val_logs.len()
        ),
        encoding: cfg.train.encoding,
        loss: cfg.train.loss,
        seed: cfg.train.seed,
        best_epoch: cfg.best_epoch,
        model,
        constant_velocity: cv,
        linear_regression: lr,
        history: Vec::new(),
    };
    print_metrics_table(&metrics);
    Ok(())
}

fn cmd_compare(a: CompareArgs) -> Result<()> {
    if a.seeds == 0 {
        bail!("--seeds must be at least 1");
    }
    if a.cv == 1 {
        bail!("--cv needs at least 2 folds (or 0 to turn it off)");
    }
    let base = a.spec.spec(Encoding::Relative, Loss::L1, a.seed);
    base.validate()?;
    let train_logs = load_split(&a.data, "train")?;
    let val_logs = load_split(&a.data, "val")?;
    let opts = CompareOptions {
        base,
        encodings: a.encodings.clone(),
        losses: a.losses.clone(),
        seeds: a.seeds,
        cv_folds: a.cv,
        bootstrap: a.bootstrap,
        threads: a.threads,
        data_label: format!(
            "nuScenes {} ({} train scenes: {}; {} val scenes: {})",
            a.data.version,
            train_logs.len(),
            train_logs
                .iter()
                .map(|l| l.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
            val_logs.len(),
            val_logs
                .iter()
                .map(|l| l.name.as_str())
                .collect::<Vec<_>>()
                .join(", ")
        ),
        version: a.data.version.clone(),
    };
    let started = std::time::Instant::now();
    let report = run_compare(&opts, &train_logs, &val_logs)?;
    let command = format!("sim-eval compare --seeds {} --cv {}", a.seeds, a.cv);
    let md = render_markdown(&report, &command);
    write_atomic(&a.report, md.as_bytes())?;
    let json_path = a.report.with_extension("json");
    write_json(&json_path, &report).with_context(|| format!("writing {}", json_path.display()))?;
    print!("{md}");
    eprintln!(
        "compare took {:.1} s; wrote {} and {}",
        started.elapsed().as_secs_f64(),
        a.report.display(),
        json_path.display()
    );
    Ok(())
}

/// Print an error chain and return the process exit code.
pub fn report_error(e: &anyhow::Error) -> std::process::ExitCode {
    eprintln!("error: {e:#}");
    std::process::ExitCode::FAILURE
}

fn cmd_list() -> Result<()> {
    for (name, desc) in scenario::list()? {
        println!("{name:<36} {desc}");
    }
    Ok(())
}

fn cmd_run(a: RunArgs) -> Result<()> {
    let sc = scenario::load(&a.scenario)?;
    let ctx = a.common.context()?;
    let started = std::time::Instant::now();
    let out = run_scenario(&ctx, &sc)?;
    let elapsed = started.elapsed().as_secs_f64();
    let json = a.reports.join(format!("{}.json", sc.name));
    let png = a.reports.join(format!("{}.png", sc.name));
    write_report(&json, &out.report)?;
    crate::output::plot::plot_drift(&out.report, &png)?;
    print!("{}", render_table(&out.report));
    eprintln!(
        "{} in {elapsed:.2} s; wrote {} and {}",
        sc.name,
        json.display(),
        png.display()
    );
    if let Some(rrd) = a.rrd {
        let path = if rrd.as_os_str().is_empty() {
            PathBuf::from("artifacts").join(format!("{}.rrd", sc.name))
        } else {
            rrd
        };
        record(&sc, &out, &path)?;
    }
    Ok(())
}

fn record(
    sc: &scenario::LoadedScenario,
    out: &crate::eval::run::RunOutput,
    path: &std::path::Path,
) -> Result<()> {
    let opts = crate::output::recording::RecordOptions {
        max_episodes: sc.scenario.record.max_episodes,
    };
    let n = crate::output::recording::record_run(path, &format!("sim-eval/{}", sc.name), out, &opts)?;
    let size = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0);
    eprintln!(
        "recorded {n} episode(s) of {} into {} ({:.2} MB)",
        sc.name,
        path.display(),
        size as f64 / 1e6
    );
    Ok(())
}

fn cmd_record_artifacts(a: RecordArtifactsArgs) -> Result<()> {
    let names = if a.scenarios.is_empty() {
        scenario::list()?.into_iter().map(|(n, _)| n).collect()
    } else {
        a.scenarios.clone()
    };
    let ctx = a.common.context()?;
    for name in names {
        let sc = scenario::load(&name)?;
        let out = run_scenario(&ctx, &sc)?;
        record(&sc, &out, &a.out.join(format!("{}.rrd", sc.name)))?;
    }
    Ok(())
}

fn cmd_bench(a: BenchArgs) -> Result<()> {
    bail!("TEMP {:?}", a.out);
}
fn cmd_check(a: CheckArgs) -> Result<()> {
    let mut ctx = a.common.context()?;
    ctx.progress = a.format == CheckFormat::Table;
    let opts = crate::eval::check::CheckOptions {
        scenarios: a.scenarios.clone(),
        all: a.all,
        update: a.update,
        baselines_dir: a.baselines.clone(),
    };
    let outcome = crate::eval::check::run_check(&ctx, &opts)?;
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
        bail!(
            "drift regression: {} metric(s) failed their tolerance",
            outcome
                .rows
                .iter()
                .filter(|r| r.status == crate::eval::check::Status::Fail)
                .count()
        );
    }
    Ok(())
}
