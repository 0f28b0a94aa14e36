//! The closed loop on log-replay scenes (10 Hz simulation, replanning at 2 Hz).
//!
//! 1. The ego starts from the log at t0: its pose (plus the scenario's perturbation) and
//!    speed. Its history at t0 is the log's own past.
//! 2. Every 0.5 s the planner sees the simulated ego's own past poses and state, and the
//!    log-derived driving command at that time (from the log's future, as in training). Its
//!    6 waypoints are turned into the world frame.
//! 3. The tracking controller (pure pursuit + speed P-control) turns them into acceleration
//!    and steering, with optional Gaussian actuation noise.
//! 4. The dynamics backend advances the ego by 0.1 s.
//! 5. Log agents are replayed, non-reactive, interpolated between their 2 Hz annotations.
//!
//! Alongside, the **open-loop counterpart** runs the same planner, controller and dynamics,
//! but at every replan its ego is reset to the log's state and the planner is fed the log's
//! history. Its drift never compounds; the difference between the two is the
//! compounding-error gap.

use anyhow::{Result, bail};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use crate::sim::control::{Controller, ControllerParams};
use crate::data::types::{DrivingLog, EGO_LENGTH, EGO_WHEELBASE, EGO_WIDTH, Pose2, wrap_angle};
use crate::sim::dynamics::{
    Actuation, AgentBox, Dynamics, DynamicsKind, Limits, VehicleState, make_dynamics,
};
use crate::util::geometry::Obb;
use crate::planner::Planner;
use crate::observation::{Command, DT_WP, DT_WP_US, N_FUT, N_HIST, PlannerInput, log_input};

/// Simulation step, microseconds (10 Hz).
pub const SIM_DT_US: i64 = 100_000;
/// Simulation step, seconds.
pub const SIM_DT: f64 = 0.1;
/// Simulation steps per replan (2 Hz).
pub const STEPS_PER_REPLAN: usize = 5;
/// Off-road tolerance: a box corner further than this outside the drivable area (nuPlan).
pub const OFFROAD_TOLERANCE_M: f64 = 0.3;
/// History needed before a start, microseconds.
pub const HISTORY_US: i64 = N_HIST as i64 * DT_WP_US;

/// Who drives.
pub enum Policy<'a> {
    /// A planner (learned or baseline).
    Planner(&'a dyn Planner),
    /// The log itself: waypoints are the log's future poses (validates the loop).
    Expert,
}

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
    pub accel_noise_std: f64,
    pub steer_noise_std: f64,
    pub noise_seed: u64,
    /// Also run the open-loop counterpart.
    pub open_loop: bool,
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
            accel_noise_std: 0.0,
            steer_noise_std: 0.0,
            noise_seed: 0,
            open_loop: false,
        }
    }
}

/// One simulated step (index 0 is the state at t0).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StepRecord {
    pub t_us: i64,
    pub sim: VehicleState,
    /// Log pose at the same time.
    pub log: Pose2,
    pub log_speed: f64,
    /// Open-loop counterpart's pose (reset to the log at every replan).
    pub open_loop: Pose2,
    /// Actuation applied over the step that ended here (after limits and noise).
    pub applied: Actuation,
    /// Ego box overlaps a log agent box (vehicle, pedestrian, cyclist).
    pub collision: bool,
    /// Agent ids (indices into the log's agents) in collision.
    pub collided_with: Vec<usize>,
    /// Some corner of the ego box is more than 0.3 m outside the drivable area; `None`
    /// without a map.
    pub offroad: Option<bool>,
}

/// One replan.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReplanRecord {
    pub t_us: i64,
    pub command: Command,
    /// Closed-loop plan in the world frame, starting at the simulated pose.
    pub closed_loop: Vec<[f64; 2]>,
    /// Open-loop plan from the log's history, starting at the log pose.
    pub open_loop: Vec<[f64; 2]>,
}

