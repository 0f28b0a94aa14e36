//! `sim-eval-bench` (run as `sim-eval bench`): the project's speed figures, every peer
//! measured side by side in one invocation so that they share the machine's load. It lives
//! outside the library (`src/`): it only calls the library's public API.
//!
//! 1. **Training throughput** of the default MLP (16 → 256 → 256 → 12, ReLU, AdamW, L1 loss,
//!    relative encoding, batch 256) on seeded random data: the default trainer
//!    ([`sim_eval::learn::mlp_fast`]) and burn flex (single-threaded: this build enables neither
//!    burn-flex's `rayon` nor its `simd` feature), their timed chunks interleaved, against
//!    PyTorch on the CPU with one thread, run as a subprocess (`python/bench_torch.py`,
//!    embedded in the binary and fed to the interpreter on stdin, or a file given in
//!    [`BenchOptions::torch_script`]).
//! 2. **Achieved FLOP/s** of the training steps (≈ 6·batch·Σ in·out per step: forward 2,
//!    backward 4) against a square f32 matmul on one thread in the same run, through the fast
//!    trainer's own sgemm and through burn flex (the `gemm` crate). Training chunks and sgemm
//!    matmuls are also interleaved round by round ([`paired_rounds`]); the goal's figure is
//!    the training step's best chunk in the run ÷ the sgemm's best matmul in the run
//!    ([`best_over_best`]), so a moment of other load on one side does not decide it.
//! 3. **Closed-loop simulated steps per second**, kinematic and rapier2d, with the scenario's
//!    learned planner replanning at 2 Hz on one thread, open-loop counterpart off, and the
//!    kinematic backend again with a planner that reads every scene group
//!    ([`scene_aware_planner`]); plus a per-component profile with plain timers (each part
//!    replayed alone over the recorded episodes). Beside them, highway-env's frames/s through
//!    the bridge in the same run, and each kinematic figure as a multiple of it (goal
//!    [`GOAL_OVER_HIGHWAY_ENV`] with the scene-aware inputs). Both sides get one estimator:
//!    the best of 3 rounds of about a second each ([`CLOSED_LOOP_ROUNDS`]); the closed loop's
//!    mean over its rounds is reported beside it. Then 5 more rounds of each, interleaved
//!    ([`paired_over_bridge`]); the goal's figure is the scene-aware lockstep's best round in
//!    the run ÷ highway-env's best round in the run ([`best_over_best`]): the VM's speed
//!    drifts by a third over minutes, and each side gets its least disturbed moment.
//! 4. **`sim-eval run` wall time** of the scenario ([`run::run_scenario`]) with a warm planner
//!    cache, split into its log loading, planner building and episodes.
//! 5. **trainval loading** (with a trainval root): sim-eval's loader against the devkit.
//! 6. **One DAgger iteration** on mini_train ([`dagger_bench`], issue #15), inputs ego+route
//!    and ego: rollouts with labels, and the retraining fit, against 30 s.
//! 7. **Verdict wall time** (`--verdicts`, [`verdict_bench`], issue #10): `sim-eval compare
//!    --seeds 5` and `sim-eval run nuscenes-mini-cv` through the CLI's own functions, from an
//!    empty planner cache, each and their sum against 300 s.
//!
//! 8. **Scaling** (`--scaling`, [`scaling`], issue #33): `run nuscenes-mini-cv` from an
//!    empty cache and warm, with 1 thread and with every core.
//!
//! Timings on a shared machine are noisy: the report carries the load average before and
//! after, and every section's process CPU time against its wall time (a ratio below 1 means
//! the process was waiting for a core).

mod scaling;

use anyhow::{Context, Result, bail};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor, TensorData};
use clap::Parser;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};
use std::fmt::Write as _;
use std::hint::black_box;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use sim_eval::data::types::DrivingLog;
use sim_eval::eval::RunContext;
use sim_eval::eval::planners::{Driver, SharedPlanner, build_planners};
use sim_eval::eval::run::run_scenario;
use sim_eval::eval::scenario;
use sim_eval::eval::sources::{SCENARIONET_VERSION, source_logs};
use sim_eval::learn::mlp_fast::{FastTrainer, Isa, init_layers};
use sim_eval::learn::model::TrainBackend;
use sim_eval::learn::model::{
    Mlp, ModelConfig, OptimConfig, Trainer, encoding_loss, training_device,
};
use sim_eval::learn::train::TrainSpec;
use sim_eval::observation::{Frame, InputSet, LogScene, N_FEATURES, N_OUT, Normalizer, ObsSpec};
use sim_eval::planner::encoding::{Encoding, Loss};
use sim_eval::planner::learned::{InferenceMlp, LearnedPlanner};
use sim_eval::planner::{LogExpert, Planner};
use sim_eval::sim::dynamics::DynamicsKind;
use sim_eval::sim::log_replay::{LoopConfig, agents_at, drive_logs_probed, episode_starts};
use sim_eval::sim::rollout::{Probe, Stage};
use sim_eval::sim::trace::{SIM_DT, SIM_DT_US, STEPS_PER_REPLAN};

/// Report format tag.
pub const BENCH_FORMAT: &str = "sim-eval-bench-v2";
/// Goal for the default trainer's throughput over PyTorch's (one thread).
pub const GOAL_TRAIN_OVER_TORCH: f64 = 1.2;
/// Goal for the training step's FLOP/s as a fraction of the 1024³ matmul rate.
pub const GOAL_TRAIN_FRACTION_OF_MATMUL: f64 = 0.85;
/// Goal for closed-loop throughput on one core with the kinematic backend.
pub const GOAL_SIM_STEPS_PER_S: f64 = 100_000.0;
/// Goal for the kinematic closed loop with the scene-aware inputs, as a multiple of
/// highway-env's frames per second through the bridge in the same run (issue #12).
pub const GOAL_OVER_HIGHWAY_ENV: f64 = 1000.0;
/// Rounds of each closed-loop measurement; the best is compared, as highway-env's rate is
/// the best of its [`sim_eval::sim::highway::bridge::BENCH_ROUNDS`].
pub const CLOSED_LOOP_ROUNDS: usize = sim_eval::sim::highway::bridge::BENCH_ROUNDS;
/// Goal for one DAgger iteration (rollouts, labels, retraining) on mini_train, seconds (#15).
pub const GOAL_DAGGER_ITERATION_S: f64 = 30.0;
/// Goal for `compare --seeds 5` plus `run nuscenes-mini-cv` from an empty cache, seconds (#10).
pub const GOAL_VERDICTS_S: f64 = 300.0;
/// Input sets of the DAgger section's rows.
pub const DAGGER_INPUTS: [&str; 2] = ["ego+route", "ego"];
/// Goal for `sim-eval run nuscenes-mini-val` with a warm planner cache, seconds.
pub const GOAL_RUN_WALL_S: f64 = 2.0;
/// The PyTorch side of the training benchmark.
pub const TORCH_SCRIPT: &str = include_str!("../../python/bench_torch.py");
/// How long the PyTorch subprocess may take before it is killed.
pub const TORCH_TIMEOUT: Duration = Duration::from_secs(300);

/// Which sections to run.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Sections {
    pub training: bool,
    pub flops: bool,
    pub closed_loop: bool,
    pub run: bool,
    /// One DAgger iteration on mini_train (issue #15).
    pub dagger: bool,
    /// `compare --seeds 5` and `run nuscenes-mini-cv` from an empty planner cache (issue
    /// #10): minutes, so off unless asked for (`--verdicts`).
    pub verdicts: bool,
}

impl Default for Sections {
    fn default() -> Self {
        Sections {
            training: true,
            flops: true,
            closed_loop: true,
            run: true,
            dagger: true,
            verdicts: false,
        }
    }
}

/// What `sim-eval bench` measures and with what.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    /// nuScenes data root (holds `v1.0-mini/` and `maps/`). `None`: sections 3 and 4 are
    /// reported as skipped.
    pub dataroot: Option<PathBuf>,
    /// Planner cache (as `sim-eval run --cache-dir`); sections 3 and 4 train into it once.
    pub cache_dir: PathBuf,
    /// Scenario whose planner and episodes sections 3 and 4 use (a name in `scenarios/` or a
    /// `.toml` path).
    pub scenario: String,
    /// Python interpreter with torch (a venv from `python/bench-requirements.txt`). `None`:
    /// PyTorch is reported as not available.
    pub torch_python: Option<PathBuf>,
    /// Run this file instead of the embedded copy of `python/bench_torch.py`.
    pub torch_script: Option<PathBuf>,
    /// The fast trainer's sgemm kernel; `None`: the fastest this CPU has (what `Trainer`
    /// uses). Every kernel gives the same bits, so another one only changes the speed.
    pub fast_kernel: Option<Isa>,
    /// Timed training steps (each trainer and PyTorch alike).
    pub train_steps: usize,
    /// Untimed steps before them.
    pub warmup_steps: usize,
    /// The timed steps run in this many separately timed chunks; the fastest is compared.
    pub rounds: usize,
    /// Training batch size.
    pub batch: usize,
    /// Side of the square f32 matmul that gives the machine's reference rate.
    pub matmul_n: usize,
    /// Timed matmuls (half before the training section, half after); the best is the
    /// reference.
    pub matmul_reps: usize,
    /// Each closed-loop backend repeats passes over all episodes until this much wall time,
    /// in each of its [`CLOSED_LOOP_ROUNDS`] rounds.
    pub closed_loop_min_s: f64,
    /// Also time the closed loop's parts one by one (section 3).
    pub profile: bool,
    /// Worker threads of the timed `run_scenario` (section 4), as `sim-eval run --threads`.
    pub threads: usize,
    pub sections: Sections,
    /// Seed of the random training data and of the weights.
    pub seed: u64,
}

impl Default for BenchOptions {
    fn default() -> Self {
        BenchOptions {
            dataroot: None,
            cache_dir: PathBuf::from("cache/planners"),
            scenario: "nuscenes-mini-val".into(),
            torch_python: None,
            torch_script: None,
            fast_kernel: None,
            train_steps: 300,
            warmup_steps: 20,
            rounds: 5,
            batch: 256,
            matmul_n: 1024,
            matmul_reps: 10,
            closed_loop_min_s: 1.0,
            profile: true,
            threads: std::thread::available_parallelism().map_or(1, |n| n.get()),
            sections: Sections::default(),
            seed: 0,
        }
    }
}

impl BenchOptions {
    /// The fast trainer's kernel: [`Self::fast_kernel`] or the best available.
    pub fn kernel(&self) -> Isa {
        self.fast_kernel.unwrap_or_else(Isa::best)
    }
}

/// A measurement, or why there is none.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome<T> {
    Measured(T),
    NotAvailable(String),
}

impl<T> Outcome<T> {
    pub fn measured(&self) -> Option<&T> {
        match self {
            Outcome::Measured(t) => Some(t),
            Outcome::NotAvailable(_) => None,
        }
    }
}

/// The machine and its load.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MachineInfo {
    pub cpu_model: Option<String>,
    /// `/proc/cpuinfo`'s "cpu family", "model" and "stepping": what tells CPU generations
    /// apart where the model name does not (a VM's "AMD EPYC" is more than one kind).
    #[serde(default)]
    pub cpu_id: Option<CpuId>,
    /// The vector instruction set the kernels use here ([`Isa::best`]).
    #[serde(default)]
    pub simd: Option<String>,
    /// Level-2 cache per core, KiB (sysfs, CPU 0).
    #[serde(default)]
    pub l2_kib: Option<u64>,
    pub logical_cpus: usize,
    /// 1-minute load average when the bench started and when it ended.
    pub load_avg_start: Option<f64>,
    pub load_avg_end: Option<f64>,
    /// `release` or `debug` (a debug build's numbers mean nothing).
    pub build: String,
}

/// Wall and CPU time of a timed loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Timing {
    pub wall_s: f64,
    /// Process CPU time (user + system, all threads) over the same span; `None` off Linux.
    pub cpu_s: Option<f64>,
}

impl Timing {
    /// CPU time / wall time: ≈ 1 for a single busy thread that had a core to itself.
    pub fn cpu_ratio(&self) -> Option<f64> {
        self.cpu_s.map(|c| c / self.wall_s)
    }
}

/// Training throughput of one framework.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Throughput {
    pub steps: usize,
    pub batch: usize,
    /// The timed steps run in this many chunks, each timed on its own.
    pub rounds: usize,
    /// All chunks together.
    pub timing: Timing,
    /// Over all chunks together.
    pub samples_per_s: f64,
    /// Of the fastest chunk (the least disturbed by other load): the number compared.
    pub best_samples_per_s: f64,
    pub median_samples_per_s: f64,
    /// Of the fastest chunk.
    pub ms_per_step: f64,
    /// Loss of the first and last timed step (both frameworks train the same problem).
    pub loss_first: f64,
    pub loss_last: f64,
}

/// Where a fast training step's time goes (each phase's median over the steps).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FastBreakdown {
    pub steps: usize,
    /// Forward (fused bias + ReLU) and the loss with its gradient.
    pub forward_ms: f64,
    /// Backward with each layer's AdamW update fused in as soon as its gradients are ready.
    pub backward_update_ms: f64,
}

/// Where a burn training step's time goes (same steps, each phase's median over the steps).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepBreakdown {
    pub steps: usize,
    /// Tensors from the batch, forward, loss, loss read-back.
    pub forward_ms: f64,
    /// `backward()` and gradient collection.
    pub backward_ms: f64,
    /// AdamW update.
    pub optimizer_ms: f64,
}

/// The PyTorch run, as `bench_torch.py` reports it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TorchThroughput {
    pub torch_version: String,
    pub python: String,
    pub threads: usize,
    pub throughput: Throughput,
}

/// Section 1.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingBench {
    /// e.g. `16-256-256-12`.
    pub model: String,
    pub optimizer: String,
    pub loss: String,
    pub warmup_steps: usize,
    /// The default trainer ([`sim_eval::learn::mlp_fast`]), and the sgemm kernel it ran.
    pub fast: Throughput,
    pub fast_kernel: String,
    pub fast_breakdown: FastBreakdown,
    /// The burn reference trainer ([`TrainBackend::Burn`]).
    pub burn: Throughput,
    pub burn_breakdown: StepBreakdown,
    pub torch: Outcome<TorchThroughput>,
    /// Fast samples/s ÷ PyTorch samples/s (best chunks; goal [`GOAL_TRAIN_OVER_TORCH`]).
    pub ratio_fast_over_torch: Option<f64>,
    /// burn samples/s ÷ PyTorch samples/s.
    pub ratio_burn_over_torch: Option<f64>,
    /// The same three trainers on the scene-aware network (inputs ego, route, agents and
    /// drivable: 124 features), where the first layer is 7.75× wider.
    #[serde(default)]
    pub scene_aware: Option<ModelVsTorch>,
}

/// The trainers on one more network shape, side by side with PyTorch in the same run.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelVsTorch {
    pub model: String,
    pub fast: Throughput,
    pub burn: Throughput,
    pub torch: Outcome<TorchThroughput>,
    pub ratio_fast_over_torch: Option<f64>,
    pub ratio_burn_over_torch: Option<f64>,
}

/// Section 2.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FlopsBench {
    /// Σ in·out over the layers.
    pub weights: usize,
    /// 6·batch·Σ in·out.
    pub flops_per_step: f64,
    /// Achieved by the default (fast) training step of section 1 (`None` when it did not run).
    pub train_gflops: Option<f64>,
    /// Achieved by the burn training step.
    pub burn_train_gflops: Option<f64>,
    /// Achieved by the PyTorch step.
    pub torch_gflops: Option<f64>,
    pub matmul_n: usize,
    pub matmul_reps: usize,
    /// The fast trainer's sgemm kernel (`avx512`, `avx2+fma`, `scalar`).
    pub matmul_kernel: String,
    /// Best and median f32 matmul rate (2·n³ per matmul), one thread, through the fast
    /// trainer's sgemm.
    pub matmul_gflops_best: f64,
    pub matmul_gflops_median: f64,
    /// The same through burn flex (the `gemm` crate).
    pub burn_matmul_gflops_best: f64,
    pub burn_matmul_gflops_median: f64,
    /// train_gflops ÷ matmul_gflops_best: two bests taken at different moments, so it
    /// moves with the machine's speed between them.
    pub train_fraction_of_matmul: Option<f64>,
    /// burn_train_gflops ÷ burn_matmul_gflops_best.
    pub burn_train_fraction_of_matmul: Option<f64>,
    /// The interleaved measurement ([`paired_rounds`]): per round, a chunk of fast training
    /// steps and the sgemm timed right after it. Absent in reports written before it existed.
    #[serde(default)]
    pub paired: Vec<PairedRound>,
    /// The fast step's best chunk over section 1's chunks and [`Self::paired`]'s ÷ the
    /// sgemm's best over every matmul (before, after and interleaved with the training): each
    /// side's least disturbed moment in the run (goal [`GOAL_TRAIN_FRACTION_OF_MATMUL`]).
    #[serde(default)]
    pub train_fraction_best_of_all: Option<f64>,
}

/// One round of the paired training-step / sgemm measurement.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PairedRound {
    /// The fast training step's rate over the round's chunk of steps.
    pub train_gflops: f64,
    /// The sgemm's rate on the n×n×n matmul timed right after the chunk.
    pub matmul_gflops: f64,
}

impl PairedRound {
    pub fn fraction(&self) -> f64 {
        self.train_gflops / self.matmul_gflops
    }
}

/// One part of a closed-loop step.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ProfilePart {
    pub part: String,
    /// Nanoseconds per simulated step (parts that run per replan are spread over its 5 steps).
    pub ns_per_step: f64,
    /// Of the timed closed loop's time per step.
    pub share: f64,
}

/// One dynamics backend's closed loop.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BackendBench {
    pub dynamics: String,
    /// The planner driving these passes, and the input groups it reads.
    #[serde(default)]
    pub planner: String,
    #[serde(default)]
    pub inputs: String,
    /// Whether every episode ran at once in lockstep (one batched planner call per replan
    /// step across the episodes), or one episode after the other.
    #[serde(default)]
    pub lockstep: bool,
    /// Passes over all episodes in the best round.
    pub passes: usize,
    /// Steps, timing, rate and time per step of the best of [`Self::rounds`] rounds (each
    /// at least `closed_loop_min_s` of passes): the figure compared, the estimator
    /// highway-env's rate gets.
    pub steps: usize,
    pub timing: Timing,
    pub steps_per_s: f64,
    pub ns_per_step: f64,
    #[serde(default)]
    pub rounds: usize,
    /// Over every round.
    #[serde(default)]
    pub mean_steps_per_s: f64,
    /// The parts timed one at a time; the last entry is what they leave unexplained.
    pub profile: Vec<ProfilePart>,
}

