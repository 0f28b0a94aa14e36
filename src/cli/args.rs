//! Command-line arguments (clap derive). Everything here is parsing: the commands that run
//! are in [`super::commands`].

use clap::{Args, Parser, Subcommand, ValueEnum};
use std::path::PathBuf;

use crate::data::resolve_dataroot;
use crate::eval::RunContext;
use crate::learn::train::{TrainMode, TrainSpec};
use crate::observation::{Frame, InputSet};
use crate::planner::encoding::{Encoding, Loss};

#[derive(Parser, Debug)]
#[command(
    name = "sim-eval",
    version,
    about = "Closed-loop evaluator for learned driving planners (nuScenes, kinematic/rapier2d, highway-env)"
)]
pub struct Cli {
    /// Python venv for highway-env and ScenarioNet (holds lib/python3.X/site-packages)
    /// [default: $VIRTUAL_ENV, else the repository's .venv]
    #[arg(long, global = true)]
    pub python_env: Option<PathBuf>,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Train a planner (behaviour cloning, or on-policy data with `--mode perturb|dagger`) and
    /// write a checkpoint folder.
    Train(TrainArgs),
    /// Print the open-loop metrics table of a checkpoint on its train and val splits.
    Eval(EvalArgs),
    /// Train every input set × encoding × loss over K seeds (val split and scene cross-validation) and
    /// write reports/open-loop.md and reports/open-loop.json.
    Compare(CompareArgs),
    /// Run a named scenario closed loop (scenarios/NAME.toml, or a path to a .toml file):
    /// prints the metrics table, writes reports/NAME.json and reports/NAME.png.
    Run(RunArgs),
    /// The A/A test of the verdicts: train every learned row of each scenario under disjoint
    /// seed sets, compare each with itself, and report the share of false "holds" (writes
    /// reports/calibration.json).
    Calibrate(CalibrateArgs),
    /// Combine the shard files of `run --shard k/N` (a complete set per scenario) into the
    /// reports the unsharded runs write, byte for byte.
    Merge(MergeArgs),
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
    /// Folder of the shard file with `--shard` (check.shard-k-of-N.json): `sim-eval merge`
    /// combines a complete set into the unsharded check's table and exit status.
    #[arg(long, default_value = "shards")]
    pub shard_dir: PathBuf,
    /// Check in this many processes at once (each with --threads / N threads; they take the
    /// scenarios from one queue, the most expensive first, and their outcomes are merged): a
    /// highway-env scenario holds its process's embedded interpreter for its whole run, so
    /// only a second process puts a second core to work.
    #[arg(long, default_value_t = 1, conflicts_with = "shard")]
    pub processes: usize,
    /// The work queue of one process of `check --processes` (internal): take the unclaimed
    /// scenarios, most expensive first, instead of a fixed share.
    #[arg(long, hide = true, requires = "shard")]
    pub queue: Option<PathBuf>,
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
    /// Worker threads for training, episodes and rollouts [default: all cores] (results do
    /// not depend on it).
    #[arg(long, default_value_t = default_threads(), value_parser = parse_threads)]
    pub threads: usize,
    /// Do only shard k of N of the work (training jobs and episode batches, 1 ≤ k ≤ N) and
    /// write a shard file instead of the report; `sim-eval merge` combines a complete set
    /// into the report the unsharded run writes, byte for byte.
    #[arg(long, value_name = "k/N")]
    pub shard: Option<crate::eval::shard::Shard>,
}

/// Most worker threads accepted: more than this many cores are not seen on one machine, and
/// a typo such as 100000 would only cost thread start-up.
pub const MAX_THREADS: usize = 1024;

fn parse_threads(s: &str) -> Result<usize, String> {
    let n: usize = s
        .parse()
        .map_err(|_| format!("--threads {s:?} is not a whole number"))?;
    if !(1..=MAX_THREADS).contains(&n) {
        return Err(format!(
            "--threads must be within 1..={MAX_THREADS}, got {n}"
        ));
    }
    Ok(n)
}

