//! On-policy training data (issue #15): the `perturb` and `dagger` modes of [`TrainSpec`].
//!
//! - **perturb** (ChauffeurNet-style synthesis): every ego window of the log gets K copies
//!   whose current pose is offset by lateral ~ U(−σ_lat, σ_lat) and heading ~ U(−σ_ψ, σ_ψ);
//!   the history is moved with the start exactly as a perturbed closed-loop start moves it
//!   ([`moved_history`], as in [`LogReplay::new`]); the observation (ego group and scene
//!   groups) is rebuilt at the moved pose by the one [`observe`]; the labels come from the
//!   recovery expert ([`recovery_plan`]).
//! - **dagger** (Ross et al. 2011): iteration 0 is behaviour cloning; iteration i = 1..N
//!   rolls the current planner out in closed loop (kinematic [`LogReplay`]) from the fit
//!   logs' starts, each start perturbed like `perturb` and with actuation noise, the expert
//!   mixed in with β_i = β0 · 0.5^(i−1); every replan's observation is labelled with the
//!   recovery expert, aggregated with all earlier data, and a fresh network (same seed) is
//!   fitted on the aggregate.
//!
//!
//!   On highway-env demonstrations the rollouts run in the highway-env world instead
//!   ([`HighwayWorlds`], given by the caller through [`DaggerWorlds`]): the planner drives
//!   episodes of seeds distinct from the demonstrations' and the evaluation's, with actuation
//!   noise and the same β-mixture, and every replan is labelled by the IDM/MOBIL expert
//!   queried on a copy of the environment.
//!
//! Every fit goes through [`super::train::fit`]. Determinism: every random draw is seeded from
//! (spec seed, purpose, iteration, scene name, time), never from a shared stream, and the
//! rollouts, which run on threads, are collected in job order (scene order, then start time).

use std::sync::Mutex;
use std::time::Instant;

use anyhow::{Context, Result, anyhow, bail};
use indicatif::ProgressBar;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

use super::train::{
    DataSpec, TrainMode, TrainSpec, TrainedModel, augmented, fit, train_with_report,
};
use crate::data::types::{DrivingLog, LogSource};
use crate::observation::history::{StartOffset, moved_history};
use crate::observation::kinematics::LOOKBACK_US;
use crate::observation::scene::LogPath;
use crate::observation::{Actor, LogScene, N_FUT, Window, build_windows, observe};
use crate::planner::{Planner, recovery_plan};
use crate::sim::control::Controller;
use crate::sim::control::ControllerParams;
use crate::sim::dynamics::DynamicsKind;
use crate::sim::highway::HighwayConfig;
use crate::sim::log_replay::{LogReplay, LoopConfig, episode_starts};
use crate::sim::rollout::{ExpertMix, NoProbe, NoiseConfig, RolloutOptions, rollout};
use crate::sim::trace::{HISTORY_US, REPLAN_US, SIM_DT_US, Trace};
use crate::util::hash::fnv;
use crate::util::python::PythonEnv;

/// One fit of a training run: how much data it saw and where its time went.
#[derive(Clone, Debug, PartialEq)]
pub struct FitReport {
    /// 0 for the behaviour-cloned (or `perturb`) fit, 1..=N for DAgger's iterations.
    pub iteration: usize,
    /// The expert's share β of this iteration's rollouts (`None`: no rollouts).
    pub beta: Option<f64>,
    /// Closed-loop rollouts run for this fit.
    pub episodes: usize,
    /// Labelled replans the rollouts added (before mirroring).
    pub new_samples: usize,
    /// Training samples of the fit, mirrored copies included.
    pub dataset_size: usize,
    /// Wall time of the rollouts (with their labels), seconds. Not part of any checkpoint.
    pub rollout_s: f64,
    /// Wall time of the fit, seconds. Not part of any checkpoint.
    pub fit_s: f64,
}

/// How the data of a training run was made: one [`FitReport`] per fit.
#[derive(Clone, Debug, PartialEq)]
pub struct OnPolicyReport {
    pub mode: TrainMode,
    pub fits: Vec<FitReport>,
}