/// Section 3.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopBench {
    pub scenario: String,
    pub scenes: Vec<String>,
    pub episodes: usize,
    pub horizon_s: f64,
    pub steps_per_episode: usize,
    pub replan_hz: f64,
    /// Collision-partner agent boxes per simulated step (what `agents_at` interpolates and
    /// rapier2d simulates as kinematic bodies), averaged over the episodes' steps.
    pub mean_agents_per_step: f64,
    pub planner: String,
    /// Building the scenario's planners (training them when the cache was cold); not part
    /// of any throughput.
    pub planner_prep_s: f64,
    pub backends: Vec<BackendBench>,
    pub goal_steps_per_s: f64,
}

/// Section 4.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunBench {
    pub scenario: String,
    pub threads: usize,
    pub episodes_per_planner: usize,
    pub planners: usize,
    /// Whole `run_scenario` with the planner cache warm.
    pub wall_s: f64,
    /// Its parts, timed separately right after: loading the driven scenes with maps, and
    /// building the planners from the cache (which loads and hashes the train scenes).
    pub load_logs_s: f64,
    pub build_planners_s: f64,
    /// wall − (load logs + build planners): the episodes and their metrics.
    pub episodes_s: f64,
    pub goal_s: f64,
}

/// One row of the DAgger section: iteration 1 of a DAgger run with one input set.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DaggerRow {
    pub inputs: String,
    pub epochs: usize,
    pub hidden: Vec<usize>,
    /// Closed-loop rollouts of the iteration.
    pub episodes: usize,
    /// Labelled replans they added (before mirroring).
    pub new_samples: usize,
    /// Training samples of the retraining fit (the aggregate, mirrored copies included).
    pub dataset_size: usize,
    /// Rollouts with their labels, seconds.
    pub rollout_s: f64,
    /// The fit on the aggregate, seconds.
    pub fit_s: f64,
    /// rollout_s + fit_s.
    pub total_s: f64,
}

/// The DAgger section (issue #15).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DaggerBench {
    pub version: String,
    pub split: String,
    pub scenes: Vec<String>,
    /// Loading the split (with maps, as `train` loads it), seconds; not part of any row.
    pub load_s: f64,
    pub rows: Vec<DaggerRow>,
    pub goal_s: f64,
}

/// One command of the verdict section, timed as the user runs it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TimedCommand {
    /// The command line (its temporary output paths left out).
    pub command: String,
    pub wall_s: f64,
    pub cpu_s: Option<f64>,
}

/// The verdict section (issue #10): `compare --seeds 5` and `run nuscenes-mini-cv`, each
/// from an empty planner cache, one after the other.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VerdictBench {
    pub threads: usize,
    pub compare: TimedCommand,
    pub run: TimedCommand,
    pub total_s: f64,
    pub goal_s: f64,
}

/// Everything `sim-eval bench` measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BenchReport {
    pub format: String,
    pub machine: MachineInfo,
    pub training: Outcome<TrainingBench>,
    pub flops: Outcome<FlopsBench>,
    pub closed_loop: Outcome<ClosedLoopBench>,
    pub run: Outcome<RunBench>,
    /// Absent in reports written before the section existed.
    #[serde(default = "off")]
    pub dagger: Outcome<DaggerBench>,
    #[serde(default = "off")]
    pub verdicts: Outcome<VerdictBench>,
}

fn off<T>() -> Outcome<T> {
    Outcome::NotAvailable("section not selected".into())
}

fn no_data<T>() -> Outcome<T> {
    Outcome::NotAvailable("no nuScenes data root (--dataroot or $NUSCENES_DATAROOT)".into())
}

/// Run the selected sections.
pub fn run_bench(opts: &BenchOptions) -> Result<BenchReport> {
    if opts.batch == 0 || opts.train_steps == 0 {
        bail!("bench needs a positive batch and at least one training step");
    }
    let load_avg_start = load_avg();
    // Half the reference matmuls before the training section, half after it.
    let early_matmuls = if opts.sections.flops {
        (
            fast_matmul_rates(
                opts.matmul_n,
                opts.matmul_reps / 2,
                opts.seed,
                opts.kernel(),
            ),
            matmul_rates(opts.matmul_n, opts.matmul_reps / 2, opts.seed),
        )
    } else {
        (Vec::new(), Vec::new())
    };
    let training = if opts.sections.training {
        Outcome::Measured(training_bench(opts)?)
    } else {
        off()
    };
    let flops = if opts.sections.flops {
        Outcome::Measured(flops_bench(opts, training.measured(), early_matmuls))
    } else {
        off()
    };
    let needs_data = opts.sections.closed_loop || opts.sections.run;
    let data = match (&opts.dataroot, needs_data) {
        (Some(root), true) => Some(root.clone()),
        _ => None,
    };
    let mut prepared = false;
    let closed_loop = match (&data, opts.sections.closed_loop) {
        (_, false) => off(),
        (None, true) => no_data(),
        (Some(root), true) => {
            prepared = true;
            Outcome::Measured(closed_loop_bench(opts, root)?)
        }
    };
    let run = match (&data, opts.sections.run) {
        (_, false) => off(),
        (None, true) => no_data(),
        (Some(root), true) => Outcome::Measured(run_bench_section(opts, root, prepared)?),
    };
    let dagger = match (&opts.dataroot, opts.sections.dagger) {
        (_, false) => off(),
        (None, true) => no_data(),
        (Some(root), true) => Outcome::Measured(dagger_bench(root, &TrainSpec::default())?),
    };
    let verdicts = match (&opts.dataroot, opts.sections.verdicts) {
        (_, false) => Outcome::NotAvailable("not selected (--verdicts runs it)".into()),
        (None, true) => no_data(),
        (Some(root), true) => Outcome::Measured(verdict_bench(opts, root)?),
    };
    Ok(BenchReport {
        format: BENCH_FORMAT.into(),
        machine: MachineInfo {
            load_avg_start,
            ..machine_info()
        },
        training,
        flops,
        closed_loop,
        run,
        dagger,
        verdicts,
    })
}

/// The machine the bench runs on (CPU kind, cores, load average now).
fn machine_info() -> MachineInfo {
    let cpuinfo = std::fs::read_to_string("/proc/cpuinfo").ok();
    MachineInfo {
        cpu_model: cpuinfo
            .as_deref()
            .and_then(|t| cpuinfo_field(t, "model name"))
            .map(str::to_string),
        cpu_id: cpuinfo.as_deref().and_then(cpu_id),
        simd: Some(Isa::best().name().to_string()),
        l2_kib: l2_kib(),
        logical_cpus: std::thread::available_parallelism().map_or(1, |n| n.get()),
        load_avg_start: load_avg(),
        load_avg_end: load_avg(),
        build: if cfg!(debug_assertions) {
            "debug"
        } else {
            "release"
        }
        .into(),
    }
}

// ---------------------------------------------------------------------------------------
// Timing helpers

/// Process CPU time (user + system of all threads), seconds, from /proc/self/stat.
fn process_cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    // Fields after the command name's closing parenthesis start at field 3 (state).
    let rest = &stat[stat.rfind(')')? + 1..];
    let f: Vec<&str> = rest.split_whitespace().collect();
    let utime: f64 = f.get(11)?.parse().ok()?;
    let stime: f64 = f.get(12)?.parse().ok()?;
    // USER_HZ is 100 on every Linux ABI Rust targets.
    Some((utime + stime) / 100.0)
}

struct Stopwatch {
    wall: Instant,
    cpu: Option<f64>,
}

impl Stopwatch {
    fn start() -> Self {
        Stopwatch {
            cpu: process_cpu_s(),
            wall: Instant::now(),
        }
    }
    fn stop(&self) -> Timing {
        let wall_s = self.wall.elapsed().as_secs_f64();
        let cpu_s = match (self.cpu, process_cpu_s()) {
            (Some(a), Some(b)) => Some(b - a),
            _ => None,
        };
        Timing { wall_s, cpu_s }
    }
}

fn load_avg() -> Option<f64> {
    std::fs::read_to_string("/proc/loadavg")
        .ok()?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The first processor's value of field `name` in a `/proc/cpuinfo` text, trimmed.
fn cpuinfo_field<'a>(cpuinfo: &'a str, name: &str) -> Option<&'a str> {
    cpuinfo
        .lines()
        .find_map(|l| l.split_once(':').filter(|(k, _)| k.trim() == name))
        .map(|(_, v)| v.trim())
}

/// Family, model and stepping of a CPU (`/proc/cpuinfo`'s decimal fields).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CpuId {
    pub family: u32,
    pub model: u32,
    pub stepping: u32,
}

/// The first processor's [`CpuId`] in a `/proc/cpuinfo` text; `None` when a field is
/// missing or not a number (e.g. on a CPU that has no such fields).
fn cpu_id(cpuinfo: &str) -> Option<CpuId> {
    let field = |name: &str| -> Option<u32> { cpuinfo_field(cpuinfo, name)?.parse().ok() };
    Some(CpuId {
        family: field("cpu family")?,
        model: field("model")?,
        stepping: field("stepping")?,
    })
}

/// The level-2 cache of CPU 0, KiB (sysfs "512K", "1024K" or "1M").
fn l2_kib() -> Option<u64> {
    let dir = std::path::Path::new("/sys/devices/system/cpu/cpu0/cache");
    std::fs::read_dir(dir).ok()?.flatten().find_map(|e| {
        let read = |f: &str| std::fs::read_to_string(e.path().join(f)).ok();
        (read("level")?.trim() == "2").then_some(())?;
        parse_cache_size(read("size")?.trim())
    })
}

/// A sysfs cache size ("512K", "1M", "32768") in KiB.
fn parse_cache_size(s: &str) -> Option<u64> {
    let (num, mult) = match s.chars().last()? {
        'K' => (&s[..s.len() - 1], 1),
        'M' => (&s[..s.len() - 1], 1024),
        _ => return s.parse::<u64>().ok().map(|b| b / 1024),
    };
    num.parse::<u64>().ok().map(|v| v * mult)
}

fn secs(f: impl FnOnce()) -> f64 {
    let t = Instant::now();
    f();
    t.elapsed().as_secs_f64()
}

// ---------------------------------------------------------------------------------------
// 1. Training throughput

/// The default planner network and optimiser (as `TrainSpec::default()`).
fn default_model() -> (ModelConfig, OptimConfig) {
    let spec = TrainSpec::default();
    (
        spec.model_config(),
        OptimConfig {
            lr: spec.lr,
            weight_decay: spec.weight_decay,
        },
    )
}

/// Σ in·out over the layers of `cfg`.
pub fn weight_count(cfg: &ModelConfig) -> usize {
    let mut dims = vec![cfg.n_in];
    dims.extend(&cfg.hidden);
    dims.push(cfg.n_out);
    dims.windows(2).map(|w| w[0] * w[1]).sum()
}

/// Matmul FLOPs of one training step: forward 2·b·in·out per layer, backward 4·b·in·out
/// (input and weight gradients).
pub fn train_step_flops(cfg: &ModelConfig, batch: usize) -> f64 {
    6.0 * batch as f64 * weight_count(cfg) as f64
}

fn model_name(cfg: &ModelConfig) -> String {
    std::iter::once(cfg.n_in)
        .chain(cfg.hidden.iter().copied())
        .chain([cfg.n_out])
        .map(|d| d.to_string())
        .collect::<Vec<_>>()
        .join("-")
}

/// Seeded random batches: x ~ N(0, 1), y ~ N(0, 5²).
fn random_batches(batch: usize, n: usize, seed: u64) -> Vec<(Vec<f32>, Vec<f32>)> {
    random_batches_of(batch, N_FEATURES, n, seed)
}

/// [`random_batches`] with `n_in` inputs per sample.
fn random_batches_of(batch: usize, n_in: usize, n: usize, seed: u64) -> Vec<(Vec<f32>, Vec<f32>)> {
    let mut rng = StdRng::seed_from_u64(seed ^ 0xbe_4c_4d);
    let unit = Normal::new(0.0f32, 1.0).expect("valid normal");
    (0..n)
        .map(|_| {
            let x = (0..batch * n_in).map(|_| unit.sample(&mut rng)).collect();
            let y = (0..batch * N_OUT)
                .map(|_| 5.0 * unit.sample(&mut rng))
                .collect();
            (x, y)
        })
        .collect()
}

/// The default (fast) and the burn trainer on the same batches, each round's chunk of one
/// right after the other's so both see the same machine load.
fn trainer_throughputs(
    opts: &BenchOptions,
    cfg: &ModelConfig,
    opt: &OptimConfig,
) -> [Throughput; 2] {
    let pool = random_batches_of(opts.batch, cfg.n_in, 8, opts.seed);
    let mut trainers =
        [TrainBackend::Fast, TrainBackend::Burn].map(|b| warmed_trainer(opts, cfg, opt, b, &pool));
    let mut first = [f64::NAN; 2];
    let mut last = [f64::NAN; 2];
    let mut chunks: [Vec<(usize, f64)>; 2] = [Vec::new(), Vec::new()];
    let mut cpu: [Option<f64>; 2] = [Some(0.0); 2];
    let mut i = 0;
    for n in round_sizes(opts.train_steps, opts.rounds) {
        for (k, trainer) in trainers.iter_mut().enumerate() {
            let sw = Stopwatch::start();
            for j in i..i + n {
                let (x, y) = &pool[j % pool.len()];
                last[k] = trainer.step(x.clone(), y.clone()) as f64;
                if j == 0 {
                    first[k] = last[k];
                }
            }
            let t = sw.stop();
            chunks[k].push((n, t.wall_s));
            cpu[k] = cpu[k].zip(t.cpu_s).map(|(a, b)| a + b);
        }
        i += n;
    }
    std::array::from_fn(|k| {
        let timing = Timing {
            wall_s: chunks[k].iter().map(|c| c.1).sum(),
            cpu_s: cpu[k],
        };
        throughput(opts.batch, &chunks[k], timing, first[k], last[k])
    })
}

/// The benchmarked fast trainer: relative encoding, L1, [`BenchOptions::kernel`].
fn fast_trainer(opts: &BenchOptions, cfg: &ModelConfig, opt: &OptimConfig) -> FastTrainer {
    FastTrainer::with_isa(
        cfg,
        opt,
        Encoding::Relative,
        Loss::L1,
        opts.seed,
        opts.kernel(),
    )
}

/// A trainer of `backend` (the fast one with [`BenchOptions::kernel`]) after
/// `opts.warmup_steps` untimed steps on `pool`.
fn warmed_trainer(
    opts: &BenchOptions,
    cfg: &ModelConfig,
    opt: &OptimConfig,
    backend: TrainBackend,
    pool: &[(Vec<f32>, Vec<f32>)],
) -> Trainer {
    let mut t = match backend {
        TrainBackend::Fast => Trainer::from_fast(fast_trainer(opts, cfg, opt)),
        TrainBackend::Burn => {
            Trainer::with_backend(cfg, opt, Encoding::Relative, Loss::L1, opts.seed, backend)
        }
    };
    for i in 0..opts.warmup_steps {
        let (x, y) = &pool[i % pool.len()];
        black_box(t.step(x.clone(), y.clone()));
    }
    t
}

/// `steps` split into `rounds` chunks as evenly as possible (as `bench_torch.py` does).
fn round_sizes(steps: usize, rounds: usize) -> Vec<usize> {
    let r = rounds.clamp(1, steps.max(1));
    (0..r)
        .map(|k| steps / r + usize::from(k < steps % r))
        .collect()
}

/// Throughput from timed chunks `(steps, wall seconds)`.
fn throughput(
    batch: usize,
    chunks: &[(usize, f64)],
    timing: Timing,
    loss_first: f64,
    loss_last: f64,
) -> Throughput {
    let steps: usize = chunks.iter().map(|c| c.0).sum();
    let mut rates: Vec<f64> = chunks
        .iter()
        .filter(|c| c.0 > 0 && c.1 > 0.0)
        .map(|c| (c.0 * batch) as f64 / c.1)
        .collect();
    rates.sort_by(f64::total_cmp);
    let best = rates.last().copied().unwrap_or(f64::NAN);
    Throughput {
        steps,
        batch,
        rounds: chunks.len(),
        samples_per_s: (steps * batch) as f64 / timing.wall_s,
        best_samples_per_s: best,
        median_samples_per_s: rates.get(rates.len() / 2).copied().unwrap_or(f64::NAN),
        ms_per_step: 1e3 * batch as f64 / best,
        timing,
        loss_first,
        loss_last,
    }
}

/// The fast trainer's step with its phase timers.
fn fast_breakdown(opts: &BenchOptions, cfg: &ModelConfig, opt: &OptimConfig) -> FastBreakdown {
    let steps = opts.train_steps.div_ceil(3).max(1);
    let pool = random_batches(opts.batch, 8, opts.seed);
    let mut t = fast_trainer(opts, cfg, opt);
    let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
    for i in 0..opts.warmup_steps.min(5) + steps {
        let (x, y) = &pool[i % pool.len()];
        let (loss, f, b) = t.step_timed(x, y);
        black_box(loss);
        if i >= opts.warmup_steps.min(5) {
            fwd.push(f);
            bwd.push(b);
        }
    }
    FastBreakdown {
        steps,
        forward_ms: median_ms(fwd),
        backward_update_ms: median_ms(bwd),
    }
}

/// Median of seconds, in ms: robust to the steps that other load on the machine delayed.
fn median_ms(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    1e3 * v[v.len() / 2]
}

