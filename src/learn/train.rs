//! Training of the MLP planner: behaviour cloning, and the on-policy modes of
//! [`super::onpolicy`], all ending in one fit.
//!
//! A checkpoint is a folder with `model.safetensors` (the weights), `config.json` (the
//! training spec, the network shape and the train-split normalisation: everything needed to
//! rebuild inputs), `metrics.json` (train and val metrics side by side, with the two
//! baselines) and `manifest.json`, written as one unit ([`super::checkpoint`]).

use anyhow::{Result, bail};
use indicatif::ProgressBar;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand::seq::SliceRandom;
use serde::{Deserialize, Serialize};

use super::checkpoint::{CHECKPOINT_FORMAT, CheckpointConfig, data_attribution};
use crate::data::types::DrivingLog;
use crate::learn::model::{ModelConfig, OptimConfig, Trainer};
use crate::learn::openloop::{OpenLoopMetrics, aggregate, evaluate};
use crate::observation::{
    EGO_STATE_FEATURES, Frame, InputGroup, InputSet, N_OUT, Normalizer, ObsSpec, Window,
    WindowOptions, build_windows,
};
use crate::planner::InferenceMlp;
use crate::planner::encoding::{Encoding, Loss};
use crate::planner::{ConstantVelocity, LearnedPlanner, LinearRegression, Planner};

/// Everything that decides a training run (besides the data).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrainSpec {
    pub encoding: Encoding,
    pub loss: Loss,
    pub epochs: usize,
    pub seed: u64,
    pub batch_size: usize,
    pub lr: f64,
    pub weight_decay: f64,
    /// Hidden layer widths (ReLU after each).
    pub hidden: Vec<usize>,
    pub frame: Frame,
    /// Input groups (`ego`, `route`, `agents`, `drivable`).
    pub inputs: InputSet,
    /// State dropout (PlanTF): per sample and epoch, with this probability the ego history
    /// and status (past positions, speed, acceleration, yaw rate) are replaced by their
    /// train-split means. 0 = off.
    pub state_dropout: f64,
    /// Spacing of current times in seconds; `None` = keyframes only.
    pub stride_s: Option<f64>,
    /// Add moving annotated vehicles as extra trajectories.
    pub agents_vehicles: bool,
    /// Mirror augmentation (flip y, negate yaw rate, swap LEFT/RIGHT).
    pub augment_mirror: bool,
    /// Stop when the held-out train scenes' loss has not improved for this many epochs, and
    /// keep the best epoch's weights. `None`: train all epochs.
    pub early_stopping: Option<usize>,
    /// How many train scenes to hold out from fitting for early stopping (never val).
    pub holdout_scenes: usize,
    /// Where the training data comes from: the log windows (`bc`), plus perturbed copies
    /// labelled by the recovery expert (`perturb`), or plus the states the planner visits in
    /// closed loop (`dagger`). See [`super::onpolicy`]. The fields below are left out of the
    /// serialised spec while they hold their defaults, so a `bc` spec serialises (and keys the
    /// planner cache) as before.
    #[serde(skip_serializing_if = "is_default")]
    pub mode: TrainMode,
    /// `perturb`: perturbed copies per log window (K).
    #[serde(skip_serializing_if = "is_default_copies")]
    pub perturb_copies: usize,
    /// `perturb` and `dagger` starts: lateral offset ~ U(−σ, σ), metres.
    #[serde(skip_serializing_if = "is_default_lateral")]
    pub perturb_lateral_m: f64,
    /// `perturb` and `dagger` starts: heading offset ~ U(−σ, σ), degrees.
    #[serde(skip_serializing_if = "is_default_heading")]
    pub perturb_heading_deg: f64,
    /// `dagger`: iterations after the behaviour-cloned iteration 0 (N).
    #[serde(skip_serializing_if = "is_default_iterations")]
    pub dagger_iterations: usize,
    /// `dagger`: probability that the expert drives a replan in iteration 1; it halves every
    /// iteration (β_i = β0 · 0.5^(i−1)).
    #[serde(skip_serializing_if = "is_default_beta0")]
    pub dagger_beta0: f64,
    /// `dagger`: closed-loop horizon of each rollout, seconds.
    #[serde(skip_serializing_if = "is_default_horizon")]
    pub dagger_horizon_s: f64,
    /// `dagger`: spacing of rollout starts (log keyframes), seconds.
    #[serde(skip_serializing_if = "is_default_start_every")]
    pub dagger_start_every_s: f64,
    /// `dagger`: per-step Gaussian noise on the commanded acceleration, m/s².
    #[serde(skip_serializing_if = "is_default_accel_noise")]
    pub dagger_accel_noise_std: f64,
    /// `dagger`: per-step Gaussian noise on the commanded steering, rad.
    #[serde(skip_serializing_if = "is_default_steer_noise")]
    pub dagger_steer_noise_std: f64,
    /// Time constant of the recovery expert's lateral decay, seconds (`perturb`, `dagger`).
    #[serde(skip_serializing_if = "is_default_tau")]
    pub recovery_tau_s: f64,
}

