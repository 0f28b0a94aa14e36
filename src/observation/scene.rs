//! The scene-aware observation groups, and the sources that provide them.
//!
//! A planner chooses its input groups ([`InputSet`]): `ego` (its own history and status),
//! `route`, `agents` and `drivable`. All are expressed in the planner's frame and read
//! nothing after the decision time t, except what a source defines as given:
//!
//! - `route`: [`ROUTE_POINTS`] points every [`ROUTE_SPACING_M`] along the route, ahead of the
//!   ego's projection onto it (positions only, no timing). What the route *is* depends on the
//!   source, and it is privileged, as nuPlan's route and Waymax's SDC paths are:
//!   - nuScenes tables (no lane graph in the official tables): the log's own ego path over
//!     the whole scene — a perfect centre line of where the expert drove;
//!   - ScenarioNet: the lane centre lines the log's path runs along, chained in order;
//!   - highway-env: the centre line of the lane the expert occupies 3 s later (its current
//!     lane, or its target lane during a lane change).
//! - `agents`: the [`MAX_AGENTS`] nearest agents within [`AGENT_RADIUS_M`] (the classes that
//!   count for collisions), sorted by distance and padded: position, heading (cos, sin),
//!   velocity from causal differences (over the last 0.5 s), length, width and a valid flag.
//! - `drivable`: signed distances along [`N_RAYS`] evenly spaced rays (from the ego heading,
//!   counter-clockwise) to the road's boundary, capped at [`RAY_MAX_M`]: positive while the
//!   ego is on the road (distance to leaving it), negative off it (distance to re-entering).
//!   nuScenes: the drivable-area polygons; ScenarioNet: road edges where present, else the
//!   lane-width corridors; highway-env: its lane corridors.

use anyhow::{Result, bail};
use serde::{Deserialize, Serialize};

use super::Frame;
use super::history::PoseHistory;
use crate::data::types::{DrivingLog, LogSource, Pose2};
use crate::map::{DrivableArea, LaneMap, Route};
use crate::util::search::partition_slice_by_time;

/// [`route_privilege`] in a few words, for plot titles.
pub fn route_privilege_short(source: LogSource) -> &'static str {
    match source {
        LogSource::Nuscenes => "privileged route = logged path",
        LogSource::ScenarioNet => "privileged route = the expert's lanes",
        LogSource::HighwayEnv => "privileged route = the expert's lane",
    }
}

/// What the `route` input is on `source`, for the reports: it is privileged everywhere
/// (see the module docs), and on the nuScenes tables it is the very path the drift split is
/// measured against.
pub fn route_privilege(source: LogSource) -> &'static str {
    match source {
        LogSource::Nuscenes => {
            "route = the logged future ego path over the whole scene (privileged: it is also the reference d_lat is measured against)"
        }
        LogSource::ScenarioNet => {
            "route = the lane centre lines the logged path runs along, chained (privileged: the lanes the expert took)"
        }
        LogSource::HighwayEnv => {
            "route = the centre line of the lane the IDM/MOBIL expert occupies 3 s later (privileged: the expert's lane choice)"
        }
    }
}

/// Route points in the observation.
pub const ROUTE_POINTS: usize = 10;
/// Spacing of the route points, metres.
pub const ROUTE_SPACING_M: f64 = 4.0;
/// Agents in the observation.
pub const MAX_AGENTS: usize = 8;
/// Agents farther than this are not observed, metres.
pub const AGENT_RADIUS_M: f64 = 50.0;
/// Features per agent: x, y, cos, sin, vx, vy, length, width, valid.
pub const AGENT_FEATURES: usize = 9;
/// Rays of the `drivable` group.
pub const N_RAYS: usize = 16;
/// Ray length cap, metres.
pub const RAY_MAX_M: f64 = 30.0;
/// Span of an agent's causal velocity, µs.
pub const AGENT_VELOCITY_SPAN_US: i64 = 500_000;
/// How far ahead of t the highway-env route is chosen (the expert's lane then), µs.
pub const TARGET_LANE_AHEAD_US: i64 = 3_000_000;

/// An input group.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum InputGroup {
    Ego,
    Route,
    Agents,
    Drivable,
}

impl InputGroup {
    pub const ALL: [InputGroup; 4] = [
        InputGroup::Ego,
        InputGroup::Route,
        InputGroup::Agents,
        InputGroup::Drivable,
    ];
    pub fn name(self) -> &'static str {
        match self {
            InputGroup::Ego => "ego",
            InputGroup::Route => "route",
            InputGroup::Agents => "agents",
            InputGroup::Drivable => "drivable",
        }
    }
    /// Features of the group.
    pub fn n_features(self) -> usize {
        match self {
            InputGroup::Ego => super::N_FEATURES,
            InputGroup::Route => 2 * ROUTE_POINTS,
            InputGroup::Agents => AGENT_FEATURES * MAX_AGENTS,
            InputGroup::Drivable => N_RAYS,
        }
    }
    /// Names of the group's features, in order.
    pub fn feature_names(self) -> Vec<String> {
        match self {
            InputGroup::Ego => {
                let mut v: Vec<String> = (0..super::N_HIST)
                    .flat_map(|k| [format!("past{k}_x"), format!("past{k}_y")])
                    .collect();
                for n in [
                    "speed",
                    "accel",
                    "yaw_rate",
                    "heading_cos",
                    "heading_sin",
                    "cmd_left",
                    "cmd_forward",
                    "cmd_right",
                ] {
                    v.push(n.into());
                }
                v
            }
            InputGroup::Route => (0..ROUTE_POINTS)
                .flat_map(|k| [format!("route{k}_x"), format!("route{k}_y")])
                .collect(),
            InputGroup::Agents => (0..MAX_AGENTS)
                .flat_map(|k| {
                    [
                        "x", "y", "cos", "sin", "vx", "vy", "length", "width", "valid",
                    ]
                    .map(|f| format!("agent{k}_{f}"))
                })
                .collect(),
            InputGroup::Drivable => (0..N_RAYS).map(|k| format!("ray{k}")).collect(),
        }
    }
}

