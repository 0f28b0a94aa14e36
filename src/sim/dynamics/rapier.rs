//! Rigid-body backend (`"rapier2d"`): the ego is a dynamic body in a top-down rapier2d
//! world (no gravity), pushed by the tyre forces of a **dynamic bicycle model with linear
//! tyres**; agents are kinematic boxes and the backend reports ego–agent overlaps.
//!
//! # Vehicle model (defaults in [`RapierParams`])
//!
//! * Mass m = 1,500 kg (Renault Zoe kerb mass ≈ 1,468–1,500 kg), centre of mass at the box
//!   centre (= [`VehicleState::pose`]).
//! * Yaw inertia I_z = m (l² + w²) / 12 with the 4.084 × 1.730 m box: ≈ 2,459 kg·m²
//!   (a uniform box; the usual m·l_f·l_r estimate gives a similar 2,512 kg·m²).
//! * Axles at l_f = l_r = 1.294 m ahead of / behind the centre (wheelbase 2.588 m).
//! * Linear tyres, cornering stiffness per axle C_f = C_r = 80,000 N/rad (a typical
//!   compact-car value). Equal stiffness and equal axle distances make the car neutral-steer.
//!   The tyres do not saturate (no friction limit): lateral force stays C·α at any slip, so
//!   the model is meant for the normal-driving regime (|α| of a few degrees).
//!
//! With body-frame velocities (u forward, v left) at the centre and yaw rate ω, steer δ,
//! commanded accel a:
//!
//! ```text
//! α_f = δ − atan2(v + l_f ω, u)        α_r = −atan2(v − l_r ω, u)        (slip angles)
//! F_yf = C_f α_f                        F_yr = C_r α_r
//! F_x = m a − F_yf sin δ                (drive/brake force m·a at the rear wheel, along the body)
//! F_y = F_yf cos δ + F_yr               τ = l_f F_yf cos δ − l_r F_yr
//! ```
//!
//! The force (rotated into the world frame) and the torque are applied with
//! `add_force` / `add_torque` before every rapier substep; rapier integrates the motion.
//!
//! # Low speed
//!
//! Slip angles are singular as u → 0, so below [`RapierParams::kinematic_below`] = 1.0 m/s
//! the forces are replaced by the ones that move the body to the **kinematic bicycle**
//! velocities within one substep (u ← max(u + a h, 0), ω ← u tan δ / L, v ← l_r ω: no
//! lateral slip at the rear axle), i.e. a dead-beat force
//! `F_x = m((u' − u)/h − vω)`, `F_y = m((v' − v)/h + uω)`, `τ = I_z(ω' − ω)/h`.
//! Between 1.0 and [`RapierParams::dynamic_above`] = 2.0 m/s the two force sets are blended
//! with a smoothstep weight w(u) = x²(3 − 2x), x = (u − 1)/(2 − 1), so the model changes
//! continuously. Above 2 m/s the model is the pure dynamic bicycle.
//!
//! # Substeps and precision
//!
//! A step of `dt` is split into N = ⌈dt / [`RapierParams::max_substep`]⌉ rapier steps
//! (default max 0.01 s, e.g. N = 10 at dt = 0.1 s); the explicit tyre forces are stable
//! with that substep down to the 1 m/s kinematic switch (stiffest yaw mode ≈ 110 s⁻¹ at
//! 1 m/s, h·λ ≈ 0.55 at 2 m/s where the blend ends). rapier2d computes in `f32`, so
//! every step re-anchors the world at the ego: the rapier frame is the ego body frame at the
//! start of the step (ego at the origin, heading +x), agents are placed relative to it, and
//! the ego's displacement read back after the step is composed onto the `f64` world pose.
//! Positions therefore keep `f64` precision at any distance from the map origin; velocities
//! round-trip through `f32` (≈ 1e-4 m/s drift over 50 steps).
//!
//! The body-frame lateral velocity v is internal state (not in [`VehicleState`]); `reset`
//! sets it to the kinematic value v = l_r · yaw_rate.
//!
//! # Collisions
//!
//! The ego collider (4.084 × 1.730 m cuboid) is a **sensor** with zero density (the mass
//! comes from the rigid body's own mass properties), so agents never push the ego: the ego
//! state is only ever driven by the tyre forces. Agents are kinematic position-based bodies
//! with solid cuboid colliders (length × width of the [`AgentBox`]), moved with
//! `set_next_kinematic_position` on every substep (linear interpolation from the previous
//! pose to the new one); an agent is tracked from the step its id first appears until the
//! first step it is absent. `StepOutcome.contacts` lists the agents whose box intersects the
//! ego's at any of the N + 1 configurations of the step (start, after every substep): the
//! first N from rapier's narrow phase (a rapier step sees the configuration at its start),
//! the end pose with the narrow phase's own parry query (`intersection_test`), which saves
//! an eleventh, zero-length rapier step. Agent–agent pairs are not tested
//! (kinematic–kinematic pairs are inactive in rapier).
//!
//! # Agent culling
//!
//! Only the agents that can touch the ego within the step are rapier bodies (a nuScenes
//! mini step has ≈ 57 collision partners; ≈ 0.5 of them are bodies on average). The bound:
//! the ego box stays inside the disk of radius r_e + E about its start centre, where r_e is
//! half its diagonal and E the largest distance its centre moves from there during the step;
//! an agent box stays inside the disk of radius r_a (half its diagonal) about a centre that
//! moves on the segment from its previous to its new centre. If the segment is farther than
//! r_e + E + r_a from the ego's start centre the boxes cannot touch at any configuration.
//! Before the step E is predicted as |v₀| dt + ½ a dt² + 0.25 m, a = 2 × the accel limit +
//! 20 m/s² (0.1 s at 10 m/s: 1.6 m against ≈ 1.0 m driven); agents within that reach are
//! inserted, and removed once they are 2 m beyond it. After the step the actual E is
//! measured from the substep poses; if it exceeds the prediction (never seen on mini), the
//! culled agents within the actual reach are tested with the same parry query at the N + 1
//! configurations. The ego never feels the agents (a sensor), so culling changes no state;
//! contacts and states are bit-identical to the world with every agent a body
//! ([`RapierParams::cull_agents`] = false), tested on a synthetic field (forcing the
//! fallback too) and on every mini scene (`tests/fast_paths.rs`).
//!
//! # Determinism
//!
//! rapier2d is built with `enhanced-determinism`; agents are kept in a `BTreeMap` and
//! inserted into the world in id order as they come within reach; contacts are sorted. The same sequence of `reset`/`step` inputs
//! gives bit-identical states and contacts (tested).
//!
//! # Accuracy against the kinematic backend (measured, unit tests, dt = 0.1 s)
//!
//! `rapier_agrees_with_kinematic_low_speed` asserts 0.5 m position and 0.05 rad heading;
//! measured:
//!
//! * 5 m/s straight, 5 s: identical (0 m, 0 rad, 0 m/s).
//! * 5 m/s, steer 0.1 rad, 5 s (≈ 0.97 rad of turn, 25 m of arc): 0.28 m position,
//!   0.0044 rad heading, rapier 0.036 m/s slower. This is the tyre model, not the
//!   integrator: with 0.001 s substeps it converges to 0.29 m / 0.0048 rad / 0.040 m/s. The
//!   rear slip angle (≈ 0.009 rad at 0.97 m/s² lateral) costs u·ω·α_r ≈ 0.008 m/s² of
//!   speed, and the centre side-slips 0.20 m/s instead of the kinematic 0.25 m/s.
//! * From rest, accel 1 m/s², steer 0.1 rad, 5 s (crosses the kinematic blend): 0.09 m,
//!   0.0054 rad.
//! * Straight with accel 1 m/s² from 5 m/s, 5 s: 3 × 10⁻⁴ m from x = v₀t + at²/2.
//!
//! rapier integrates with symplectic Euler (each substep moves with the velocity *after*
//! the force), which overshoots by h/2 · Δv per substep (2.5 cm after 5 s at 1 m/s²).
//! The sum telescopes to h/2 · (V_end − V_start) over the step, so the backend subtracts
//! that from the displacement it reads back (and h/2 · Δω from the heading). That makes the
//! position update trapezoidal.
//!
//! # Cost (measured, release, the 2-core Intel Xeon machine under a load average of ≈ 7.5)
//!
//! The closed loop on nuscenes-mini-val (39 episodes × 80 steps, ≈ 57 collision partners
//! per step, ≈ 0.5 of them bodies): 15,162–21,524 sim steps/s, of which the dynamics step is
//! ≈ 30 µs (10 rapier substeps); before culling, with every agent a body and the
//! zero-length step, 3,645–3,809 steps/s (≈ 245 µs) in the same runs
//! (`sim-eval-bench --closed-loop-only`, rapier2d row; see docs/benchmarks.md).

