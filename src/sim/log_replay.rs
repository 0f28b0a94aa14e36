//! The log-replay worlds (10 Hz simulation, replanning at 2 Hz):
//!
//! - [`LogReplay`], the closed loop. The ego starts from the log at t0: its pose (plus the
//!   scenario's perturbation) and speed; its history at t0 is the log's own past. Each step
//!   the dynamics backend ([`Dynamics`]: kinematic bicycle or rapier2d) advances it under the
//!   controller's actuation, while the log agents are replayed non-reactively, interpolated
//!   between their 2 Hz annotations.
//! - [`OpenLoopReplay`], the **open-loop counterpart**: the same controller and dynamics, but
//!   at every replan its ego is reset to the log's state and the planner sees the log's
//!   history. Its drift never compounds; the difference between the two is the
//!   compounding-error gap.
//!
//! [`drive_log`] runs both through the one [`rollout`] and merges them into an
//! [`EpisodeTrace`].

use anyhow::{Result, anyhow, bail};

use crate::data::types::{DrivingLog, EGO_LENGTH, EGO_REACH, EGO_WHEELBASE, EGO_WIDTH, Pose2};
use crate::observation::history::{StartOffset, moved_history};
use crate::observation::kinematics::LOOKBACK_US;
use crate::observation::scene::NearCache;
use crate::observation::{
    Command, LogScene, Observation, PoseHistory, SceneSource, log_command, log_command_clamped,
};
use crate::planner::{Planner, recovery_plan_world};
use crate::sim::control::{Controller, ControllerParams};
use crate::sim::dynamics::{
    Actuation, AgentBox, Dynamics, DynamicsKind, Limits, VehicleState, make_dynamics,
};
use crate::sim::rollout::{
    NoProbe, NoiseConfig, Probe, RolloutOptions, Stage, rollout, rollout_batch, timed,
};
use crate::sim::trace::{EpisodeTrace, HISTORY_US, SIM_DT, SIM_DT_US, StepRecord, Trace};
use crate::sim::world::World;
use crate::util::geometry::Obb;

/// Off-road tolerance: a box corner further than this outside the drivable area (nuPlan).
pub const OFFROAD_TOLERANCE_M: f64 = 0.3;
/// Timestamp jitter allowed at a log's ends when choosing starts, µs.
pub const START_JITTER_US: i64 = 1000;

/// Closed-loop settings of one scenario.
#[derive(Clone, Debug)]
pub struct LoopConfig {
    pub horizon_s: f64,
    pub dynamics: DynamicsKind,
    pub limits: Limits,
    pub controller: ControllerParams,
    pub lateral_m: f64,
    pub heading_rad: f64,
    pub speed_scale: f64,
    pub noise: NoiseConfig,
    /// Also run the open-loop counterpart.
    pub open_loop: bool,
    /// Time constant of the recovery expert's lateral decay (its labels and β-mixture
    /// steps), seconds.
    pub recovery_tau_s: f64,
}

impl LoopConfig {
    /// No perturbation, no noise, default limits and controller, no open-loop counterpart.
    pub fn unperturbed(horizon_s: f64, dynamics: DynamicsKind) -> Self {
        LoopConfig {
            horizon_s,
            dynamics,
            limits: Limits::default(),
            controller: ControllerParams::default(),
            lateral_m: 0.0,
            heading_rad: 0.0,
            speed_scale: 1.0,
            noise: NoiseConfig::default(),
            open_loop: false,
            recovery_tau_s: crate::planner::RECOVERY_TAU_S,
        }
    }
    /// The start perturbation.
    pub fn start_offset(&self) -> StartOffset {
        StartOffset {
            lateral_m: self.lateral_m,
            heading_rad: self.heading_rad,
            speed_scale: self.speed_scale,
        }
    }
    /// Simulation steps over the horizon.
    pub fn n_steps(&self) -> usize {
        (self.horizon_s / SIM_DT).round() as usize
    }
}