/// The input groups of a planner (a set; at least one group). Serialised as the sorted list
/// of group names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "Vec<InputGroup>", into = "Vec<InputGroup>")]
pub struct InputSet(u8);

impl InputGroup {
    fn bit(self) -> u8 {
        1 << (self as u8)
    }
}

impl TryFrom<Vec<InputGroup>> for InputSet {
    type Error = String;
    fn try_from(v: Vec<InputGroup>) -> std::result::Result<Self, String> {
        if v.is_empty() {
            return Err(
                "inputs is empty: give at least one of ego, route, agents, drivable".into(),
            );
        }
        Ok(InputSet(v.iter().fold(0, |m, g| m | g.bit())))
    }
}

impl From<InputSet> for Vec<InputGroup> {
    fn from(s: InputSet) -> Self {
        s.groups()
    }
}

impl Default for InputSet {
    fn default() -> Self {
        InputSet(InputGroup::Ego.bit())
    }
}

impl std::fmt::Display for InputSet {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.label())
    }
}

impl InputSet {
    /// Every group.
    pub fn all() -> Self {
        InputSet(InputGroup::ALL.iter().fold(0, |m, g| m | g.bit()))
    }
    /// The ego group only (the default).
    pub fn ego() -> Self {
        InputSet::default()
    }
    /// Every group of either set.
    pub fn union(self, other: InputSet) -> Self {
        InputSet(self.0 | other.0)
    }
    /// The groups, in feature order (ego, route, agents, drivable).
    pub fn groups(&self) -> Vec<InputGroup> {
        InputGroup::ALL
            .into_iter()
            .filter(|g| self.has(*g))
            .collect()
    }
    pub fn has(&self, g: InputGroup) -> bool {
        self.0 & g.bit() != 0
    }
    /// Whether only `ego` is chosen.
    pub fn is_ego_only(&self) -> bool {
        *self == InputSet::ego()
    }
    /// Features of all groups.
    pub fn n_features(&self) -> usize {
        self.groups().iter().map(|g| g.n_features()).sum()
    }
    /// The feature layout: every feature's name, in order.
    pub fn feature_names(&self) -> Vec<String> {
        self.groups()
            .iter()
            .flat_map(|g| g.feature_names())
            .collect()
    }
    /// The range of `g`'s features in the vector (`None` when `g` is not chosen).
    pub fn range_of(&self, g: InputGroup) -> Option<std::ops::Range<usize>> {
        let mut at = 0;
        for h in self.groups() {
            if h == g {
                return Some(at..at + h.n_features());
            }
            at += h.n_features();
        }
        None
    }
    /// `ego+route+…`.
    pub fn label(&self) -> String {
        self.groups()
            .iter()
            .map(|g| g.name())
            .collect::<Vec<_>>()
            .join("+")
    }
    /// Parse `ego,route` or `ego+route` or `all`.
    pub fn parse(s: &str) -> std::result::Result<Self, String> {
        if s.trim() == "all" {
            return Ok(InputSet::all());
        }
        let groups = s
            .split([',', '+'])
            .map(|g| {
                InputGroup::ALL
                    .into_iter()
                    .find(|x| x.name() == g.trim())
                    .ok_or_else(|| {
                        format!("unknown input group {g:?}: choose from ego, route, agents, drivable (or all)")
                    })
            })
            .collect::<std::result::Result<Vec<_>, _>>()?;
        InputSet::try_from(groups)
    }
}

/// The scene-aware groups of one observation, in the planner's frame. A group not chosen
/// (or not built) is `None`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SceneObs {
    /// [`ROUTE_POINTS`] route points ahead of the ego's projection.
    pub route: Option<[[f64; 2]; ROUTE_POINTS]>,
    /// Per agent slot: x, y, cos, sin, vx, vy, length, width, valid (0 for padding).
    pub agents: Option<[[f64; AGENT_FEATURES]; MAX_AGENTS]>,
    /// Signed distances along the [`N_RAYS`] rays.
    pub rays: Option<[f64; N_RAYS]>,
}

/// Direction (world frame) of ray `k` from an ego with heading `yaw`: counter-clockwise
/// from the heading, `2πk / N_RAYS` apart.
pub fn ray_direction(yaw: f64, k: usize) -> [f64; 2] {
    let (s, c) = (yaw + std::f64::consts::TAU * k as f64 / N_RAYS as f64).sin_cos();
    [c, s]
}

impl SceneObs {
    /// Build the chosen scene-aware groups of `inputs` at `t` for an ego at `origin`, in
    /// `frame`. `None` when `src` cannot provide a chosen group at `t`.
    pub fn build(
        inputs: InputSet,
        frame: Frame,
        t: i64,
        origin: &Pose2,
        src: &dyn SceneSource,
    ) -> Option<SceneObs> {
        let mut out = SceneObs::default();
        let placed = frame.placed(origin);
        if inputs.has(InputGroup::Route) {
            let route = src.route_at(t)?;
            let s0 = route.frenet(origin.xy()).s;
            let mut pts = [[0.0; 2]; ROUTE_POINTS];
            for (k, p) in pts.iter_mut().enumerate() {
                *p = placed.to_frame(route.point_at(s0 + ROUTE_SPACING_M * (k + 1) as f64));
            }
            out.route = Some(pts);
        }
        if inputs.has(InputGroup::Agents) {
            let mut near = Vec::with_capacity(MAX_AGENTS);
            if !src.nearest_agents(t, origin.xy(), AGENT_RADIUS_M, MAX_AGENTS, &mut near) {
                return None;
            }
            let mut slots = [[0.0; AGENT_FEATURES]; MAX_AGENTS];
            for (slot, a) in slots.iter_mut().zip(&near) {
                let p = placed.to_frame(a.pose.xy());
                let h = placed.heading_in(a.pose.yaw);
                let v = placed.vector_in(a.vel);
                *slot = [
                    p[0],
                    p[1],
                    h.cos(),
                    h.sin(),
                    v[0],
                    v[1],
                    a.length,
                    a.width,
                    1.0,
                ];
            }
            out.agents = Some(slots);
        }
        if inputs.has(InputGroup::Drivable) {
            let road = src.road()?;
            let mut rays = [0.0; N_RAYS];
            for (k, r) in rays.iter_mut().enumerate() {
                *r = road.ray(origin.xy(), ray_direction(origin.yaw, k), RAY_MAX_M);
            }
            out.rays = Some(rays);
        }
        Some(out)
    }