use std::collections::BTreeMap;

use rapier2d::math::{Pose as RPose, Vector as RVec};
use rapier2d::parry::query::intersection_test;
use rapier2d::parry::shape::Cuboid;
use rapier2d::prelude::{
    ActiveCollisionTypes, ColliderBuilder, ColliderHandle, MassProperties, PhysicsWorld,
    RigidBodyBuilder, RigidBodyHandle, SharedShape,
};

use super::{
    Actuation, AgentBox, Dynamics, EGO_FRONT_AXLE_OFFSET, EGO_REAR_AXLE_OFFSET, Limits,
    StepOutcome, VehicleState,
};
use crate::data::types::{EGO_LENGTH, EGO_WIDTH, Pose2, lerp_pose, wrap_angle};

/// Physical parameters of the rapier backend (all SI units). See the module docs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RapierParams {
    /// Vehicle mass, kg (default 1,500).
    pub mass: f64,
    /// Yaw moment of inertia about the centre, kg·m² (default m(l² + w²)/12 ≈ 2,459).
    pub yaw_inertia: f64,
    /// Front-axle cornering stiffness, N/rad (default 80,000).
    pub cornering_stiffness_front: f64,
    /// Rear-axle cornering stiffness, N/rad (default 80,000).
    pub cornering_stiffness_rear: f64,
    /// Centre → front axle, m (default 1.294).
    pub front_axle_offset: f64,
    /// Centre → rear axle, m (default 1.294).
    pub rear_axle_offset: f64,
    /// Ego box length, m (default 4.084).
    pub length: f64,
    /// Ego box width, m (default 1.730).
    pub width: f64,
    /// Longest rapier substep, s (default 0.01).
    pub max_substep: f64,
    /// Below this longitudinal speed the model is purely kinematic, m/s (default 1.0).
    pub kinematic_below: f64,
    /// Above this longitudinal speed the model is purely dynamic, m/s (default 2.0).
    pub dynamic_above: f64,
    /// Keep agents that cannot reach the ego within the step out of the rapier world
    /// (default true; see "Agent culling" in the module docs). Off, every agent of the
    /// step's list is a body: the reference the culled world is tested against.
    pub cull_agents: bool,
}

impl Default for RapierParams {
    fn default() -> Self {
        let mass = 1500.0;
        Self {
            mass,
            yaw_inertia: mass * (EGO_LENGTH * EGO_LENGTH + EGO_WIDTH * EGO_WIDTH) / 12.0,
            cornering_stiffness_front: 80_000.0,
            cornering_stiffness_rear: 80_000.0,
            front_axle_offset: EGO_FRONT_AXLE_OFFSET,
            rear_axle_offset: EGO_REAR_AXLE_OFFSET,
            length: EGO_LENGTH,
            width: EGO_WIDTH,
            max_substep: 0.01,
            kinematic_below: 1.0,
            dynamic_above: 2.0,
            cull_agents: true,
        }
    }
}

impl RapierParams {
    /// Wheelbase l_f + l_r, m.
    pub fn wheelbase(&self) -> f64 {
        self.front_axle_offset + self.rear_axle_offset
    }

    /// Weight of the dynamic (tyre) model at longitudinal speed `u`: 0 below
    /// `kinematic_below`, 1 above `dynamic_above`, smoothstep in between.
    pub fn dynamic_weight(&self, u: f64) -> f64 {
        let span = self.dynamic_above - self.kinematic_below;
        if span <= 0.0 {
            return if u >= self.dynamic_above { 1.0 } else { 0.0 };
        }
        let x = super::clamp_f((u - self.kinematic_below) / span, 0.0, 1.0);
        x * x * (3.0 - 2.0 * x)
    }