/// A whole episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeTrace {
    pub scene: String,
    pub t0_us: i64,
    pub steps: Vec<StepRecord>,
    pub replans: Vec<ReplanRecord>,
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
        // Allow 1 ms of timestamp jitter on real data.
        if t - HISTORY_US < first - 1000 || t + horizon_us > last + 1000 {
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

/// Log pose at `t`, clamped to the log's span.
pub fn log_pose_clamped(log: &DrivingLog, t: i64) -> Pose2 {
    let (first, last) = log.time_span();
    log.ego_pose_at(t.clamp(first, last)).unwrap_or_default()
}

/// Driving command at `t` from the log: the lateral offset of the log pose 3 s later (clamped
/// to the log's end) in the log's ego frame at `t`.
pub fn log_command_clamped(log: &DrivingLog, t: i64) -> Command {
    let origin = log_pose_clamped(log, t);
    let fut = log_pose_clamped(log, t + N_FUT as i64 * DT_WP_US);
    Command::from_lateral(crate::util::geometry::to_local(&origin, fut.xy())[1])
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

fn log_vehicle_state(log: &DrivingLog, t: i64, limits: &Limits) -> Result<VehicleState> {
    let (first, last) = log.time_span();
    let Some(s) = log.ego_state_at(t.clamp(first, last)) else {
        bail!("{}: no ego pose at t = {} µs", log.name, t)
    };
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

/// Ids of agents whose boxes overlap the ego box at `pose`.
pub fn geometric_contacts(pose: &Pose2, agents: &[AgentBox]) -> Vec<usize> {
    let ego = Obb::from_pose(pose, EGO_LENGTH, EGO_WIDTH);
    let reach = 0.5 * (EGO_LENGTH.hypot(EGO_WIDTH));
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
        return Some(
            corners
                .iter()
                .any(|c| map.outside_by(*c) > OFFROAD_TOLERANCE_M),
        );
    }
    let lanes = log.lanes.as_ref().filter(|l| !l.is_empty())?;
    Some(corners.iter().any(|c| lanes.offroad(*c)))
}

/// Position of a time-sorted pose history at `t` (linear interpolation, clamped to its
/// ends): how the planner's past positions are read from the simulated history.
pub fn history_at(history: &[(i64, Pose2)], t: i64) -> [f64; 2] {
    let i = history.partition_point(|h| h.0 < t);
    if i < history.len() && history[i].0 == t {
        return history[i].1.xy();
    }
    if i == 0 {
        return history[0].1.xy();
    }
    if i == history.len() {
        return history[i - 1].1.xy();
    }
    let (a, b) = (&history[i - 1], &history[i]);
    let s = (t - a.0) as f64 / (b.0 - a.0) as f64;
    [a.1.x + (b.1.x - a.1.x) * s, a.1.y + (b.1.y - a.1.y) * s]
}

/// The planner's input from the simulated history.
fn sim_input(
    planner: &dyn Planner,
    history: &[(i64, Pose2)],
    state: &VehicleState,
    t: i64,
    command: Command,
) -> PlannerInput {
    let past: [[f64; 2]; N_HIST] =
        std::array::from_fn(|k| history_at(history, t - (N_HIST - k) as i64 * DT_WP_US));
    PlannerInput::from_world(
        planner.frame(),
        &state.pose,
        &past,
        state.speed,
        state.accel,
        state.yaw_rate,
        command,
    )
}

/// World waypoints of a plan (the frame origin is `origin`).
fn plan_to_world(planner: &dyn Planner, origin: &Pose2, input: &PlannerInput) -> Vec<[f64; 2]> {
    planner
        .plan(input)
        .iter()
        .map(|p| planner.frame().to_world(origin, *p))
        .collect()
}

fn expert_plan(log: &DrivingLog, t: i64) -> Vec<[f64; 2]> {
    (1..=N_FUT as i64)
        .map(|k| log_pose_clamped(log, t + k * DT_WP_US).xy())
        .collect()
}

/// The open-loop counterpart of an episode: at every replan the ego is reset to the log's
/// state and the planner is fed the log's history; the same controller and dynamics then
/// follow that plan until the next replan.
#[derive(Clone, Debug, PartialEq)]
pub struct OpenLoopTrace {
    /// Pose at every step (index 0 = t0), `n_steps + 1` of them.
    pub poses: Vec<Pose2>,
    /// World-frame plan of every replan, starting at the log pose.
    pub plans: Vec<Vec<[f64; 2]>>,
}

/// Open-loop counterpart over `n_steps` from `t0` (see [`OpenLoopTrace`]).
pub fn open_loop_counterpart(
    log: &DrivingLog,
    t0: i64,
    n_steps: usize,
    policy: &Policy,
    cfg: &LoopConfig,
) -> Result<OpenLoopTrace> {
    let controller = Controller::new(cfg.controller);
    let mut dynamics: Box<dyn Dynamics> = make_dynamics(cfg.dynamics, cfg.limits);
    let mut poses = vec![log_vehicle_state(log, t0, &cfg.limits)?.pose];
    let mut plans = Vec::new();
    let mut plan: Vec<[f64; 2]> = Vec::new();
    let mut start = poses[0];
    let mut plan_t = t0;
    for i in 0..n_steps {
        let t = t0 + i as i64 * SIM_DT_US;
        if i % STEPS_PER_REPLAN == 0 {
            let log_state = log_vehicle_state(log, t, &cfg.limits)?;
            plan = match policy {
                Policy::Expert => expert_plan(log, t),
                Policy::Planner(p) => {
                    let input = match log_input(log, t, p.frame()) {
                        Some(input) => input,
                        // Near the log's end the 3 s future for the command is missing: use
                        // the clamped command and the log's history.
                        None => {
                            let hist: Vec<(i64, Pose2)> = (0..=HISTORY_US / SIM_DT_US)
                                .map(|k| {
                                    let tk = t - HISTORY_US + k * SIM_DT_US;
                                    (tk, log_pose_clamped(log, tk))
                                })
                                .collect();
                            sim_input(*p, &hist, &log_state, t, log_command_clamped(log, t))
                        }
                    };
                    plan_to_world(*p, &log_state.pose, &input)
                }
            };
            dynamics.reset(log_state);
            start = log_state.pose;
            plan_t = t;
            plans.push(
                std::iter::once(start.xy())
                    .chain(plan.iter().copied())
                    .collect(),
            );
        }
        let state = dynamics.state();
        let cmd = controller.actuation(&state, t, plan_t, start, &plan, DT_WP);
        poses.push(dynamics.step(cmd, SIM_DT, &[]).state.pose);
    }
    Ok(OpenLoopTrace { poses, plans })
}

/// Run one episode from `t0`.
pub fn run_episode(
    log: &DrivingLog,
    t0: i64,
    policy: &Policy,
    cfg: &LoopConfig,
) -> Result<EpisodeTrace> {
    let n_steps = (cfg.horizon_s / SIM_DT).round() as usize;
    let (first, last) = log.time_span();
    if t0 - HISTORY_US < first - 1000 || t0 + n_steps as i64 * SIM_DT_US > last + 1000 {
        bail!(
            "{}: start t0 = {} µs needs {:.1} s of history and {:.1} s of log after it",
            log.name,
            t0,
            HISTORY_US as f64 / 1e6,
            cfg.horizon_s
        );
    }
    let open_loop = if cfg.open_loop {
        Some(open_loop_counterpart(log, t0, n_steps, policy, cfg)?)
    } else {
        None
    };
    let controller = Controller::new(cfg.controller);
    let mut dynamics: Box<dyn Dynamics> = make_dynamics(cfg.dynamics, cfg.limits);
    let log_t0 = log_vehicle_state(log, t0, &cfg.limits)?;
    // Perturb the start: lateral offset to the left of the log heading, heading offset, speed scale.
    let (s, c) = log_t0.pose.yaw.sin_cos();
    let start_pose = Pose2 {
        x: log_t0.pose.x - s * cfg.lateral_m,
        y: log_t0.pose.y + c * cfg.lateral_m,
        yaw: wrap_angle(log_t0.pose.yaw + cfg.heading_rad),
    };
    dynamics.reset(VehicleState {
        pose: start_pose,
        speed: log_t0.speed * cfg.speed_scale,
        ..log_t0
    });
    let mut state = dynamics.state();
    // The history at t0 is the log's own past, at 10 Hz.
    let mut history: Vec<(i64, Pose2)> = (0..(HISTORY_US / SIM_DT_US))
        .map(|k| {
            let t = t0 - HISTORY_US + k * SIM_DT_US;
            (t, log_pose_clamped(log, t))
        })
        .collect();
    history.push((t0, state.pose));

    let mut rng = StdRng::seed_from_u64(
        cfg.noise_seed ^ (t0 as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ fnv(&log.name),
    );
    let accel_noise = Normal::new(0.0, cfg.accel_noise_std.max(0.0))
        .map_err(|e| anyhow::anyhow!("accel noise: {e}"))?;
    let steer_noise = Normal::new(0.0, cfg.steer_noise_std.max(0.0))
        .map_err(|e| anyhow::anyhow!("steer noise: {e}"))?;
    let ol_pose = |i: usize, fallback: Pose2| open_loop.as_ref().map_or(fallback, |o| o.poses[i]);

    let initial_contacts = geometric_contacts(&state.pose, &agents_at(log, t0));
    let mut steps = vec![StepRecord {
        t_us: t0,
        sim: state,
        log: log_t0.pose,
        log_speed: log_t0.speed,
        open_loop: ol_pose(0, log_t0.pose),
        applied: Actuation {
            accel: state.accel,
            steer: state.steer,
        },
        collision: !initial_contacts.is_empty(),
        collided_with: initial_contacts,
        offroad: offroad_at(log, &state.pose),
    }];
    let mut replans = Vec::new();
    let mut plan: Vec<[f64; 2]> = Vec::new();
    let mut plan_start = state.pose;
    let mut plan_t = t0;
    for i in 0..n_steps {
        let t = t0 + i as i64 * SIM_DT_US;
        if i % STEPS_PER_REPLAN == 0 {
            let command = log_command_clamped(log, t);
            plan_t = t;
            plan_start = state.pose;
            plan = match policy {
                Policy::Expert => expert_plan(log, t),
                Policy::Planner(p) => plan_to_world(
                    *p,
                    &state.pose,
                    &sim_input(*p, &history, &state, t, command),
                ),
            };
            replans.push(ReplanRecord {
                t_us: t,
                command,
                closed_loop: std::iter::once(plan_start.xy())
                    .chain(plan.iter().copied())
                    .collect(),
                open_loop: open_loop
                    .as_ref()
                    .map_or_else(Vec::new, |o| o.plans[i / STEPS_PER_REPLAN].clone()),
            });
        }
        let mut cmd = controller.actuation(&state, t, plan_t, plan_start, &plan, DT_WP);
        if cfg.accel_noise_std > 0.0 {
            cmd.accel += accel_noise.sample(&mut rng);
        }
        if cfg.steer_noise_std > 0.0 {
            cmd.steer += steer_noise.sample(&mut rng);
        }
        let t_next = t + SIM_DT_US;
        let agents = agents_at(log, t_next);
        let outcome = dynamics.step(cmd, SIM_DT, &agents);
        state = outcome.state;
        if !state.is_finite() {
            bail!(
                "{}: the simulated ego state became non-finite at t = {} µs",
                log.name,
                t_next
            );
        }
        let contacts = if dynamics.detects_collisions() {
            outcome.contacts
        } else {
            geometric_contacts(&state.pose, &agents)
        };
        history.push((t_next, state.pose));
        let log_next = log_vehicle_state(log, t_next, &cfg.limits)?;
        steps.push(StepRecord {
            t_us: t_next,
            sim: state,
            log: log_next.pose,
            log_speed: log_next.speed,
            open_loop: ol_pose(i + 1, log_next.pose),
            applied: Actuation {
                accel: state.accel,
                steer: state.steer,
            },
            collision: !contacts.is_empty(),
            collided_with: contacts,
            offroad: offroad_at(log, &state.pose),
        });
    }
    Ok(EpisodeTrace {
        scene: log.name.clone(),
        t0_us: t0,
        steps,
        replans,
    })
}

/// FNV-1a hash of a string (stable across runs and platforms, unlike std's hasher).
pub fn fnv(s: &str) -> u64 {
    s.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}