impl OnPolicyReport {
    /// A run with a single fit on `dataset_size` samples and no rollouts.
    pub fn single(mode: TrainMode, dataset_size: usize) -> Self {
        OnPolicyReport {
            mode,
            fits: vec![FitReport {
                iteration: 0,
                beta: None,
                episodes: 0,
                new_samples: 0,
                dataset_size,
                rollout_s: 0.0,
                fit_s: 0.0,
            }],
        }
    }
    /// Training samples of every fit, in order.
    pub fn dataset_sizes(&self) -> Vec<usize> {
        self.fits.iter().map(|f| f.dataset_size).collect()
    }
}

/// A generator seeded from (seed, purpose, scene, time) only: the same draw whatever thread
/// or order asks for it.
fn keyed_rng(seed: u64, purpose: u64, scene: &str, t_us: i64) -> StdRng {
    StdRng::seed_from_u64(
        seed ^ purpose.wrapping_mul(0xd6e8_feb8_6659_fd93)
            ^ fnv(scene)
            ^ (t_us as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
    )
}

const PERTURB_PURPOSE: u64 = 0x7065_7274_7572_62;
const DAGGER_PURPOSE: u64 = 0x6461_6767_6572;

/// A start offset with lateral ~ U(−σ_lat, σ_lat) m and heading ~ U(−σ_ψ, σ_ψ), speed kept.
pub fn draw_offset(spec: &TrainSpec, rng: &mut StdRng) -> StartOffset {
    let mut u = || 2.0 * rng.random::<f64>() - 1.0;
    let lateral_m = spec.perturb_lateral_m * u();
    let heading_rad = spec.perturb_heading_deg.to_radians() * u();
    StartOffset {
        lateral_m,
        heading_rad,
        speed_scale: 1.0,
    }
}

/// The log path the recovery expert rejoins, or an error naming the scene.
fn path_of<'a>(scene: &'a LogScene<'_>) -> Result<&'a LogPath> {
    scene.path().ok_or_else(|| {
        anyhow!(
            "{}: the ego never moves, so the recovery expert has no path to label against",
            scene.log.name
        )
    })
}

/// The copy of the ego window `base` (of the log of `scene`) started at `offset` from it:
/// the current pose moved, the history moved with it like a perturbed closed-loop start's,
/// the observation rebuilt there with the same command, labelled by the recovery expert.
pub fn perturbed_window(
    spec: &TrainSpec,
    scene: &LogScene<'_>,
    base: &Window,
    offset: StartOffset,
) -> Result<Window> {
    let log = scene.log;
    if base.mirrored || base.actor != Actor::Ego || base.scene != log.name {
        bail!(
            "perturbed copies are made of {}'s unmirrored ego windows, not of a window of {} ({:?}{})",
            log.name,
            base.scene,
            base.actor,
            if base.mirrored { ", mirrored" } else { "" }
        );
    }
    let t0 = base.t0_us();
    let origin = offset.apply(&base.obs.origin);
    // Exactly the closed loop's start (`LogReplay::new`).
    let mut history = moved_history(
        log,
        t0,
        (!offset.is_none()).then_some((origin, offset.speed_scale)),
        SIM_DT_US,
        HISTORY_US + LOOKBACK_US,
    );
    history.push((t0, origin));
    let obs = observe(
        spec.obs_spec(),
        t0,
        origin,
        &history,
        base.obs.input.command,
        scene,
    )
    .ok_or_else(|| {
        anyhow!(
            "{}: the perturbed observation at t = {t0} µs (offset {:.3} m, {:.2}°) cannot be built for inputs {}",
            log.name,
            offset.lateral_m,
            offset.heading_rad.to_degrees(),
            spec.inputs
        )
    })?;
    let future = recovery_plan(
        path_of(scene)?,
        t0,
        &origin,
        spec.frame,
        spec.recovery_tau_s,
    );
    if future.iter().flatten().any(|v| !v.is_finite()) {
        bail!(
            "{}: the recovery label at t = {t0} µs is not finite",
            log.name
        );
    }
    Ok(Window {
        scene: log.name.clone(),
        actor: Actor::Ego,
        obs,
        future,
        mirrored: false,
    })
}

/// K perturbed copies (in order) of every unmirrored ego window of `base`, each window's
/// offsets drawn from its own generator (seed, scene, t0).
pub fn perturbed_windows(
    spec: &TrainSpec,
    logs: &[DrivingLog],
    base: &[Window],
) -> Result<Vec<Window>> {
    let mut out = Vec::new();
    for log in logs {
        let scene = LogScene::new(log);
        for w in base
            .iter()
            .filter(|w| w.scene == log.name && w.actor == Actor::Ego && !w.mirrored)
        {
            let mut rng = keyed_rng(spec.seed, PERTURB_PURPOSE, &log.name, w.t0_us());
            for _ in 0..spec.perturb_copies {
                let offset = draw_offset(spec, &mut rng);
                out.push(perturbed_window(spec, &scene, w, offset)?);
            }
        }
    }
    Ok(out)
}

/// `perturb`: the log windows plus their K perturbed copies, mirrored when the spec says so,
/// one fit.
pub(crate) fn train_perturb(
    spec: &TrainSpec,
    fit_logs: &[DrivingLog],
    holdout: &[Window],
    data: DataSpec,
    progress: Option<&ProgressBar>,
) -> Result<(TrainedModel, OnPolicyReport)> {
    let mut raw = build_windows(fit_logs, &spec.window_options())?;
    let copies = perturbed_windows(spec, fit_logs, &raw)?;
    raw.extend(copies);
    let (windows, normalizer) = augmented(spec, raw);
    let t = Instant::now();
    let model = fit(spec, &windows, normalizer, holdout, data, progress)?;
    let mut report = OnPolicyReport::single(TrainMode::Perturb, windows.len());
    report.fits[0].fit_s = t.elapsed().as_secs_f64();
    Ok((model, report))
}

/// Without a [`DaggerWorlds`], DAgger's rollouts replay the logs with the recovery expert; a
/// highway-env demonstration needs the highway-env world and its IDM expert
/// ([`HighwayWorlds`]), which only its caller can build (it knows the environment).
fn refuse_highway(logs: &[DrivingLog]) -> Result<()> {
    if let Some(l) = logs.iter().find(|l| l.source == LogSource::HighwayEnv) {
        bail!(
            "mode dagger on highway-env ({}) needs the highway-env world and its IDM expert for its rollouts, and none was given: train it through a scenario with train_source = \"highway-env\" (sim-eval run), or train highway-env planners here with mode bc or perturb",
            l.name
        );
    }
    Ok(())
}

/// Where DAgger rolls the current planner out: a fixed list of episodes, the same for every
/// iteration, each run with the iteration's expert mix. `Sync`: log replay runs its
/// episodes on threads.
pub trait DaggerWorlds: Sync {
    /// Rollouts per iteration.
    fn episodes(&self) -> usize;
    /// Rollout `k` (< [`Self::episodes`]) of iteration `iteration` (1-based) of `planner`,
    /// the expert labelling every replan and driving with probability `expert.beta`: the
    /// episode's name and its trace (replans with observation and world-frame label).
    fn rollout(
        &self,
        k: usize,
        iteration: usize,
        planner: &dyn Planner,
        expert: ExpertMix,
    ) -> Result<(String, Trace)>;
    /// Whether the rollouts may run on threads (log replay) or must run one after another
    /// (highway-env: one interpreter).
    fn parallel(&self) -> bool;
    /// Everything besides the spec and the training logs that decides the rollouts, for the
    /// planner cache key (empty when the spec and logs decide them).
    fn key(&self) -> String;
}

/// DAgger's log-replay rollouts: kinematic [`LogReplay`] from every start of the fit logs,
/// perturbed like `perturb`, with actuation noise, labelled by the recovery expert.
pub struct LogReplayWorlds<'a> {
    spec: &'a TrainSpec,
    scenes: Vec<LogScene<'a>>,
    jobs: Vec<Episode>,
}