    /// Body-frame force (F_x, F_y) and torque τ for one substep of `h` seconds, from the
    /// body-frame velocities (u, v, ω) and the applied actuation (see the module docs).
    pub fn body_forces(&self, u: f64, v: f64, w: f64, act: Actuation, h: f64) -> [f64; 3] {
        let (m, iz) = (self.mass, self.yaw_inertia);
        let (lf, lr) = (self.front_axle_offset, self.rear_axle_offset);
        let (delta, a) = (act.steer, act.accel);
        let weight = self.dynamic_weight(u);
        let mut f = [0.0; 3];
        if weight > 0.0 {
            let alpha_f = delta - (v + lf * w).atan2(u);
            let alpha_r = -(v - lr * w).atan2(u);
            let fyf = self.cornering_stiffness_front * alpha_f;
            let fyr = self.cornering_stiffness_rear * alpha_r;
            let (sd, cd) = delta.sin_cos();
            f[0] += weight * (m * a - fyf * sd);
            f[1] += weight * (fyf * cd + fyr);
            f[2] += weight * (lf * fyf * cd - lr * fyr);
        }
        if weight < 1.0 {
            let k = 1.0 - weight;
            let u1 = (u + a * h).max(0.0);
            let w1 = u1 * delta.tan() / self.wheelbase();
            let v1 = lr * w1;
            f[0] += k * m * ((u1 - u) / h - v * w);
            f[1] += k * m * ((v1 - v) / h + u * w);
            f[2] += k * iz * (w1 - w) / h;
        }
        f
    }
}

struct AgentSlot {
    /// The agent's body and collider while it is in the rapier world (within reach of the
    /// ego, see "Agent culling" in the module docs); `None` while it is culled.
    handles: Option<(RigidBodyHandle, ColliderHandle)>,
    /// Pose at the start of the current step (world frame).
    prev: Pose2,
    /// Pose at the end of the current step (world frame).
    cur: Pose2,
    size: [f64; 2],
    seen: u64,
}

impl AgentSlot {
    /// Radius of the disk around the box centre that holds the box (half its diagonal), m.
    fn radius(&self) -> f64 {
        0.5 * self.size[0].hypot(self.size[1])
    }

    /// Distance from the point (ox, oy) to the segment the centre sweeps this step, m.
    fn swept_distance(&self, ox: f64, oy: f64) -> f64 {
        let (ax, ay) = (self.prev.x - ox, self.prev.y - oy);
        let (dx, dy) = (self.cur.x - self.prev.x, self.cur.y - self.prev.y);
        let len2 = dx * dx + dy * dy;
        let s = if len2 > 0.0 {
            super::clamp_f(-(ax * dx + ay * dy) / len2, 0.0, 1.0)
        } else {
            0.0
        };
        (ax + s * dx).hypot(ay + s * dy)
    }

    fn cuboid(&self) -> SharedShape {
        SharedShape::cuboid((self.size[0] / 2.0) as f32, (self.size[1] / 2.0) as f32)
    }

    fn parry_cuboid(&self) -> Cuboid {
        Cuboid::new(RVec::new(
            (self.size[0] / 2.0) as f32,
            (self.size[1] / 2.0) as f32,
        ))
    }
}

/// How far beyond the predicted reach an agent body may stay in the world before it is
/// removed (hysteresis, so that an agent near the boundary is not re-inserted every step), m.
const CULL_HYSTERESIS_M: f64 = 2.0;
/// Rounding allowance of the culling test (the rapier frame is `f32`, a few metres across), m.
const CULL_EPS_M: f64 = 1e-3;

/// The rapier2d backend. See the module docs for the model, conventions and measurements.
pub struct RapierDynamics {
    limits: Limits,
    params: RapierParams,
    world: PhysicsWorld,
    ego_body: RigidBodyHandle,
    ego_collider: ColliderHandle,
    agents: BTreeMap<usize, AgentSlot>,
    state: VehicleState,
    /// Body-frame lateral velocity of the centre, m/s.
    lat_vel: f64,
    step_count: u64,
    contacts: Vec<usize>,
    /// The ego pose (rapier frame) at each of the step's N + 1 contact configurations.
    ego_configs: Vec<RPose>,
    /// Steps whose ego excursion exceeded the predicted one, so that the culled agents were
    /// tested geometrically (see "Agent culling").
    fallback_steps: u64,
    /// Scale of the predicted excursion (1 in use; 0 in a test forces the fallback).
    excursion_scale: f64,
}

/// World pose `p` in the frame whose origin is `o` (x, y, yaw, cos yaw, sin yaw), as f32.
#[inline]
fn to_local(o: &(f64, f64, f64, f64, f64), p: &Pose2) -> RPose {
    let (dx, dy) = (p.x - o.0, p.y - o.1);
    let lx = o.3 * dx + o.4 * dy;
    let ly = -o.4 * dx + o.3 * dy;
    RPose::new(
        RVec::new(lx as f32, ly as f32),
        wrap_angle(p.yaw - o.2) as f32,
    )
}

impl RapierDynamics {
    /// Default physical parameters ([`RapierParams::default`]).
    pub fn new(limits: Limits) -> Self {
        Self::with_params(limits, RapierParams::default())
    }

    /// Custom physical parameters.
    pub fn with_params(limits: Limits, params: RapierParams) -> Self {
        let (world, ego_body, ego_collider) = Self::build_world(&params);
        let mut r = Self {
            limits,
            params,
            world,
            ego_body,
            ego_collider,
            agents: BTreeMap::new(),
            state: VehicleState::default(),
            lat_vel: 0.0,
            step_count: 0,
            contacts: Vec::new(),
            ego_configs: Vec::new(),
            fallback_steps: 0,
            excursion_scale: 1.0,
        };
        r.reset(VehicleState::default());
        r
    }

    /// The physical parameters.
    pub fn params(&self) -> &RapierParams {
        &self.params
    }

    /// The limits this backend applies.
    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// Body-frame lateral velocity of the box centre, m/s (positive = left).
    pub fn lateral_velocity(&self) -> f64 {
        self.lat_vel
    }

    /// Number of agents currently tracked (those of the last step's list), culled or not.
    pub fn num_agents(&self) -> usize {
        self.agents.len()
    }

    /// Number of agent bodies currently in the rapier world (the tracked agents within
    /// reach of the ego; all of them with [`RapierParams::cull_agents`] off).
    pub fn num_agent_bodies(&self) -> usize {
        self.agents.values().filter(|s| s.handles.is_some()).count()
    }