/// Start times of a log: keyframes with 2 s of history and at least `horizon_s` of log after
/// them, every `every_s` seconds from the first such keyframe.
pub fn episode_starts(
    log: &DrivingLog,
    horizon_s: f64,
    every_s: f64,
    max: Option<usize>,
) -> Vec<i64> {
    let (first, last) = log.time_span();
    let horizon_us = (horizon_s * 1e6).round() as i64;
    let every_us = (every_s * 1e6).round() as i64;
    let mut out: Vec<i64> = Vec::new();
    for &k in &log.keyframes {
        let t = log.ego[k].t_us;
        if t - HISTORY_US < first - START_JITTER_US || t + horizon_us > last + START_JITTER_US {
            continue;
        }
        if out.last().is_none_or(|&prev| t - prev >= every_us - 50_000) {
            out.push(t);
        }
    }
    if let Some(m) = max {
        out.truncate(m);
    }
    out
}

/// Steering angle of a kinematic bicycle with this speed and yaw rate.
fn steer_from_yaw_rate(speed: f64, yaw_rate: f64, limits: &Limits) -> f64 {
    if speed < 0.5 {
        return 0.0;
    }
    (EGO_WHEELBASE * yaw_rate / speed)
        .atan()
        .clamp(-limits.max_steer, limits.max_steer)
}

/// The log's interpolated ego state at `t` clamped to the log's span.
fn log_ego_state(log: &DrivingLog, t: i64) -> Result<crate::data::types::EgoState> {
    let (first, last) = log.time_span();
    log.ego_state_at(t.clamp(first, last))
        .ok_or_else(|| anyhow!("{}: no ego pose at t = {} µs", log.name, t))
}

/// The log's ego as a vehicle state at `t` (clamped to the log's span): speed ≥ 0,
/// acceleration within the limits, steering from the yaw rate.
pub fn log_vehicle_state(log: &DrivingLog, t: i64, limits: &Limits) -> Result<VehicleState> {
    let s = log_ego_state(log, t)?;
    Ok(VehicleState {
        pose: s.pose,
        speed: s.speed.max(0.0),
        accel: s.accel.clamp(-limits.max_accel, limits.max_accel),
        steer: steer_from_yaw_rate(s.speed, s.yaw_rate, limits),
        yaw_rate: s.yaw_rate,
    })
}

/// Agent boxes at time `t` (collision partners only), with their indices.
pub fn agents_at(log: &DrivingLog, t: i64) -> Vec<AgentBox> {
    log.agents
        .iter()
        .enumerate()
        .filter(|(_, a)| a.class.is_collision_partner())
        .filter_map(|(id, a)| {
            a.pose_at(t).map(|pose| AgentBox {
                id,
                pose,
                length: a.size[1],
                width: a.size[0],
            })
        })
        .collect()
}

/// The agent boxes at `t` (as [`agents_at`], ids ascending) that can overlap an ego box at
/// `pose`: culled with the scene's [`crate::observation::scene::BoxIndex`] first, so
/// [`geometric_contacts`] on them equals it on every box. Outside the log's span, every box.
pub fn agents_near_pose(scene: &LogScene<'_>, t: i64, pose: &Pose2) -> Vec<AgentBox> {
    let mut out = Vec::new();
    agents_near_pose_into(scene, t, pose, &mut NearScratch::default(), &mut out);
    out
}

/// What a closed loop keeps across steps for [`agents_near_pose_into`].
#[derive(Default)]
pub struct NearScratch {
    ids: Vec<u32>,
    cache: NearCache,
}

/// [`agents_near_pose`] into `out` (cleared first), with `scratch` kept across steps: the
/// candidate list and the cache of the box index
/// ([`crate::observation::scene::BoxIndex::candidates`]).
pub fn agents_near_pose_into(
    scene: &LogScene<'_>,
    t: i64,
    pose: &Pose2,
    scratch: &mut NearScratch,
    out: &mut Vec<AgentBox>,
) {
    let ids = &mut scratch.ids;
    let log = scene.log;
    let reach = EGO_REACH;
    ids.clear();
    out.clear();
    let (lo, hi) = (
        [pose.x - reach, pose.y - reach],
        [pose.x + reach, pose.y + reach],
    );
    if scene
        .box_index()
        .candidates(t, lo, hi, &mut scratch.cache, ids)
        .is_none()
    {
        out.extend(agents_at(log, t));
        return;
    }
    out.extend(ids.iter().filter_map(|&id| {
        let a = &log.agents[id as usize];
        a.pose_at(t).map(|pose| AgentBox {
            id: id as usize,
            pose,
            length: a.size[1],
            width: a.size[0],
        })
    }));
}

