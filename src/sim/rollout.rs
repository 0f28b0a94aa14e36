//! The one rollout loop: the only place that orders the stages
//! observation → planner → controller → (actuation noise) → world, and writes the
//! [`Trace`] that the metrics and the recorder read (after rapier's physics pipeline and
//! Waymax's `rollout`). Every world, the open-loop counterpart, training-data collection and
//! the benchmark go through [`rollout`].
//!
//! Replanning: at the first step and then at the first step at or after every multiple of
//! the replan period after the start ([`ReplanClock`]). Between replans the controller keeps
//! tracking the latest plan (it reads the plan by elapsed time).

use std::time::Instant;

use anyhow::{Result, anyhow, bail};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use crate::observation::{DT_WP, Observation, observe};
use crate::planner::Planner;
use crate::sim::control::{Controller, PreparedPlan};
use crate::sim::dynamics::Actuation;
use crate::sim::trace::{ReplanRecord, SIM_DT_US, Trace};
use crate::sim::world::World;
use crate::util::hash::fnv;

/// A stage of the loop, for timing ([`Probe`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum Stage {
    /// Building the observation (history interpolation, frame, status, command).
    Observe,
    /// The planner's forward pass and the plan into the world frame.
    Plan,
    /// The tracking controller.
    Control,
    /// The reference (log) lookups of a step.
    Reference,
    /// Placing the agents of the step (interpolating their tracks).
    Agents,
    /// The dynamics backend's step.
    Dynamics,
    /// Ego–agent overlap tests.
    Collision,
    /// Off-road queries.
    Offroad,
}

impl Stage {
    pub const ALL: [Stage; 8] = [
        Stage::Observe,
        Stage::Plan,
        Stage::Control,
        Stage::Reference,
        Stage::Agents,
        Stage::Dynamics,
        Stage::Collision,
        Stage::Offroad,
    ];
    /// Label for reports.
    pub fn label(self) -> &'static str {
        match self {
            Stage::Observe => "observation (history interpolation, frame, status, command)",
            Stage::Plan => "planner forward (features, normalise, network, decode, to world)",
            Stage::Control => "controller (pure pursuit + speed P)",
            Stage::Reference => "reference lookups (log state every step)",
            Stage::Agents => "agents (interpolate every agent box)",
            Stage::Dynamics => "dynamics step",
            Stage::Collision => "collision check (ego box vs agent boxes)",
            Stage::Offroad => "off-road query (4 box corners)",
        }
    }
}

/// Receives the time spent in each stage (the benchmark's profile). [`NoProbe`] times nothing.
pub trait Probe {
    /// Whether stages should be timed at all.
    fn enabled(&self) -> bool;
    /// `ns` nanoseconds were spent in `stage`.
    fn add(&mut self, stage: Stage, ns: u64);
}

/// A probe that times nothing.
pub struct NoProbe;

impl Probe for NoProbe {
    fn enabled(&self) -> bool {
        false
    }
    fn add(&mut self, _: Stage, _: u64) {}
}

/// Run `f`, charging its time to `stage` when the probe is enabled.
pub fn timed<T>(probe: &mut dyn Probe, stage: Stage, f: impl FnOnce() -> T) -> T {
    if !probe.enabled() {
        return f();
    }
    let t = Instant::now();
    let r = f();
    probe.add(stage, t.elapsed().as_nanos() as u64);
    r
}

/// When to replan: at `start`, then at the first time at or after each multiple of `period`.
#[derive(Clone, Copy, Debug)]
pub struct ReplanClock {
    next: i64,
    period: i64,
}

impl ReplanClock {
    pub fn new(start: i64, period_us: i64) -> Self {
        ReplanClock {
            next: start,
            period: period_us.max(1),
        }
    }
    /// Whether to replan at `t` (and, if so, move on to the next period).
    pub fn due(&mut self, t: i64) -> bool {
        if t < self.next {
            return false;
        }
        while self.next <= t {
            self.next += self.period;
        }
        true
    }
}

/// Gaussian actuation noise (standard deviations; 0 = off).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct NoiseConfig {
    pub accel_std: f64,
    pub steer_std: f64,
    pub seed: u64,
}

/// The noise stream of one episode, seeded from the noise seed, the episode's start and name
/// (so every episode differs and the same episode repeats).
struct ActuationNoise {
    cfg: NoiseConfig,
    rng: StdRng,
    accel: Normal<f64>,
    steer: Normal<f64>,
}