    /// Steps so far (since `reset`) whose ego excursion exceeded the predicted one, so that
    /// the culled agents were tested for contact geometrically.
    pub fn fallback_steps(&self) -> u64 {
        self.fallback_steps
    }

    fn build_world(p: &RapierParams) -> (PhysicsWorld, RigidBodyHandle, ColliderHandle) {
        let mut world = PhysicsWorld::new();
        world.gravity = RVec::ZERO;
        world.integration_parameters.dt = p.max_substep as f32;
        // No joints or solid contacts act on the ego: one solver iteration suffices.
        world.integration_parameters.num_solver_iterations = 1;
        let body = RigidBodyBuilder::dynamic()
            .additional_mass_properties(MassProperties::new(
                RVec::ZERO,
                p.mass as f32,
                p.yaw_inertia as f32,
            ))
            .can_sleep(false)
            .linear_damping(0.0)
            .angular_damping(0.0);
        let collider = ColliderBuilder::cuboid((p.length / 2.0) as f32, (p.width / 2.0) as f32)
            .sensor(true)
            .density(0.0)
            .active_collision_types(ActiveCollisionTypes::default())
            .user_data(u128::MAX);
        let (b, c) = world.insert(body, collider);
        (world, b, c)
    }

    /// Track `agents` (poses at the end of the step): update the known ones, add new ones
    /// (culled until [`Self::cull_agents`] puts them in the world), drop the absent ones.
    fn sync_agents(&mut self, agents: &[AgentBox]) {
        self.step_count += 1;
        let tick = self.step_count;
        for a in agents {
            let ok = a.pose.x.is_finite()
                && a.pose.y.is_finite()
                && a.pose.yaw.is_finite()
                && a.length.is_finite()
                && a.width.is_finite()
                && a.length > 0.0
                && a.width > 0.0;
            if !ok {
                continue;
            }
            let size = [a.length, a.width];
            if let Some(slot) = self.agents.get_mut(&a.id) {
                if slot.seen == tick {
                    continue; // duplicate id in this step's list: first one wins
                }
                slot.seen = tick;
                slot.prev = slot.cur;
                slot.cur = a.pose;
                if slot.size != size {
                    slot.size = size;
                    if let Some((_, c)) = slot.handles
                        && let Some(c) = self.world.colliders.get_mut(c)
                    {
                        c.set_shape(slot.cuboid());
                    }
                }
            } else {
                self.agents.insert(
                    a.id,
                    AgentSlot {
                        handles: None,
                        prev: a.pose,
                        cur: a.pose,
                        size,
                        seen: tick,
                    },
                );
            }
        }
        let world = &mut self.world;
        self.agents.retain(|_, s| {
            if s.seen == tick {
                return true;
            }
            if let Some((b, _)) = s.handles {
                world.remove_body(b);
            }
            false
        });
    }

    /// Put in the world the agents whose swept box can come within `reach` of the step's
    /// start pose (world `origin`), and take out those beyond `reach` + hysteresis.
    fn cull_agents(&mut self, ox: f64, oy: f64, reach: f64) {
        let cull = self.params.cull_agents;
        for (&id, slot) in self.agents.iter_mut() {
            let d = slot.swept_distance(ox, oy) - slot.radius();
            match slot.handles {
                None if !cull || d <= reach => {
                    let body = RigidBodyBuilder::kinematic_position_based();
                    let collider = ColliderBuilder::new(slot.cuboid()).user_data(id as u128);
                    slot.handles = Some(self.world.insert(body, collider));
                }
                Some((b, _)) if cull && d > reach + CULL_HYSTERESIS_M => {
                    self.world.remove_body(b);
                    slot.handles = None;
                }
                _ => {}
            }
        }
    }

    /// Contacts of the culled agents when the ego went further than predicted: each one
    /// that could reach the ego is tested against it at the step's N + 1 configurations.
    fn culled_contacts(&mut self, origin: &(f64, f64, f64, f64, f64), reach: f64, n: usize) {
        let ego_shape = self.ego_cuboid();
        for (&id, slot) in &self.agents {
            if slot.handles.is_some()
                || slot.swept_distance(origin.0, origin.1) - slot.radius() > reach
            {
                continue;
            }
            let shape = slot.parry_cuboid();
            let hit = self.ego_configs.iter().enumerate().any(|(k, ego)| {
                let p = match k {
                    0 => slot.prev,
                    k if k == n => slot.cur,
                    k => lerp_pose(&slot.prev, &slot.cur, k as f64 / n as f64),
                };
                intersection_test(ego, &ego_shape, &to_local(origin, &p), &shape)
                    .is_ok_and(|i| i.intersecting)
            });
            if hit {
                self.contacts.push(id);
            }
        }
    }

    /// Record the agents whose collider intersects the ego collider in the narrow phase.
    /// Set the ego body's force and torque for one substep of `h` seconds under `act`, from
    /// its current body-frame velocities.
    fn apply_ego_forces(&mut self, act: Actuation, h: f64) {
        let ego = &mut self.world.bodies[self.ego_body];
        let rot = *ego.rotation();
        let (cr, sr) = (rot.cos() as f64, rot.sin() as f64);
        let lv = ego.linvel();
        let (vx, vy) = (lv.x as f64, lv.y as f64);
        let u = cr * vx + sr * vy;
        let v = -sr * vx + cr * vy;
        let w = ego.angvel() as f64;
        let [fx, fy, tau] = self.params.body_forces(u, v, w, act, h);
        ego.reset_forces(false);
        ego.reset_torques(false);
        ego.add_force(
            RVec::new((cr * fx - sr * fy) as f32, (sr * fx + cr * fy) as f32),
            true,
        );
        ego.add_torque(tau as f32, true);
    }

    fn ego_cuboid(&self) -> Cuboid {
        Cuboid::new(RVec::new(
            (self.params.length / 2.0) as f32,
            (self.params.width / 2.0) as f32,
        ))
    }