/// The same step as [`Trainer::step`], with a timer between its phases.
fn burn_breakdown(opts: &BenchOptions, cfg: &ModelConfig, opt: &OptimConfig) -> StepBreakdown {
    let steps = opts.train_steps.div_ceil(3).max(1);
    let pool = random_batches(opts.batch, 8, opts.seed);
    let device = training_device();
    let mut model = Some(Mlp::new(cfg, opts.seed, &device));
    let mut optim: burn::optim::ModuleOptimizer = AdamWConfig::new()
        .with_weight_decay(opt.weight_decay as f32)
        .init();
    let (mut fwd, mut bwd, mut upd) = (Vec::new(), Vec::new(), Vec::new());
    for i in 0..opts.warmup_steps.min(5) + steps {
        let (x, y) = &pool[i % pool.len()];
        let t0 = Instant::now();
        let xt =
            Tensor::<2>::from_data(TensorData::new(x.clone(), [opts.batch, cfg.n_in]), &device);
        let yt =
            Tensor::<2>::from_data(TensorData::new(y.clone(), [opts.batch, cfg.n_out]), &device);
        let m = model.take().expect("model between steps");
        let loss = encoding_loss(Encoding::Relative, Loss::L1, m.forward(xt), yt);
        black_box(loss.clone().into_scalar::<f32>());
        let t1 = Instant::now();
        let grads = GradientsParams::from_grads(loss.backward(), &m);
        let t2 = Instant::now();
        model = Some(optim.step(opt.lr, m, grads));
        let t3 = Instant::now();
        if i >= opts.warmup_steps.min(5) {
            fwd.push((t1 - t0).as_secs_f64());
            bwd.push((t2 - t1).as_secs_f64());
            upd.push((t3 - t2).as_secs_f64());
        }
    }
    StepBreakdown {
        steps,
        forward_ms: median_ms(fwd),
        backward_ms: median_ms(bwd),
        optimizer_ms: median_ms(upd),
    }
}

#[derive(Deserialize)]
struct TorchJson {
    torch_version: String,
    python: String,
    threads: usize,
    steps: usize,
    batch: usize,
    wall_s: f64,
    cpu_s: Option<f64>,
    #[serde(default)]
    round_steps: Vec<usize>,
    #[serde(default)]
    round_wall_s: Vec<f64>,
    loss_first: f64,
    loss_last: f64,
}

/// Parse `bench_torch.py`'s stdout (its last JSON line).
fn parse_torch_output(stdout: &str) -> std::result::Result<TorchThroughput, String> {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .ok_or("no JSON line on stdout")?;
    let v: serde_json::Value =
        serde_json::from_str(line).map_err(|e| format!("unreadable JSON: {e}"))?;
    if let Some(err) = v.get("error").and_then(|e| e.as_str()) {
        return Err(err.to_string());
    }
    let j: TorchJson = serde_json::from_value(v).map_err(|e| format!("unexpected JSON: {e}"))?;
    if !(j.wall_s > 0.0) {
        return Err(format!("non-positive wall time {}", j.wall_s));
    }
    let timing = Timing {
        wall_s: j.wall_s,
        cpu_s: j.cpu_s,
    };
    let chunks: Vec<(usize, f64)> = if j.round_steps.is_empty() {
        vec![(j.steps, j.wall_s)]
    } else {
        j.round_steps
            .iter()
            .copied()
            .zip(j.round_wall_s.iter().copied())
            .collect()
    };
    Ok(TorchThroughput {
        torch_version: j.torch_version,
        python: j.python,
        threads: j.threads,
        throughput: throughput(j.batch, &chunks, timing, j.loss_first, j.loss_last),
    })
}

fn tail(s: &str, n: usize) -> String {
    let lines: Vec<&str> = s.lines().filter(|l| !l.trim().is_empty()).collect();
    lines[lines.len().saturating_sub(n)..].join(" | ")
}

/// Run `bench_torch.py` with the same model, batch, optimiser and one thread.
fn torch_throughput(
    opts: &BenchOptions,
    cfg: &ModelConfig,
    opt: &OptimConfig,
) -> Outcome<TorchThroughput> {
    let Some(python) = &opts.torch_python else {
        return Outcome::NotAvailable(
            "no Python interpreter given (--torch-python): install python/bench-requirements.txt into a venv".into(),
        );
    };
    let hidden = cfg
        .hidden
        .iter()
        .map(|h| h.to_string())
        .collect::<Vec<_>>()
        .join(",");
    let mut cmd = Command::new(python);
    match &opts.torch_script {
        Some(path) => cmd.arg(path),
        None => cmd.arg("-"),
    };
    cmd.args(["--steps", &opts.train_steps.to_string()])
        .args(["--warmup", &opts.warmup_steps.to_string()])
        .args(["--rounds", &opts.rounds.to_string()])
        .args(["--batch", &opts.batch.to_string()])
        .args(["--threads", "1"])
        .args(["--hidden", &hidden])
        .args([
            "--n-in",
            &cfg.n_in.to_string(),
            "--n-out",
            &cfg.n_out.to_string(),
        ])
        .args([
            "--lr",
            &opt.lr.to_string(),
            "--weight-decay",
            &opt.weight_decay.to_string(),
        ])
        .args(["--eps", "1e-5", "--seed", &opts.seed.to_string()])
        // One thread for every BLAS / OpenMP layer torch may use.
        .env("OMP_NUM_THREADS", "1")
        .env("MKL_NUM_THREADS", "1")
        .stdin(if opts.torch_script.is_some() {
            Stdio::null()
        } else {
            Stdio::piped()
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped());
    let mut child = match cmd.spawn() {
        Ok(c) => c,
        Err(e) => return Outcome::NotAvailable(format!("cannot run {}: {e}", python.display())),
    };
    if let Some(mut stdin) = child.stdin.take() {
        if let Err(e) = stdin.write_all(TORCH_SCRIPT.as_bytes()) {
            let _ = child.kill();
            let _ = child.wait();
            return Outcome::NotAvailable(format!(
                "cannot feed the script to {}: {e}",
                python.display()
            ));
        }
    }
    // Read the pipes on threads so a chatty child cannot block; kill it past the timeout.
    let mut out_pipe = child.stdout.take().expect("piped stdout");
    let mut err_pipe = child.stderr.take().expect("piped stderr");
    let out_t = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut out_pipe, &mut s);
        s
    });
    let err_t = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut err_pipe, &mut s);
        s
    });
    let started = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break Some(status),
            Ok(None) if started.elapsed() > TORCH_TIMEOUT => {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => {
                return Outcome::NotAvailable(format!("waiting for {}: {e}", python.display()));
            }
        }
    };
    let stdout = out_t.join().unwrap_or_default();
    let stderr = err_t.join().unwrap_or_default();
    let Some(status) = status else {
        return Outcome::NotAvailable(format!(
            "{} ran past {} s and was killed",
            python.display(),
            TORCH_TIMEOUT.as_secs()
        ));
    };
    match parse_torch_output(&stdout) {
        Ok(t) if status.success() => Outcome::Measured(t),
        Ok(_) => Outcome::NotAvailable(format!("{} exited with {status}", python.display())),
        Err(why) if status.success() => {
            Outcome::NotAvailable(format!("{}: {why}", python.display()))
        }
        Err(why) => {
            let detail = if stdout.contains("\"error\"") {
                why
            } else {
                tail(&stderr, 2)
            };
            Outcome::NotAvailable(format!(
                "{} exited with {status}: {detail}",
                python.display()
            ))
        }
    }
}

/// A trainer's best-chunk samples/s over PyTorch's, when PyTorch ran.
fn over_torch(t: &Throughput, torch: &Outcome<TorchThroughput>) -> Option<f64> {
    torch
        .measured()
        .map(|p| t.best_samples_per_s / p.throughput.best_samples_per_s)
}

fn training_bench(opts: &BenchOptions) -> Result<TrainingBench> {
    let (cfg, opt) = default_model();
    let [fast, burn] = trainer_throughputs(opts, &cfg, &opt);
    for (name, t) in [("fast", &fast), ("burn", &burn)] {
        if !(t.loss_last.is_finite()) {
            bail!(
                "{name} training diverged on random data (loss {})",
                t.loss_last
            );
        }
    }
    let torch = torch_throughput(opts, &cfg, &opt);
    let aware_cfg = ModelConfig {
        n_in: InputSet::all().n_features(),
        ..cfg.clone()
    };
    let [aware_fast, aware_burn] = trainer_throughputs(opts, &aware_cfg, &opt);
    let aware_torch = torch_throughput(opts, &aware_cfg, &opt);
    let scene_aware = Some(ModelVsTorch {
        model: model_name(&aware_cfg),
        ratio_fast_over_torch: over_torch(&aware_fast, &aware_torch),
        ratio_burn_over_torch: over_torch(&aware_burn, &aware_torch),
        fast: aware_fast,
        burn: aware_burn,
        torch: aware_torch,
    });
    let fast_breakdown = fast_breakdown(opts, &cfg, &opt);
    let burn_breakdown = burn_breakdown(opts, &cfg, &opt);

    Ok(TrainingBench {
        model: model_name(&cfg),
        optimizer: format!(
            "AdamW lr {} eps 1e-5 weight decay {}",
            opt.lr, opt.weight_decay
        ),
        loss: "L1 (relative encoding)".into(),
        warmup_steps: opts.warmup_steps,
        ratio_fast_over_torch: over_torch(&fast, &torch),
        ratio_burn_over_torch: over_torch(&burn, &torch),
        fast,
        fast_kernel: opts.kernel().to_string(),
        fast_breakdown,
        burn,
        burn_breakdown,
        torch,
        scene_aware,
    })
}

// ---------------------------------------------------------------------------------------
// 2. FLOP/s

/// Best and median GFLOP/s of an n×n×n f32 matmul through burn flex.
pub fn matmul_gflops(n: usize, reps: usize, seed: u64) -> (f64, f64) {
    best_and_median(matmul_rates(n, reps, seed))
}

fn best_and_median(mut rates: Vec<f64>) -> (f64, f64) {
    rates.sort_by(f64::total_cmp);
    match rates.last() {
        Some(&best) => (best, rates[rates.len() / 2]),
        None => (f64::NAN, f64::NAN),
    }
}

/// GFLOP/s of each of `reps` timed n×n×n f32 matmuls (after one untimed) through the fast
/// trainer's sgemm ([`sim_eval::learn::mlp_fast::sgemm`]) with kernel `isa`.
pub fn fast_matmul_rates(n: usize, reps: usize, seed: u64, isa: Isa) -> Vec<f64> {
    let mut m = FastMatmul::new(n, seed, isa);
    (0..reps).map(|_| m.gflops()).collect()
}

/// A seeded n×n×n f32 matmul through the fast trainer's sgemm, its matrices made once.
struct FastMatmul {
    n: usize,
    isa: Isa,
    a: Vec<f32>,
    b: Vec<f32>,
    c: Vec<f32>,
}

impl FastMatmul {
    /// The matrices, and one untimed matmul.
    fn new(n: usize, seed: u64, isa: Isa) -> Self {
        let mut rng = StdRng::seed_from_u64(seed ^ 0x6d6d);
        let unit = Normal::new(0.0f32, 1.0).expect("valid normal");
        let mut mat = || -> Vec<f32> { (0..n * n).map(|_| unit.sample(&mut rng)).collect() };
        let (a, b) = (mat(), mat());
        let mut m = FastMatmul {
            n,
            isa,
            a,
            b,
            c: vec![0.0f32; n * n],
        };
        m.run();
        m
    }

    fn run(&mut self) {
        let n = self.n;
        sim_eval::learn::mlp_fast::sgemm(self.isa, n, n, n, &self.a, &self.b, &mut self.c);
        black_box(&self.c);
    }

    /// GFLOP/s of one timed matmul (2·n³ per matmul).
    fn gflops(&mut self) -> f64 {
        2.0 * (self.n as f64).powi(3) / secs(|| self.run()) / 1e9
    }
}

/// GFLOP/s of each of `reps` timed n×n×n f32 matmuls (after one untimed) through burn flex.
pub fn matmul_rates(n: usize, reps: usize, seed: u64) -> Vec<f64> {
    let device = Device::flex();
    let mut rng = StdRng::seed_from_u64(seed ^ 0x6d6d);
    let unit = Normal::new(0.0f32, 1.0).expect("valid normal");
    let mut mat = || {
        let v: Vec<f32> = (0..n * n).map(|_| unit.sample(&mut rng)).collect();
        Tensor::<2>::from_data(TensorData::new(v, [n, n]), &device)
    };
    let (a, b) = (mat(), mat());
    let flops = 2.0 * (n as f64).powi(3);
    let run = || {
        let c = a.clone().matmul(b.clone());
        black_box(c.into_data());
    };
    run();
    (0..reps).map(|_| flops / secs(run) / 1e9).collect()
}

/// `early`: matmul rates (fast sgemm, burn flex) measured before the training section (the
/// rest are measured now, so the reference spans the training run's load).
fn flops_bench(
    opts: &BenchOptions,
    training: Option<&TrainingBench>,
    early: (Vec<f64>, Vec<f64>),
) -> FlopsBench {
    let (cfg, _) = default_model();
    let flops_per_step = train_step_flops(&cfg, opts.batch);
    let (mut fast, mut burn) = early;
    let late = opts.matmul_reps.max(1).saturating_sub(fast.len()).max(1);
    fast.extend(fast_matmul_rates(
        opts.matmul_n,
        late,
        opts.seed,
        opts.kernel(),
    ));
    burn.extend(matmul_rates(opts.matmul_n, late, opts.seed));
    let matmul_reps = fast.len();
    let (best, median) = best_and_median(fast);
    let (burn_best, burn_median) = best_and_median(burn);
    let paired = paired_rounds(opts, &cfg, &default_model().1);
    let gflops = |t: &Throughput| flops_per_step / (t.ms_per_step * 1e-3) / 1e9;
    let train_gflops = training.map(|t| gflops(&t.fast));
    let burn_train_gflops = training.map(|t| gflops(&t.burn));
    let torch_gflops = training
        .and_then(|t| t.torch.measured())
        .map(|t| gflops(&t.throughput));
    FlopsBench {
        weights: weight_count(&cfg),
        flops_per_step,
        train_gflops,
        burn_train_gflops,
        torch_gflops,
        matmul_n: opts.matmul_n,
        matmul_reps,
        matmul_kernel: opts.kernel().to_string(),
        matmul_gflops_best: best,
        matmul_gflops_median: median,
        burn_matmul_gflops_best: burn_best,
        burn_matmul_gflops_median: burn_median,
        train_fraction_of_matmul: train_gflops.map(|g| g / best),
        burn_train_fraction_of_matmul: burn_train_gflops.map(|g| g / burn_best),
        train_fraction_best_of_all: best_over_best(
            train_gflops
                .into_iter()
                .chain(paired.iter().map(|p| p.train_gflops)),
            std::iter::once(best).chain(paired.iter().map(|p| p.matmul_gflops)),
        ),
        paired,
    }
}

/// The best of `a` ÷ the best of `b` (two sides' rates, each timed the same way in rounds):
/// each side's least disturbed round. `None` when either side has no round.
pub fn best_over_best(
    a: impl IntoIterator<Item = f64>,
    b: impl IntoIterator<Item = f64>,
) -> Option<f64> {
    let best = |v: &mut dyn Iterator<Item = f64>| v.reduce(f64::max);
    Some(best(&mut a.into_iter())? / best(&mut b.into_iter())?)
}

/// Rounds of [`paired_rounds`].
pub const PAIRED_ROUNDS: usize = 7;

/// The default model's fast training step and the sgemm side by side: per round, a chunk of
/// `train_steps / rounds` steps (as section 1 times them, after its warm-up), then one
/// `matmul_n`³ matmul on matrices made once, so that both sides have rounds over the same
/// stretch of time (the VM's speed drifts over minutes); the goal's figure takes each side's
/// best over these and its other rounds in the run ([`best_over_best`]).
pub fn paired_rounds(
    opts: &BenchOptions,
    cfg: &ModelConfig,
    opt: &OptimConfig,
) -> Vec<PairedRound> {
    let mut matmul = FastMatmul::new(opts.matmul_n, opts.seed, opts.kernel());
    let pool = random_batches_of(opts.batch, cfg.n_in, 8, opts.seed);
    let mut t = warmed_trainer(opts, cfg, opt, TrainBackend::Fast, &pool);
    let chunk = (opts.train_steps / opts.rounds.max(1)).max(1);
    let step_flops = train_step_flops(cfg, opts.batch);
    (0..PAIRED_ROUNDS)
        .map(|r| {
            let s = secs(|| {
                for j in 0..chunk {
                    let (x, y) = &pool[(r * chunk + j) % pool.len()];
                    black_box(t.step(x.clone(), y.clone()));
                }
            });
            PairedRound {
                train_gflops: step_flops * chunk as f64 / s / 1e9,
                matmul_gflops: matmul.gflops(),
            }
        })
        .collect()
}

// ---------------------------------------------------------------------------------------
// 3. Closed loop

fn run_context(opts: &BenchOptions, root: &Path, threads: usize) -> RunContext {
    RunContext {
        dataroot: root.to_path_buf(),
        cache_dir: opts.cache_dir.clone(),
        threads,
        progress: false,
        python_env: None,
        shard: sim_eval::eval::shard::Shard::ALL,
    }
}

/// The logs a scenario drives (with maps, as `sim-eval run` loads them) and their version.
fn scenario_logs(
    ctx: &RunContext,
    sc: &scenario::LoadedScenario,
) -> Result<(Vec<DrivingLog>, String)> {
    let logs = source_logs(ctx, sc)?.logs;
    let src = &sc.scenario.source;
    let version = if src.scenarionet.is_some() {
        SCENARIONET_VERSION.to_string()
    } else {
        src.version.clone()
    };
    Ok((logs, version))
}

/// The planner of the scenario's first row and seed (what `sim-eval run` drives first);
/// `None` for the log expert.
fn scenario_planner(
    ctx: &RunContext,
    sc: &scenario::LoadedScenario,
    logs: &[DrivingLog],
    version: &str,
) -> Result<Option<SharedPlanner>> {
    let scenes: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    let rows = build_planners(ctx, sc, &scenes, logs, version)?;
    let first = rows
        .into_iter()
        .next()
        .context("the scenario builds no planner")?;
    let driver = first
        .seeds
        .first()
        .and_then(|s| s.by_scene.values().next().cloned());
    Ok(match driver {
        Some(Driver::Planner(p)) => Some(p),
        _ => None,
    })
}