/// How a planner's training data is made.
#[derive(
    Clone, Copy, Debug, Default, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum TrainMode {
    /// Behaviour cloning on the log windows.
    #[default]
    Bc,
    /// The log windows plus K perturbed copies of each, labelled by the recovery expert.
    Perturb,
    /// DAgger: behaviour cloning, then N rounds of closed-loop rollouts labelled by the
    /// expert, aggregated, retrained.
    Dagger,
}

impl std::fmt::Display for TrainMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            TrainMode::Bc => "bc",
            TrainMode::Perturb => "perturb",
            TrainMode::Dagger => "dagger",
        })
    }
}

fn is_default<T: Default + PartialEq>(v: &T) -> bool {
    *v == T::default()
}
macro_rules! default_is {
    ($($name:ident: $t:ty = $field:ident),* $(,)?) => {
        $(fn $name(v: &$t) -> bool {
            *v == TrainSpec::default().$field
        })*
    };
}
default_is!(
    is_default_copies: usize = perturb_copies,
    is_default_lateral: f64 = perturb_lateral_m,
    is_default_heading: f64 = perturb_heading_deg,
    is_default_iterations: usize = dagger_iterations,
    is_default_beta0: f64 = dagger_beta0,
    is_default_horizon: f64 = dagger_horizon_s,
    is_default_start_every: f64 = dagger_start_every_s,
    is_default_accel_noise: f64 = dagger_accel_noise_std,
    is_default_steer_noise: f64 = dagger_steer_noise_std,
    is_default_tau: f64 = recovery_tau_s,
);

impl Default for TrainSpec {
    fn default() -> Self {
        TrainSpec {
            encoding: Encoding::Relative,
            loss: Loss::L1,
            epochs: 100,
            seed: 0,
            batch_size: 128,
            lr: 1e-3,
            weight_decay: 1e-4,
            hidden: vec![256, 256],
            frame: Frame::Ego,
            inputs: InputSet::ego(),
            state_dropout: 0.0,
            stride_s: None,
            agents_vehicles: false,
            augment_mirror: true,
            early_stopping: None,
            holdout_scenes: 1,
            mode: TrainMode::Bc,
            perturb_copies: 4,
            perturb_lateral_m: 1.5,
            perturb_heading_deg: 10.0,
            dagger_iterations: 4,
            dagger_beta0: 0.5,
            dagger_horizon_s: 8.0,
            dagger_start_every_s: 2.0,
            dagger_accel_noise_std: 0.2,
            dagger_steer_noise_std: 0.01,
            recovery_tau_s: crate::planner::RECOVERY_TAU_S,
        }
    }
}