    /// Predicted largest distance of the ego centre from its start during a step of `dt`:
    /// |v₀| dt + ½ a dt², with a = 2 × the accel limit + 20 m/s² of lateral acceleration,
    /// plus 0.25 m. A bound in practice, not a proof: the step checks it (see "Agent
    /// culling").
    fn predicted_excursion(&self, dt: f64) -> f64 {
        let v0 = self.state.speed.hypot(self.lat_vel);
        let a = 2.0 * self.limits.max_accel.abs() + 20.0;
        let d = v0 * dt + 0.5 * a * dt * dt + 0.25;
        // A non-finite prediction keeps every agent in the world.
        if d.is_finite() { d } else { f64::INFINITY }
    }

    fn collect_contacts(&mut self) {
        let ego = self.ego_collider;
        for (h1, h2, hit) in self.world.narrow_phase.intersection_pairs_with(ego) {
            if !hit {
                continue;
            }
            let other = if h1 == ego { h2 } else { h1 };
            if let Some(c) = self.world.colliders.get(other)
                && c.user_data != u128::MAX
            {
                self.contacts.push(c.user_data as usize);
            }
        }
    }
}

impl RapierDynamics {
    /// The contacts at the step's end pose. The narrow phase of a rapier step sees the
    /// configuration at its start, so the final configuration is tested here, with the same
    /// shape query the narrow phase uses (a zero-length rapier step did it before, at the
    /// cost of an eleventh step).
    fn end_pose_contacts(&mut self, origin: &(f64, f64, f64, f64, f64), n: usize) {
        let ego_end = self.ego_configs[n];
        let ego_shape = self.ego_cuboid();
        for (&id, slot) in &self.agents {
            if slot.handles.is_some()
                && intersection_test(
                    &ego_end,
                    &ego_shape,
                    &to_local(origin, &slot.cur),
                    &slot.parry_cuboid(),
                )
                .is_ok_and(|i| i.intersecting)
            {
                self.contacts.push(id);
            }
        }
    }

    /// Read back the ego's displacement over the step (in the start frame `origin`) and
    /// compose it into the f64 state.
    fn read_back(
        &mut self,
        origin: &(f64, f64, f64, f64, f64),
        v_start: RVec,
        w_start: f32,
        h: f64,
        act: Actuation,
    ) {
        let (p0, c0, s0) = (self.state.pose, origin.3, origin.4);
        let ego = &mut self.world.bodies[self.ego_body];
        ego.reset_forces(false);
        ego.reset_torques(false);
        let pos = *ego.position();
        let lv = ego.linvel();
        let (vx, vy) = (lv.x as f64, lv.y as f64);
        let w = ego.angvel() as f64;
        // rapier's symplectic Euler moves each substep with the *new* velocity; the sum of
        // its excess over the trapezoidal rule telescopes to h/2·(V_N − V_0), removed here.
        let half_h = 0.5 * h;
        let dx = pos.translation.x as f64 - half_h * (vx - v_start.x as f64);
        let dy = pos.translation.y as f64 - half_h * (vy - v_start.y as f64);
        let dth = pos.rotation.angle() as f64 - half_h * (w - w_start as f64);
        // Body-frame velocities relative to the body's actual (rapier) heading.
        let (sr, cr) = (pos.rotation.sin() as f64, pos.rotation.cos() as f64);
        let u = cr * vx + sr * vy;
        let v = -sr * vx + cr * vy;
        let finite = dx.is_finite()
            && dy.is_finite()
            && dth.is_finite()
            && u.is_finite()
            && v.is_finite()
            && w.is_finite();
        if finite {
            self.state.pose = Pose2 {
                x: p0.x + c0 * dx - s0 * dy,
                y: p0.y + s0 * dx + c0 * dy,
                yaw: wrap_angle(p0.yaw + dth),
            };
            self.state.speed = u.max(0.0);
            self.state.yaw_rate = w;
            self.lat_vel = v;
        } else {
            // Cannot happen with finite inputs; keep the state usable if it ever does.
            self.state.speed = 0.0;
            self.state.yaw_rate = 0.0;
            self.lat_vel = 0.0;
        }
        self.state.accel = act.accel;
        self.state.steer = act.steer;
    }
}