/// Ids of agents whose boxes overlap the ego box at `pose`.
pub fn geometric_contacts(pose: &Pose2, agents: &[AgentBox]) -> Vec<usize> {
    let ego = Obb::from_pose(pose, EGO_LENGTH, EGO_WIDTH);
    let reach = EGO_REACH;
    agents
        .iter()
        .filter(|a| {
            let r = reach + 0.5 * a.length.hypot(a.width);
            (a.pose.x - pose.x).abs() <= r && (a.pose.y - pose.y).abs() <= r
        })
        .filter(|a| ego.overlaps(&Obb::from_pose(&a.pose, a.length, a.width)))
        .map(|a| a.id)
        .collect()
}

/// Whether the ego box at `pose` has a corner more than 0.3 m outside the drivable area.
/// Without a polygon (ScenarioNet sources) the lane rule is used instead: a corner further
/// than half the lane width + 0.3 m from the nearest lane centre line.
pub fn offroad_at(log: &DrivingLog, pose: &Pose2) -> Option<bool> {
    let corners = Obb::from_pose(pose, EGO_LENGTH, EGO_WIDTH).corners();
    if let Some(map) = log.map.as_ref() {
        return Some(map.any_outside_by(&corners, OFFROAD_TOLERANCE_M));
    }
    let lanes = log.lanes.as_ref().filter(|l| !l.is_empty())?;
    Some(corners.iter().any(|c| lanes.offroad(*c)))
}

/// Check that `t0` has 2 s of history and `n_steps` of log after it.
fn check_start(log: &DrivingLog, t0: i64, n_steps: usize, horizon_s: f64) -> Result<()> {
    let (first, last) = log.time_span();
    if t0 - HISTORY_US < first - START_JITTER_US
        || t0 + n_steps as i64 * SIM_DT_US > last + START_JITTER_US
    {
        bail!(
            "{}: start t0 = {} µs needs {:.1} s of history and {:.1} s of log after it",
            log.name,
            t0,
            HISTORY_US as f64 / 1e6,
            horizon_s
        );
    }
    Ok(())
}

/// Time of a log-replay world: `n_steps` steps of 0.1 s from `t0`.
#[derive(Clone, Copy, Debug)]
struct StepClock {
    t0: i64,
    n_steps: usize,
    step: usize,
}

impl StepClock {
    fn now(&self) -> i64 {
        self.t0 + self.step as i64 * SIM_DT_US
    }
    fn done(&self) -> bool {
        self.step >= self.n_steps
    }
    fn left(&self) -> usize {
        self.n_steps.saturating_sub(self.step)
    }
}

/// The closed loop on a log (see the module docs).
pub struct LogReplay<'a> {
    log: &'a DrivingLog,
    scene: &'a LogScene<'a>,
    recovery_tau_s: f64,
    clock: StepClock,
    dynamics: Box<dyn Dynamics>,
    history: Vec<(i64, Pose2)>,
    record: StepRecord,
    /// Scratch of the per-step agent culling (candidates and their cache, boxes).
    scratch: (NearScratch, Vec<AgentBox>),
}