fn loop_config(horizon_s: f64, dynamics: DynamicsKind) -> LoopConfig {
    LoopConfig::unperturbed(horizon_s, dynamics)
}

/// The scenario's logs (with maps), their version and every episode start `(log, t0)`, as
/// section 3 drives them.
#[allow(clippy::type_complexity)]
fn bench_episodes(
    opts: &BenchOptions,
    root: &Path,
) -> Result<(
    scenario::LoadedScenario,
    Vec<DrivingLog>,
    String,
    Vec<(usize, i64)>,
)> {
    let sc = scenario::load(&opts.scenario)?;
    let s = &sc.scenario;
    let ctx = run_context(opts, root, 1);
    let (logs, version) = scenario_logs(&ctx, &sc)?;
    let episodes: Vec<(usize, i64)> = logs
        .iter()
        .enumerate()
        .flat_map(|(i, log)| {
            episode_starts(
                log,
                s.horizon_s,
                s.source.start_every_s,
                s.source.max_starts_per_scene,
            )
            .into_iter()
            .map(move |t0| (i, t0))
        })
        .collect();
    if episodes.is_empty() {
        bail!("scenario {}: no episode start", sc.name);
    }
    Ok((sc, logs, version, episodes))
}

fn closed_loop_bench(opts: &BenchOptions, root: &Path) -> Result<ClosedLoopBench> {
    let (sc, logs, version, episodes) = bench_episodes(opts, root)?;
    let s = &sc.scenario;
    let ctx = run_context(opts, root, 1);
    let scenes: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    let t = Instant::now();
    let planner = scenario_planner(&ctx, &sc, &logs, &version)?;
    let planner_prep_s = t.elapsed().as_secs_f64();
    let steps_per_episode = (s.horizon_s / SIM_DT).round() as usize;
    let agent_counts: Vec<usize> = episodes
        .iter()
        .flat_map(|&(i, t0)| (1..=steps_per_episode).map(move |k| (i, t0 + k as i64 * SIM_DT_US)))
        .map(|(i, t)| agents_at(&logs[i], t).len())
        .collect();
    let mean_agents_per_step =
        agent_counts.iter().sum::<usize>() as f64 / agent_counts.len().max(1) as f64;
    let log_scenes: Vec<LogScene> = logs.iter().map(LogScene::new).collect();
    let planner_name = planner
        .as_ref()
        .map_or_else(|| "expert-log".to_string(), |p| p.name());
    let planner_inputs = planner
        .as_ref()
        .map_or_else(String::new, |p| p.inputs().label());
    let aware = scene_aware_planner(opts.seed)?;
    let runs = closed_loop_runs(planner.as_ref(), &planner_name, &planner_inputs, &aware);
    let mut backends = Vec::new();
    for (kind, planner, planner_name, inputs, lockstep) in runs {
        let cfg = loop_config(s.horizon_s, kind);
        // One untimed pass warms the caches.
        black_box(drive_pass(
            &log_scenes,
            &episodes,
            planner,
            &cfg,
            lockstep,
            None,
        )?);
        let rounds = best_round(opts.closed_loop_min_s, || {
            drive_pass(&log_scenes, &episodes, planner, &cfg, lockstep, None)
        })?;
        let (passes, steps, timing) = (rounds.passes, rounds.steps, rounds.timing);
        let ns_per_step = 1e9 * timing.wall_s / steps as f64;
        let profile = if opts.profile {
            profile_parts(
                &log_scenes,
                &episodes,
                planner,
                &cfg,
                lockstep,
                opts.closed_loop_min_s,
            )?
        } else {
            Vec::new()
        };
        backends.push(BackendBench {
            dynamics: kind.to_string(),
            planner: planner_name,
            inputs,
            lockstep,
            passes,
            steps,
            steps_per_s: steps as f64 / timing.wall_s,
            ns_per_step,
            rounds: CLOSED_LOOP_ROUNDS,
            mean_steps_per_s: rounds.mean_steps_per_s,
            timing,
            profile,
        });
    }
    Ok(ClosedLoopBench {
        scenario: sc.name.clone(),
        scenes,
        episodes: episodes.len(),
        horizon_s: s.horizon_s,
        steps_per_episode,
        replan_hz: 1.0 / (STEPS_PER_REPLAN as f64 * SIM_DT),
        mean_agents_per_step,
        planner: planner_name,
        planner_prep_s,
        backends,
        goal_steps_per_s: GOAL_SIM_STEPS_PER_S,
    })
}

/// The closed-loop section's runs (dynamics, planner, its name, its inputs, lockstep): every
/// backend with the scenario's planner, then the kinematic one with a planner that reads
/// every scene group, on the same episodes; each kinematic run one episode at a time and all
/// episodes in lockstep.
type ClosedLoopRun<'a> = (
    DynamicsKind,
    Option<&'a SharedPlanner>,
    String,
    String,
    bool,
);

fn closed_loop_runs<'a>(
    planner: Option<&'a SharedPlanner>,
    planner_name: &str,
    planner_inputs: &str,
    aware: &'a SharedPlanner,
) -> Vec<ClosedLoopRun<'a>> {
    let mut runs = Vec::new();
    for k in DynamicsKind::ALL {
        for lockstep in [false, true] {
            if lockstep && (k != DynamicsKind::Kinematic || planner.is_none()) {
                continue;
            }
            runs.push((
                k,
                planner,
                planner_name.to_string(),
                planner_inputs.to_string(),
                lockstep,
            ));
        }
    }
    for lockstep in [false, true] {
        runs.push((
            DynamicsKind::Kinematic,
            Some(aware),
            aware.name(),
            aware.inputs().label(),
            lockstep,
        ));
    }
    runs
}

/// The scene-aware planner of the closed-loop section: an untrained MLP of the default shape
/// (hidden widths of [`TrainSpec::default`]) that reads every input group (ego, route,
/// agents, drivable; 124 features), weights initialised as training starts them
/// ([`init_layers`] with `seed`), identity normalisation, relative encoding, ego frame. Its
/// plans mean nothing; what it costs per step is what a trained one of that shape costs.
pub fn scene_aware_planner(seed: u64) -> Result<SharedPlanner> {
    let inputs = InputSet::all();
    let n_in = inputs.n_features();
    let cfg = ModelConfig {
        n_in,
        hidden: TrainSpec::default().hidden,
        n_out: N_OUT,
    };
    let widths: Vec<String> = cfg.widths().iter().map(|w| w.to_string()).collect();
    let p = LearnedPlanner::new(
        format!("untrained MLP {} (all inputs)", widths.join("→")),
        Encoding::Relative,
        ObsSpec {
            frame: Frame::Ego,
            inputs,
        },
        Normalizer {
            mean: vec![0.0; n_in],
            std: vec![1.0; n_in],
        },
        InferenceMlp {
            layers: init_layers(&cfg, seed),
        },
    )?;
    Ok(std::sync::Arc::new(p))
}

/// What [`best_round`] measured: the best round's passes, steps and timing.
struct Rounds {
    passes: usize,
    steps: usize,
    timing: Timing,
    /// Over every round.
    mean_steps_per_s: f64,
}

/// The best of [`CLOSED_LOOP_ROUNDS`] rounds of `pass` (each repeated for at least `min_s`
/// of wall time; `pass` returns its steps): the estimator highway-env's rate gets (the best
/// of its rounds), with the mean rate over every round.
fn best_round(min_s: f64, mut pass: impl FnMut() -> Result<usize>) -> Result<Rounds> {
    let mut best: Option<(usize, usize, Timing)> = None;
    let (mut all_steps, mut all_wall) = (0, 0.0);
    for _ in 0..CLOSED_LOOP_ROUNDS {
        let (passes, steps, timing) = one_round(min_s, &mut pass)?;
        all_steps += steps;
        all_wall += timing.wall_s;
        let rate = |steps: usize, t: &Timing| steps as f64 / t.wall_s;
        if best
            .as_ref()
            .is_none_or(|(_, s, t)| rate(steps, &timing) > rate(*s, t))
        {
            best = Some((passes, steps, timing));
        }
    }
    let (passes, steps, timing) = best.expect("at least one round");
    Ok(Rounds {
        passes,
        steps,
        timing,
        mean_steps_per_s: all_steps as f64 / all_wall,
    })
}

/// One round: `pass` repeated for at least `min_s` of wall time (at least once); its passes,
/// steps and timing.
fn one_round(
    min_s: f64,
    mut pass: impl FnMut() -> Result<usize>,
) -> Result<(usize, usize, Timing)> {
    let (mut passes, mut steps) = (0, 0);
    let sw = Stopwatch::start();
    while passes == 0 || sw.wall.elapsed().as_secs_f64() < min_s {
        steps += pass()?;
        passes += 1;
    }
    Ok((passes, steps, sw.stop()))
}

/// Rounds of [`paired_over_bridge`] (more than [`CLOSED_LOOP_ROUNDS`]: highway-env's rounds
/// vary by a third from one to the next).
pub const PAIRED_CLOSED_LOOP_ROUNDS: usize = 5;

/// The scene-aware lockstep closed loop (section 3's run) interleaved with highway-env round
/// by round ([`sim_eval::sim::highway::bench_bridge_paired`]): per round, `frames` bridge
/// frames, then one round of at least `closed_loop_min_s` of passes. `[bridge frames/s,
/// sim steps/s]` per round.
fn paired_over_bridge(
    opts: &BenchOptions,
    root: &Path,
    env: &sim_eval::util::python::PythonEnv,
    cfg: &sim_eval::sim::highway::HighwayConfig,
    frames: usize,
) -> Result<Vec<[f64; 2]>> {
    let (sc, logs, _, episodes) = bench_episodes(opts, root)?;
    let scenes: Vec<LogScene> = logs.iter().map(LogScene::new).collect();
    let aware = scene_aware_planner(opts.seed)?;
    let lc = loop_config(sc.scenario.horizon_s, DynamicsKind::Kinematic);
    let mut pass = || drive_pass(&scenes, &episodes, Some(&aware), &lc, true, None);
    // One untimed pass warms the caches.
    black_box(pass()?);
    sim_eval::sim::highway::bench_bridge_paired(
        env,
        cfg,
        0,
        frames,
        PAIRED_CLOSED_LOOP_ROUNDS,
        || {
            let (_, steps, timing) = one_round(opts.closed_loop_min_s, &mut pass)?;
            Ok(steps as f64 / timing.wall_s)
        },
    )
}

/// One pass over every episode with the scenario's planner (the log expert when it has
/// none): one episode after the other, or all at once in lockstep ([`drive_logs_probed`],
/// which batches the planner's replans across episodes; the log expert differs per scene, so
/// it always runs per episode). Returns the simulated steps; with a probe when profiling.
fn drive_pass(
    scenes: &[LogScene<'_>],
    episodes: &[(usize, i64)],
    planner: Option<&SharedPlanner>,
    cfg: &LoopConfig,
    lockstep: bool,
    mut probe: Option<&mut StageTimes>,
) -> Result<usize> {
    let mut none = sim_eval::sim::rollout::NoProbe;
    let mut run = |eps: &[(&LogScene, i64)], p: &dyn Planner| -> Result<usize> {
        let probe: &mut dyn Probe = match probe.as_deref_mut() {
            Some(p) => p,
            None => &mut none,
        };
        let trs = drive_logs_probed(eps, p, cfg, probe)?;
        Ok(black_box(trs).iter().map(|t| t.steps.len() - 1).sum())
    };
    let eps: Vec<(&LogScene, i64)> = episodes.iter().map(|&(i, t0)| (&scenes[i], t0)).collect();
    match planner {
        Some(p) if lockstep => run(&eps, p.as_ref()),
        _ => {
            let mut steps = 0;
            for e in &eps {
                let expert = LogExpert { log: e.0.log };
                let p: &dyn Planner = match planner {
                    Some(p) => p.as_ref(),
                    None => &expert,
                };
                steps += run(std::slice::from_ref(e), p)?;
            }
            Ok(steps)
        }
    }
}

/// Nanoseconds per stage, summed over a pass.
#[derive(Default)]
struct StageTimes {
    ns: std::collections::BTreeMap<Stage, u64>,
}

impl Probe for StageTimes {
    fn enabled(&self) -> bool {
        true
    }
    fn add(&mut self, stage: Stage, ns: u64) {
        *self.ns.entry(stage).or_default() += ns;
    }
}

/// Where a closed-loop step's time goes: rounds of one unprobed pass over every episode (the
/// whole loop) and one pass with the rollout's stage probe; the fastest of each is kept
/// (at least 3 rounds, more until `min_s`), in nanoseconds per simulated step.
fn profile_parts(
    logs: &[LogScene<'_>],
    episodes: &[(usize, i64)],
    planner: Option<&SharedPlanner>,
    cfg: &LoopConfig,
    lockstep: bool,
    min_s: f64,
) -> Result<Vec<ProfilePart>> {
    let mut whole = f64::INFINITY;
    let mut best: std::collections::BTreeMap<Stage, f64> = Default::default();
    let started = Instant::now();
    let mut rounds = 0;
    while rounds < 3 || started.elapsed().as_secs_f64() < min_s {
        let t = Instant::now();
        let steps = drive_pass(logs, episodes, planner, cfg, lockstep, None)?;
        whole = whole.min(1e9 * t.elapsed().as_secs_f64() / steps as f64);
        let mut probe = StageTimes::default();
        black_box(drive_pass(
            logs,
            episodes,
            planner,
            cfg,
            lockstep,
            Some(&mut probe),
        )?);
        for (stage, ns) in probe.ns {
            let v = ns as f64 / steps as f64;
            let b = best.entry(stage).or_insert(f64::INFINITY);
            *b = b.min(v);
        }
        rounds += 1;
    }
    let explained: f64 = best.values().sum();
    let mut out: Vec<ProfilePart> = best
        .iter()
        .map(|(stage, &ns)| ProfilePart {
            part: stage.label().into(),
            ns_per_step: ns,
            share: ns / whole,
        })
        .collect();
    out.push(ProfilePart {
        part: "rest (records, allocations, loop; whole − parts)".into(),
        ns_per_step: whole - explained,
        share: (whole - explained) / whole,
    });
    out.push(ProfilePart {
        part: format!("whole closed loop (unprobed, fastest of {rounds} passes)"),
        ns_per_step: whole,
        share: 1.0,
    });
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// 4. `sim-eval run` wall time

fn run_bench_section(opts: &BenchOptions, root: &Path, cache_warmed: bool) -> Result<RunBench> {
    let sc = scenario::load(&opts.scenario)?;
    let ctx = run_context(opts, root, opts.threads.max(1));
    if !cache_warmed {
        // Warm the planner cache; training time is not part of the number.
        let (logs, version) = scenario_logs(&ctx, &sc)?;
        let scenes: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
        build_planners(&ctx, &sc, &scenes, &logs, &version)?;
    }
    let t = Instant::now();
    let out = run_scenario(&ctx, &sc)?;
    let wall_s = t.elapsed().as_secs_f64();
    // Its parts, again, one by one.
    let t = Instant::now();
    let (logs, version) = scenario_logs(&ctx, &sc)?;
    let load_logs_s = t.elapsed().as_secs_f64();
    let scenes: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    let build_planners_s = secs(|| {
        black_box(build_planners(&ctx, &sc, &scenes, &logs, &version)).ok();
    });
    Ok(RunBench {
        scenario: sc.name.clone(),
        threads: ctx.threads,
        episodes_per_planner: out.report.episodes_per_planner,
        planners: out.report.planners.len(),
        wall_s,
        load_logs_s,
        build_planners_s,
        episodes_s: wall_s - load_logs_s - build_planners_s,
        goal_s: GOAL_RUN_WALL_S,
    })
}

// ---------------------------------------------------------------------------------------
// 6. One DAgger iteration (issue #15)

/// Iteration 1 of a DAgger run on all of mini_train (loaded with maps, as `sim-eval train`
/// loads it) with `base`'s network and epochs, once per [`DAGGER_INPUTS`] set, through
/// [`sim_eval::learn::onpolicy::bench_dagger_iteration`]: the rollouts with their labels and
/// the retraining on the aggregate, each timed by the library.
pub fn dagger_bench(root: &Path, base: &TrainSpec) -> Result<DaggerBench> {
    let (version, split) = ("v1.0-mini", "mini_train");
    let t = Instant::now();
    let logs = sim_eval::eval::train::load_split(root, version, split)
        .with_context(|| format!("DAgger section: loading {split} of {}", root.display()))?;
    let load_s = t.elapsed().as_secs_f64();
    let mut rows = Vec::new();
    for label in DAGGER_INPUTS {
        let inputs = InputSet::parse(label).map_err(anyhow::Error::msg)?;
        let spec = TrainSpec {
            inputs,
            ..base.clone()
        };
        let f = sim_eval::learn::onpolicy::bench_dagger_iteration(&spec, &logs, version)
            .with_context(|| format!("DAgger section, inputs {label}"))?;
        rows.push(DaggerRow {
            inputs: inputs.label(),
            epochs: spec.epochs,
            hidden: spec.hidden.clone(),
            episodes: f.episodes,
            new_samples: f.new_samples,
            dataset_size: f.dataset_size,
            rollout_s: f.rollout_s,
            fit_s: f.fit_s,
            total_s: f.rollout_s + f.fit_s,
        });
    }
    Ok(DaggerBench {
        version: version.into(),
        split: split.into(),
        scenes: logs.iter().map(|l| l.name.clone()).collect(),
        load_s,
        rows,
        goal_s: GOAL_DAGGER_ITERATION_S,
    })
}

/// The DAgger section as plain text.
pub fn render_dagger(r: &Outcome<DaggerBench>) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "\n6. one DAgger iteration (rollouts with labels, then retraining on the aggregate)"
    );
    let d = match r {
        Outcome::Measured(d) => d,
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   skipped ({why})");
            return o;
        }
    };
    let _ = writeln!(
        o,
        "   nuScenes {} {} ({} scenes, loaded with maps in {:.2} s, not counted)",
        d.version,
        d.split,
        d.scenes.len(),
        d.load_s
    );
    let _ = writeln!(
        o,
        "   {:<20} {:>8} {:>9} {:>9} {:>10} {:>7} {:>8}  goal",
        "inputs", "rollouts", "new", "training", "rollouts s", "fit s", "total s"
    );
    for x in &d.rows {
        let verdict = if x.total_s < d.goal_s {
            "met"
        } else {
            "NOT met"
        };
        let _ = writeln!(
            o,
            "   {:<20} {:>8} {:>9} {:>9} {:>10.2} {:>7.2} {:>8.2}  < {} s: {verdict}",
            x.inputs,
            x.episodes,
            x.new_samples,
            x.dataset_size,
            x.rollout_s,
            x.fit_s,
            x.total_s,
            d.goal_s
        );
    }
    if let Some(x) = d.rows.first() {
        let _ = writeln!(
            o,
            "   (network hidden {:?}, {} epochs per fit)",
            x.hidden, x.epochs
        );
    }
    o
}