impl<'a> LogReplayWorlds<'a> {
    pub fn new(spec: &'a TrainSpec, logs: &'a [DrivingLog]) -> Result<Self> {
        refuse_highway(logs)?;
        let scenes: Vec<LogScene<'_>> = logs.iter().map(LogScene::new).collect();
        for s in &scenes {
            path_of(s)?;
        }
        let jobs: Vec<Episode> = logs
            .iter()
            .enumerate()
            .flat_map(|(i, l)| {
                episode_starts(l, spec.dagger_horizon_s, spec.dagger_start_every_s, None)
                    .into_iter()
                    .map(move |t0| Episode { log: i, t0 })
            })
            .collect();
        if jobs.is_empty() {
            bail!(
                "mode dagger: none of the {} train scene(s) has a start with 2 s of history and {} s of log after it",
                logs.len(),
                spec.dagger_horizon_s
            );
        }
        Ok(LogReplayWorlds { spec, scenes, jobs })
    }
}

impl DaggerWorlds for LogReplayWorlds<'_> {
    fn episodes(&self) -> usize {
        self.jobs.len()
    }
    fn rollout(
        &self,
        k: usize,
        iteration: usize,
        planner: &dyn Planner,
        expert: ExpertMix,
    ) -> Result<(String, Trace)> {
        let job = &self.jobs[k];
        let scene = &self.scenes[job.log];
        let log = scene.log;
        let cfg = episode_config(self.spec, iteration, log, job.t0);
        let trace = LogReplay::new(scene, job.t0, &cfg)
            .and_then(|mut world| {
                let opts = RolloutOptions {
                    replan_us: REPLAN_US,
                    noise: cfg.noise,
                    expert,
                };
                rollout(
                    &mut world,
                    planner,
                    &Controller::new(cfg.controller),
                    &opts,
                    &mut NoProbe,
                )
            })
            .with_context(|| {
                format!(
                    "DAgger iteration {iteration}: rollout of {} from t0 = {} µs",
                    log.name, job.t0
                )
            })?;
        Ok((log.name.clone(), trace))
    }
    fn parallel(&self) -> bool {
        true
    }
    fn key(&self) -> String {
        String::new()
    }
}