impl<'a> LogReplay<'a> {
    /// Start at `t0` with the perturbation of `cfg` (lateral offset to the left of the log
    /// heading, heading offset, speed scale), on the log of `scene` (which also gives the
    /// planner its route, agents and road).
    pub fn new(scene: &'a LogScene<'a>, t0: i64, cfg: &LoopConfig) -> Result<Self> {
        let log = scene.log;
        let n_steps = cfg.n_steps();
        check_start(log, t0, n_steps, cfg.horizon_s)?;
        let mut dynamics = make_dynamics(cfg.dynamics, cfg.limits);
        let log_t0 = log_vehicle_state(log, t0, &cfg.limits)?;
        dynamics.reset(VehicleState {
            pose: cfg.start_offset().apply(&log_t0.pose),
            speed: log_t0.speed * cfg.speed_scale,
            ..log_t0
        });
        let state = dynamics.state();
        // The history at t0 is the log's own past at 10 Hz, moved with a perturbed start.
        let offset = cfg.start_offset();
        let mut history = moved_history(
            log,
            t0,
            (!offset.is_none()).then_some((state.pose, offset.speed_scale)),
            SIM_DT_US,
            HISTORY_US + LOOKBACK_US,
        );
        history.reserve(n_steps + 1);
        history.push((t0, state.pose));
        let contacts = geometric_contacts(&state.pose, &agents_at(log, t0));
        let record = StepRecord {
            t_us: t0,
            sim: state,
            log: log_t0.pose,
            log_speed: log_t0.speed,
            open_loop: log_t0.pose,
            applied: state.actuation(),
            collision: !contacts.is_empty(),
            collided_with: contacts,
            offroad: offroad_at(log, &state.pose),
            lat_lon: scene.path().map(|p| p.drift(state.pose.xy(), t0)),
        };
        Ok(LogReplay {
            log,
            scene,
            recovery_tau_s: cfg.recovery_tau_s,
            clock: StepClock {
                t0,
                n_steps,
                step: 0,
            },
            dynamics,
            history,
            record,
            scratch: (NearScratch::default(), Vec::new()),
        })
    }
}

impl World for LogReplay<'_> {
    fn name(&self) -> &str {
        &self.log.name
    }
    fn t0(&self) -> i64 {
        self.clock.t0
    }
    fn now(&self) -> i64 {
        self.clock.now()
    }
    fn done(&self) -> bool {
        self.clock.done()
    }
    fn steps_left(&self) -> usize {
        self.clock.left()
    }
    fn ego(&self) -> VehicleState {
        self.dynamics.state()
    }
    fn history(&self) -> &dyn PoseHistory {
        &self.history
    }
    fn command(&self) -> Command {
        log_command_clamped(self.log, self.now())
    }
    fn scene(&self) -> &dyn SceneSource {
        self.scene
    }
    /// The recovery expert from the simulated state back to the log path.
    fn expert_plan(&self, obs: &Observation) -> Result<Option<Vec<[f64; 2]>>> {
        Ok(self
            .scene
            .path()
            .map(|p| recovery_plan_world(p, obs.t_us, &obs.origin, self.recovery_tau_s)))
    }
    fn step(&mut self, cmd: Actuation, probe: &mut dyn Probe) -> Result<()> {
        let t_next = self.now() + SIM_DT_US;
        let log = self.log;
        // A backend that simulates the agents gets every box; for one that does not, only
        // the boxes that can touch the ego's new pose are interpolated, after the step
        // ([`agents_near_pose`]: the same contacts as testing every box).
        let simulates_agents = self.dynamics.detects_collisions();
        let agents = if simulates_agents {
            timed(probe, Stage::Agents, || agents_at(log, t_next))
        } else {
            Vec::new()
        };
        let dynamics = &mut self.dynamics;
        let outcome = timed(probe, Stage::Dynamics, || {
            dynamics.step(cmd, SIM_DT, &agents)
        });
        let state = outcome.state;
        if !state.is_finite() {
            bail!(
                "{}: the simulated ego state became non-finite at t = {} µs",
                log.name,
                t_next
            );
        }
        let contacts = if simulates_agents {
            outcome.contacts
        } else {
            let (scene, scratch) = (self.scene, &mut self.scratch);
            timed(probe, Stage::Agents, || {
                agents_near_pose_into(scene, t_next, &state.pose, &mut scratch.0, &mut scratch.1)
            });
            timed(probe, Stage::Collision, || {
                geometric_contacts(&state.pose, &scratch.1)
            })
        };
        self.history.push((t_next, state.pose));
        self.clock.step += 1;
        // The record keeps the log's pose and speed only (as [`log_vehicle_state`] gives them).
        let log_next = timed(probe, Stage::Reference, || log_ego_state(log, t_next))?;
        let offroad = timed(probe, Stage::Offroad, || offroad_at(log, &state.pose));
        let path = self.scene.path();
        let lat_lon = timed(probe, Stage::Reference, || {
            path.map(|p| p.drift(state.pose.xy(), t_next))
        });
        self.record = StepRecord {
            t_us: t_next,
            sim: state,
            log: log_next.pose,
            log_speed: log_next.speed.max(0.0),
            open_loop: log_next.pose,
            applied: state.actuation(),
            collision: !contacts.is_empty(),
            collided_with: contacts,
            offroad,
            lat_lon,
        };
        Ok(())
    }
    fn record(&self) -> StepRecord {
        self.record.clone()
    }
}