// ---------------------------------------------------------------------------------------
// 7. Verdict wall time (issue #10)

/// A fresh, empty folder under the system temp dir, removed on drop.
struct ScratchDir(PathBuf);

impl ScratchDir {
    fn new(what: &str) -> Result<Self> {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let p = std::env::temp_dir().join(format!(
            "sim-eval-bench-{what}-{}-{nanos}",
            std::process::id()
        ));
        std::fs::create_dir_all(&p).with_context(|| format!("creating {}", p.display()))?;
        Ok(ScratchDir(p))
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// Parse `args` as the `sim-eval` command line and run it through the same function of
/// [`sim_eval::cli::commands`] the binary calls, timed (wall and process CPU).
fn time_cli(shown: &str, args: &[String]) -> Result<TimedCommand> {
    use sim_eval::cli::{Cli, args::Command as CliCommand, commands};
    let cli =
        Cli::try_parse_from(std::iter::once("sim-eval".to_string()).chain(args.iter().cloned()))
            .with_context(|| format!("bench: parsing `{shown}`"))?;
    let cpu0 = process_cpu_s();
    let t = Instant::now();
    match cli.command {
        CliCommand::Compare(a) => commands::compare(a),
        CliCommand::Run(a) => commands::run(a, cli.python_env),
        other => bail!("bench: unexpected command {other:?}"),
    }
    .with_context(|| format!("bench: `{shown}`"))?;
    let wall_s = t.elapsed().as_secs_f64();
    let cpu_s = match (cpu0, process_cpu_s()) {
        (Some(a), Some(b)) => Some(b - a),
        _ => None,
    };
    Ok(TimedCommand {
        command: shown.into(),
        wall_s,
        cpu_s,
    })
}

/// `sim-eval compare --seeds 5` then `sim-eval run nuscenes-mini-cv` (its 5 seeds), as the
/// user runs them, with the planner cache and every report in a fresh temporary folder (so
/// the run trains every planner it drives, and nothing in `reports/` or `cache/` changes).
pub fn verdict_bench(opts: &BenchOptions, root: &Path) -> Result<VerdictBench> {
    let scratch = ScratchDir::new("verdicts")?;
    let s = |p: &str| scratch.0.join(p).display().to_string();
    let threads = opts.threads.max(1);
    let common = vec![
        "--dataroot".to_string(),
        root.display().to_string(),
        "--threads".into(),
        threads.to_string(),
    ];
    let mut compare_args: Vec<String> = ["compare", "--seeds", "5"].map(String::from).to_vec();
    compare_args.extend(common.clone());
    compare_args.extend(["--report".into(), s("open-loop.md")]);
    let compare = time_cli("sim-eval compare --seeds 5", &compare_args)?;
    let mut run_args: Vec<String> = ["run", "nuscenes-mini-cv"].map(String::from).to_vec();
    run_args.extend(common);
    run_args.extend([
        "--cache-dir".into(),
        s("cache"),
        "--reports".into(),
        s("reports"),
    ]);
    let run = time_cli(
        "sim-eval run nuscenes-mini-cv (empty planner cache)",
        &run_args,
    )?;
    Ok(VerdictBench {
        threads,
        total_s: compare.wall_s + run.wall_s,
        compare,
        run,
        goal_s: GOAL_VERDICTS_S,
    })
}

/// The verdict section as plain text.
pub fn render_verdicts(r: &Outcome<VerdictBench>) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "\n7. verdict wall time (as the user runs them, empty planner cache)"
    );
    let v = match r {
        Outcome::Measured(v) => v,
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   skipped ({why})");
            return o;
        }
    };
    for c in [&v.compare, &v.run] {
        let cpu = c
            .cpu_s
            .map_or_else(String::new, |x| format!(" (cpu/wall {:.2})", x / c.wall_s));
        let _ = writeln!(o, "   {:<54} {:>8.1} s{cpu}", c.command, c.wall_s);
    }
    let verdict = if v.total_s < v.goal_s {
        "met"
    } else {
        "NOT met"
    };
    let _ = writeln!(
        o,
        "   both, {} thread(s): {:.1} s — goal < {} s: {verdict}",
        v.threads, v.total_s, v.goal_s
    );
    o
}

// ---------------------------------------------------------------------------------------
// Trainval loading: sim-eval's loader against the nuScenes devkit, each in a process of its
// own (so that each peak RSS is its own), one after the other in the same run.

/// Goal: sim-eval's trainval load in at most this fraction of the devkit's time.
pub const GOAL_TRAINVAL_TIME_RATIO: f64 = 0.1;
/// Goal: sim-eval's peak RSS at most this fraction of the devkit's.
pub const GOAL_TRAINVAL_MEMORY_RATIO: f64 = 0.25;
/// The devkit side (`python/bench_devkit_load.py`), fed to the interpreter on stdin.
pub const DEVKIT_SCRIPT: &str = include_str!("../../python/bench_devkit_load.py");
/// How long either child may take before it is killed.
pub const TRAINVAL_LOAD_TIMEOUT: Duration = Duration::from_secs(900);
/// Longest a trainval `compare` or `run` child may take.
pub const TRAINVAL_COMMAND_TIMEOUT: Duration = Duration::from_secs(1800);
/// The table folder the section loads.
pub const TRAINVAL_VERSION: &str = "v1.0-trainval";

/// What `sim-eval-bench --load-only DATAROOT VERSION` prints: one JSON line.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LoadOnly {
    pub tool: String,
    pub dataroot: String,
    pub version: String,
    /// Wall time of `load_nuscenes` (all scenes, with maps), seconds.
    pub wall_s: f64,
    /// Process CPU time over the same span.
    pub cpu_s: Option<f64>,
    /// VmHWM of the process right after the load (before the digest), bytes.
    pub peak_rss_bytes: u64,
    pub scenes: usize,
    /// Keyframes (samples) over all logs.
    pub samples: usize,
    /// Agent poses (annotations) over all logs.
    pub annotations: usize,
    /// Agent tracks (instances) over all logs.
    pub agents: usize,
    /// Ego states (LIDAR_TOP ego poses) over all logs.
    pub ego_states: usize,
    /// Logs that have a drivable-area map.
    pub with_map: usize,
    /// [`sim_eval::data::nuscenes::logs_digest`] of the logs (computed after the timing).
    pub digest: String,
}

/// The devkit's run, as `bench_devkit_load.py --no-checks` reports it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DevkitLoad {
    pub devkit_version: String,
    pub python: String,
    /// The whole `NuScenes(...)` constructor, seconds.
    pub total_s: f64,
    pub load_tables_s: f64,
    pub reverse_index_s: f64,
    pub peak_rss_bytes: u64,
    pub rows: std::collections::BTreeMap<String, u64>,
}

/// The trainval loading section.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainvalLoadBench {
    pub dataroot: String,
    pub version: String,
    /// sim-eval's loader, run once before the devkit and twice after it.
    pub sim_eval: Vec<LoadOnly>,
    pub devkit: Outcome<DevkitLoad>,
    /// The median sim-eval wall time ÷ the devkit's constructor time (the goal's figure: a
    /// 2–4 s run is more exposed to other load's bursts than the devkit's 40–60 s).
    pub time_ratio: Option<f64>,
    /// The slowest sim-eval run's wall time ÷ the devkit's.
    pub time_ratio_slowest: Option<f64>,
    /// The larger sim-eval peak RSS ÷ the devkit's.
    pub memory_ratio: Option<f64>,
    /// Whether sim-eval's scene, sample and annotation counts are the devkit's row counts.
    pub counts_agree: Option<bool>,
    pub goal_time_ratio: f64,
    pub goal_memory_ratio: f64,
    /// 1-minute load average before the first child and after the last.
    pub load_avg_start: Option<f64>,
    pub load_avg_end: Option<f64>,
    /// `sim-eval compare` and one closed-loop `sim-eval run` on the same root, each in a
    /// process of its own ([`TRAINVAL_COMMANDS`]), with wall time and peak RSS.
    #[serde(default)]
    pub commands: Vec<Outcome<ChildCommand>>,
}

/// A `sim-eval` command run in a child process (`sim-eval-bench --cli-child …`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ChildCommand {
    pub command: String,
    pub wall_s: f64,
    pub cpu_s: Option<f64>,
    /// The child's VmHWM.
    pub peak_rss_bytes: u64,
}

/// The closed-loop scenario of the trainval section: the official val split, one start per
/// scene, the relative planner trained on the 700 train scenes (5 epochs: what is timed is
/// the loop at this scale, not the planner's quality), the two baselines.
const TRAINVAL_SCENARIO: &str = r#"description = "bench: one start per val scene of v1.0-trainval"
horizon_s = 8.0

[source]
version = "v1.0-trainval"
split = "val"
max_starts_per_scene = 1

[planner]
seeds = [0]
encodings = ["relative"]

[planner.train]
loss = "l1"
epochs = 5
seed = 0

[dynamics]
model = "kinematic"
"#;

/// `--cli-child ARGS…`: run `sim-eval ARGS…` in this process, then print one
/// [`ChildCommand`] JSON line with this process's peak RSS.
fn cli_child_main(args: &[String]) -> Result<()> {
    let shown = args.join(" ");
    let t = time_cli(&shown, args)?;
    let peak = proc_status_kib("VmHWM").map_or(0, |k| k * 1024);
    println!(
        "{}",
        serde_json::to_string(&ChildCommand {
            command: t.command,
            wall_s: t.wall_s,
            cpu_s: t.cpu_s,
            peak_rss_bytes: peak,
        })?
    );
    Ok(())
}

/// `sim-eval compare` (1 seed, relative vs residual-chain, L1, 5 epochs, no CV) and
/// `sim-eval run` of [`TRAINVAL_SCENARIO`] on `root`, each in its own process, its reports
/// and planner cache in a scratch folder.
fn trainval_commands(root: &Path) -> Vec<Outcome<ChildCommand>> {
    let scratch = match ScratchDir::new("trainval") {
        Ok(s) => s,
        Err(e) => return vec![Outcome::NotAvailable(format!("{e:#}"))],
    };
    let scenario = scratch.0.join("trainval-val.toml");
    if let Err(e) = std::fs::write(&scenario, TRAINVAL_SCENARIO) {
        return vec![Outcome::NotAvailable(format!(
            "writing {}: {e}",
            scenario.display()
        ))];
    }
    let root_s = root.display().to_string();
    let at = |p: &str| scratch.0.join(p).display().to_string();
    let commands: [(String, Vec<String>); 2] = [
        (
            "sim-eval compare --version v1.0-trainval --seeds 1 --cv 0 --encodings relative,residual-chain --losses l1 --epochs 5".into(),
            [
                "compare", "--dataroot", &root_s, "--version", TRAINVAL_VERSION, "--seeds", "1",
                "--cv", "0", "--encodings", "relative,residual-chain", "--losses", "l1",
                "--epochs", "5", "--report", &at("open-loop.md"),
            ]
            .map(String::from)
            .to_vec(),
        ),
        (
            "sim-eval run <val, 1 start per scene, relative 5 epochs + baselines>".into(),
            [
                "run", &scenario.display().to_string(), "--dataroot", &root_s, "--reports",
                &at("reports"), "--cache-dir", &at("cache"),
            ]
            .map(String::from)
            .to_vec(),
        ),
    ];
    let exe = match std::env::current_exe() {
        Ok(e) => e,
        Err(e) => {
            return vec![Outcome::NotAvailable(format!(
                "cannot find the bench binary: {e}"
            ))];
        }
    };
    commands
        .into_iter()
        .map(|(shown, args)| {
            let mut cmd = Command::new(&exe);
            cmd.arg("--cli-child").args(&args);
            match run_child(cmd, None, TRAINVAL_COMMAND_TIMEOUT) {
                Ok((status, stdout, _)) if status.success() => {
                    match last_json_line::<ChildCommand>(&stdout) {
                        Ok(mut c) => {
                            c.command = shown;
                            Outcome::Measured(c)
                        }
                        Err(why) => Outcome::NotAvailable(format!("{shown}: {why}")),
                    }
                }
                Ok((status, _, stderr)) => {
                    Outcome::NotAvailable(format!("{shown} failed, {status}: {}", tail(&stderr, 3)))
                }
                Err(why) => Outcome::NotAvailable(format!("{shown}: {why}")),
            }
        })
        .collect()
}

/// `--load-only`: load every scene with maps, print one [`LoadOnly`] JSON line.
fn load_only_main(dataroot: &Path, version: &str) -> Result<()> {
    let out = load_only(dataroot, version)?;
    println!("{}", serde_json::to_string(&out)?);
    Ok(())
}

/// Load every scene of `dataroot/version` with maps, timed, with the process's peak RSS.
fn load_only(dataroot: &Path, version: &str) -> Result<LoadOnly> {
    let opts = sim_eval::data::LoadOptions {
        version: version.to_owned(),
        scenes: None,
        load_maps: true,
    };
    let sw = Stopwatch::start();
    let logs = sim_eval::data::load_nuscenes(dataroot, &opts)?;
    let t = sw.stop();
    let peak = proc_status_kib("VmHWM").context("no VmHWM in /proc/self/status")? * 1024;
    let out = LoadOnly {
        tool: "sim-eval".into(),
        dataroot: dataroot.display().to_string(),
        version: version.to_owned(),
        wall_s: t.wall_s,
        cpu_s: t.cpu_s,
        peak_rss_bytes: peak,
        scenes: logs.len(),
        samples: logs.iter().map(|l| l.keyframes.len()).sum(),
        annotations: logs
            .iter()
            .flat_map(|l| &l.agents)
            .map(|a| a.poses.len())
            .sum(),
        agents: logs.iter().map(|l| l.agents.len()).sum(),
        ego_states: logs.iter().map(|l| l.ego.len()).sum(),
        with_map: logs.iter().filter(|l| l.map.is_some()).count(),
        digest: sim_eval::data::nuscenes::logs_digest(&logs),
    };
    Ok(out)
}

/// A `kB` field of /proc/self/status, in KiB.
fn proc_status_kib(field: &str) -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix(field)?.strip_prefix(':'))?
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// Run a child to its end (killed past `timeout`), feeding it `stdin`; its stdout and stderr.
fn run_child(
    mut cmd: Command,
    stdin: Option<&[u8]>,
    timeout: Duration,
) -> std::result::Result<(std::process::ExitStatus, String, String), String> {
    let what = cmd.get_program().to_string_lossy().into_owned();
    cmd.stdin(if stdin.is_some() {
        Stdio::piped()
    } else {
        Stdio::null()
    })
    .stdout(Stdio::piped())
    .stderr(Stdio::piped());
    let mut child = cmd.spawn().map_err(|e| format!("cannot run {what}: {e}"))?;
    if let (Some(bytes), Some(mut pipe)) = (stdin, child.stdin.take()) {
        if let Err(e) = pipe.write_all(bytes) {
            let _ = child.kill();
            let _ = child.wait();
            return Err(format!("cannot feed the script to {what}: {e}"));
        }
    }
    let mut out_pipe = child.stdout.take().expect("piped stdout");
    let mut err_pipe = child.stderr.take().expect("piped stderr");
    let out_t = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut out_pipe, &mut s);
        s
    });
    let err_t = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = std::io::Read::read_to_string(&mut err_pipe, &mut s);
        s
    });
    let started = Instant::now();
    let status = loop {
        match child.try_wait() {
            Ok(Some(status)) => break Some(status),
            Ok(None) if started.elapsed() > timeout => {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
            Ok(None) => std::thread::sleep(Duration::from_millis(20)),
            Err(e) => return Err(format!("waiting for {what}: {e}")),
        }
    };
    let stdout = out_t.join().unwrap_or_default();
    let stderr = err_t.join().unwrap_or_default();
    match status {
        Some(status) => Ok((status, stdout, stderr)),
        None => Err(format!(
            "{what} ran past {} s and was killed",
            timeout.as_secs()
        )),
    }
}

/// The last line of `stdout` that starts with `{`, parsed.
fn last_json_line<T: for<'de> Deserialize<'de>>(stdout: &str) -> std::result::Result<T, String> {
    let line = stdout
        .lines()
        .rev()
        .find(|l| l.trim_start().starts_with('{'))
        .ok_or("no JSON line on stdout")?;
    serde_json::from_str(line).map_err(|e| format!("unexpected JSON ({e}): {line}"))
}

/// sim-eval's loader in a child process (this binary with `--load-only`). A failed load is an
/// error: the section cannot report a figure for a loader that did not load.
fn sim_eval_load_child(dataroot: &Path, version: &str) -> Result<LoadOnly> {
    let exe = std::env::current_exe().context("cannot find the sim-eval-bench binary")?;
    let mut cmd = Command::new(&exe);
    cmd.arg("--load-only").arg(dataroot).arg(version);
    let (status, stdout, stderr) =
        run_child(cmd, None, TRAINVAL_LOAD_TIMEOUT).map_err(anyhow::Error::msg)?;
    if !status.success() {
        bail!(
            "sim-eval's loader failed on {} ({version}), {status}: {}",
            dataroot.display(),
            tail(&stderr, 3)
        );
    }
    last_json_line(&stdout).map_err(|why| anyhow::anyhow!("{} --load-only: {why}", exe.display()))
}