    /// The features of the chosen scene-aware groups, appended in [`InputSet`] order.
    /// `None` when a chosen group was not built.
    pub fn push_features(&self, inputs: InputSet, out: &mut Vec<f64>) -> Option<()> {
        if inputs.has(InputGroup::Route) {
            out.extend(self.route?.iter().flatten());
        }
        if inputs.has(InputGroup::Agents) {
            out.extend(self.agents?.iter().flatten());
        }
        if inputs.has(InputGroup::Drivable) {
            out.extend(self.rays?);
        }
        Some(())
    }

    /// Mirrored about the frame's x axis: y, sin and vy negate; ray k swaps with ray N − k.
    pub fn mirrored(&self) -> SceneObs {
        SceneObs {
            route: self.route.map(|r| r.map(|p| [p[0], -p[1]])),
            agents: self.agents.map(|a| {
                a.map(|mut f| {
                    f[1] = -f[1];
                    f[3] = -f[3];
                    f[5] = -f[5];
                    f
                })
            }),
            rays: self
                .rays
                .map(|r| std::array::from_fn(|k| r[(N_RAYS - k) % N_RAYS])),
        }
    }
}

/// An agent as the observation sees it at t, in the world frame.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct AgentState {
    pub pose: Pose2,
    /// World-frame velocity, m/s.
    pub vel: [f64; 2],
    pub length: f64,
    pub width: f64,
}

/// The road geometry rays are cast against.
#[derive(Clone, Copy)]
pub enum Road<'a> {
    Polygons(&'a DrivableArea),
    Lanes(&'a LaneMap),
}

impl Road<'_> {
    /// Signed distance along a ray (see the module docs).
    pub fn ray(&self, origin: [f64; 2], dir: [f64; 2], max: f64) -> f64 {
        match self {
            Road::Polygons(a) => a.ray_boundary(origin, dir, max),
            Road::Lanes(l) => l.ray_boundary(origin, dir, max),
        }
    }
}

/// What a source provides to the scene-aware groups.
pub trait SceneSource {
    /// The route at decision time `t` (see the module docs); `None`: the source has none.
    fn route_at(&self, t: i64) -> Option<&Route>;
    /// The agents known at `t` within `radius` of `at` (any order); `false` when the source
    /// has no agents at all.
    fn agents_near(&self, t: i64, at: [f64; 2], radius: f64, out: &mut Vec<AgentState>) -> bool;
    /// The `k` nearest of [`Self::agents_near`], nearest first, equal distances in its order
    /// (what [`nearest_by_scan`] gives, which is the default); `false` as there.
    fn nearest_agents(
        &self,
        t: i64,
        at: [f64; 2],
        radius: f64,
        k: usize,
        out: &mut Vec<AgentState>,
    ) -> bool {
        nearest_by_scan(self, t, at, radius, k, out)
    }
    /// The road; `None`: the source has no map.
    fn road(&self) -> Option<Road<'_>>;
    /// A short description for errors.
    fn describe(&self) -> String;
    /// Whether the source can provide `g` at all.
    fn provides(&self, g: InputGroup, t: i64) -> bool {
        match g {
            InputGroup::Ego => true,
            InputGroup::Route => self.route_at(t).is_some(),
            InputGroup::Agents => self.agents_near(t, [0.0, 0.0], 0.0, &mut Vec::new()),
            InputGroup::Drivable => self.road().is_some(),
        }
    }
    /// An error naming the first group of `inputs` this source cannot provide.
    fn check(&self, inputs: InputSet, t: i64) -> Result<()> {
        if let Some(g) = inputs.groups().iter().find(|g| !self.provides(**g, t)) {
            bail!(
                "the planner's inputs include `{}`, but {} does not provide it{}",
                g.name(),
                self.describe(),
                match g {
                    InputGroup::Drivable => " (no drivable-area map or lanes)",
                    InputGroup::Route => " (no route: no ego path or lanes)",
                    _ => "",
                }
            );
        }
        Ok(())
    }
}

/// A source with no scene: only `ego` observations can be built.
pub struct NoScene;

impl SceneSource for NoScene {
    fn route_at(&self, _: i64) -> Option<&Route> {
        None
    }
    fn agents_near(&self, _: i64, _: [f64; 2], _: f64, _: &mut Vec<AgentState>) -> bool {
        false
    }
    fn road(&self) -> Option<Road<'_>> {
        None
    }
    fn describe(&self) -> String {
        "this source".into()
    }
}

/// Time buckets of the agent indexes, µs.
const AGENT_BUCKET_US: i64 = 500_000;
/// Growth of every [`AgentIndex`] box, metres: far more than the rounding of the positions
/// the box was built from (~1e-12 m), so that a box-to-point distance is a strict lower bound.
const AGENT_BOUND_MARGIN_M: f64 = 1e-3;