impl ActuationNoise {
    fn new(cfg: NoiseConfig, name: &str, t0: i64) -> Result<Self> {
        let rng = StdRng::seed_from_u64(
            cfg.seed ^ (t0 as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ fnv(name),
        );
        Ok(ActuationNoise {
            cfg,
            rng,
            accel: Normal::new(0.0, cfg.accel_std.max(0.0))
                .map_err(|e| anyhow!("accel noise: {e}"))?,
            steer: Normal::new(0.0, cfg.steer_std.max(0.0))
                .map_err(|e| anyhow!("steer noise: {e}"))?,
        })
    }
    fn apply(&mut self, cmd: &mut Actuation) {
        if self.cfg.accel_std > 0.0 {
            cmd.accel += self.accel.sample(&mut self.rng);
        }
        if self.cfg.steer_std > 0.0 {
            cmd.steer += self.steer.sample(&mut self.rng);
        }
    }
}

/// How the world's expert takes part (on-policy training): label every replan with its plan,
/// and with probability `beta` track the expert's plan instead of the planner's.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ExpertMix {
    pub label: bool,
    /// Probability per replan that the expert drives (0 = the planner always drives).
    pub beta: f64,
    /// Seed of the per-replan coin (with the episode's name and the replan time).
    pub seed: u64,
}

impl ExpertMix {
    fn wants_expert(&self) -> bool {
        self.label || self.beta > 0.0
    }
    /// Whether the expert drives after the replan at `t` of episode `name`: a coin from a
    /// hash of (seed, name, t), so no state is carried and every run repeats.
    fn expert_drives(&self, name: &str, t: i64) -> bool {
        if self.beta <= 0.0 {
            return false;
        }
        // FNV, then the splitmix64 finaliser so every bit of the coin is mixed.
        let mut z = crate::util::hash::fnv(&format!("{}:{name}:{t}", self.seed))
            .wrapping_add(0x9e37_79b9_7f4a_7c15);
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^= z >> 31;
        ((z >> 11) as f64 / (1u64 << 53) as f64) < self.beta
    }
}

/// How a rollout replans, perturbs the actuation and uses the expert.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RolloutOptions {
    /// Replanning period, µs.
    pub replan_us: i64,
    pub noise: NoiseConfig,
    pub expert: ExpertMix,
}

impl Default for RolloutOptions {
    fn default() -> Self {
        RolloutOptions {
            replan_us: crate::sim::trace::REPLAN_US,
            noise: NoiseConfig::default(),
            expert: ExpertMix::default(),
        }
    }
}

/// Drive `world` with `planner` through `controller` until the world is done:
/// [`rollout_batch`] with one world.
pub fn rollout(
    world: &mut dyn World,
    planner: &dyn Planner,
    controller: &Controller,
    opts: &RolloutOptions,
    probe: &mut dyn Probe,
) -> Result<Trace> {
    let mut traces = rollout_batch(&mut [world], planner, controller, opts, probe)?;
    Ok(traces.pop().expect("one trace per world"))
}

/// One world's place in a lockstep rollout.
struct Episode {
    noise: ActuationNoise,
    clock: ReplanClock,
    steps: Vec<crate::sim::trace::StepRecord>,
    replans: Vec<ReplanRecord>,
    /// The plan the controller tracks now.
    active: Option<PreparedPlan>,
}