/// The devkit in a child process, or why there is no figure.
fn devkit_load_child(python: &Path, dataroot: &Path, version: &str) -> Outcome<DevkitLoad> {
    let mut cmd = Command::new(python);
    cmd.arg("-")
        .arg("--dataroot")
        .arg(dataroot)
        .args(["--version", version, "--no-checks"]);
    let (status, stdout, stderr) =
        match run_child(cmd, Some(DEVKIT_SCRIPT.as_bytes()), TRAINVAL_LOAD_TIMEOUT) {
            Ok(r) => r,
            Err(why) => return Outcome::NotAvailable(why),
        };
    if !status.success() {
        return Outcome::NotAvailable(format!(
            "{} exited with {status}: {}",
            python.display(),
            tail(&stderr, 2)
        ));
    }
    match last_json_line::<DevkitLoad>(&stdout) {
        Ok(d) if d.total_s > 0.0 && d.peak_rss_bytes > 0 => Outcome::Measured(d),
        Ok(d) => Outcome::NotAvailable(format!(
            "{}: implausible figures (total {} s, peak RSS {} bytes)",
            python.display(),
            d.total_s,
            d.peak_rss_bytes
        )),
        Err(why) => Outcome::NotAvailable(format!("{}: {why}", python.display())),
    }
}

/// Read every table of `dir` once, untimed, so that each child starts with the tables in the
/// page cache (the devkit's 8 GB can push some of them out, and the next child would then
/// time the disk). Best effort: a table that cannot be read is the child's to report.
fn warm_page_cache(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    let mut buf = vec![0u8; 1 << 20];
    for e in entries.flatten() {
        if let Ok(mut f) = std::fs::File::open(e.path()) {
            while matches!(std::io::Read::read(&mut f, &mut buf), Ok(n) if n > 0) {}
        }
    }
}

/// The section: sim-eval, the devkit, sim-eval again, each after [`warm_page_cache`].
/// Without a root: not available.
pub fn trainval_loading_bench(
    root: Option<&Path>,
    devkit_python: Option<&Path>,
) -> Result<Outcome<TrainvalLoadBench>> {
    let Some(root) = root else {
        return Ok(Outcome::NotAvailable(
            "no trainval data root (--trainval-root or $SIM_EVAL_TRAINVAL_ROOT)".into(),
        ));
    };
    let version = TRAINVAL_VERSION;
    if !root.join(version).is_dir() {
        return Ok(Outcome::NotAvailable(format!(
            "{} has no {version}/ folder",
            root.display()
        )));
    }
    let tables = root.join(version);
    let load_avg_start = load_avg();
    warm_page_cache(&tables);
    let first = sim_eval_load_child(root, version)?;
    let devkit = match devkit_python {
        Some(py) => {
            warm_page_cache(&tables);
            devkit_load_child(py, root, version)
        }
        None => Outcome::NotAvailable(
            "no devkit interpreter (--devkit-python or $SIM_EVAL_DEVKIT_PYTHON): install python/devkit-requirements.txt into a venv".into(),
        ),
    };
    let mut sim_eval = vec![first];
    for _ in 0..2 {
        warm_page_cache(&tables);
        let again = sim_eval_load_child(root, version)?;
        if again.digest != sim_eval[0].digest {
            bail!(
                "sim-eval's loader gave two different results on {} ({} then {})",
                root.display(),
                sim_eval[0].digest,
                again.digest
            );
        }
        sim_eval.push(again);
    }
    let mut walls: Vec<f64> = sim_eval.iter().map(|r| r.wall_s).collect();
    walls.sort_by(f64::total_cmp);
    let (median_s, slowest_s) = (walls[walls.len() / 2], walls[walls.len() - 1]);
    let worst_rss = sim_eval.iter().map(|r| r.peak_rss_bytes).max().unwrap_or(0);
    let (time_ratio, time_ratio_slowest, memory_ratio) = match devkit.measured() {
        Some(d) => (
            Some(median_s / d.total_s),
            Some(slowest_s / d.total_s),
            Some(worst_rss as f64 / d.peak_rss_bytes as f64),
        ),
        None => (None, None, None),
    };
    let counts_agree = devkit.measured().map(|d| {
        let s = &sim_eval[0];
        let row = |t: &str| d.rows.get(t).copied();
        row("scene") == Some(s.scenes as u64)
            && row("sample") == Some(s.samples as u64)
            && row("sample_annotation") == Some(s.annotations as u64)
    });
    Ok(Outcome::Measured(TrainvalLoadBench {
        dataroot: root.display().to_string(),
        version: version.into(),
        sim_eval,
        devkit,
        time_ratio,
        time_ratio_slowest,
        memory_ratio,
        counts_agree,
        goal_time_ratio: GOAL_TRAINVAL_TIME_RATIO,
        goal_memory_ratio: GOAL_TRAINVAL_MEMORY_RATIO,
        load_avg_start,
        load_avg_end: load_avg(),
        commands: trainval_commands(root),
    }))
}

fn gib(bytes: u64) -> f64 {
    bytes as f64 / (1u64 << 30) as f64
}

/// The section as plain text.
pub fn render_trainval_loading(r: &Outcome<TrainvalLoadBench>) -> String {
    let mut o = String::new();
    let _ = writeln!(
        o,
        "\n5. trainval loading (all scenes with maps; each loader in its own process, tables in the page cache)"
    );
    let t = match r {
        Outcome::Measured(t) => t,
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   not available: {why}");
            return o;
        }
    };
    let la = |v: Option<f64>| v.map_or("?".to_string(), |v| format!("{v:.2}"));
    let _ = writeln!(
        o,
        "   {} ({}), load average {} → {}",
        t.dataroot,
        t.version,
        la(t.load_avg_start),
        la(t.load_avg_end)
    );
    if let Some(s) = t.sim_eval.first() {
        let _ = writeln!(
            o,
            "   {} scenes, {} samples, {} annotations, {} ego states, {} with a map; digest {}",
            s.scenes, s.samples, s.annotations, s.ego_states, s.with_map, s.digest
        );
    }
    let _ = writeln!(o, "   {:<36} {:>9} {:>12}", "", "wall s", "peak RSS");
    let names = [
        "sim-eval (before the devkit)",
        "sim-eval (after the devkit)",
        "sim-eval (after the devkit, again)",
    ];
    for (s, name) in t.sim_eval.iter().zip(names) {
        let cpu = s
            .cpu_s
            .map_or_else(String::new, |c| format!(" (cpu/wall {:.2})", c / s.wall_s));
        let _ = writeln!(
            o,
            "   {:<36} {:>9.2} {:>8.2} GiB{cpu}",
            name,
            s.wall_s,
            gib(s.peak_rss_bytes)
        );
    }
    match &t.devkit {
        Outcome::Measured(d) => {
            let _ = writeln!(
                o,
                "   {:<36} {:>9.2} {:>8.2} GiB (tables {:.1} s, reverse index {:.1} s)",
                format!("nuscenes-devkit {}", d.devkit_version),
                d.total_s,
                gib(d.peak_rss_bytes),
                d.load_tables_s,
                d.reverse_index_s
            );
        }
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   nuscenes-devkit: not available ({why})");
        }
    }
    let verdict = |ratio: Option<f64>, goal: f64| match ratio {
        Some(x) if x <= goal => format!("{x:.3}× (goal ≤ {goal}×: met)"),
        Some(x) => format!("{x:.3}× (goal ≤ {goal}×: NOT met)"),
        None => format!("? (goal ≤ {goal}×: no devkit figure)"),
    };
    let _ = writeln!(
        o,
        "   sim-eval / devkit: time {} (median run; slowest run {}), memory {} (largest run)",
        verdict(t.time_ratio, t.goal_time_ratio),
        verdict(t.time_ratio_slowest, t.goal_time_ratio),
        verdict(t.memory_ratio, t.goal_memory_ratio)
    );
    match t.counts_agree {
        Some(true) => {
            let _ = writeln!(
                o,
                "   scene, sample and annotation counts agree with the devkit's row counts"
            );
        }
        Some(false) => {
            let _ = writeln!(
                o,
                "   warning: scene, sample or annotation counts differ from the devkit's row counts"
            );
        }
        None => {}
    }
    for c in &t.commands {
        match c {
            Outcome::Measured(c) => {
                let _ = writeln!(
                    o,
                    "   {:<90} {:>7.1} s {:>6.2} GiB peak RSS{}",
                    c.command,
                    c.wall_s,
                    gib(c.peak_rss_bytes),
                    c.cpu_s.map_or(String::new(), |cpu| format!(
                        " (cpu/wall {:.2})",
                        cpu / c.wall_s
                    ))
                );
            }
            Outcome::NotAvailable(why) => {
                let _ = writeln!(o, "   not measured: {why}");
            }
        }
    }
    o
}

#[cfg(test)]
mod trainval_loading_tests {
    use super::*;

    fn fake_python(dir: &Path, body: &str) -> PathBuf {
        use std::os::unix::fs::PermissionsExt;
        let p = dir.join("fake-python");
        std::fs::write(&p, format!("#!/bin/sh\ncat > /dev/null\n{body}\n")).unwrap();
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
        p
    }

    #[test]
    fn without_a_root_the_section_is_not_available() {
        let r = trainval_loading_bench(None, None).unwrap();
        assert!(
            matches!(&r, Outcome::NotAvailable(w) if w.contains("--trainval-root")),
            "{r:?}"
        );
        let text = render_trainval_loading(&r);
        assert!(
            text.contains("5. trainval loading") && text.contains("not available: "),
            "{text}"
        );
        let dir = tempfile::tempdir().unwrap();
        let r = trainval_loading_bench(Some(dir.path()), None).unwrap();
        assert!(
            matches!(&r, Outcome::NotAvailable(w) if w.contains("v1.0-trainval")),
            "{r:?}"
        );
    }

    #[test]
    fn devkit_child_results_and_failures() {
        let dir = tempfile::tempdir().unwrap();
        let ok = fake_python(
            dir.path(),
            r#"echo progress >&2; echo '{"devkit_version": "1.2.0", "python": "3.11.7", "total_s": 50.0, "load_tables_s": 41.0, "reverse_index_s": 9.0, "peak_rss_bytes": 8000000000, "rows": {"scene": 850}}'"#,
        );
        match devkit_load_child(&ok, dir.path(), TRAINVAL_VERSION) {
            Outcome::Measured(d) => {
                assert_eq!((d.total_s, d.peak_rss_bytes), (50.0, 8_000_000_000));
                assert_eq!(d.rows["scene"], 850);
            }
            other => panic!("{other:?}"),
        }
        let failing = fake_python(
            dir.path(),
            "echo 'bench_devkit_load: error: no table folder' >&2; exit 1",
        );
        let r = devkit_load_child(&failing, dir.path(), TRAINVAL_VERSION);
        assert!(
            matches!(&r, Outcome::NotAvailable(w) if w.contains("no table folder")),
            "{r:?}"
        );
        let zero = fake_python(
            dir.path(),
            r#"echo '{"devkit_version": "1", "python": "3", "total_s": 0.0, "load_tables_s": 0, "reverse_index_s": 0, "peak_rss_bytes": 1, "rows": {}}'"#,
        );
        assert!(matches!(
            devkit_load_child(&zero, dir.path(), TRAINVAL_VERSION),
            Outcome::NotAvailable(w) if w.contains("implausible")
        ));
        let missing = devkit_load_child(
            Path::new("/nonexistent/python3"),
            dir.path(),
            TRAINVAL_VERSION,
        );
        assert!(
            matches!(&missing, Outcome::NotAvailable(w) if w.contains("/nonexistent/python3")),
            "{missing:?}"
        );
    }

    #[test]
    fn load_only_reports_the_mini_logs() {
        let Some(root) = std::env::var_os("NUSCENES_DATAROOT")
            .map(PathBuf::from)
            .filter(|p| p.join("v1.0-mini").is_dir())
        else {
            eprintln!("skipped: NUSCENES_DATAROOT does not hold v1.0-mini");
            return;
        };
        let r = load_only(&root, "v1.0-mini").unwrap();
        assert_eq!(
            (r.scenes, r.samples, r.ego_states, r.with_map),
            (10, 404, 1980, 10)
        );
        assert!(r.wall_s > 0.0 && r.peak_rss_bytes > 0);
        // The digest of tests/loader_trainval.rs (the loader before the fast path).
        assert_eq!(
            r.digest,
            "1ba536cd3da4bda8180335ef1038f4ab00149b68581270e98b7be6a4de062f1b"
        );
        assert!(load_only(&root, "v9-none").is_err());
    }

    #[test]
    fn render_shows_ratios_against_the_goals() {
        let run = |wall_s: f64, rss: u64| LoadOnly {
            tool: "sim-eval".into(),
            dataroot: "/d".into(),
            version: TRAINVAL_VERSION.into(),
            wall_s,
            cpu_s: Some(wall_s),
            peak_rss_bytes: rss,
            scenes: 850,
            samples: 34149,
            annotations: 1_166_187,
            agents: 64_386,
            ego_states: 334_196,
            with_map: 850,
            digest: "ab".into(),
        };
        let b = TrainvalLoadBench {
            dataroot: "/d".into(),
            version: TRAINVAL_VERSION.into(),
            sim_eval: vec![run(4.0, 1 << 28), run(6.0, 1 << 29), run(7.0, 1 << 28)],
            devkit: Outcome::Measured(DevkitLoad {
                devkit_version: "1.2.0".into(),
                python: "3.11.7".into(),
                total_s: 50.0,
                load_tables_s: 41.0,
                reverse_index_s: 9.0,
                peak_rss_bytes: 1 << 33,
                rows: Default::default(),
            }),
            time_ratio: Some(6.0 / 50.0),
            time_ratio_slowest: Some(7.0 / 50.0),
            memory_ratio: Some(1.0 / 16.0),
            counts_agree: Some(false),
            goal_time_ratio: GOAL_TRAINVAL_TIME_RATIO,
            goal_memory_ratio: GOAL_TRAINVAL_MEMORY_RATIO,
            load_avg_start: Some(1.0),
            load_avg_end: Some(2.0),
            commands: vec![
                Outcome::Measured(ChildCommand {
                    command: "sim-eval compare x".into(),
                    wall_s: 12.5,
                    cpu_s: Some(25.0),
                    peak_rss_bytes: 1 << 31,
                }),
                Outcome::NotAvailable("run y failed".into()),
            ],
        };
        let text = render_trainval_loading(&Outcome::Measured(b.clone()));
        assert!(
            text.contains("sim-eval compare x")
                && text.contains("12.5 s   2.00 GiB peak RSS (cpu/wall 2.00)"),
            "{text}"
        );
        assert!(text.contains("not measured: run y failed"), "{text}");
        assert!(
            text.contains("time 0.120× (goal ≤ 0.1×: NOT met)"),
            "{text}"
        );
        assert!(
            text.contains("slowest run 0.140×") && text.contains("again"),
            "{text}"
        );
        assert!(text.contains("memory 0.062× (goal ≤ 0.25×: met)"), "{text}");
        assert!(
            text.contains("nuscenes-devkit 1.2.0") && text.contains("8.00 GiB"),
            "{text}"
        );
        assert!(text.contains("counts differ"), "{text}");
        let json = serde_json::to_string(&b).unwrap();
        let back: TrainvalLoadBench = serde_json::from_str(&json).unwrap();
        assert_eq!(back, b);
    }
}

// ---------------------------------------------------------------------------------------
// Rendering

/// How a closed-loop row ran its episodes.
fn mode_label(lockstep: bool, episodes: usize) -> String {
    if lockstep {
        format!("lockstep ×{episodes}")
    } else {
        "one by one".into()
    }
}

fn cpu_note(t: &Timing) -> String {
    t.cpu_ratio()
        .map_or_else(String::new, |r| format!(" (cpu/wall {r:.2})"))
}

/// Section 1 of [`render`].
fn render_training(o: &mut String, training: &Outcome<TrainingBench>) {
    let _ = writeln!(o, "\n1. training throughput (samples/s, one thread)");
    match training {
        Outcome::Measured(t) => {
            let _ = writeln!(
                o,
                "   {} MLP, ReLU, {}, {}, batch {}, {} warm-up + {} timed steps in {} chunks, random data",
                t.model,
                t.optimizer,
                t.loss,
                t.fast.batch,
                t.warmup_steps,
                t.fast.steps,
                t.fast.rounds
            );
            let _ = writeln!(
                o,
                "   {:<34} {:>10} {:>10} {:>10} {:>9} {:>8}",
                "samples/s:", "best chunk", "median", "overall", "ms/step", "loss"
            );
            let row = |o: &mut String, name: String, t: &Throughput| {
                let _ = writeln!(
                    o,
                    "   {:<34} {:>10.0} {:>10.0} {:>10.0} {:>9.3} {:>8.3}{}",
                    name,
                    t.best_samples_per_s,
                    t.median_samples_per_s,
                    t.samples_per_s,
                    t.ms_per_step,
                    t.loss_last,
                    cpu_note(&t.timing)
                );
            };
            let trio = |o: &mut String,
                        fast: &Throughput,
                        burn: &Throughput,
                        torch: &Outcome<TorchThroughput>,
                        ratios: (Option<f64>, Option<f64>)| {
                row(o, format!("sim-eval fast ({})", t.fast_kernel), fast);
                row(o, "burn flex (reference)".into(), burn);
                match torch {
                    Outcome::Measured(p) => row(
                        o,
                        format!("PyTorch {} (CPU, {} thread)", p.torch_version, p.threads),
                        &p.throughput,
                    ),
                    Outcome::NotAvailable(why) => {
                        let _ = writeln!(o, "   PyTorch: not available ({why})");
                    }
                }
                if let (Some(f), Some(b)) = ratios {
                    let _ = writeln!(
                        o,
                        "   fast / PyTorch = {f:.2} (goal ≥ {GOAL_TRAIN_OVER_TORCH}), burn / PyTorch = {b:.2} (best chunks)"
                    );
                }
            };
            let ratios = (t.ratio_fast_over_torch, t.ratio_burn_over_torch);
            trio(o, &t.fast, &t.burn, &t.torch, ratios);
            let _ = writeln!(
                o,
                "   fast / burn = {:.2} (best chunks)",
                t.fast.best_samples_per_s / t.burn.best_samples_per_s
            );
            if let Some(a) = &t.scene_aware {
                let _ = writeln!(
                    o,
                    "   scene-aware network {} (same batch, optimiser, loss):",
                    a.model
                );
                let ratios = (a.ratio_fast_over_torch, a.ratio_burn_over_torch);
                trio(o, &a.fast, &a.burn, &a.torch, ratios);
            }
            let f = &t.fast_breakdown;
            let _ = writeln!(
                o,
                "   fast step breakdown (medians of {} steps): forward+loss {:.3} ms, backward+AdamW {:.3} ms",
                f.steps, f.forward_ms, f.backward_update_ms
            );
            let b = &t.burn_breakdown;
            let _ = writeln!(
                o,
                "   burn step breakdown (medians of {} steps): forward+loss {:.3} ms, backward {:.3} ms, AdamW {:.3} ms",
                b.steps, b.forward_ms, b.backward_ms, b.optimizer_ms
            );
        }
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   skipped ({why})");
        }
    }
}