/// Axis-aligned boxes with ids, stored column by column (ids ascending) so that the scans
/// over a bucket vectorise.
#[derive(Clone, Debug, Default)]
struct BoxColumns {
    id: Vec<u32>,
    lo: [Vec<f64>; 2],
    hi: [Vec<f64>; 2],
}

/// Boxes tested per bit mask in the scans.
const SCAN_CHUNK: usize = 64;

impl BoxColumns {
    fn len(&self) -> usize {
        self.id.len()
    }
    fn push(&mut self, id: u32, lo: [f64; 2], hi: [f64; 2]) {
        self.id.push(id);
        for k in 0..2 {
            self.lo[k].push(lo[k]);
            self.hi[k].push(hi[k]);
        }
    }
    /// Call `f(index)` for every box (ascending) where `keep(lo_x, lo_y, hi_x, hi_y)` holds;
    /// `keep` is evaluated for whole chunks into a bit mask first.
    #[inline]
    fn scan(&self, keep: impl Fn(f64, f64, f64, f64) -> bool, mut f: impl FnMut(usize)) {
        let n = self.id.len();
        let mut c0 = 0;
        while c0 < n {
            let c1 = (c0 + SCAN_CHUNK).min(n);
            let mut bits = 0u64;
            for i in c0..c1 {
                let k = keep(self.lo[0][i], self.lo[1][i], self.hi[0][i], self.hi[1][i]);
                bits |= u64::from(k) << (i - c0);
            }
            while bits != 0 {
                f(c0 + bits.trailing_zeros() as usize);
                bits &= bits - 1;
            }
            c0 = c1;
        }
    }
    /// Rows (ascending) of the boxes that meet the closed box `[min, max]`.
    fn meeting_rows(&self, min: [f64; 2], max: [f64; 2], out: &mut Vec<u32>) {
        self.scan(
            |lx, ly, hx, hy| box_meets([lx, ly], [hx, hy], min, max),
            |i| out.push(i as u32),
        );
    }
    /// Whether box `i` meets the closed box `[min, max]` (the test of [`Self::meeting_rows`]).
    #[inline]
    fn meets(&self, i: usize, min: [f64; 2], max: [f64; 2]) -> bool {
        let (lo, hi) = (
            [self.lo[0][i], self.lo[1][i]],
            [self.hi[0][i], self.hi[1][i]],
        );
        box_meets(lo, hi, min, max)
    }
    /// `(squared distance, id)` of the boxes within `r2` (squared) of `p`, ids ascending.
    fn within(&self, p: [f64; 2], r2: f64, out: &mut Vec<(f64, u32)>) {
        self.scan(
            |lx, ly, hx, hy| box_dist2([lx, ly], [hx, hy], p) <= r2,
            |i| {
                let (lo, hi) = (
                    [self.lo[0][i], self.lo[1][i]],
                    [self.hi[0][i], self.hi[1][i]],
                );
                out.push((box_dist2(lo, hi, p), self.id[i]))
            },
        );
    }
}

/// Whether the closed boxes `[lo, hi]` and `[min, max]` meet.
#[inline(always)]
fn box_meets(lo: [f64; 2], hi: [f64; 2], min: [f64; 2], max: [f64; 2]) -> bool {
    (lo[0] <= max[0]) & (hi[0] >= min[0]) & (lo[1] <= max[1]) & (hi[1] >= min[1])
}

/// The squared distance from `p` to the box `[lo, hi]` (0 inside).
#[inline(always)]
fn box_dist2(lo: [f64; 2], hi: [f64; 2], p: [f64; 2]) -> f64 {
    let dx = (lo[0] - p[0]).max(0.0).max(p[0] - hi[0]);
    let dy = (lo[1] - p[1]).max(0.0).max(p[1] - hi[1]);
    dx * dx + dy * dy
}

/// A time index of a log's agents (collision partners) for the observation: per 0.5 s
/// bucket, every agent that is known somewhere in it, with a box that holds its causal
/// position ([`agent_state`]'s pose) at every query time in the bucket; ids ascending.
///
/// Why the box holds: with `now = t`, [`causal_pose`](super::history::causal_pose) holds or
/// extrapolates the last annotation at or before `t`, an affine function of `t` between
/// consecutive "cuts" (annotation times, and the times where the gap limit starts to
/// apply). The box is built from the causal poses at both ends of every such piece inside
/// the bucket, grown by [`AGENT_BOUND_MARGIN_M`].
///
/// A query then tests only the agents whose box comes within the radius, and the nearest-k
/// query computes exact poses in order of box distance, stopping once a box is farther than
/// the k-th nearest pose: the same agents, in the same order, as a scan over every agent.
#[derive(Clone, Debug, Default)]
pub struct AgentIndex {
    t_first: i64,
    buckets: Vec<BoxColumns>,
}

impl AgentIndex {
    pub fn new(log: &DrivingLog) -> Self {
        let (t_first, t_last) = log.time_span();
        let n = ((t_last - t_first).max(0) / AGENT_BUCKET_US + 1) as usize;
        let mut buckets = vec![BoxColumns::default(); n];
        let gap = crate::data::types::MAX_INTERP_GAP_US;
        let mut cuts = Vec::new();
        for (id, a) in log.agents.iter().enumerate() {
            if !a.class.is_collision_partner() || a.poses.is_empty() {
                continue;
            }
            for (b, bucket) in buckets.iter_mut().enumerate() {
                let t = t_first + b as i64 * AGENT_BUCKET_US;
                let end = t + AGENT_BUCKET_US;
                // The annotations that can be the last one visible in the bucket, and the
                // ones that appear in it.
                let lo = a.poses.partition_point(|q| q.t_us < t - gap - 1);
                let hi = a.poses.partition_point(|q| q.t_us < end);
                cuts.clear();
                cuts.extend([t, end]);
                for q in &a.poses[lo.saturating_sub(1)..hi] {
                    for c in [q.t_us, q.t_us + gap + 1] {
                        if c > t && c < end {
                            cuts.push(c);
                        }
                    }
                }
                cuts.sort_unstable();
                cuts.dedup();
                let (mut mn, mut mx) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
                for w in cuts.windows(2) {
                    for tau in [w[0], w[1] - 1] {
                        if let Some(p) = a.pose_known_at(tau, tau) {
                            for (k, v) in [p.x, p.y].into_iter().enumerate() {
                                mn[k] = mn[k].min(v);
                                mx[k] = mx[k].max(v);
                            }
                        }
                    }
                }
                if mn[0] <= mx[0] && mn[1] <= mx[1] {
                    let m = AGENT_BOUND_MARGIN_M;
                    bucket.push(id as u32, [mn[0] - m, mn[1] - m], [mx[0] + m, mx[1] + m]);
                }
            }
        }
        AgentIndex { t_first, buckets }
    }