/// The log's ego track clamped to its span: what the open-loop counterpart's planner sees.
struct ClampedLog<'a>(&'a DrivingLog);

impl PoseHistory for ClampedLog<'_> {
    fn pose_known_at(&self, t_query: i64, now: i64) -> Option<Pose2> {
        let (first, last) = self.0.time_span();
        self.0
            .pose_known_at(t_query.clamp(first, last), now.clamp(first, last))
    }
}

/// The open-loop counterpart (see the module docs).
pub struct OpenLoopReplay<'a> {
    log: ClampedLog<'a>,
    scene: &'a LogScene<'a>,
    clock: StepClock,
    limits: Limits,
    dynamics: Box<dyn Dynamics>,
}

impl<'a> OpenLoopReplay<'a> {
    /// The counterpart over `n_steps` from `t0` with `dynamics` and `limits`, on the log of
    /// `scene`.
    pub fn new(
        scene: &'a LogScene<'a>,
        t0: i64,
        n_steps: usize,
        dynamics: DynamicsKind,
        limits: Limits,
    ) -> Result<Self> {
        let log = scene.log;
        let mut dynamics = make_dynamics(dynamics, limits);
        let start = log_vehicle_state(log, t0, &limits)?;
        dynamics.reset(start);
        Ok(OpenLoopReplay {
            log: ClampedLog(log),
            scene,
            clock: StepClock {
                t0,
                n_steps,
                step: 0,
            },
            limits,
            dynamics,
        })
    }
}

impl World for OpenLoopReplay<'_> {
    fn name(&self) -> &str {
        &self.log.0.name
    }
    fn t0(&self) -> i64 {
        self.clock.t0
    }
    fn now(&self) -> i64 {
        self.clock.now()
    }
    fn done(&self) -> bool {
        self.clock.done()
    }
    fn steps_left(&self) -> usize {
        self.clock.left()
    }
    fn ego(&self) -> VehicleState {
        self.dynamics.state()
    }
    fn history(&self) -> &dyn PoseHistory {
        &self.log
    }
    fn command(&self) -> Command {
        log_command(self.log.0, self.now())
            .unwrap_or_else(|| log_command_clamped(self.log.0, self.now()))
    }
    fn scene(&self) -> &dyn SceneSource {
        self.scene
    }
    fn begin_replan(&mut self) -> Result<()> {
        // The log's state now, its pose as known now (no later sample).
        let t = self.now();
        let mut s = log_vehicle_state(self.log.0, t, &self.limits)?;
        if let Some(p) = self.log.pose_known_at(t, t) {
            s.pose = p;
        }
        self.dynamics.reset(s);
        Ok(())
    }
    fn step(&mut self, cmd: Actuation, probe: &mut dyn Probe) -> Result<()> {
        let dynamics = &mut self.dynamics;
        timed(probe, Stage::Dynamics, || dynamics.step(cmd, SIM_DT, &[]));
        self.clock.step += 1;
        Ok(())
    }
    fn record(&self) -> StepRecord {
        let sim = self.dynamics.state();
        StepRecord {
            t_us: self.now(),
            sim,
            log: sim.pose,
            log_speed: sim.speed,
            open_loop: sim.pose,
            applied: sim.actuation(),
            collision: false,
            collided_with: Vec::new(),
            offroad: None,
            lat_lon: None,
        }
    }
}

/// Run one episode of the log of `scene` from `t0`: the closed loop and, if
/// `cfg.open_loop`, its open-loop counterpart, merged.
pub fn drive_log(
    scene: &LogScene<'_>,
    t0: i64,
    planner: &dyn Planner,
    cfg: &LoopConfig,
) -> Result<EpisodeTrace> {
    drive_log_probed(scene, t0, planner, cfg, &mut NoProbe)
}