/// Offset of DAgger's highway-env rollout seeds from the demonstrations' first seed: episode
/// k of every iteration is seed `demo_seed + 5000 + k`.
pub const HIGHWAY_DAGGER_SEED_OFFSET: u64 = 5000;

/// DAgger's highway-env rollouts: `episodes` episodes of seeds `demo_seed + 5000 + k`
/// (checked distinct from the evaluation seeds `cfg.seeds` and from the demonstrations'
/// seeds), each the IDM expert's run of the seed (command and route) and then the planner's
/// closed loop with the spec's actuation noise, labelled by the IDM/MOBIL expert queried on a
/// copy of the environment. highway-env starts every episode from its own reset, so the
/// starts are not perturbed; the noise and the β-mixture move the states off the expert's.
/// Run one after another, one at a time in the process.
pub struct HighwayWorlds {
    pub spec: TrainSpec,
    pub py_env: PythonEnv,
    pub cfg: HighwayConfig,
    pub controller: ControllerParams,
    pub demo_seed: u64,
    pub episodes: usize,
}

/// One highway-env rollout at a time in the process (they share the embedded interpreter).
static HIGHWAY_ROLLOUTS: Mutex<()> = Mutex::new(());

impl HighwayWorlds {
    /// The rollout worlds, or an error when a rollout seed is an evaluation or demonstration
    /// seed, or there are no episodes.
    pub fn new(
        spec: &TrainSpec,
        py_env: PythonEnv,
        cfg: HighwayConfig,
        controller: ControllerParams,
        demo_seed: u64,
        episodes: usize,
    ) -> Result<Self> {
        cfg.validate()?;
        if episodes == 0 {
            bail!("mode dagger on highway-env: demo_episodes = 0 gives no rollout episodes");
        }
        let w = HighwayWorlds {
            spec: spec.clone(),
            py_env,
            cfg,
            controller,
            demo_seed,
            episodes,
        };
        let demos = demo_seed..demo_seed.saturating_add(episodes as u64);
        for k in 0..episodes {
            let s = w.seed(k);
            if w.cfg.seeds.contains(&s) || demos.contains(&s) {
                bail!(
                    "mode dagger on highway-env: rollout seed {s} (demo_seed {demo_seed} + {HIGHWAY_DAGGER_SEED_OFFSET} + {k}) is also an evaluation seed (highway.seeds) or a demonstration seed; choose another demo_seed"
                );
            }
        }
        Ok(w)
    }
    /// The seed of rollout `k`.
    pub fn seed(&self, k: usize) -> u64 {
        self.demo_seed
            .wrapping_add(HIGHWAY_DAGGER_SEED_OFFSET)
            .wrapping_add(k as u64)
    }
}