    /// The bucket of `t`; `None` outside the indexed span (the caller scans every agent).
    fn bucket(&self, t: i64) -> Option<&BoxColumns> {
        if t < self.t_first {
            return None;
        }
        let b = usize::try_from((t - self.t_first) / AGENT_BUCKET_US).ok()?;
        self.buckets.get(b)
    }
}

/// Where each collision partner's *interpolated* box ([`crate::data::types::AgentTrack::pose_at`])
/// can be within each 0.5 s bucket: per bucket, `(id, min, max)` with the box around every
/// annotation the interpolation can use there, grown by the agent's half diagonal, ids
/// ascending. A box the ego can overlap at `t` has its centre within the ego's reach plus that
/// half diagonal on each axis, so it lies in the grown box: culling with it before the exact
/// box tests changes no contact.
#[derive(Clone, Debug, Default)]
pub struct BoxIndex {
    /// Unique per built index: what a [`NearCache`] was filled from.
    id: u64,
    t_first: i64,
    t_last: i64,
    buckets: Vec<BoxColumns>,
}

/// Source of [`BoxIndex`] ids.
static NEXT_BOX_INDEX_ID: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(1);

impl BoxIndex {
    pub fn new(log: &DrivingLog) -> Self {
        let (t_first, t_last) = log.time_span();
        let n = ((t_last - t_first).max(0) / AGENT_BUCKET_US + 1) as usize;
        let mut buckets = vec![BoxColumns::default(); n];
        for (id, a) in log.agents.iter().enumerate() {
            if !a.class.is_collision_partner() || a.poses.is_empty() {
                continue;
            }
            let half = 0.5 * a.size[1].hypot(a.size[0]);
            for (b, bucket) in buckets.iter_mut().enumerate() {
                let t = t_first + b as i64 * AGENT_BUCKET_US;
                let end = t + AGENT_BUCKET_US;
                // `pose_at(q)`, q in [t, end), reads poses[i − 1] and poses[i] with
                // i = partition_point(< q): i within [partition_point(< t), partition_point(< end)].
                let lo = a.poses.partition_point(|p| p.t_us < t).saturating_sub(1);
                let hi = a
                    .poses
                    .partition_point(|p| p.t_us < end)
                    .min(a.poses.len() - 1);
                // `pose_at` is `None` outside the annotated span.
                if a.poses[a.poses.len() - 1].t_us < t || a.poses[0].t_us >= end {
                    continue;
                }
                let (mut mn, mut mx) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
                for p in &a.poses[lo..=hi] {
                    for (k, v) in [p.pose.x, p.pose.y].into_iter().enumerate() {
                        mn[k] = mn[k].min(v);
                        mx[k] = mx[k].max(v);
                    }
                }
                bucket.push(
                    id as u32,
                    [mn[0] - half, mn[1] - half],
                    [mx[0] + half, mx[1] + half],
                );
            }
        }
        BoxIndex {
            id: NEXT_BOX_INDEX_ID.fetch_add(1, std::sync::atomic::Ordering::Relaxed),
            t_first,
            t_last,
            buckets,
        }
    }

    /// Ids (ascending) of the partners whose box may reach into `[min, max]` at `t`; `None`
    /// when `t` is outside the log's span (the caller then tests every agent).
    ///
    /// `cache` keeps the boxes of the bucket that meet a box grown by
    /// [`NEAR_CACHE_MARGIN_M`] around an earlier query. A query inside that box, in the same
    /// bucket, tests only those (every box meeting the query meets the grown box), so a
    /// closed loop's consecutive steps scan a handful of boxes instead of the whole bucket.
    pub fn candidates(
        &self,
        t: i64,
        min: [f64; 2],
        max: [f64; 2],
        cache: &mut NearCache,
        out: &mut Vec<u32>,
    ) -> Option<()> {
        if t < self.t_first || t > self.t_last {
            return None;
        }
        let b = ((t - self.t_first) / AGENT_BUCKET_US) as usize;
        let bucket = self.buckets.get(b)?;
        let covered = cache.filled_by == (self.id, b)
            && cache.lo[0] <= min[0]
            && cache.lo[1] <= min[1]
            && cache.hi[0] >= max[0]
            && cache.hi[1] >= max[1];
        if !covered {
            let m = NEAR_CACHE_MARGIN_M;
            cache.filled_by = (self.id, b);
            cache.lo = [min[0] - m, min[1] - m];
            cache.hi = [max[0] + m, max[1] + m];
            cache.rows.clear();
            bucket.meeting_rows(cache.lo, cache.hi, &mut cache.rows);
        }
        // Every cached row's id written, the length advanced only past the kept ones: no
        // branch on the (data-dependent) test, the same ids in the same order.
        let n0 = out.len();
        out.resize(n0 + cache.rows.len(), 0);
        let mut n = n0;
        for &i in &cache.rows {
            out[n] = bucket.id[i as usize];
            n += usize::from(bucket.meets(i as usize, min, max));
        }
        out.truncate(n);
        Some(())
    }
}