impl TrainSpec {
    /// Frame and inputs of the planner's observations.
    pub fn obs_spec(&self) -> ObsSpec {
        ObsSpec {
            frame: self.frame,
            inputs: self.inputs,
        }
    }
    pub fn window_options(&self) -> WindowOptions {
        WindowOptions {
            spec: self.obs_spec(),
            stride_s: self.stride_s,
            agent_vehicles: self.agents_vehicles,
        }
    }
    pub fn model_config(&self) -> ModelConfig {
        ModelConfig {
            n_in: self.inputs.n_features(),
            hidden: self.hidden.clone(),
            n_out: N_OUT,
        }
    }
    pub fn validate(&self) -> Result<()> {
        if self.epochs == 0 {
            bail!("epochs must be at least 1");
        }
        if self.batch_size == 0 {
            bail!("batch_size must be at least 1");
        }
        self.model_config().validate()?;
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            bail!("lr must be positive, got {}", self.lr);
        }
        if !(self.weight_decay >= 0.0 && self.weight_decay.is_finite()) {
            bail!("weight_decay must be ≥ 0, got {}", self.weight_decay);
        }
        if !(0.0..1.0).contains(&self.state_dropout) {
            bail!(
                "state_dropout is a probability in [0, 1), got {}",
                self.state_dropout
            );
        }
        if self.state_dropout > 0.0 && !self.inputs.has(InputGroup::Ego) {
            bail!(
                "state_dropout drops the ego group, but inputs {} lack it",
                self.inputs
            );
        }
        if self.state_dropout > 0.0 && self.inputs.is_ego_only() {
            bail!(
                "state_dropout needs a scene input besides ego: with inputs [\"ego\"] a dropped sample keeps only its heading and command"
            );
        }
        if let Some(s) = self.stride_s {
            if !(s >= 0.05 && s.is_finite()) {
                bail!("stride must be at least 0.05 s, got {s}");
            }
        }
        if let Some(p) = self.early_stopping {
            if p == 0 {
                bail!("early_stopping (patience) must be at least 1 epoch, got 0");
            }
            if self.holdout_scenes == 0 {
                bail!(
                    "holdout_scenes = 0 with early stopping: at least 1 train scene must be held out"
                );
            }
        }
        self.validate_onpolicy()
    }

    /// The on-policy parameters (checked in every mode, so a bad value is never silently
    /// carried in a spec).
    fn validate_onpolicy(&self) -> Result<()> {
        let finite_in = |name: &str, v: f64, lo: f64, hi: f64, unit: &str| -> Result<()> {
            if !(v.is_finite() && v >= lo && v <= hi) {
                bail!("{name} must be within [{lo}, {hi}]{unit}, got {v}");
            }
            Ok(())
        };
        if !(1..=64).contains(&self.perturb_copies) {
            bail!(
                "perturb_copies must be within 1..=64, got {}",
                self.perturb_copies
            );
        }
        finite_in("perturb_lateral_m", self.perturb_lateral_m, 0.0, 20.0, " m")?;
        finite_in(
            "perturb_heading_deg",
            self.perturb_heading_deg,
            0.0,
            90.0,
            "°",
        )?;
        if !(1..=20).contains(&self.dagger_iterations) {
            bail!(
                "dagger_iterations must be within 1..=20, got {}",
                self.dagger_iterations
            );
        }
        finite_in("dagger_beta0", self.dagger_beta0, 0.0, 1.0, "")?;
        if !(self.dagger_horizon_s > 0.0 && self.dagger_horizon_s <= 60.0) {
            bail!(
                "dagger_horizon_s must be within (0, 60] s, got {}",
                self.dagger_horizon_s
            );
        }
        finite_in(
            "dagger_start_every_s",
            self.dagger_start_every_s,
            0.5,
            60.0,
            " s",
        )?;
        finite_in(
            "dagger_accel_noise_std",
            self.dagger_accel_noise_std,
            0.0,
            10.0,
            " m/s²",
        )?;
        finite_in(
            "dagger_steer_noise_std",
            self.dagger_steer_noise_std,
            0.0,
            1.0,
            " rad",
        )?;
        if !(self.recovery_tau_s > 0.0 && self.recovery_tau_s <= 60.0) {
            bail!(
                "recovery_tau_s must be within (0, 60] s, got {}",
                self.recovery_tau_s
            );
        }
        Ok(())
    }

    /// Epochs over all the fits of a run (a `dagger` run fits N + 1 times): the length of a
    /// progress bar.
    pub fn total_epochs(&self) -> usize {
        match self.mode {
            TrainMode::Dagger => self.epochs * (self.dagger_iterations + 1),
            _ => self.epochs,
        }
    }
}

/// Which data a model was trained and validated on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataSpec {
    /// `v1.0-mini`, `v1.0-trainval`, or `highway-env`.
    pub version: String,
    pub train_scenes: Vec<String>,
    pub val_scenes: Vec<String>,
}

/// One epoch's losses.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochLog {
    pub epoch: usize,
    /// Mean training loss over the epoch's batches (the encoding's own loss).
    pub train_loss: f64,
    /// Position loss on the held-out train scenes, when early stopping is on.
    pub holdout_loss: Option<f64>,
}