impl RunCommon {
    /// The run context, with the command line's `--python-env`.
    pub fn context(&self, python_env: Option<PathBuf>) -> RunContext {
        RunContext {
            // Unresolved stays empty; the loader then names --dataroot and NUSCENES_DATAROOT
            // (highway-env scenarios need no data root).
            dataroot: resolve_dataroot(self.dataroot.as_deref()).unwrap_or_default(),
            cache_dir: self.cache_dir.clone(),
            threads: self.threads,
            progress: true,
            python_env,
            shard: self.shard.unwrap_or(crate::eval::shard::Shard::ALL),
        }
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
    #[arg(long, num_args = 0..=1, value_name = "PATH", conflicts_with = "shard")]
    pub rrd: Option<Option<PathBuf>>,
    /// Folder of the shard file with `--shard` (NAME.shard-k-of-N.json).
    #[arg(long, default_value = "shards")]
    pub shard_dir: PathBuf,
    /// Run in this many processes at once (shards 1/N … N/N, each with --threads / N
    /// threads, merged into the same report): highway-env episodes step a process's embedded
    /// interpreter one at a time, so only more processes run them in parallel.
    #[arg(long, default_value_t = 1, conflicts_with_all = ["shard", "rrd"])]
    pub processes: usize,
}

#[derive(Args, Debug)]
pub struct MergeArgs {
    /// Shard files, or folders of them (every `*.shard-*-of-*.json` inside), of one or more
    /// runs: each run's complete set is merged into its report.
    #[arg(required = true)]
    pub inputs: Vec<PathBuf>,
    /// Report folder (NAME.json and NAME.png are written there).
    #[arg(long, default_value = "reports")]
    pub reports: PathBuf,
}

#[derive(Args, Debug)]
pub struct CalibrateArgs {
    /// Scenario names or .toml paths [default: nuscenes-mini-cv, nuscenes-mini-cv-inputs,
    /// nuscenes-mini-cv-dagger-perturbed, the cross-validated ones behind the README headline].
    pub scenarios: Vec<String>,
    /// Disjoint training-seed sets (the scenario's seeds shifted by their span: 0–4, 5–9, …);
    /// every pair of sets is compared.
    #[arg(long, default_value_t = 3)]
    pub seed_sets: usize,
    /// The JSON report.
    #[arg(long, default_value = "reports/calibration.json")]
    pub out: PathBuf,
    #[command(flatten)]
    pub common: RunCommon,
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

/// `sim-eval bench` runs the benchmark binary `sim-eval-bench` (built beside `sim-eval`) with
/// these arguments; `sim-eval bench --help` lists them.
#[derive(Args, Debug)]
#[command(disable_help_flag = true)]
pub struct BenchArgs {
    /// Arguments for sim-eval-bench.
    #[arg(trailing_var_arg = true, allow_hyphen_values = true)]
    pub args: Vec<String>,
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
    /// State dropout (PlanTF): the probability, per sample and epoch, of dropping the ego
    /// history and status (needs a scene input besides `ego`).
    #[arg(long, default_value_t = 0.0)]
    pub state_dropout: f64,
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
    pub fn spec(&self, encoding: Encoding, loss: Loss, seed: u64) -> TrainSpec {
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
            inputs: InputSet::ego(),
            state_dropout: self.state_dropout,
            stride_s: self.stride,
            agents_vehicles: self.agents == Some(AgentsArg::Vehicles),
            augment_mirror: self.augment == AugmentArg::Mirror,
            early_stopping: self.early_stopping,
            holdout_scenes: self.holdout_scenes,
            ..TrainSpec::default()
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
    /// Input groups, e.g. `ego`, `ego,route`, `all` (ego, route, agents, drivable).
    #[arg(long, value_parser = InputSet::parse, default_value = "ego")]
    pub inputs: InputSet,
    #[command(flatten)]
    pub spec: SpecArgs,
    /// Training data: `bc` (behaviour cloning on the log windows), `perturb` (plus K = 4
    /// perturbed copies of each window, ±1.5 m, ±10°, labelled by the recovery expert) or
    /// `dagger` (behaviour cloning, then N = 4 rounds of closed-loop rollouts on the train
    /// scenes labelled by the recovery expert, aggregated and retrained; nuScenes/ScenarioNet
    /// only). See docs/onpolicy.md.
    #[arg(long, value_enum, default_value_t = TrainMode::Bc)]
    pub mode: TrainMode,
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
    /// Input sets to compare (space separated; groups within a set joined by `+` or `,`),
    /// e.g. `--inputs ego ego+route all`.
    #[arg(long, value_parser = InputSet::parse, num_args = 1.., default_value = "ego")]
    pub inputs: Vec<InputSet>,
    #[command(flatten)]
    pub spec: SpecArgs,
    /// Re-train every learned row with this many more seeds (the next ones after `--seeds`)
    /// and say for every comparison whether its verdict replicated; 0: no replication.
    #[arg(long, default_value_t = 5)]
    pub replicate_seeds: usize,
    /// Worker threads (each trains one model at a time) [default: all cores].
    #[arg(long, default_value_t = default_threads(), value_parser = parse_threads)]
    pub threads: usize,
    /// Markdown report path (a JSON twin is written beside it).
    #[arg(long, default_value = "reports/open-loop.md")]
    pub report: PathBuf,
    /// Train only shard k of N of the jobs (1 ≤ k ≤ N) and write a shard file to
    /// `--shard-dir` (open-loop.shard-k-of-N.json); `sim-eval merge` writes the report.
    #[arg(long, value_name = "k/N")]
    pub shard: Option<crate::eval::shard::Shard>,
    /// Folder of the shard file with `--shard`.
    #[arg(long, default_value = "shards")]
    pub shard_dir: PathBuf,
}

pub fn default_threads() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run_args(argv: &[&str]) -> RunArgs {
        match Cli::try_parse_from(argv).expect("parses").command {
            Command::Run(a) => a,
            other => panic!("not run: {other:?}"),
        }
    }

    #[test]
    fn rrd_takes_an_optional_path_anywhere_on_the_line() {
        assert_eq!(run_args(&["sim-eval", "run", "expert-replay"]).rrd, None);
        // The README's form: the flag last, without a value.
        assert_eq!(
            run_args(&["sim-eval", "run", "expert-replay", "--rrd"]).rrd,
            Some(None)
        );
        let a = run_args(&["sim-eval", "run", "--rrd", "x.rrd", "expert-replay"]);
        assert_eq!(
            (a.rrd, a.scenario.as_str()),
            (Some(Some("x.rrd".into())), "expert-replay")
        );
    }
}