impl DaggerWorlds for HighwayWorlds {
    fn episodes(&self) -> usize {
        self.episodes
    }
    fn rollout(
        &self,
        k: usize,
        iteration: usize,
        planner: &dyn Planner,
        expert: ExpertMix,
    ) -> Result<(String, Trace)> {
        let seed = self.seed(k);
        let noise = dagger_noise(&self.spec, iteration);
        let _one = HIGHWAY_ROLLOUTS
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        let trace = crate::sim::highway::rollout_trace(
            &self.py_env,
            &self.cfg,
            seed,
            planner,
            &self.controller,
            noise,
            expert,
        )
        .with_context(|| {
            format!("DAgger iteration {iteration}: highway-env rollout of seed {seed}")
        })?;
        Ok((crate::sim::highway::episode_name(&self.cfg, seed), trace))
    }
    fn parallel(&self) -> bool {
        false
    }
    fn key(&self) -> String {
        format!(
            "highway-env dagger rollouts: {}; controller {}; seeds {} + {HIGHWAY_DAGGER_SEED_OFFSET} + 0..{}",
            serde_json::to_string(&self.cfg).expect("config serialises"),
            serde_json::to_string(&self.controller).expect("controller serialises"),
            self.demo_seed,
            self.episodes
        )
    }
}

/// β of DAgger iteration `i` (1-based): β0 · 0.5^(i−1).
pub fn dagger_beta(spec: &TrainSpec, i: usize) -> f64 {
    spec.dagger_beta0 * 0.5f64.powi(i as i32 - 1)
}

/// One closed-loop rollout of DAgger iteration `iteration`.
#[derive(Clone, Debug)]
struct Episode {
    log: usize,
    t0: i64,
}

/// The actuation noise of DAgger iteration `iteration`'s rollouts (log replay and
/// highway-env alike).
fn dagger_noise(spec: &TrainSpec, iteration: usize) -> NoiseConfig {
    NoiseConfig {
        accel_std: spec.dagger_accel_noise_std,
        steer_std: spec.dagger_steer_noise_std,
        seed: spec.seed ^ DAGGER_PURPOSE.wrapping_mul(iteration as u64 + 1),
    }
}

/// The closed-loop settings of one DAgger rollout from `t0` of `log`: kinematic, the spec's
/// horizon, a start offset drawn like `perturb`'s, actuation noise.
fn episode_config(spec: &TrainSpec, iteration: usize, log: &DrivingLog, t0: i64) -> LoopConfig {
    let mut rng = keyed_rng(
        spec.seed,
        DAGGER_PURPOSE.wrapping_add(iteration as u64),
        &log.name,
        t0,
    );
    let offset = draw_offset(spec, &mut rng);
    let mut cfg = LoopConfig::unperturbed(spec.dagger_horizon_s, DynamicsKind::Kinematic);
    cfg.lateral_m = offset.lateral_m;
    cfg.heading_rad = offset.heading_rad;
    cfg.noise = dagger_noise(spec, iteration);
    cfg.recovery_tau_s = spec.recovery_tau_s;
    cfg
}

/// Every replan of one rollout (of episode `name`) as a window: the observation it saw and
/// the expert's label in that observation's frame.
fn trace_windows(name: &str, trace: Trace) -> Result<Vec<Window>> {
    trace
        .replans
        .into_iter()
        .map(|r| {
            let (Some(obs), Some(label)) = (r.obs, r.label) else {
                bail!(
                    "{name}: the replan at t = {} µs has no observation or label",
                    r.t_us
                );
            };
            if label.len() != N_FUT || label.iter().flatten().any(|v| !v.is_finite()) {
                bail!(
                    "{name}: the expert's label at t = {} µs is not {N_FUT} finite points",
                    r.t_us
                );
            }
            let future = std::array::from_fn(|k| obs.frame.to_frame(&obs.origin, label[k]));
            Ok(Window {
                scene: name.to_string(),
                actor: Actor::Ego,
                obs,
                future,
                mirrored: false,
            })
        })
        .collect()
}

/// The labelled replans of DAgger iteration `iteration` (1-based) of `planner` on `logs`
/// (log replay), in job order (log order, then start time), and the number of rollouts.
pub fn dagger_samples(
    spec: &TrainSpec,
    logs: &[DrivingLog],
    planner: &dyn Planner,
    iteration: usize,
) -> Result<(Vec<Window>, usize)> {
    dagger_samples_in(spec, &LogReplayWorlds::new(spec, logs)?, planner, iteration)
}