/// A finished training run.
pub struct TrainedModel {
    pub config: CheckpointConfig,
    pub weights: Vec<u8>,
    pub planner: LearnedPlanner,
    pub history: Vec<EpochLog>,
}

/// The normalised features of every window, one row each.
fn normalised_rows(windows: &[Window], inputs: InputSet, norm: &Normalizer) -> Vec<Vec<f32>> {
    windows
        .iter()
        .map(|w| norm.apply(&w.obs.features(inputs)))
        .collect()
}

/// State dropout of one batch: which samples drop the ego state (`None`: dropout off). Drawn
/// from its own stream, so turning it on leaves the shuffle unchanged.
struct StateDropout {
    p: f64,
    range: std::ops::Range<usize>,
    rng: StdRng,
}

impl StateDropout {
    fn new(spec: &TrainSpec) -> Option<Self> {
        let ego = spec.inputs.range_of(InputGroup::Ego)?;
        (spec.state_dropout > 0.0).then(|| StateDropout {
            p: spec.state_dropout,
            range: ego.start + EGO_STATE_FEATURES.start..ego.start + EGO_STATE_FEATURES.end,
            rng: StdRng::seed_from_u64(spec.seed ^ 0x5747_4154_4544_524f),
        })
    }
    /// Zero (the normalised mean) the ego state of the dropped samples of `x` (rows of `d`).
    fn apply(&mut self, x: &mut [f32], d: usize) {
        use rand::RngExt;
        for row in x.chunks_mut(d) {
            if self.rng.random_bool(self.p) {
                row[self.range.clone()].fill(0.0);
            }
        }
    }
}

fn flatten(windows: &[Window], rows: &[Vec<f32>], idx: &[usize]) -> (Vec<f32>, Vec<f32>) {
    let d = rows.first().map_or(0, Vec::len);
    let mut x = Vec::with_capacity(idx.len() * d);
    let mut y = Vec::with_capacity(idx.len() * N_OUT);
    for &i in idx {
        x.extend_from_slice(&rows[i]);
        y.extend(
            windows[i]
                .future
                .iter()
                .flat_map(|p| [p[0] as f32, p[1] as f32]),
        );
    }
    (x, y)
}

/// Deterministic choice of `k` held-out scenes from `names`.
pub fn holdout_split(names: &[String], k: usize, seed: u64) -> (Vec<String>, Vec<String>) {
    let mut sorted = names.to_vec();
    sorted.sort();
    let mut rng = StdRng::seed_from_u64(seed ^ 0x686f_6c64_6f75_74);
    sorted.shuffle(&mut rng);
    let k = k.min(sorted.len().saturating_sub(1));
    let held = sorted[..k].to_vec();
    let mut fit = sorted[k..].to_vec();
    fit.sort();
    let mut held = held;
    held.sort();
    (fit, held)
}

/// Train windows (augmented) and the normaliser fitted on them.
pub fn training_windows(
    spec: &TrainSpec,
    logs: &[DrivingLog],
) -> Result<(Vec<Window>, Normalizer)> {
    Ok(augmented(
        spec,
        build_windows(logs, &spec.window_options())?,
    ))
}

/// `windows` with their mirrored copies appended (when the spec mirrors), and the normaliser
/// fitted on all of them.
pub(crate) fn augmented(spec: &TrainSpec, mut windows: Vec<Window>) -> (Vec<Window>, Normalizer) {
    if spec.augment_mirror {
        let mirrored: Vec<Window> = windows.iter().map(Window::mirror).collect();
        windows.extend(mirrored);
    }
    let feats: Vec<_> = windows
        .iter()
        .map(|w| w.obs.features(spec.inputs))
        .collect();
    let norm = Normalizer::fit(&feats);
    (windows, norm)
}

/// Train a planner on `logs` (all of them train split). `data` is recorded in the config.
/// The spec's [`TrainMode`] decides the data ([`train_with_report`] also returns how it was
/// made).
pub fn train(
    spec: &TrainSpec,
    logs: &[DrivingLog],
    data: DataSpec,
    progress: Option<&ProgressBar>,
) -> Result<TrainedModel> {
    Ok(train_with_report(spec, logs, data, progress)?.0)
}