/// The report as a plain-text table.
pub fn render(r: &BenchReport) -> String {
    let mut o = String::new();
    let m = &r.machine;
    let la = |v: Option<f64>| v.map_or("?".to_string(), |v| format!("{v:.2}"));
    let mut kind = Vec::new();
    if let Some(c) = m.cpu_id {
        kind.push(format!(
            "family {} model {} stepping {}",
            c.family, c.model, c.stepping
        ));
    }
    if let Some(s) = &m.simd {
        kind.push(format!("kernels {s}"));
    }
    if let Some(k) = m.l2_kib {
        kind.push(format!("L2 {k} KiB per core"));
    }
    let _ = writeln!(
        o,
        "sim-eval bench — {} build, {}{} ({} logical CPUs), load average {} → {}",
        m.build,
        m.cpu_model.as_deref().unwrap_or("unknown CPU"),
        if kind.is_empty() {
            String::new()
        } else {
            format!(" [{}]", kind.join(", "))
        },
        m.logical_cpus,
        la(m.load_avg_start),
        la(m.load_avg_end)
    );
    if m.build != "release" {
        let _ = writeln!(
            o,
            "warning: a debug build; these numbers are not meaningful"
        );
    }

    render_training(&mut o, &r.training);

    let _ = writeln!(o, "\n2. achieved FLOP/s (6·batch·Σ in·out per step)");
    match &r.flops {
        Outcome::Measured(f) => {
            let _ = writeln!(
                o,
                "   {:.1} MFLOP per step; f32 matmul {n}×{n}×{n}, 1 thread: fast sgemm ({}) best {:.1} GFLOP/s, median {:.1}; burn flex (gemm) best {:.1}, median {:.1}",
                f.flops_per_step / 1e6,
                f.matmul_kernel,
                f.matmul_gflops_best,
                f.matmul_gflops_median,
                f.burn_matmul_gflops_best,
                f.burn_matmul_gflops_median,
                n = f.matmul_n
            );
            if let Some(g) = f.train_gflops {
                let _ = writeln!(
                    o,
                    "   fast training step (section 1's best chunk): {g:.2} GFLOP/s = {:.0} % of the sgemm's best, {:.0} % of burn flex's",
                    100.0 * f.train_fraction_of_matmul.unwrap_or(f64::NAN),
                    100.0 * g / f.burn_matmul_gflops_best
                );
            }
            if let Some(frac) = f.train_fraction_best_of_all {
                let fr: Vec<f64> = f.paired.iter().map(PairedRound::fraction).collect();
                let lo = fr.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = fr.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let best = |k: fn(&PairedRound) -> f64| {
                    f.paired.iter().map(k).fold(f64::NEG_INFINITY, f64::max)
                };
                let _ = writeln!(
                    o,
                    "   fast training step interleaved with the sgemm ({} rounds of a chunk of steps, then one matmul): best round {:.1} GFLOP/s, the sgemm's {:.1} (per-round ratios {:.0}–{:.0} %)\n   fast training step's best chunk in the run ÷ the sgemm's best matmul in the run: {:.0} % — goal ≥ {:.0} %: {}",
                    f.paired.len(),
                    best(|p| p.train_gflops),
                    best(|p| p.matmul_gflops),
                    100.0 * lo,
                    100.0 * hi,
                    100.0 * frac,
                    100.0 * GOAL_TRAIN_FRACTION_OF_MATMUL,
                    if frac >= GOAL_TRAIN_FRACTION_OF_MATMUL {
                        "met"
                    } else {
                        "NOT met"
                    }
                );
            }
            if let Some(g) = f.burn_train_gflops {
                let _ = writeln!(
                    o,
                    "   burn training step: {g:.2} GFLOP/s = {:.0} % of the burn flex matmul rate",
                    100.0 * f.burn_train_fraction_of_matmul.unwrap_or(f64::NAN)
                );
            }
            if let Some(g) = f.torch_gflops {
                let _ = writeln!(
                    o,
                    "   PyTorch training step: {g:.2} GFLOP/s = {:.0} % of the fast sgemm rate, {:.0} % of burn flex's",
                    100.0 * g / f.matmul_gflops_best,
                    100.0 * g / f.burn_matmul_gflops_best
                );
            }
        }
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   skipped ({why})");
        }
    }

    let _ = writeln!(
        o,
        "\n3. closed-loop simulated steps per second (one thread, open-loop counterpart off)"
    );
    match &r.closed_loop {
        Outcome::Measured(c) => {
            let _ = writeln!(
                o,
                "   {} ({}): {} episodes × {} steps, horizon {} s, planner {} replanning at {} Hz (planner ready in {:.1} s)",
                c.scenario,
                c.scenes.join(", "),
                c.episodes,
                c.steps_per_episode,
                c.horizon_s,
                c.planner,
                c.replan_hz,
                c.planner_prep_s
            );
            let _ = writeln!(
                o,
                "   {:.1} collision-partner agents per step on average",
                c.mean_agents_per_step
            );
            let _ = writeln!(
                o,
                "   {:<12} {:<44} {:<26} {:<13} {:>7} {:>9} {:>12} {:>8} {:>12}  goal",
                "dynamics",
                "planner",
                "inputs",
                "episodes",
                "passes",
                "steps",
                "sim steps/s",
                "µs/step",
                "mean steps/s"
            );
            for b in &c.backends {
                let goal = if b.dynamics == "kinematic" {
                    if b.steps_per_s >= c.goal_steps_per_s {
                        format!("≥ {:.0}: met", c.goal_steps_per_s)
                    } else {
                        format!("≥ {:.0}: NOT met", c.goal_steps_per_s)
                    }
                } else {
                    "-".to_string()
                };
                let _ = writeln!(
                    o,
                    "   {:<12} {:<44} {:<26} {:<13} {:>7} {:>9} {:>12.0} {:>8.2} {:>12.0}  {goal}{}",
                    b.dynamics,
                    b.planner,
                    b.inputs,
                    mode_label(b.lockstep, c.episodes),
                    b.passes,
                    b.steps,
                    b.steps_per_s,
                    b.ns_per_step / 1e3,
                    b.mean_steps_per_s,
                    cpu_note(&b.timing)
                );
            }
            for b in c.backends.iter().filter(|b| !b.profile.is_empty()) {
                let _ = writeln!(
                    o,
                    "   where a {} step's {:.2} µs go with inputs {}, {} (parts timed alone on the recorded episodes):",
                    b.dynamics,
                    b.ns_per_step / 1e3,
                    b.inputs,
                    mode_label(b.lockstep, c.episodes)
                );
                for p in &b.profile {
                    let _ = writeln!(
                        o,
                        "     {:<62} {:>9.0} ns {:>6.1} %",
                        p.part,
                        p.ns_per_step,
                        100.0 * p.share
                    );
                }
            }
        }
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   skipped ({why})");
        }
    }

    let _ = writeln!(o, "\n4. `sim-eval run` wall time, planner cache warm");
    match &r.run {
        Outcome::Measured(x) => {
            let verdict = if x.wall_s < x.goal_s {
                "met"
            } else {
                "NOT met"
            };
            let _ = writeln!(
                o,
                "   {}: {:.2} s with {} thread(s) ({} planners × {} episodes, open-loop counterpart on) — goal < {} s: {verdict}",
                x.scenario, x.wall_s, x.threads, x.planners, x.episodes_per_planner, x.goal_s
            );
            let _ = writeln!(
                o,
                "   parts: load scenes with maps {:.2} s, build planners from the cache {:.2} s, episodes + metrics {:.2} s",
                x.load_logs_s, x.build_planners_s, x.episodes_s
            );
            let _ = writeln!(
                o,
                "   (the CLI adds writing reports/NAME.json and the plot)"
            );
        }
        Outcome::NotAvailable(why) => {
            let _ = writeln!(o, "   skipped ({why})");
        }
    }
    o
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quick() -> BenchOptions {
        BenchOptions {
            train_steps: 3,
            warmup_steps: 1,
            batch: 32,
            matmul_n: 64,
            matmul_reps: 2,
            closed_loop_min_s: 0.0,
            sections: Sections {
                training: true,
                flops: true,
                closed_loop: false,
                run: false,
                dagger: false,
                verdicts: false,
            },
            ..BenchOptions::default()
        }
    }

    #[test]
    fn flop_count_of_the_default_mlp() {
        let (cfg, _) = default_model();
        assert_eq!(weight_count(&cfg), 16 * 256 + 256 * 256 + 256 * 12);
        assert_eq!(train_step_flops(&cfg, 256), 6.0 * 256.0 * 72_704.0);
        assert_eq!(model_name(&cfg), "16-256-256-12");
    }

    #[test]
    fn torch_json_is_parsed_and_errors_are_reasons() {
        let out = "noise\n{\"torch_version\": \"2.15.0\", \"python\": \"3.11.7\", \"threads\": 1, \"steps\": 10, \"batch\": 256, \"wall_s\": 0.5, \"cpu_s\": 0.5, \"loss_first\": 4.0, \"loss_last\": 3.9}\n";
        let t = parse_torch_output(out).unwrap();
        assert_eq!(t.throughput.samples_per_s, 10.0 * 256.0 / 0.5);
        assert_eq!(t.throughput.timing.cpu_ratio(), Some(1.0));
        let e = parse_torch_output("{\"error\": \"cannot import torch: ModuleNotFoundError\"}")
            .unwrap_err();
        assert!(e.contains("cannot import torch"), "{e}");
        assert!(parse_torch_output("").is_err());
    }

    #[test]
    fn missing_interpreter_is_reported_not_fatal() {
        let (cfg, opt) = default_model();
        let none = torch_throughput(&quick(), &cfg, &opt);
        assert!(
            matches!(&none, Outcome::NotAvailable(w) if w.contains("--torch-python")),
            "{none:?}"
        );
        let opts = BenchOptions {
            torch_python: Some("/nonexistent/python3".into()),
            ..quick()
        };
        let bad = torch_throughput(&opts, &cfg, &opt);
        assert!(
            matches!(&bad, Outcome::NotAvailable(w) if w.contains("/nonexistent/python3")),
            "{bad:?}"
        );
    }

    #[test]
    fn python_without_torch_is_not_available_with_the_reason() {
        // Any interpreter without torch: the script itself must say why.
        let python = std::env::var_os("PYO3_PYTHON")
            .map(PathBuf::from)
            .unwrap_or_else(|| "python3".into());
        let (cfg, opt) = default_model();
        let opts = BenchOptions {
            torch_python: Some(python),
            ..quick()
        };
        match torch_throughput(&opts, &cfg, &opt) {
            Outcome::NotAvailable(why) => {
                assert!(why.contains("torch") || why.contains("cannot run"), "{why}")
            }
            Outcome::Measured(t) => assert!(t.throughput.samples_per_s > 0.0),
        }
    }

    #[test]
    fn best_over_best_takes_each_sides_best_round() {
        assert_eq!(best_over_best([1.0, 3.0, 2.0], [4.0, 2.0]), Some(0.75));
        assert_eq!(best_over_best([5.0], [2.0]), Some(2.5));
        assert_eq!(best_over_best([], [2.0]), None);
        assert_eq!(best_over_best([2.0], []), None);
    }

    #[test]
    fn quick_bench_without_data_reports_both_trainers_and_renders() {
        let r = run_bench(&quick()).unwrap();
        let t = r.training.measured().expect("training measured");
        for x in [&t.fast, &t.burn] {
            assert!(x.samples_per_s > 0.0 && x.loss_last.is_finite());
        }
        // Same data, same initial weights: the two trainers start from the same loss.
        assert!((t.fast.loss_first - t.burn.loss_first).abs() < 1e-5 * t.burn.loss_first);
        assert!(t.ratio_burn_over_torch.is_none() && t.ratio_fast_over_torch.is_none());
        assert!(t.fast_breakdown.forward_ms > 0.0 && t.fast_breakdown.backward_update_ms > 0.0);
        let f = r.flops.measured().expect("flops measured");
        assert!(f.matmul_gflops_best > 0.0 && f.burn_matmul_gflops_best > 0.0);
        assert!(f.train_gflops.unwrap() > 0.0 && f.burn_train_gflops.unwrap() > 0.0);
        assert_eq!(f.matmul_reps, 2);
        assert_eq!(f.paired.len(), PAIRED_ROUNDS);
        assert!(
            f.paired
                .iter()
                .all(|p| p.train_gflops > 0.0 && p.matmul_gflops > 0.0)
        );
        let frac = f.train_fraction_best_of_all.expect("best-of-all ratio");
        let best = |k: fn(&PairedRound) -> f64| f.paired.iter().map(k).fold(0.0, f64::max);
        assert_eq!(
            frac,
            best(|p| p.train_gflops).max(f.train_gflops.unwrap())
                / best(|p| p.matmul_gflops).max(f.matmul_gflops_best)
        );
        let text = render(&r);
        assert!(text.contains("PyTorch: not available ("), "{text}");
        assert!(
            text.contains("sim-eval fast (")
                && text.contains("burn flex (reference)")
                && text.contains("GFLOP/s"),
            "{text}"
        );
        assert!(
            text.contains("3. closed-loop") && text.contains("skipped"),
            "{text}"
        );
        let json = serde_json::to_string(&r).unwrap();
        let back: BenchReport = serde_json::from_str(&json).unwrap();
        assert_eq!(back.format, BENCH_FORMAT);
    }

    #[test]
    fn the_cpu_kind_is_read_from_cpuinfo_and_sysfs() {
        let zen3 = "processor\t: 0\nvendor_id\t: AuthenticAMD\ncpu family\t: 25\nmodel\t\t: 1\nmodel name\t: AMD EPYC\nstepping\t: 1\n\nprocessor\t: 1\ncpu family\t: 25\nmodel\t\t: 17\nstepping\t: 0\n";
        assert_eq!(
            cpu_id(zen3),
            Some(CpuId {
                family: 25,
                model: 1,
                stepping: 1
            })
        );
        // "model name" is not "model"; a missing or non-numeric field gives None.
        assert_eq!(
            cpu_id("model name\t: X\ncpu family\t: 6\nstepping\t: 2\n"),
            None
        );
        assert_eq!(cpu_id("cpu family\t: 6\nmodel\t: x\nstepping\t: 2\n"), None);
        assert_eq!(parse_cache_size("512K"), Some(512));
        assert_eq!(parse_cache_size("1M"), Some(1024));
        assert_eq!(parse_cache_size("2097152"), Some(2048));
        assert_eq!(parse_cache_size("lots"), None);
        assert_eq!(parse_cache_size(""), None);
    }

    #[test]
    fn no_dataroot_skips_the_simulation_sections() {
        let opts = BenchOptions {
            sections: Sections {
                training: false,
                flops: false,
                closed_loop: true,
                run: true,
                dagger: true,
                verdicts: true,
            },
            dataroot: None,
            ..quick()
        };
        let r = run_bench(&opts).unwrap();
        assert!(matches!(&r.closed_loop, Outcome::NotAvailable(w) if w.contains("data root")));
        assert!(matches!(&r.run, Outcome::NotAvailable(w) if w.contains("data root")));
        assert!(matches!(&r.dagger, Outcome::NotAvailable(w) if w.contains("data root")));
        assert!(matches!(&r.verdicts, Outcome::NotAvailable(w) if w.contains("data root")));
        assert!(render_dagger(&r.dagger).contains("6. one DAgger iteration"));
        assert!(render_verdicts(&r.verdicts).contains("skipped (no nuScenes data root"));
        // The verdicts are off by default, and the skip says how to turn them on.
        let r = run_bench(&BenchOptions {
            sections: Sections {
                training: false,
                flops: false,
                closed_loop: false,
                run: false,
                ..Sections::default()
            },
            ..quick()
        })
        .unwrap();
        assert!(matches!(&r.verdicts, Outcome::NotAvailable(w) if w.contains("--verdicts")));
        // A report from before the two sections still reads, with them not selected.
        let mut old = serde_json::to_value(&r).unwrap();
        let o = old.as_object_mut().unwrap();
        o.remove("dagger");
        o.remove("verdicts");
        let back: BenchReport = serde_json::from_value(old).unwrap();
        assert!(matches!(back.dagger, Outcome::NotAvailable(_)));
    }

    #[test]
    fn verdicts_render_each_command_and_the_sum_against_the_goal() {
        let c = |command: &str, wall_s: f64| TimedCommand {
            command: command.into(),
            wall_s,
            cpu_s: Some(2.0 * wall_s),
        };
        let mut v = VerdictBench {
            threads: 2,
            compare: c("sim-eval compare --seeds 5", 100.0),
            run: c("sim-eval run nuscenes-mini-cv (empty planner cache)", 150.0),
            total_s: 250.0,
            goal_s: GOAL_VERDICTS_S,
        };
        let text = render_verdicts(&Outcome::Measured(v.clone()));
        assert!(
            text.contains("compare --seeds 5") && text.contains("100.0 s (cpu/wall 2.00)"),
            "{text}"
        );
        assert!(text.contains("250.0 s — goal < 300 s: met"), "{text}");
        v.total_s = 301.0;
        let text = render_verdicts(&Outcome::Measured(v));
        assert!(text.contains("NOT met"), "{text}");
    }

    #[test]
    fn a_bad_verdict_command_line_is_an_error_naming_it() {
        let e = time_cli(
            "sim-eval compare --seeds x",
            &["compare".into(), "--seeds".into(), "x".into()],
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("--seeds x"), "{e:#}");
    }

    /// With the mini data: the DAgger section with a small network and few epochs gives one
    /// row per input set whose figures add up (the default network's timing is printed by
    /// `sim-eval bench`, not asserted).
    #[test]
    fn dagger_section_on_mini_train() {
        let Some(root) = std::env::var_os("NUSCENES_DATAROOT")
            .map(PathBuf::from)
            .filter(|p| p.join("v1.0-mini").is_dir())
        else {
            eprintln!("skipped: NUSCENES_DATAROOT does not hold v1.0-mini");
            return;
        };
        let base = TrainSpec {
            epochs: 2,
            hidden: vec![16],
            ..TrainSpec::default()
        };
        let d = dagger_bench(&root, &base).unwrap();
        assert_eq!(d.scenes.len(), 8);
        let labels: Vec<&str> = d.rows.iter().map(|r| r.inputs.as_str()).collect();
        assert_eq!(labels, DAGGER_INPUTS);
        for r in &d.rows {
            assert!(r.episodes > 0 && r.new_samples > 0, "{r:?}");
            // The aggregate holds the iteration-0 data and the new samples (mirrored).
            assert!(r.dataset_size > r.new_samples, "{r:?}");
            assert_eq!(r.total_s, r.rollout_s + r.fit_s);
            assert_eq!((r.epochs, r.hidden.as_slice()), (2, &[16][..]));
        }
        // Same seed, same data: the same rollouts whatever the inputs read.
        assert_eq!(d.rows[0].episodes, d.rows[1].episodes);
        let text = render_dagger(&Outcome::Measured(d));
        assert!(
            text.contains("ego+route") && text.contains("< 30 s: "),
            "{text}"
        );
    }

    /// The full default bench, printed: `cargo test --release --lib bench::tests::full -- --ignored
    /// --nocapture`, with `SIM_EVAL_TORCH_PYTHON` naming a Python with torch (optional).
    #[test]
    #[ignore = "minutes of benchmarking; run by hand"]
    fn full_default_bench_prints_its_table() {
        let opts = BenchOptions {
            dataroot: sim_eval::data::resolve_dataroot(None).ok(),
            torch_python: std::env::var_os("SIM_EVAL_TORCH_PYTHON").map(PathBuf::from),
            ..BenchOptions::default()
        };
        let r = run_bench(&opts).unwrap();
        println!("{}", render(&r));
        println!("{}", serde_json::to_string_pretty(&r).unwrap());
    }

    /// Sections 1 and 2 alone, printed: `cargo test --release --lib
    /// bench::tests::training_sections -- --ignored --nocapture`, with `SIM_EVAL_TORCH_PYTHON`
    /// naming a Python with torch (optional).
    /// With every SIMD kernel the CPU has (AVX2 on an AVX-512 machine shows what an
    /// AVX2-only CPU runs, with the same bits).
    #[test]
    #[ignore = "a minute of benchmarking per kernel; run by hand"]
    fn training_sections_print_their_table() {
        for isa in [Isa::Avx512, Isa::Avx2]
            .into_iter()
            .filter(|i| i.is_available())
        {
            let opts = BenchOptions {
                torch_python: std::env::var_os("SIM_EVAL_TORCH_PYTHON").map(PathBuf::from),
                fast_kernel: Some(isa),
                sections: Sections {
                    training: true,
                    flops: true,
                    closed_loop: false,
                    run: false,
                    dagger: false,
                    verdicts: false,
                },
                ..BenchOptions::default()
            };
            let r = run_bench(&opts).unwrap();
            println!("{}", render(&r));
        }
    }

    /// The verdict section on the mini data, printed: `cargo test --release --bin
    /// sim-eval-bench verdicts_section -- --ignored --nocapture` (minutes of training).
    #[test]
    #[ignore = "minutes of training; run by hand"]
    fn verdicts_section_prints_its_figures() {
        let root = sim_eval::data::resolve_dataroot(None).unwrap();
        let v = verdict_bench(&BenchOptions::default(), &root).unwrap();
        println!("{}", render_verdicts(&Outcome::Measured(v.clone())));
        println!("{}", serde_json::to_string_pretty(&v).unwrap());
    }

    /// The DAgger section with the default network, printed: `cargo test --release --bin
    /// sim-eval-bench dagger_section_prints -- --ignored --nocapture`.
    #[test]
    #[ignore = "benchmark; run by hand"]
    fn dagger_section_prints_its_figures() {
        let root = sim_eval::data::resolve_dataroot(None).unwrap();
        let d = dagger_bench(&root, &TrainSpec::default()).unwrap();
        println!("{}", render_dagger(&Outcome::Measured(d.clone())));
        println!("{}", serde_json::to_string_pretty(&d).unwrap());
    }

    /// With the mini data present: a tiny scenario (2 epochs, one encoding) through sections
    /// 3 and 4 into a temporary cache.
    #[test]
    fn closed_loop_and_run_sections_on_mini_val() {
        let Some(root) = std::env::var_os("NUSCENES_DATAROOT")
            .map(PathBuf::from)
            .filter(|p| p.join("v1.0-mini").is_dir())
        else {
            eprintln!("skipped: NUSCENES_DATAROOT does not hold v1.0-mini");
            return;
        };
        let dir = tempfile::tempdir().unwrap();
        let toml = dir.path().join("bench-tiny.toml");
        std::fs::write(
            &toml,
            "description = \"bench test\"\nhorizon_s = 8.0\n[source]\nversion = \"v1.0-mini\"\nsplit = \"mini_val\"\nmax_starts_per_scene = 2\n[planner]\ntrain_split = \"mini_train\"\n[planner.train]\nepochs = 2\n",
        )
        .unwrap();
        let opts = BenchOptions {
            dataroot: Some(root),
            cache_dir: dir.path().join("cache"),
            scenario: toml.display().to_string(),
            threads: 1,
            sections: Sections {
                training: false,
                flops: false,
                closed_loop: true,
                run: true,
                dagger: false,
                verdicts: false,
            },
            ..quick()
        };
        let r = run_bench(&opts).unwrap();
        let c = r.closed_loop.measured().expect("closed loop measured");
        assert_eq!(c.episodes, 4);
        // Both backends with the scenario's planner, and the kinematic one scene-aware; each
        // kinematic row one episode at a time and in lockstep.
        let rows: Vec<(&str, &str, bool)> = c
            .backends
            .iter()
            .map(|b| (b.dynamics.as_str(), b.inputs.as_str(), b.lockstep))
            .collect();
        let all = "ego+route+agents+drivable";
        assert_eq!(
            rows,
            [
                ("kinematic", "ego", false),
                ("kinematic", "ego", true),
                ("rapier2d", "ego", false),
                ("kinematic", all, false),
                ("kinematic", all, true)
            ]
        );
        for b in &c.backends {
            assert_eq!(b.steps, b.passes * 4 * 80);
            assert!(b.steps_per_s > 0.0);
            assert!(b.profile.len() >= 7, "{:?}", b.profile);
        }
        let x = r.run.measured().expect("run measured");
        // The learned row and the two baselines.
        assert_eq!((x.planners, x.episodes_per_planner), (3, 4));
        let text = render(&r);
        assert!(
            text.contains("kinematic") && text.contains("rapier2d") && text.contains("off-road"),
            "{text}"
        );
    }
}