/// [`drive_log`] with a timing probe on the closed loop.
pub fn drive_log_probed(
    scene: &LogScene<'_>,
    t0: i64,
    planner: &dyn Planner,
    cfg: &LoopConfig,
    probe: &mut dyn Probe,
) -> Result<EpisodeTrace> {
    let mut v = drive_logs_probed(&[(scene, t0)], planner, cfg, probe)?;
    Ok(v.pop().expect("one trace per episode"))
}

/// [`drive_log`] for several episodes (scene, start) with the same planner, in lockstep
/// ([`rollout_batch`]): every replan step plans all the episodes that replan in one call.
/// Each trace equals the one [`drive_log`] gives for its episode alone, bit for bit.
pub fn drive_logs(
    episodes: &[(&LogScene<'_>, i64)],
    planner: &dyn Planner,
    cfg: &LoopConfig,
) -> Result<Vec<EpisodeTrace>> {
    drive_logs_probed(episodes, planner, cfg, &mut NoProbe)
}

/// [`drive_logs`] with a timing probe on the closed loop.
pub fn drive_logs_probed(
    episodes: &[(&LogScene<'_>, i64)],
    planner: &dyn Planner,
    cfg: &LoopConfig,
    probe: &mut dyn Probe,
) -> Result<Vec<EpisodeTrace>> {
    let controller = Controller::new(cfg.controller);
    let n_steps = cfg.n_steps();
    let open = if cfg.open_loop {
        let mut worlds = Vec::with_capacity(episodes.len());
        for &(scene, t0) in episodes {
            check_start(scene.log, t0, n_steps, cfg.horizon_s)?;
            worlds.push(OpenLoopReplay::new(
                scene,
                t0,
                n_steps,
                cfg.dynamics,
                cfg.limits,
            )?);
        }
        let mut refs: Vec<&mut dyn World> =
            worlds.iter_mut().map(|w| w as &mut dyn World).collect();
        Some(rollout_batch(
            &mut refs,
            planner,
            &controller,
            &RolloutOptions::default(),
            &mut NoProbe,
        )?)
    } else {
        None
    };
    let mut worlds = Vec::with_capacity(episodes.len());
    for &(scene, t0) in episodes {
        worlds.push(LogReplay::new(scene, t0, cfg)?);
    }
    let opts = RolloutOptions {
        noise: cfg.noise,
        ..RolloutOptions::default()
    };
    let mut refs: Vec<&mut dyn World> = worlds.iter_mut().map(|w| w as &mut dyn World).collect();
    let closed = rollout_batch(&mut refs, planner, &controller, &opts, probe)?;
    // With the counterpart, the compounding reference too: each start driven by the planner
    // kept to its first plan, over the plan's 3 s, with the same controller and noise.
    let kept = if cfg.open_loop {
        let short = LoopConfig {
            horizon_s: cfg.horizon_s.min(MATCHED_HORIZON_S),
            ..cfg.clone()
        };
        let mut out = Vec::with_capacity(episodes.len());
        for &(scene, t0) in episodes {
            let mut world = LogReplay::new(scene, t0, &short)?;
            let keeper = crate::planner::KeepFirstPlan::new(planner);
            let tr = rollout(&mut world, &keeper, &controller, &opts, &mut NoProbe)?;
            out.push(d_every_second(&tr));
        }
        out
    } else {
        vec![Vec::new(); episodes.len()]
    };
    Ok(closed
        .into_iter()
        .zip(kept)
        .enumerate()
        .map(|(k, (c, kept))| {
            let (scene, t0) = episodes[k];
            let mut tr = EpisodeTrace::merge(&scene.log.name, t0, c, open.as_ref().map(|o| &o[k]));
            tr.kept_first_plan_d = kept;
            tr
        })
        .collect())
}

/// The horizon of the compounding factor's reference: a plan's length, s.
pub const MATCHED_HORIZON_S: f64 = 3.0;

/// d = ‖sim − log‖ at 1, 2, … s of a trace.
fn d_every_second(tr: &Trace) -> Vec<f64> {
    let per = (1.0 / crate::sim::trace::SIM_DT).round() as usize;
    tr.steps
        .iter()
        .skip(per)
        .step_by(per)
        .map(|s| (s.sim.pose.x - s.log.x).hypot(s.sim.pose.y - s.log.y))
        .collect()
}