/// How far [`BoxIndex::candidates`] grows the box it caches, metres: more than an ego at
/// 20 m/s travels between its first and last step in one 0.5 s bucket (0.4 s), so such an
/// ego fills the cache once per bucket. A faster one refills it more often, with the same
/// candidates. On mini_val a query then tests about 10 cached boxes, against 26 with a
/// 20 m margin, and the cache is still filled only at bucket changes.
pub const NEAR_CACHE_MARGIN_M: f64 = 8.0;

/// The cache of [`BoxIndex::candidates`] (one per closed loop; one filled from
/// another index or bucket is refilled).
#[derive(Clone, Debug, Default)]
pub struct NearCache {
    /// (index id, bucket) it was filled from; index ids start at 1, so the default is empty.
    filled_by: (u64, usize),
    lo: [f64; 2],
    hi: [f64; 2],
    /// Rows of the bucket's columns meeting `[lo, hi]`, ascending.
    rows: Vec<u32>,
}

/// The causal state of a track at `t`: its pose as known at `t`, its velocity over the last
/// [`AGENT_VELOCITY_SPAN_US`] (0 when it was not seen that long ago).
pub fn agent_state(track: &dyn PoseHistory, length: f64, width: f64, t: i64) -> Option<AgentState> {
    let p = track.pose_known_at(t, t)?;
    Some(agent_state_at(track, p, length, width, t))
}

/// [`agent_state`] of a track whose pose at `t` (`pose_known_at(t, t)`) is `p`.
fn agent_state_at(
    track: &dyn PoseHistory,
    p: Pose2,
    length: f64,
    width: f64,
    t: i64,
) -> AgentState {
    let dt = AGENT_VELOCITY_SPAN_US as f64 * 1e-6;
    let vel = track
        .pose_known_at(t - AGENT_VELOCITY_SPAN_US, t)
        .map_or([0.0, 0.0], |q| [(p.x - q.x) / dt, (p.y - q.y) / dt]);
    AgentState {
        pose: p,
        vel,
        length,
        width,
    }
}

/// Whether `p` is within `radius` of `at` by `hypot` (the observation's test), deciding
/// from the squared distance where that is certain (9 orders of magnitude away from
/// rounding) and calling `hypot` only in between.
#[inline]
fn within_radius(p: &Pose2, at: [f64; 2], radius: f64) -> bool {
    let (d2, r2) = (agent_d2(p, at), radius * radius);
    if d2 <= r2 * (1.0 - 1e-9) {
        return true;
    }
    if d2 > r2 * (1.0 + 1e-9) {
        return false;
    }
    (p.x - at[0]).hypot(p.y - at[1]) <= radius
}

/// The squared distance the observation sorts agents by.
#[inline]
fn agent_d2(p: &Pose2, at: [f64; 2]) -> f64 {
    (p.x - at[0]).powi(2) + (p.y - at[1]).powi(2)
}

/// The `k` nearest of the agents `src.agents_near` gives, nearest first (a stable sort by
/// squared distance: equal distances keep the source's order); `false` when the source has
/// no agents. The reference of every faster [`SceneSource::nearest_agents`].
pub fn nearest_by_scan<S: SceneSource + ?Sized>(
    src: &S,
    t: i64,
    at: [f64; 2],
    radius: f64,
    k: usize,
    out: &mut Vec<AgentState>,
) -> bool {
    let mut near = Vec::new();
    if !src.agents_near(t, at, radius, &mut near) {
        return false;
    }
    near.sort_by(|a, b| agent_d2(&a.pose, at).total_cmp(&agent_d2(&b.pose, at)));
    near.truncate(k);
    out.extend(near);
    true
}

/// How a log's route is defined (see the module docs).
#[derive(Clone, Debug)]
enum RouteKind {
    Static(Option<Route>),
    /// One route per lane; the one nearest the log's pose 3 s ahead is chosen.
    TargetLane(Vec<Route>),
}

/// The log's own ego path with the arc length of every ego sample: the reference the drift
/// split (cross-track d_lat, along-track d_lon) and the recovery expert measure against.
#[derive(Clone, Debug)]
pub struct LogPath {
    route: Route,
    times: Vec<i64>,
    s: Vec<f64>,
}

/// Extra arc length searched around the log's own position, beyond the distance to it, m.
const PATH_SEARCH_MARGIN_M: f64 = 5.0;

impl LogPath {
    /// `None` when the log's ego has fewer than two distinct positions.
    pub fn new(log: &DrivingLog) -> Option<LogPath> {
        let pts: Vec<[f64; 2]> = log.ego.iter().map(|e| e.pose.xy()).collect();
        let route = Route::new(&pts)?;
        // The same merging of coincident points as the route's arc length.
        let mut s = Vec::with_capacity(pts.len());
        let (mut acc, mut kept) = (0.0, pts[0]);
        for p in &pts {
            let l = (p[0] - kept[0]).hypot(p[1] - kept[1]);
            if l > 1e-6 {
                acc += l;
                kept = *p;
            }
            s.push(acc);
        }
        Some(LogPath {
            route,
            times: log.ego.iter().map(|e| e.t_us).collect(),
            s,
        })
    }
    pub fn route(&self) -> &Route {
        &self.route
    }
    /// The log's arc length at `t`, interpolated between its samples (clamped to its span).
    pub fn s_at(&self, t: i64) -> f64 {
        let i = partition_slice_by_time(&self.times, |&ti| ti, t, |ti| ti <= t);
        if i == 0 {
            return self.s[0];
        }
        if i == self.times.len() {
            return self.s[i - 1];
        }
        let (ta, tb) = (self.times[i - 1], self.times[i]);
        let u = (t - ta) as f64 / (tb - ta) as f64;
        self.s[i - 1] + (self.s[i] - self.s[i - 1]) * u
    }
    /// `p` in the path's Frenet frame, projected locally around the log's position at `t`
    /// (within the distance to it plus 5 m of arc length).
    pub fn frenet_near(&self, p: [f64; 2], t: i64) -> crate::map::Frenet {
        self.frenet_near_s(p, self.s_at(t))
    }
    /// [`Self::frenet_near`] around the log's arc length `s_log`.
    fn frenet_near_s(&self, p: [f64; 2], s_log: f64) -> crate::map::Frenet {
        let q = self.route.point_at(s_log);
        let w = (p[0] - q[0]).hypot(p[1] - q[1]) + PATH_SEARCH_MARGIN_M;
        self.route.frenet_within(p, s_log - w, s_log + w)
    }
    /// `[d_lat, d_lon]` of `p` at `t`: its signed cross-track offset from the path (left
    /// positive) and its along-track position minus the log's at `t`.
    pub fn drift(&self, p: [f64; 2], t: i64) -> [f64; 2] {
        let s_log = self.s_at(t);
        let f = self.frenet_near_s(p, s_log);
        [f.lateral, f.s - s_log]
    }
}