/// `sim-eval bench`: training throughput vs PyTorch, FLOP/s vs the machine's matmul rate,
/// closed-loop sim steps/s (kinematic, rapier2d) with a per-stage profile, the `run` wall
/// time, and highway-env through the bridge beside the Rust simulator, in one run.
#[derive(Parser, Debug)]
#[command(name = "sim-eval bench", version)]
struct BenchArgs {
    /// Folder holding `<version>/` and `maps/` [default: $NUSCENES_DATAROOT]
    #[arg(long, env = "NUSCENES_DATAROOT")]
    dataroot: Option<PathBuf>,
    /// Planner cache.
    #[arg(long, env = "SIM_EVAL_CACHE", default_value = "cache/planners")]
    cache_dir: PathBuf,
    /// Python with torch for the side-by-side PyTorch run (a venv from
    /// python/bench-requirements.txt); without it PyTorch is reported as not available.
    #[arg(long, env = "SIM_EVAL_TORCH_PYTHON")]
    torch_python: Option<PathBuf>,
    /// Python venv with highway-env for the bridge section
    /// [default: $VIRTUAL_ENV, else the repository's .venv].
    #[arg(long, env = "VIRTUAL_ENV")]
    python_env: Option<PathBuf>,
    /// Write the report as JSON here too.
    #[arg(long, default_value = "reports/bench.json")]
    out: PathBuf,
    /// Data root holding v1.0-trainval/ (e.g. the synthetic one from
    /// python/make_synthetic_trainval.py) for the trainval loading section.
    #[arg(long, env = "SIM_EVAL_TRAINVAL_ROOT")]
    trainval_root: Option<PathBuf>,
    /// Python with the nuscenes-devkit (python/devkit-requirements.txt) for that section.
    #[arg(long, env = "SIM_EVAL_DEVKIT_PYTHON")]
    devkit_python: Option<PathBuf>,
    /// Run only the trainval loading section.
    #[arg(long)]
    trainval_loading_only: bool,
    /// Run only the closed-loop section (3) and the highway-env comparison beside it.
    #[arg(long)]
    closed_loop_only: bool,
    /// Also time `sim-eval compare --seeds 5` and `sim-eval run nuscenes-mini-cv` as the user
    /// runs them, from an empty planner cache in a temporary folder (issue #10: the sum
    /// against 300 s). Minutes of training.
    #[arg(long)]
    verdicts: bool,
    /// Also time `sim-eval run nuscenes-mini-cv` from an empty cache and warm, with 1
    /// thread and with every core (issue #33: at least 1.7× on 2 cores). Minutes.
    #[arg(long)]
    scaling: bool,
    /// Run only the scaling section.
    #[arg(long)]
    scaling_only: bool,
    /// Internal (the trainval section's child): load DATAROOT/VERSION, print one JSON line.
    #[arg(long, num_args = 2, value_names = ["DATAROOT", "VERSION"], hide = true)]
    load_only: Option<Vec<String>>,
    /// Internal (the trainval section's children): run `sim-eval ARGS…` in this process and
    /// print its wall time and peak RSS as one JSON line.
    #[arg(long, num_args = 1.., allow_hyphen_values = true, hide = true, value_name = "ARGS")]
    cli_child: Option<Vec<String>>,
}

/// highway-env through the bridge next to the Rust kinematic backend, in the same run.
fn highway_section(
    a: &BenchArgs,
    opts: &BenchOptions,
    report: &BenchReport,
) -> Result<serde_json::Value> {
    let env = match sim_eval::util::python::resolve_python_env(a.python_env.as_deref()) {
        Ok(env) => env,
        Err(e) => return Ok(serde_json::Value::String(format!("not available: {e:#}"))),
    };
    let cfg = sim_eval::sim::highway::HighwayConfig::default();
    let frames = 400;
    let b = sim_eval::sim::highway::bench_bridge(&env, &cfg, 0, frames)?;
    let kinematic: Vec<&BackendBench> = report.closed_loop.measured().map_or(Vec::new(), |c| {
        c.backends
            .iter()
            .filter(|x| x.dynamics == "kinematic")
            .collect()
    });
    println!(
        "\nhighway-env {} ({} Hz): {:.0} sim frames/s through the bridge, {:.0} from pure Python (bridge overhead {:+.1}%)",
        b.env_id,
        cfg.simulation_frequency,
        b.bridge_frames_per_s,
        b.python_frames_per_s,
        100.0 * (b.python_frames_per_s / b.bridge_frames_per_s - 1.0)
    );
    let mut ratios = Vec::new();
    for k in &kinematic {
        let x = k.steps_per_s / b.bridge_frames_per_s;
        // The goal is for the scene-aware inputs; the ego-only row is shown beside it.
        let goal = if k.inputs.contains("drivable") {
            format!(
                "best ÷ best {}",
                if x >= GOAL_OVER_HIGHWAY_ENV {
                    "≥ the goal"
                } else {
                    "below the goal"
                }
            )
        } else {
            "-".into()
        };
        let mode = if k.lockstep { "lockstep" } else { "one by one" };
        let x_mean = k.mean_steps_per_s / b.bridge_frames_per_s;
        println!(
            "Rust kinematic closed loop, inputs {:<26} {mode:<10} {:>9.0} sim steps/s = {x:>6.0}× highway-env's frames through the bridge (mean over its rounds {x_mean:.0}×)  {goal}",
            k.inputs, k.steps_per_s
        );
        ratios.push(serde_json::json!({
            "inputs": k.inputs,
            "lockstep": k.lockstep,
            "planner": k.planner,
            "sim_steps_per_s": k.steps_per_s,
            "over_highway_env_bridge": x,
            "mean_sim_steps_per_s": k.mean_steps_per_s,
            "mean_over_highway_env_bridge": x_mean,
        }));
    }
    let mut v = serde_json::to_value(&b)?;
    v["kinematic_over_bridge"] = serde_json::Value::Array(ratios);
    v["goal_over_bridge"] = serde_json::json!(GOAL_OVER_HIGHWAY_ENV);
    if let (Some(root), Some(cl)) = (&opts.dataroot, report.closed_loop.measured()) {
        let rounds = paired_over_bridge(opts, root, &env, &cfg, frames)?;
        let ours = |r: &[f64; 2]| r[1];
        let hw = |r: &[f64; 2]| r[0];
        let interleaved =
            best_over_best(rounds.iter().map(ours), rounds.iter().map(hw)).unwrap_or(f64::NAN);
        // Every round of each side in the run: section 3's three and the interleaved five
        // for the scene-aware lockstep (section 3 keeps only its best), highway-env's three
        // above (likewise) and its five interleaved.
        let section3 = cl
            .backends
            .iter()
            .filter(|k| k.lockstep && k.inputs.contains("drivable"))
            .map(|k| k.steps_per_s);
        let x = best_over_best(
            section3.chain(rounds.iter().map(ours)),
            std::iter::once(b.bridge_frames_per_s).chain(rounds.iter().map(hw)),
        )
        .unwrap_or(f64::NAN);
        let best = |k: fn(&[f64; 2]) -> f64| rounds.iter().map(k).fold(f64::NEG_INFINITY, f64::max);
        println!(
            "Interleaved ({} rounds: {frames} highway-env frames through the bridge, then ≥ {:.0} s of the scene-aware lockstep closed loop on {}): best round {:.0} sim steps/s ÷ highway-env's best round {:.0} frames/s = {interleaved:.0}×\nScene-aware lockstep's best round in the run ÷ highway-env's best round in the run (section 3's and the interleaved rounds): {x:.0}× — goal ≥ {GOAL_OVER_HIGHWAY_ENV:.0}×: {}",
            rounds.len(),
            opts.closed_loop_min_s,
            cl.scenario,
            best(ours),
            best(hw),
            if x >= GOAL_OVER_HIGHWAY_ENV {
                "met"
            } else {
                "NOT met"
            }
        );
        v["interleaved_scene_aware_lockstep"] = serde_json::json!({
            "rounds": rounds
                .iter()
                .map(|[hw, ours]| serde_json::json!({
                    "bridge_frames_per_s": hw,
                    "sim_steps_per_s": ours,
                    "over_highway_env_bridge": ours / hw,
                }))
                .collect::<Vec<_>>(),
            "interleaved_best_over_best": interleaved,
            "best_of_all_rounds_over_highway_env_bridge": x,
            "goal_over_bridge": GOAL_OVER_HIGHWAY_ENV,
        });
    }
    Ok(v)
}

fn run_main(a: BenchArgs) -> Result<()> {
    if let Some(v) = &a.load_only {
        return load_only_main(Path::new(&v[0]), &v[1]);
    }
    if let Some(v) = &a.cli_child {
        return cli_child_main(v);
    }
    if a.trainval_loading_only {
        let tv = trainval_loading_bench(a.trainval_root.as_deref(), a.devkit_python.as_deref())?;
        print!("{}", render_trainval_loading(&tv));
        let json = serde_json::json!({ "format": BENCH_FORMAT, "trainval_loading": tv });
        sim_eval::util::io::write_json(&a.out, &json)?;
        eprintln!("wrote {}", a.out.display());
        return Ok(());
    }
    let mut opts = BenchOptions {
        dataroot: a.dataroot.clone(),
        cache_dir: a.cache_dir.clone(),
        torch_python: a.torch_python.clone(),
        ..Default::default()
    };
    opts.sections.verdicts = a.verdicts;
    if a.scaling_only {
        let root = opts.dataroot.clone().context(
            "--scaling-only needs the nuScenes data root (--dataroot or $NUSCENES_DATAROOT)",
        )?;
        let s = scaling::scaling_bench(&root)?;
        print!("{}", scaling::render_scaling(&s));
        let json =
            serde_json::json!({ "format": BENCH_FORMAT, "machine": machine_info(), "scaling": s });
        sim_eval::util::io::write_json(&a.out, &json)?;
        eprintln!("wrote {}", a.out.display());
        return Ok(());
    }
    if a.closed_loop_only {
        opts.sections = Sections {
            training: false,
            flops: false,
            closed_loop: true,
            run: false,
            dagger: false,
            verdicts: false,
        };
    }
    let report = run_bench(&opts)?;
    print!("{}", render(&report));
    let mut json = serde_json::to_value(&report)?;
    json["highway_bridge"] = highway_section(&a, &opts, &report)?;
    if a.closed_loop_only {
        sim_eval::util::io::write_json(&a.out, &json)?;
        eprintln!("wrote {}", a.out.display());
        return Ok(());
    }
    let tv = trainval_loading_bench(a.trainval_root.as_deref(), a.devkit_python.as_deref())?;
    print!("{}", render_trainval_loading(&tv));
    json["trainval_loading"] = serde_json::to_value(&tv)?;
    print!("{}", render_dagger(&report.dagger));
    print!("{}", render_verdicts(&report.verdicts));
    if a.scaling {
        match &opts.dataroot {
            Some(root) => {
                let s = scaling::scaling_bench(root)?;
                print!("{}", scaling::render_scaling(&s));
                json["scaling"] = serde_json::to_value(&s)?;
            }
            None => println!("\n8. scaling: skipped (no nuScenes data root)"),
        }
    }
    sim_eval::util::io::write_json(&a.out, &json)?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

fn main() -> std::process::ExitCode {
    match run_main(BenchArgs::parse()) {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