/// [`train`], with the report of the on-policy data (dataset sizes per fit, timings).
pub fn train_with_report(
    spec: &TrainSpec,
    logs: &[DrivingLog],
    data: DataSpec,
    progress: Option<&ProgressBar>,
) -> Result<(TrainedModel, super::onpolicy::OnPolicyReport)> {
    train_with_worlds(spec, logs, data, progress, None)
}

/// [`train_with_report`] with DAgger's rollouts in `worlds` (mode `dagger` only; `None`:
/// log replay of the fit logs, which refuses highway-env demonstrations).
pub fn train_with_worlds(
    spec: &TrainSpec,
    logs: &[DrivingLog],
    data: DataSpec,
    progress: Option<&ProgressBar>,
    worlds: Option<&dyn super::onpolicy::DaggerWorlds>,
) -> Result<(TrainedModel, super::onpolicy::OnPolicyReport)> {
    spec.validate()?;
    let (fit_logs, holdout_logs) = split_holdout(spec, logs)?;
    let holdout = holdout_windows(spec, &holdout_logs)?;
    match spec.mode {
        TrainMode::Bc => {
            let (windows, normalizer) = training_windows(spec, &fit_logs)?;
            let n = windows.len();
            let m = fit(spec, &windows, normalizer, &holdout, data, progress)?;
            Ok((m, super::onpolicy::OnPolicyReport::single(TrainMode::Bc, n)))
        }
        TrainMode::Perturb => {
            super::onpolicy::train_perturb(spec, &fit_logs, &holdout, data, progress)
        }
        TrainMode::Dagger => {
            super::onpolicy::train_dagger(spec, &fit_logs, &holdout, data, progress, worlds)
        }
    }
}

/// The train scenes fitted on and those held out for early stopping.
fn split_holdout(
    spec: &TrainSpec,
    logs: &[DrivingLog],
) -> Result<(Vec<DrivingLog>, Vec<DrivingLog>)> {
    if spec.early_stopping.is_none() {
        return Ok((logs.to_vec(), Vec::new()));
    }
    let names: Vec<String> = logs.iter().map(|l| l.name.clone()).collect();
    if names.len() < 2 {
        bail!(
            "early stopping holds out train scenes, but only {} train scene(s) were given",
            names.len()
        );
    }
    let (k, n) = (spec.holdout_scenes, names.len());
    if k >= n {
        bail!(
            "holdout_scenes = {k} leaves no train scene to fit: {n} were given, \
             so at most {} can be held out for early stopping",
            n - 1
        );
    }
    let (_, held) = holdout_split(&names, k, spec.seed);
    Ok(logs.iter().cloned().partition(|l| !held.contains(&l.name)))
}

/// The (unaugmented, ego-only actor) windows of the held-out scenes.
fn holdout_windows(spec: &TrainSpec, holdout_logs: &[DrivingLog]) -> Result<Vec<Window>> {
    if holdout_logs.is_empty() {
        return Ok(Vec::new());
    }
    build_windows(
        holdout_logs,
        &WindowOptions {
            agent_vehicles: false,
            ..spec.window_options()
        },
    )
}