/// The scene of a driving log, with its indexes (build it once per log and share it; the
/// route, the log path and the agent index are built on first use).
pub struct LogScene<'a> {
    pub log: &'a DrivingLog,
    route: std::sync::OnceLock<RouteKind>,
    agents: std::sync::OnceLock<AgentIndex>,
    boxes: std::sync::OnceLock<BoxIndex>,
    path: std::sync::OnceLock<Option<LogPath>>,
}

/// Lanes farther than this from the ego path are not snapped to, metres.
const SNAP_MAX_M: f64 = 4.0;
/// Lanes whose direction differs from the ego heading by more than this are not snapped to.
const SNAP_MAX_ANGLE: f64 = std::f64::consts::FRAC_PI_4;
/// The ego path is snapped every this many metres.
const SNAP_SPACING_M: f64 = 1.0;

/// The lane centre lines `log` drives along, chained: the ego path (every metre) snapped onto
/// the nearest centre line running in its direction (within 4 m and 45°), then continued
/// along the last lane to its end. Poses with no such lane keep their own position. `None`
/// when no pose snaps to any lane.
fn chained_lanes(log: &DrivingLog, lanes: &LaneMap) -> Option<Route> {
    let lane_routes: Vec<Option<Route>> = lanes
        .lanes()
        .iter()
        .map(|l| Route::new(&l.centreline))
        .collect();
    let mut pts: Vec<[f64; 2]> = Vec::new();
    let mut last: Option<(usize, f64)> = None;
    let mut snapped_any = false;
    let mut prev: Option<[f64; 2]> = None;
    for e in &log.ego {
        let p = e.pose.xy();
        if prev.is_some_and(|q| (p[0] - q[0]).hypot(p[1] - q[1]) < SNAP_SPACING_M) {
            continue;
        }
        prev = Some(p);
        let r = SNAP_MAX_M;
        let mut best: Option<(f64, usize, f64, [f64; 2])> = None;
        for i in lanes.lane_indices_near([p[0] - r, p[1] - r], [p[0] + r, p[1] + r]) {
            let Some(route) = &lane_routes[i] else {
                continue;
            };
            let f = route.frenet(p);
            if f.s < -SNAP_MAX_M || f.s > route.length() + SNAP_MAX_M {
                continue;
            }
            let dyaw = crate::util::geometry::wrap_angle(route.heading_at(f.s) - e.pose.yaw);
            if f.lateral.abs() > SNAP_MAX_M || dyaw.abs() > SNAP_MAX_ANGLE {
                continue;
            }
            if best.is_none_or(|b| f.lateral.abs() < b.0) {
                best = Some((f.lateral.abs(), i, f.s, route.point_at(f.s)));
            }
        }
        match best {
            Some((_, i, s, q)) => {
                snapped_any = true;
                last = Some((i, s));
                pts.push(q);
            }
            None => pts.push(p),
        }
    }
    if !snapped_any {
        return None;
    }
    if let Some((i, s)) = last {
        let lane = &lanes.lanes()[i].centreline;
        let mut acc = 0.0;
        for w in lane.windows(2) {
            acc += (w[1][0] - w[0][0]).hypot(w[1][1] - w[0][1]);
            if acc > s + SNAP_SPACING_M {
                pts.push(w[1]);
            }
        }
    }
    Route::new(&pts)
}

impl<'a> LogScene<'a> {
    pub fn new(log: &'a DrivingLog) -> Self {
        LogScene {
            log,
            route: std::sync::OnceLock::new(),
            agents: std::sync::OnceLock::new(),
            boxes: std::sync::OnceLock::new(),
            path: std::sync::OnceLock::new(),
        }
    }

    /// The log's agent index of the observation ([`AgentIndex`]), built on first use.
    pub fn agent_index(&self) -> &AgentIndex {
        self.agents.get_or_init(|| AgentIndex::new(self.log))
    }

    /// Agent `id`'s pose as known at `t`, if it is within `radius` of `at`.
    fn pose_within(&self, id: usize, t: i64, at: [f64; 2], radius: f64) -> Option<Pose2> {
        let p = self.log.agents[id].pose_known_at(t, t)?;
        within_radius(&p, at, radius).then_some(p)
    }

    /// Agent `id`'s causal state at `t`, its pose there being `p`.
    fn state_of(&self, id: usize, p: Pose2, t: i64) -> AgentState {
        let a = &self.log.agents[id];
        agent_state_at(a, p, a.size[1], a.size[0], t)
    }

    /// The log's index of interpolated partner boxes ([`BoxIndex`]), built on first use.
    pub fn box_index(&self) -> &BoxIndex {
        self.boxes.get_or_init(|| BoxIndex::new(self.log))
    }