impl Dynamics for RapierDynamics {
    fn name(&self) -> &'static str {
        "rapier2d"
    }

    fn reset(&mut self, s: VehicleState) {
        let s = self.limits.sanitize(s);
        let (world, b, c) = Self::build_world(&self.params);
        self.world = world;
        self.ego_body = b;
        self.ego_collider = c;
        self.agents.clear();
        self.step_count = 0;
        self.lat_vel = self.params.rear_axle_offset * s.yaw_rate;
        self.state = s;
    }

    fn state(&self) -> VehicleState {
        self.state
    }

    fn step(&mut self, cmd: Actuation, dt: f64, agents: &[AgentBox]) -> StepOutcome {
        self.contacts.clear();
        if !(dt.is_finite() && dt > 0.0) {
            return StepOutcome {
                state: self.state,
                contacts: Vec::new(),
            };
        }
        let act = self.limits.apply(self.state.actuation(), cmd, dt);
        let n = ((dt / self.params.max_substep).ceil() as usize).max(1);
        let h = dt / n as f64;

        // Anchor the rapier frame at the ego body frame at the start of the step.
        let p0 = self.state.pose;
        let (s0, c0) = p0.yaw.sin_cos();
        let origin = (p0.x, p0.y, p0.yaw, c0, s0);

        self.sync_agents(agents);
        // The ego box stays within `ego_radius + excursion` of its start centre, where
        // `excursion` is the largest distance its centre moves from there during the step.
        let ego_radius = 0.5 * self.params.length.hypot(self.params.width);
        let predicted = self.excursion_scale * self.predicted_excursion(dt);
        self.cull_agents(p0.x, p0.y, ego_radius + predicted + CULL_EPS_M);
        let v_start = RVec::new(self.state.speed as f32, self.lat_vel as f32);
        let w_start = self.state.yaw_rate as f32;
        {
            let ego = &mut self.world.bodies[self.ego_body];
            ego.set_position(RPose::IDENTITY, true);
            ego.set_linvel(v_start, true);
            ego.set_angvel(w_start, true);
        }
        for slot in self.agents.values() {
            if let Some((b, _)) = slot.handles {
                self.world.bodies[b].set_position(to_local(&origin, &slot.prev), true);
            }
        }
        self.ego_configs.clear();
        self.ego_configs.push(RPose::IDENTITY);

        self.world.integration_parameters.dt = h as f32;
        for k in 1..=n {
            self.apply_ego_forces(act, h);
            let s = k as f64 / n as f64;
            for slot in self.agents.values() {
                let Some((b, _)) = slot.handles else { continue };
                let target = if k == n {
                    slot.cur
                } else {
                    lerp_pose(&slot.prev, &slot.cur, s)
                };
                self.world.bodies[b].set_next_kinematic_position(to_local(&origin, &target));
            }
            self.world.step();
            self.collect_contacts();
            self.ego_configs
                .push(*self.world.bodies[self.ego_body].position());
        }
        // Culling is exact when the ego stayed within the predicted excursion; otherwise the
        // culled agents that the actual excursion could reach are tested geometrically.
        let excursion = self
            .ego_configs
            .iter()
            .map(|p| p.translation.length() as f64)
            .fold(0.0, f64::max);
        if self.params.cull_agents && excursion > predicted {
            self.fallback_steps += 1;
            self.culled_contacts(&origin, ego_radius + excursion + CULL_EPS_M, n);
        }
        self.end_pose_contacts(&origin, n);
        self.read_back(&origin, v_start, w_start, h, act);

        for slot in self.agents.values_mut() {
            slot.prev = slot.cur;
        }
        self.contacts.sort_unstable();
        self.contacts.dedup();
        StepOutcome {
            state: self.state,
            contacts: self.contacts.clone(),
        }
    }

    fn detects_collisions(&self) -> bool {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A step's state as bits (pose, speed, accel, steer, yaw rate) and its contacts.
    fn outcome_bits(o: StepOutcome) -> ([u64; 7], Vec<usize>) {
        let s = o.state;
        (
            [
                s.pose.x, s.pose.y, s.pose.yaw, s.speed, s.accel, s.steer, s.yaw_rate,
            ]
            .map(f64::to_bits),
            o.contacts,
        )
    }
    use crate::sim::dynamics::KinematicBicycle;

    fn run_pair(speed: f64, steer: f64, secs: f64, dt: f64) -> (VehicleState, VehicleState) {
        let start = VehicleState {
            pose: Pose2::new(1234.5, -987.6, 0.7),
            speed,
            steer,
            yaw_rate: speed * steer.tan() / crate::data::types::EGO_WHEELBASE,
            ..Default::default()
        };
        let mut k = KinematicBicycle::new(Limits::default());
        let mut r = RapierDynamics::new(Limits::default());
        k.reset(start);
        r.reset(start);
        let cmd = Actuation { accel: 0.0, steer };
        let n = (secs / dt).round() as usize;
        for _ in 0..n {
            k.step(cmd, dt, &[]);
            r.step(cmd, dt, &[]);
        }
        (k.state(), r.state())
    }

    fn pose_err(a: &VehicleState, b: &VehicleState) -> (f64, f64) {
        (
            (a.pose.x - b.pose.x).hypot(a.pose.y - b.pose.y),
            wrap_angle(a.pose.yaw - b.pose.yaw).abs(),
        )
    }

    #[test]
    fn rapier_agrees_with_kinematic_low_speed() {
        let (k, r) = run_pair(5.0, 0.0, 5.0, 0.1);
        let (dp, dy) = pose_err(&k, &r);
        println!(
            "straight 5 m/s 5 s: dpos {dp:.3e} m, dyaw {dy:.3e} rad, dv {:.3e}",
            k.speed - r.speed
        );
        assert!(dp < 0.5 && dy < 0.05, "straight: {dp} m {dy} rad");
        let (k, r) = run_pair(5.0, 0.1, 5.0, 0.1);
        let (dp, dy) = pose_err(&k, &r);
        println!(
            "arc 5 m/s steer 0.1 5 s: dpos {dp:.3e} m, dyaw {dy:.3e} rad, dv {:.3e}",
            k.speed - r.speed
        );
        assert!(dp < 0.5 && dy < 0.05, "arc: {dp} m {dy} rad");
        // Starting from rest with throttle crosses the kinematic → dynamic blend.
        let mut k = KinematicBicycle::new(Limits::default());
        let mut r = RapierDynamics::new(Limits::default());
        let s0 = VehicleState::new(Pose2::new(-50.0, 30.0, -1.0), 0.0);
        k.reset(s0);
        r.reset(s0);
        for _ in 0..50 {
            let cmd = Actuation {
                accel: 1.0,
                steer: 0.1,
            };
            k.step(cmd, 0.1, &[]);
            r.step(cmd, 0.1, &[]);
        }
        let (dp, dy) = pose_err(&k.state(), &r.state());
        println!("launch 0→5 m/s steer 0.1: dpos {dp:.3e} m, dyaw {dy:.3e} rad");
        assert!(dp < 0.5 && dy < 0.05, "launch: {dp} m {dy} rad");
    }

    #[test]
    fn rapier_mass_and_straight_accel() {
        // rapier computes mass properties inside its step.
        let mut r = RapierDynamics::new(Limits::default());
        r.step(Actuation::default(), 0.1, &[]);
        let body = &r.world.bodies[r.ego_body];
        assert!(
            (body.mass() as f64 - 1500.0).abs() < 1e-3,
            "mass {}",
            body.mass()
        );
        // Straight line with accel, above the kinematic blend: x = v0 t + a t²/2.
        let mut r = RapierDynamics::new(Limits::default());
        let (v0, a) = (5.0, 1.0);
        r.reset(VehicleState {
            pose: Pose2::new(-300.0, 800.0, std::f64::consts::FRAC_PI_2),
            speed: v0,
            accel: a,
            ..Default::default()
        });
        for _ in 0..50 {
            r.step(
                Actuation {
                    accel: a,
                    steer: 0.0,
                },
                0.1,
                &[],
            );
        }
        let s = r.state();
        let expect = v0 * 5.0 + 0.5 * a * 25.0;
        println!(
            "rapier straight accel: dx {:.3e} m, dv {:.3e}",
            s.pose.y - 800.0 - expect,
            s.speed - 10.0
        );
        assert!((s.pose.y - 800.0 - expect).abs() < 1e-3, "{s:?}");
        assert!(
            (s.speed - 10.0).abs() < 1e-3 && (s.pose.x + 300.0).abs() < 1e-6,
            "{s:?}"
        );
    }

    #[test]
    fn rapier_speed_never_negative_and_stops() {
        let mut r = RapierDynamics::new(Limits::default());
        r.reset(VehicleState::new(Pose2::new(3.0, 4.0, 0.5), 8.0));
        for _ in 0..100 {
            let s = r
                .step(
                    Actuation {
                        accel: -6.0,
                        steer: 0.2,
                    },
                    0.1,
                    &[],
                )
                .state;
            assert!(s.speed >= 0.0 && s.is_finite());
        }
        let s = r.state();
        assert!(s.speed < 1e-6, "{s:?}");
        let again = r
            .step(
                Actuation {
                    accel: -6.0,
                    steer: 0.2,
                },
                0.1,
                &[],
            )
            .state;
        assert!((again.pose.x - s.pose.x).abs() < 1e-6 && (again.pose.y - s.pose.y).abs() < 1e-6);
    }

    #[test]
    fn rapier_reports_contacts() {
        let mut r = RapierDynamics::new(Limits::default());
        let start = VehicleState::new(Pose2::new(500.0, 500.0, 0.0), 5.0);
        r.reset(start);
        // Agent 7 parked 15 m ahead on the ego path, agent 3 far away.
        let parked = AgentBox {
            id: 7,
            pose: Pose2::new(515.0, 500.0, 0.3),
            length: 4.5,
            width: 1.9,
        };
        let far = AgentBox {
            id: 3,
            pose: Pose2::new(515.0, 530.0, 0.0),
            length: 4.5,
            width: 1.9,
        };
        let mut first_hit = None;
        for i in 0..40 {
            let out = r.step(Actuation::default(), 0.1, &[far, parked]);
            assert!(!out.contacts.contains(&3));
            if out.contacts.contains(&7) && first_hit.is_none() {
                first_hit = Some(i);
                // Geometric check: the boxes overlap along x when the gap is < half lengths.
                let gap = 515.0 - out.state.pose.x;
                assert!(gap < (4.084 + 4.5) / 2.0 + 0.3, "reported at gap {gap}");
            }
        }
        let i = first_hit.expect("no contact reported");
        // Centre distance (4.084 + 4.5)/2 ≈ 4.3 m is reached after ≈ 10.7 m at 5 m/s ≈ 2.1 s.
        assert!((19..=23).contains(&i), "first contact at step {i}");
        // The ego is a sensor: it drove straight through, unaffected.
        let s = r.state();
        assert!(
            (s.speed - 5.0).abs() < 1e-3 && (s.pose.y - 500.0).abs() < 1e-4,
            "{s:?}"
        );

        // None when everything is far away; agents disappear when absent.
        let mut r = RapierDynamics::new(Limits::default());
        r.reset(start);
        for _ in 0..20 {
            let out = r.step(Actuation::default(), 0.1, &[far]);
            assert!(out.contacts.is_empty());
        }
        assert_eq!(r.num_agents(), 1);
        r.step(Actuation::default(), 0.1, &[]);
        assert_eq!(r.num_agents(), 0);

        // An agent box placed overlapping the ego is reported on the first step.
        let mut r = RapierDynamics::new(Limits::default());
        r.reset(start);
        let on_top = AgentBox {
            id: 11,
            pose: Pose2::new(501.0, 500.5, 1.0),
            length: 2.0,
            width: 1.0,
        };
        assert_eq!(
            r.step(Actuation::default(), 0.1, &[on_top]).contacts,
            vec![11]
        );
        // A moving agent that crosses the ego path inside one step is caught by the substeps.
        let mut r = RapierDynamics::new(Limits::default());
        r.reset(VehicleState::new(Pose2::new(0.0, 0.0, 0.0), 0.0));
        let mut cross = AgentBox {
            id: 5,
            pose: Pose2::new(0.0, -6.0, std::f64::consts::FRAC_PI_2),
            length: 1.0,
            width: 1.0,
        };
        assert!(
            r.step(Actuation::default(), 0.1, &[cross])
                .contacts
                .is_empty()
        );
        cross.pose.y = 6.0; // 12 m in 0.1 s: passes through the ego between substeps ends
        assert_eq!(
            r.step(Actuation::default(), 0.1, &[cross]).contacts,
            vec![5]
        );
    }

    #[test]
    fn rapier_is_deterministic() {
        let run = || {
            let mut r = RapierDynamics::new(Limits::default());
            r.reset(VehicleState::new(Pose2::new(401.25, -77.5, 2.9), 3.0));
            let mut out = Vec::new();
            for i in 0..300 {
                let t = i as f64 * 0.1;
                let cmd = Actuation {
                    accel: 2.0 * (0.3 * t).sin(),
                    steer: 0.3 * (0.5 * t).cos(),
                };
                let agents: Vec<AgentBox> = (0..5)
                    .filter(|j| (i + j) % 7 != 0)
                    .map(|j| AgentBox {
                        id: j,
                        pose: Pose2::new(
                            401.25 + 3.0 * j as f64 + 0.2 * t,
                            -77.5 + (j as f64 - 2.0) * 2.0,
                            0.1 * t,
                        ),
                        length: 4.0,
                        width: 1.8,
                    })
                    .collect();
                let o = r.step(cmd, 0.1, &agents);
                out.push(outcome_bits(o));
            }
            out
        };
        let a = run();
        let b = run();
        assert!(
            a.iter().any(|(_, c)| !c.is_empty()),
            "the scenario should touch agents"
        );
        assert_eq!(a, b);
        // reset() rebuilds the world: a reused instance reproduces a fresh one.
        let mut r = RapierDynamics::new(Limits::default());
        let s0 = VehicleState::new(Pose2::new(1.0, 2.0, 0.3), 4.0);
        r.reset(s0);
        for _ in 0..10 {
            r.step(
                Actuation {
                    accel: 1.0,
                    steer: 0.2,
                },
                0.1,
                &[],
            );
        }
        let first = r.state();
        r.reset(s0);
        for _ in 0..10 {
            r.step(
                Actuation {
                    accel: 1.0,
                    steer: 0.2,
                },
                0.1,
                &[],
            );
        }
        assert_eq!(first, r.state());
    }

    /// One rapier run through a field of 48 agents (a grid around the path, some moving, one
    /// crossing at 30 m/s): per step the state bits and contacts, the agent bodies in the
    /// world, and the fallback steps at the end.
    fn field_run(
        cull: bool,
        excursion_scale: f64,
    ) -> (Vec<([u64; 7], Vec<usize>)>, Vec<usize>, u64) {
        let params = RapierParams {
            cull_agents: cull,
            ..Default::default()
        };
        let mut r = RapierDynamics::with_params(Limits::default(), params);
        r.excursion_scale = excursion_scale;
        r.reset(VehicleState::new(Pose2::new(812.5, 1604.25, 0.4), 8.0));
        let (mut out, mut bodies) = (Vec::new(), Vec::new());
        for i in 0..200 {
            let t = i as f64 * 0.1;
            let cmd = Actuation {
                accel: 1.5 * (0.4 * t).sin(),
                steer: 0.25 * (0.3 * t).cos(),
            };
            let mut agents: Vec<AgentBox> = (0..48)
                .filter(|j| (i + 3 * j) % 37 != 0) // agents leave and come back
                .map(|j| {
                    let (gx, gy) = ((j % 8) as f64 - 3.5, (j / 8) as f64 - 2.5);
                    let v = if j % 3 == 0 {
                        2.0 + j as f64 * 0.1
                    } else {
                        0.0
                    };
                    AgentBox {
                        id: j,
                        pose: Pose2::new(
                            812.5 + 14.0 * gx + v * t,
                            1604.25 + 9.0 * gy,
                            0.05 * j as f64,
                        ),
                        length: 3.5 + 0.05 * j as f64,
                        width: 1.7,
                    }
                })
                .collect();
            agents.push(AgentBox {
                id: 99,
                pose: Pose2::new(812.5 + 30.0 * (t - 6.0), 1604.25 + 20.0, 0.0),
                length: 4.5,
                width: 2.0,
            });
            let o = r.step(cmd, 0.1, &agents);
            out.push(outcome_bits(o));
            bodies.push(r.num_agent_bodies());
        }
        (out, bodies, r.fallback_steps())
    }

    /// The culled world gives the full world's states and contacts bit for bit, and so does
    /// the geometric fallback (forced by predicting no excursion at all).
    #[test]
    fn culled_world_equals_the_full_world() {
        let (full, full_bodies, _) = field_run(false, 1.0);
        let (culled, culled_bodies, fallbacks) = field_run(true, 1.0);
        let (forced, forced_bodies, forced_fallbacks) = field_run(true, 0.0);
        let hits: usize = full.iter().filter(|(_, c)| !c.is_empty()).count();
        let ids: std::collections::BTreeSet<usize> =
            full.iter().flat_map(|(_, c)| c.iter().copied()).collect();
        println!(
            "steps with contacts {hits}, agents touched {ids:?}, bodies full {} culled {} forced {} (sums), fallbacks {fallbacks} / forced {forced_fallbacks}",
            full_bodies.iter().sum::<usize>(),
            culled_bodies.iter().sum::<usize>(),
            forced_bodies.iter().sum::<usize>()
        );
        assert!(
            hits >= 5 && ids.len() >= 3,
            "the run should touch agents: {ids:?}"
        );
        assert!(full_bodies.iter().all(|&b| b >= 40));
        assert!(
            culled_bodies.iter().sum::<usize>() * 4 < full_bodies.iter().sum::<usize>(),
            "culling should keep most agents out of the world"
        );
        assert_eq!(fallbacks, 0, "the predicted excursion held");
        assert!(forced_fallbacks >= 150, "{forced_fallbacks}");
        for (i, ((f, c), g)) in full.iter().zip(&culled).zip(&forced).enumerate() {
            assert_eq!(f, c, "culled differs at step {i}");
            assert_eq!(f, g, "fallback differs at step {i}");
        }
    }

    #[test]
    fn rapier_limits_and_bad_inputs() {
        let l = Limits::default();
        let mut r = RapierDynamics::new(l);
        r.reset(VehicleState::new(Pose2::default(), 10.0));
        let mut prev = r.state();
        for _ in 0..30 {
            let s = r
                .step(
                    Actuation {
                        accel: f64::NAN,
                        steer: 9.0,
                    },
                    0.1,
                    &[],
                )
                .state;
            assert!(s.is_finite());
            assert!(s.steer <= l.max_steer + 1e-12);
            assert!((s.steer - prev.steer).abs() <= l.max_steer_rate * 0.1 + 1e-12);
            assert_eq!(s.accel, 0.0);
            prev = s;
        }
        let bad = AgentBox {
            id: 1,
            pose: Pose2::new(f64::NAN, 0.0, 0.0),
            length: 4.0,
            width: 2.0,
        };
        let out = r.step(Actuation::default(), 0.1, &[bad]);
        assert!(out.state.is_finite() && out.contacts.is_empty());
        assert_eq!(r.num_agents(), 0);
        let s = r.state();
        assert_eq!(r.step(Actuation::default(), 0.0, &[]).state, s);
    }

    /// Against the kinematic bicycle on a low-speed arc, the deviation converges as the substep
    /// shrinks (to the dynamic model's own ≈ 0.29 m): successive halvings change it less and less.
    #[test]
    fn rapier_substep_convergence() {
        let mut errs = Vec::new();
        for hmax in [0.02, 0.01, 0.005, 0.001] {
            let start = VehicleState {
                pose: Pose2::new(1234.5, -987.6, 0.7),
                speed: 5.0,
                steer: 0.1,
                yaw_rate: 5.0 * 0.1f64.tan() / crate::data::types::EGO_WHEELBASE,
                ..Default::default()
            };
            let mut k = KinematicBicycle::new(Limits::default());
            let params = RapierParams {
                max_substep: hmax,
                ..Default::default()
            };
            let mut r = RapierDynamics::with_params(Limits::default(), params);
            k.reset(start);
            r.reset(start);
            for _ in 0..50 {
                let cmd = Actuation {
                    accel: 0.0,
                    steer: 0.1,
                };
                k.step(cmd, 0.1, &[]);
                r.step(cmd, 0.1, &[]);
            }
            errs.push(pose_err(&k.state(), &r.state()).0);
        }
        assert!(errs.iter().all(|e| *e < 0.5), "{errs:?}");
        let steps: Vec<f64> = errs.windows(2).map(|w| (w[1] - w[0]).abs()).collect();
        assert!(steps[0] > steps[2] && steps[2] < 0.005, "{errs:?}");
    }
}