/// The one training loop: fit a fresh network (seeded by the spec) on `windows` with
/// `normalizer`, early-stopping on `holdout` when the spec asks for it. Every mode ends here.
pub(crate) fn fit(
    spec: &TrainSpec,
    windows: &[Window],
    normalizer: Normalizer,
    holdout: &[Window],
    data: DataSpec,
    progress: Option<&ProgressBar>,
) -> Result<TrainedModel> {
    let cfg = spec.model_config();
    let data_version = data.version.clone();
    let mut trainer = Trainer::new(
        &cfg,
        &OptimConfig {
            lr: spec.lr,
            weight_decay: spec.weight_decay,
        },
        spec.encoding,
        spec.loss,
        spec.seed,
    );
    let mut rng = StdRng::seed_from_u64(spec.seed.wrapping_add(0x5eed));
    let mut order: Vec<usize> = (0..windows.len()).collect();
    let rows = normalised_rows(windows, spec.inputs, &normalizer);
    let mut dropout = StateDropout::new(spec);
    let mut history = Vec::new();
    let mut best: Option<(f64, usize, InferenceMlp, Vec<u8>)> = None;
    let label = format!("{}-{}-s{}", spec.encoding, spec.loss, spec.seed);
    for epoch in 1..=spec.epochs {
        order.shuffle(&mut rng);
        let mut sum = 0.0;
        let mut batches = 0;
        for chunk in order.chunks(spec.batch_size) {
            let (mut x, y) = flatten(windows, &rows, chunk);
            if let Some(d) = dropout.as_mut() {
                d.apply(&mut x, cfg.n_in);
            }
            let l = trainer.step(x, y) as f64;
            if !l.is_finite() {
                bail!("training diverged: loss is {l} at epoch {epoch} ({label})");
            }
            sum += l;
            batches += 1;
        }
        let mut log = EpochLog {
            epoch,
            train_loss: sum / batches as f64,
            holdout_loss: None,
        };
        if let Some(patience) = spec.early_stopping {
            let inf = trainer.model().to_inference()?;
            let planner = LearnedPlanner::new(
                label.clone(),
                spec.encoding,
                spec.obs_spec(),
                normalizer.clone(),
                inf.clone(),
            )?;
            let m = aggregate(&evaluate(&planner, holdout, &[]));
            let hl = match spec.loss {
                Loss::L1 => m.loss_l1,
                Loss::L2 => m.loss_l2,
            };
            log.holdout_loss = Some(hl);
            if best.as_ref().is_none_or(|b| hl < b.0) {
                best = Some((hl, epoch, inf, trainer.model().to_safetensors()?));
            } else if epoch - best.as_ref().map_or(0, |b| b.1) >= patience {
                history.push(log);
                if let Some(p) = progress {
                    p.inc((spec.epochs - epoch) as u64);
                }
                break;
            }
        }
        history.push(log);
        if let Some(p) = progress {
            p.inc(1);
        }
    }
    let (best_epoch, inference, weights) = match best {
        Some((_, e, inf, w)) => (e, inf, w),
        None => (
            history.len(),
            trainer.model().to_inference()?,
            trainer.model().to_safetensors()?,
        ),
    };
    let epochs = history.len();
    let steps = (epochs * windows.len().div_ceil(spec.batch_size)) as u64;
    let config = CheckpointConfig {
        format: CHECKPOINT_FORMAT.into(),
        train: spec.clone(),
        data,
        model: cfg,
        feature_names: spec.inputs.feature_names(),
        normalizer: normalizer.clone(),
        best_epoch,
        attribution: data_attribution(&data_version).into(),
        training: Some(super::checkpoint::TrainingAmount {
            dataset_size: windows.len(),
            epochs,
            optimizer_steps: steps,
            samples_seen: (epochs * windows.len()) as u64,
            total_optimizer_steps: steps,
        }),
    };
    let planner =
        LearnedPlanner::new(label, spec.encoding, spec.obs_spec(), normalizer, inference)?;
    Ok(TrainedModel {
        config,
        weights,
        planner,
        history,
    })
}

/// Open-loop metrics of one planner on the train and val windows.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SplitMetrics {
    pub train: OpenLoopMetrics,
    pub val: OpenLoopMetrics,
}

/// `metrics.json` of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetricsFile {
    pub attribution: String,
    pub data: String,
    pub encoding: Encoding,
    pub loss: Loss,
    pub seed: u64,
    pub best_epoch: usize,
    pub model: SplitMetrics,
    pub constant_velocity: SplitMetrics,
    pub linear_regression: SplitMetrics,
    pub history: Vec<EpochLog>,
}

/// Score the model and both baselines on train (unaugmented ego windows) and val.
pub fn split_metrics(
    spec: &TrainSpec,
    planner: &dyn Planner,
    train_logs: &[DrivingLog],
    val_logs: &[DrivingLog],
) -> Result<(SplitMetrics, SplitMetrics, SplitMetrics)> {
    let opts = WindowOptions {
        agent_vehicles: false,
        ..spec.window_options()
    };
    let train_w = build_windows(train_logs, &opts)?;
    let val_w = if val_logs.is_empty() {
        Vec::new()
    } else {
        build_windows(val_logs, &opts)?
    };
    let (fit_w, norm) = training_windows(spec, train_logs)?;
    let lr = LinearRegression::fit(&fit_w, &norm)?;
    let cv = ConstantVelocity { frame: spec.frame };
    let score = |p: &dyn Planner| SplitMetrics {
        train: aggregate(&evaluate(p, &train_w, train_logs)),
        val: aggregate(&evaluate(p, &val_w, val_logs)),
    };
    Ok((score(planner), score(&cv), score(&lr)))
}