/// The labelled replans of DAgger iteration `iteration` (1-based) of `planner` in `worlds`,
/// in episode order, and the number of rollouts. With [`DaggerWorlds::parallel`], rollouts
/// run on the current thread pool (`--threads`, [`crate::util::par`]), collected in episode
/// order; otherwise one after another.
pub fn dagger_samples_in(
    spec: &TrainSpec,
    worlds: &dyn DaggerWorlds,
    planner: &dyn Planner,
    iteration: usize,
) -> Result<(Vec<Window>, usize)> {
    let n = worlds.episodes();
    if n == 0 {
        bail!("mode dagger: no rollout episodes");
    }
    let expert = ExpertMix {
        label: true,
        beta: dagger_beta(spec, iteration),
        seed: spec.seed.wrapping_add(iteration as u64),
    };
    let job = |k: usize| -> Result<Vec<Window>> {
        let (name, trace) = worlds.rollout(k, iteration, planner, expert)?;
        trace_windows(&name, trace)
            .with_context(|| format!("DAgger iteration {iteration}: rollout {k} ({name})"))
    };
    let windows: Vec<Vec<Window>> = if worlds.parallel() {
        crate::util::par::map(0..n, job)?
    } else {
        (0..n).map(job).collect::<Result<_>>()?
    };
    Ok((windows.into_iter().flatten().collect(), n))
}

/// `dagger`: a behaviour-cloned fit, then N iterations of rollouts, labels, aggregation and a
/// fresh fit on everything so far. The returned model is the last fit's.
pub(crate) fn train_dagger(
    spec: &TrainSpec,
    fit_logs: &[DrivingLog],
    holdout: &[Window],
    data: DataSpec,
    progress: Option<&ProgressBar>,
    worlds: Option<&dyn DaggerWorlds>,
) -> Result<(TrainedModel, OnPolicyReport)> {
    let log_worlds;
    let worlds: &dyn DaggerWorlds = match worlds {
        Some(w) => w,
        None => {
            log_worlds = LogReplayWorlds::new(spec, fit_logs)?;
            &log_worlds
        }
    };
    let mut raw = build_windows(fit_logs, &spec.window_options())?;
    let (windows, normalizer) = augmented(spec, raw.clone());
    let t = Instant::now();
    let mut model = fit(spec, &windows, normalizer, holdout, data.clone(), progress)?;
    let mut report = OnPolicyReport::single(TrainMode::Dagger, windows.len());
    report.fits[0].fit_s = t.elapsed().as_secs_f64();
    let steps = |m: &TrainedModel| m.config.training.map_or(0, |t| t.optimizer_steps);
    let mut total_steps = steps(&model);
    for i in 1..=spec.dagger_iterations {
        let t = Instant::now();
        let (new, episodes) = dagger_samples_in(spec, worlds, &model.planner, i)?;
        let rollout_s = t.elapsed().as_secs_f64();
        let new_samples = new.len();
        raw.extend(new);
        let (windows, normalizer) = augmented(spec, raw.clone());
        let t = Instant::now();
        model = fit(spec, &windows, normalizer, holdout, data.clone(), progress)?;
        total_steps += steps(&model);
        report.fits.push(FitReport {
            iteration: i,
            beta: Some(dagger_beta(spec, i)),
            episodes,
            new_samples,
            dataset_size: windows.len(),
            rollout_s,
            fit_s: t.elapsed().as_secs_f64(),
        });
    }
    if let Some(t) = model.config.training.as_mut() {
        t.total_optimizer_steps = total_steps;
    }
    Ok((model, report))
}

/// The benchmark of one DAgger iteration on `logs` (e.g. mini train): a run with N = 1 of
/// `spec` (its mode set to `dagger`), whose iteration-1 report holds the rollout (with
/// labels) and retraining times. For `sim-eval bench` to print; nothing asserts on it.
pub fn bench_dagger_iteration(
    spec: &TrainSpec,
    logs: &[DrivingLog],
    version: &str,
) -> Result<FitReport> {
    let spec = TrainSpec {
        mode: TrainMode::Dagger,
        dagger_iterations: 1,
        ..spec.clone()
    };
    let data = DataSpec {
        version: version.into(),
        train_scenes: logs.iter().map(|l| l.name.clone()).collect(),
        val_scenes: Vec::new(),
    };
    let (_, report) = train_with_report(&spec, logs, data, None)?;
    report
        .fits
        .into_iter()
        .find(|f| f.iteration == 1)
        .context("a DAgger run with N = 1 reports its iteration 1")
}