/// Drive every world of `worlds` with `planner` in lockstep, each until it is done, and
/// return their traces in order.
///
/// Per step of each world: at a replan, the observation is built by [`observe`] from the
/// world's history and command; the planner plans every world that replans at this step in
/// one call ([`Planner::plan_world_batch`]: one matrix product per layer for the MLP), and
/// each plan (world frame) must be finite — a non-finite plan is an error naming the
/// episode, time and planner, never a silent stop. Then the controller's command, plus the
/// world's own actuation noise, advances the world by one step.
///
/// Worlds share nothing but the planner, whose batched plans equal its one-at-a-time plans
/// bit for bit, so each trace is the one that world gives alone ([`rollout`]); tests check
/// this on real episodes.
pub fn rollout_batch(
    worlds: &mut [&mut dyn World],
    planner: &dyn Planner,
    controller: &Controller,
    opts: &RolloutOptions,
    probe: &mut dyn Probe,
) -> Result<Vec<Trace>> {
    let spec = planner.spec();
    let mut eps = Vec::with_capacity(worlds.len());
    for world in worlds.iter() {
        world
            .scene()
            .check(spec.inputs, world.now())
            .map_err(|e| anyhow!("{}: planner {}: {e}", world.name(), planner.name()))?;
        let mut steps = Vec::with_capacity(1 + world.steps_left());
        steps.push(world.record());
        // The replans of steps of SIM_DT_US (a world stepping otherwise just grows it).
        let replans = world.steps_left() * SIM_DT_US as usize / opts.replan_us.max(1) as usize;
        eps.push(Episode {
            noise: ActuationNoise::new(opts.noise, world.name(), world.t0())?,
            clock: ReplanClock::new(world.now(), opts.replan_us),
            steps,
            replans: Vec::with_capacity(replans + 2),
            active: None,
        });
    }
    let mut due: Vec<(usize, Observation)> = Vec::new();
    loop {
        due.clear();
        for (k, (world, ep)) in worlds.iter_mut().zip(&mut eps).enumerate() {
            if !world.done() && ep.clock.due(world.now()) {
                due.push((k, observe_now(&mut **world, spec, probe)?));
            }
        }
        if !due.is_empty() {
            let obs: Vec<&Observation> = due.iter().map(|(_, o)| o).collect();
            let plans = timed(probe, Stage::Plan, || planner.plan_world_batch(&obs));
            for ((k, obs), points) in due.drain(..).zip(plans) {
                let (world, ep) = (&mut *worlds[k], &mut eps[k]);
                accept_plan(world, ep, planner, opts, obs, points)?;
            }
        }
        let mut stepped = false;
        for (world, ep) in worlds.iter_mut().zip(&mut eps) {
            if world.done() {
                continue;
            }
            let t = world.now();
            let plan = ep.active.as_ref().expect("the first step replans");
            let ego = world.ego();
            let mut cmd = timed(probe, Stage::Control, || {
                controller.actuation_for(&ego, t, plan)
            });
            ep.noise.apply(&mut cmd);
            world.step(cmd, probe)?;
            ep.steps.push(world.record());
            stepped = true;
        }
        if !stepped {
            break;
        }
    }
    Ok(eps
        .into_iter()
        .map(|ep| Trace {
            steps: ep.steps,
            replans: ep.replans,
        })
        .collect())
}

/// The observation of a world that replans now (after its `begin_replan`).
fn observe_now(
    world: &mut dyn World,
    spec: crate::observation::ObsSpec,
    probe: &mut dyn Probe,
) -> Result<Observation> {
    let t = world.now();
    world.begin_replan()?;
    let origin = world.ego().pose;
    timed(probe, Stage::Observe, || {
        observe(spec, t, origin, world.history(), world.command(), world.scene())
    })
    .ok_or_else(|| {
        anyhow!(
            "{}: the observation at t = {} µs cannot be built: the ego history does not cover it, or the scene cannot provide inputs {}",
            world.name(),
            t,
            spec.inputs
        )
    })
}

/// A replan's outcome: the expert's label and mixture, the finiteness check, the record, and
/// the plan the controller tracks from now on.
fn accept_plan(
    world: &mut dyn World,
    ep: &mut Episode,
    planner: &dyn Planner,
    opts: &RolloutOptions,
    obs: Observation,
    mut points: Vec<[f64; 2]>,
) -> Result<()> {
    let (t, origin) = (obs.t_us, obs.origin);
    let label = if opts.expert.wants_expert() {
        Some(world.expert_plan(&obs)?.ok_or_else(|| {
            anyhow!(
                "{}: this world has no expert to label or mix in",
                world.name()
            )
        })?)
    } else {
        None
    };
    let expert_drove = opts.expert.expert_drives(world.name(), t);
    if expert_drove {
        points = label.clone().expect("the expert was asked for");
    }
    if points.iter().flatten().any(|v| !v.is_finite()) {
        bail!(
            "{}: planner {} returned a non-finite plan at t = {:.1} s ({} µs)",
            world.name(),
            planner.name(),
            (t - world.t0()) as f64 * 1e-6,
            t
        );
    }
    ep.replans.push(ReplanRecord {
        t_us: t,
        command: obs.input.command,
        closed_loop: std::iter::once(origin.xy())
            .chain(points.iter().copied())
            .collect(),
        open_loop: Vec::new(),
        obs: Some(obs),
        label,
        expert_drove,
    });
    ep.active = Some(PreparedPlan::new(t, origin, &points, DT_WP));
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn replan_clock_fires_at_the_start_and_every_period() {
        let mut c = ReplanClock::new(0, 500_000);
        let fired: Vec<i64> = (0..12).map(|i| i * 100_000).filter(|&t| c.due(t)).collect();
        assert_eq!(fired, vec![0, 500_000, 1_000_000]);
        // 15 Hz frames: the first frame at or after each multiple.
        let mut c = ReplanClock::new(0, 500_000);
        let frames: Vec<i64> = (0..20).map(|k| (k * 1_000_000 + 7) / 15).collect();
        let fired: Vec<i64> = frames.into_iter().filter(|&t| c.due(t)).collect();
        assert_eq!(fired, vec![0, 533_333, 1_000_000]);
    }
}