    /// The log's own ego path ([`LogPath`]); `None` for a log that does not move.
    pub fn path(&self) -> Option<&LogPath> {
        self.path.get_or_init(|| LogPath::new(self.log)).as_ref()
    }

    fn route_kind(&self) -> &RouteKind {
        self.route.get_or_init(|| route_kind(self.log))
    }
}

/// Log positions closer than this to the last kept one are dropped from the log-path route:
/// a standing ego's pose jitter (centimetres per pose, metres of arc length over a long stop)
/// must not turn the route into a random zig-zag whose extension points anywhere.
pub const ROUTE_PATH_SPACING_M: f64 = 0.5;

/// The route along the log's own path: its positions at least [`ROUTE_PATH_SPACING_M`]
/// apart (past its end the route continues straight along its last segment, i.e. along the
/// direction the ego last moved). A log that never moves that far gets the straight line
/// along its first heading.
pub fn log_path_route(log: &DrivingLog) -> Option<Route> {
    let mut pts: Vec<[f64; 2]> = Vec::new();
    for e in &log.ego {
        let p = e.pose.xy();
        if pts
            .last()
            .is_none_or(|q: &[f64; 2]| (p[0] - q[0]).hypot(p[1] - q[1]) >= ROUTE_PATH_SPACING_M)
        {
            pts.push(p);
        }
    }
    if pts.len() < 2 {
        let e = log.ego.first()?;
        let (sn, cs) = e.pose.yaw.sin_cos();
        let p = e.pose.xy();
        pts = vec![p, [p[0] + cs, p[1] + sn]];
    }
    Route::new(&pts)
}

/// The route definition of `log` (see the module docs).
fn route_kind(log: &DrivingLog) -> RouteKind {
    {
        match (log.source, &log.lanes) {
            (LogSource::ScenarioNet, Some(l)) if !l.is_empty() => {
                RouteKind::Static(chained_lanes(log, l).or_else(|| log_path_route(log)))
            }
            (LogSource::HighwayEnv, Some(l)) => RouteKind::TargetLane(
                l.lanes()
                    .iter()
                    .filter_map(|lane| Route::new(&lane.centreline))
                    .collect(),
            ),
            _ => RouteKind::Static(log_path_route(log)),
        }
    }
}

impl SceneSource for LogScene<'_> {
    fn route_at(&self, t: i64) -> Option<&Route> {
        match self.route_kind() {
            RouteKind::Static(r) => r.as_ref(),
            RouteKind::TargetLane(lanes) => {
                let p = self.log.pose_clamped(t + TARGET_LANE_AHEAD_US).xy();
                lanes.iter().min_by(|a, b| {
                    a.frenet(p)
                        .lateral
                        .abs()
                        .total_cmp(&b.frenet(p).lateral.abs())
                })
            }
        }
    }
    fn agents_near(&self, t: i64, at: [f64; 2], radius: f64, out: &mut Vec<AgentState>) -> bool {
        let log = self.log;
        // The distance test on the pose first: the velocity only for agents kept.
        let state = |id: usize| {
            let p = self.pose_within(id, t, at, radius)?;
            Some(self.state_of(id, p, t))
        };
        match self.agent_index().bucket(t) {
            Some(bucket) => {
                let mut cands = Vec::with_capacity(bucket.len());
                bucket.within(at, radius * radius, &mut cands);
                out.extend(cands.into_iter().filter_map(|(_, id)| state(id as usize)));
            }
            None => out.extend(
                (0..log.agents.len())
                    .filter(|&id| log.agents[id].class.is_collision_partner())
                    .filter_map(state),
            ),
        }
        true
    }
    fn nearest_agents(
        &self,
        t: i64,
        at: [f64; 2],
        radius: f64,
        k: usize,
        out: &mut Vec<AgentState>,
    ) -> bool {
        let Some(bucket) = self.agent_index().bucket(t) else {
            return nearest_by_scan(self, t, at, radius, k, out);
        };
        if k == 0 {
            return true;
        }
        let mut cands: Vec<(f64, u32)> = Vec::with_capacity(bucket.len());
        bucket.within(at, radius * radius, &mut cands);
        // The k best by (squared distance, id), ascending.
        let mut best: Vec<(f64, u32, Pose2)> = Vec::with_capacity(k + 1);
        let consider = |id: u32, best: &mut Vec<(f64, u32, Pose2)>| {
            let Some(p) = self.pose_within(id as usize, t, at, radius) else {
                return;
            };
            let d2 = agent_d2(&p, at);
            let key = |e: &(f64, u32, Pose2)| e.0.total_cmp(&d2).then(e.1.cmp(&id));
            let rank = best.partition_point(|e| key(e).is_lt());
            if rank < k {
                best.insert(rank, (d2, id, p));
                best.truncate(k);
            }
        };
        // The k nearest boxes first (no full sort); then only the boxes that come closer
        // than the k-th nearest pose found so far can hold a better one.
        let split = k.min(cands.len());
        if cands.len() > k {
            cands.select_nth_unstable_by(k, |a, b| a.0.total_cmp(&b.0));
        }
        for &(_, id) in &cands[..split] {
            consider(id, &mut best);
        }
        for &(lb2, id) in &cands[split..] {
            if best.len() < k || lb2 <= best[k - 1].0 {
                consider(id, &mut best);
            }
        }
        out.extend(
            best.into_iter()
                .map(|(_, id, p)| self.state_of(id as usize, p, t)),
        );
        true
    }
    fn road(&self) -> Option<Road<'_>> {
        if let Some(m) = &self.log.map {
            return Some(Road::Polygons(m));
        }
        self.log
            .lanes
            .as_deref()
            .filter(|l| !l.is_empty())
            .map(Road::Lanes)
    }
    fn describe(&self) -> String {
        format!("log {}", self.log.name)
    }
}
