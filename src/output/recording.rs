//! Rerun recordings of finished runs (`.rrd`, rerun 0.36).
//!
//! [`record_run`] writes the first episodes of a [`RunOutput`] into one recording, each in
//! its own subtree, so a run can be replayed step by step in the Rerun viewer
//! (`rerun FILE.rrd`) or checked headlessly (`rerun rrd verify FILE.rrd`).
//!
//! # Layout
//!
//! Episode roots ([`episode_root`]):
//!
//! * one planner row: `episodes/<scene>/<t0>`,
//! * several rows: `episodes/<planner>/<scene>/<t0>`,
//!
//! where `<t0>` is the start in seconds since the scene's first ego pose, one decimal, at
//! least two integer digits: `t05.0`, `t12.5` (starts are keyframes, about 0.5 s apart). Names
//! are kept to `[A-Za-z0-9_.-]` (anything else becomes `_`) so the paths print unescaped.
//!
//! The recording also holds `episodes` itself: a static `Transform3D` with scale
//! (1, −1, 1). Rerun's 2D views are y-down; the flip shows the map frame north-up (the
//! logged coordinates stay in the nuScenes map frame, metres; poses are box centres).
//!
//! Under each root ([`STATIC_ENTITIES`], [`TEMPORAL_ENTITIES`]):
//!
//! | entity | archetype | when |
//! |---|---|---|
//! | `attribution` | `TextDocument` | static: "nuScenes, Motional, CC BY-NC-SA 4.0", scene, t0 |
//! | `map/drivable_area` | `LineStrips2D` | static: drivable-area boundary edges within the episode's bounding box + 30 m (only with a map) |
//! | `log/path` | `LineStrips2D` | static: the expert (log) path over the episode horizon |
//! | `log/box` | `LineStrips2D` | every step: the expert's box at that time |
//! | `ego/box` | `LineStrips2D` | every step: the simulated ego's box |
//! | `ego/trail` | `LineStrips2D` | every step: the simulated path so far |
//! | `plan/closed_loop` | `LineStrips2D` | every replan (2 Hz): the closed-loop plan from the simulated pose |
//! | `plan/open_loop` | `LineStrips2D` | every replan: the open-loop plan from the log's state (only when the run has one) |
//! | `obs/route` | `Points2D` | every replan: the 10 route points the planner saw (only when it reads `route`) |
//! | `obs/agents` | `LineStrips2D` | every replan: the boxes of the agent slots the planner saw, valid slots only (only when it reads `agents`) |
//! | `obs/agent_velocities` | `Arrows2D` | every replan: those agents' observed velocities, arrows over 1 s (only when it reads `agents`) |
//! | `obs/rays` | `LineStrips2D` | every replan: the 16 drivable-area rays, from the ego to their signed distance's end (capped at 30 m; red where negative, i.e. off the road) (only when it reads `drivable`) |
//! | `agents` | `LineStrips2D` | every 5th step (2 Hz, the annotation rate) and every step in or just after a collision: log agents (vehicles, pedestrians, cyclists) within 60 m of the simulated ego |
//! | `metrics/d` | `Scalars` | every step: distance simulated ↔ log, m |
//! | `metrics/heading_error` | `Scalars` | every step: \|simulated − log yaw\|, rad |
//! | `metrics/speed` | `Scalars` | every step: simulated speed, m/s |
//! | `metrics/accel` | `Scalars` | every step: applied acceleration, m/s² |
//! | `metrics/steer` | `Scalars` | every step: applied steering angle, rad |
//! | `metrics/collision` | `Scalars` | every step: 1 while the ego box overlaps an agent box, else 0 |
//! | `metrics/offroad` | `Scalars` | every step: 1 while off the drivable area, else 0 (only with a map) |
//!
//! Boxes are closed `LineStrips2D` rectangles (rerun's `Boxes2D` cannot rotate); the ego and
//! expert boxes carry a tick from the centre to the front edge. Agents in collision with the
//! ego at that step are drawn in [`COLOR_AGENT_IN_COLLISION`].
//!
//! Timelines: `sim_time` (a duration, seconds since the episode's t0) and `step` (the
//! simulation step index, 10 Hz); every episode starts at 0 on both. Static data has no
//! time. The recording carries a blueprint with one tab per episode: the bird's-eye 2D view
//! next to a time-series view of `metrics/*`.
//!
//! Colours are fixed ([`COLOR_EXPERT_LOG`], [`COLOR_SIM_EGO`], [`COLOR_CLOSED_LOOP`],
//! [`COLOR_OPEN_LOOP`], [`COLOR_AGENTS`], [`COLOR_AGENT_IN_COLLISION`],
//! [`COLOR_DRIVABLE_AREA`], [`COLOR_OBS_ROUTE`], [`COLOR_OBS_AGENTS`], [`COLOR_OBS_RAY`],
//! [`COLOR_OBS_RAY_OFFROAD`]; RGBA).
//!
//! The `obs/*` entities are what the planner's observation held at that replan (its scene
//! groups, see [`crate::observation::scene`]), converted from the planner's frame back to the
//! map frame with the observation's frame and origin. A group the planner does not read is
//! not logged at all; non-finite values are left out.
//!
//! # Size
//!
//! Every chunk costs about 2 KiB of schema and footer manifest (one chunk per entity and
//! episode, plus five blueprint chunks per episode), and `agents` dominates the data, hence
//! its 2 Hz rate: an 8 s episode takes about 120 KiB. The 12-episode recording of the
//! `expert-replay` scenario (mini_val, 8 s) is 1.48 MB.
//!
//! # Checking a file headlessly
//!
//! `rerun rrd verify FILE.rrd` (exit status 0: valid) and `rerun rrd stats FILE.rrd`, whose
//! "Num chunks per entity" section lists one entity per line as `/<path>: <n>`, e.g.
//! `/episodes/scene-0103/t02.0/ego/box: 1` (blueprint entities `/container/…`, `/view/…`
//! are listed there too). [`expected_entity_paths`] gives the paths to expect.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

use rerun::blueprint::{Blueprint, Horizontal, Spatial2DView, Tabs, TimePanel, TimeSeriesView};
use rerun::{
    Arrows2D, LineStrips2D, Points2D, RecordingStream, RecordingStreamBuilder, Scalars,
    TextDocument, TimeColumn, Transform3D,
};

use crate::data::types::{
    DrivingLog, EGO_LENGTH, EGO_WIDTH, NUSCENES_ATTRIBUTION, Pose2, US_PER_S, wrap_angle,
};
use crate::observation::scene::{N_RAYS, ray_direction};
use crate::observation::{InputGroup, Observation};
use crate::output::report::RunOutput;
use crate::sim::trace::{EpisodeTrace, StepRecord};
use crate::util::geometry::Obb;
use crate::util::io::{commit_temp, temp_for};

/// Expert log (path and box), RGBA: green `#2CA02C`.
pub const COLOR_EXPERT_LOG: [u8; 4] = [44, 160, 44, 255];
/// Simulated ego (box and trail), RGBA: blue `#1F77B4`.
pub const COLOR_SIM_EGO: [u8; 4] = [31, 119, 180, 255];
/// Closed-loop prediction (the plan from the simulated state), RGBA: orange `#FF7F0E`.
pub const COLOR_CLOSED_LOOP: [u8; 4] = [255, 127, 14, 255];
/// Open-loop prediction (the plan from the log's state), RGBA: purple `#9467BD`.
pub const COLOR_OPEN_LOOP: [u8; 4] = [148, 103, 189, 255];
/// Log agents, RGBA: grey-brown `#8C564B`.
pub const COLOR_AGENTS: [u8; 4] = [140, 86, 75, 255];
/// A log agent the ego box overlaps at that step, RGBA: red `#D62728`.
pub const COLOR_AGENT_IN_COLLISION: [u8; 4] = [214, 39, 40, 255];
/// Drivable-area boundary, RGBA: light grey `#B4B4B4`.
pub const COLOR_DRIVABLE_AREA: [u8; 4] = [180, 180, 180, 255];

/// The route points the planner saw, RGBA: cyan `#17BECF`.
pub const COLOR_OBS_ROUTE: [u8; 4] = [23, 190, 207, 255];
/// The agent boxes (and velocity arrows) the planner saw, RGBA: yellow `#FFD700`.
pub const COLOR_OBS_AGENTS: [u8; 4] = [255, 215, 0, 255];
/// A drivable-area ray with a positive distance (on the road), RGBA: olive `#BCBD22`, 60 %.
pub const COLOR_OBS_RAY: [u8; 4] = [188, 189, 34, 153];
/// A drivable-area ray with a negative distance (off the road), RGBA: red `#D62728`, 60 %.
pub const COLOR_OBS_RAY_OFFROAD: [u8; 4] = [214, 39, 40, 153];
/// Velocity arrows show the distance covered in this long, seconds.
pub const VELOCITY_ARROW_S: f64 = 1.0;

/// Margin around an episode's bounding box within which map edges are drawn, metres.
pub const MAP_MARGIN_M: f64 = 30.0;
/// Log agents are drawn within this distance of the simulated ego, metres.
pub const AGENT_RADIUS_M: f64 = 60.0;
/// `agents` is refreshed every this many simulation steps (5: 2 Hz, nuScenes' annotation
/// rate), and at every step in or right after a collision.
pub const AGENT_UPDATE_STEPS: usize = 5;
/// The first bytes of every `.rrd` file rerun 0.36 writes (`re_log_encoding::RRD_FOURCC`).
pub const RRD_MAGIC: [u8; 4] = *b"RRF2";
/// The stream footer of a finished `.rrd` file: these 8 bytes start the last 12.
pub const RRD_STREAM_FOOTER_TAG: [u8; 8] = *b"RRF2FOOT";
/// Entity (at the top) holding the static y-flip for the 2D views.
pub const EPISODES_ENTITY: &str = "episodes";
/// Duration timeline: seconds since the episode's t0.
pub const TIMELINE_SIM_TIME: &str = "sim_time";
/// Sequence timeline: simulation step index (10 Hz).
pub const TIMELINE_STEP: &str = "step";

/// Entities (relative to an episode root) logged once, statically. `map/drivable_area` only
/// when the scene's map is loaded.
pub const STATIC_ENTITIES: [&str; 3] = ["attribution", "map/drivable_area", "log/path"];
/// Entities (relative to an episode root) on the `sim_time` and `step` timelines.
/// `plan/open_loop` only when the run has open-loop plans, `metrics/offroad` only with a map.
/// `obs/*` only for the groups the planner reads (route; agents and their velocities; drivable).
pub const TEMPORAL_ENTITIES: [&str; 17] = [
    "log/box",
    "ego/box",
    "ego/trail",
    "plan/closed_loop",
    "plan/open_loop",
    "obs/route",
    "obs/agents",
    "obs/agent_velocities",
    "obs/rays",
    "agents",
    "metrics/d",
    "metrics/heading_error",
    "metrics/speed",
    "metrics/accel",
    "metrics/steer",
    "metrics/collision",
    "metrics/offroad",
];

/// Recording options.
#[derive(Clone, Debug, PartialEq)]
pub struct RecordOptions {
    /// Episodes per recording at most (≥ 1), spread over the planner rows round-robin.
    pub max_episodes: usize,
}

/// Episodes per recording by default (keeps checked-in artifacts under 2 MB).
pub const DEFAULT_MAX_EPISODES: usize = 12;

impl Default for RecordOptions {
    fn default() -> Self {
        RecordOptions {
            max_episodes: DEFAULT_MAX_EPISODES,
        }
    }
}

/// The episodes a recording holds, as `(row, index into out.traces[row])`: round-robin over
/// the rows (episode 0 of every row, then episode 1, …) until `max_episodes`, then sorted by
/// row and index. Rows with fewer episodes leave their share to the others.
pub fn selected_episodes(out: &RunOutput, opts: &RecordOptions) -> Vec<(usize, usize)> {
    let mut sel = Vec::new();
    let longest = out.traces.iter().map(Vec::len).max().unwrap_or(0);
    'outer: for k in 0..longest {
        for (r, row) in out.traces.iter().enumerate() {
            if sel.len() >= opts.max_episodes {
                break 'outer;
            }
            if k < row.len() {
                sel.push((r, k));
            }
        }
    }
    sel.sort_unstable();
    sel
}

/// `[A-Za-z0-9_.-]` only (anything else → `_`), never empty.
fn sanitize(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '_' | '-' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect();
    if s.is_empty() { "_".into() } else { s }
}

/// Row names as used in paths: sanitised, made unique (`name`, `name-2`, …).
fn row_names(out: &RunOutput) -> Vec<String> {
    let mut names: Vec<String> = Vec::new();
    for r in 0..out.traces.len() {
        let base = sanitize(
            out.report
                .planners
                .get(r)
                .map_or(&format!("planner{r}"), |p| &p.name),
        );
        let mut name = base.clone();
        let mut k = 2;
        while names.contains(&name) {
            name = format!("{base}-{k}");
            k += 1;
        }
        names.push(name);
    }
    names
}

/// `t05.0`: seconds since the scene's first ego pose.
fn t0_label(log: &DrivingLog, t0_us: i64, mirrored: bool) -> String {
    let first = log.ego.first().map_or(t0_us, |e| e.t_us);
    let side = if mirrored { "-mirrored" } else { "" };
    format!("t{:04.1}{side}", (t0_us - first) as f64 / US_PER_S)
}

/// The log episode `index` of row `row` is drawn against: its own (highway-env), else its
/// scene's.
fn log_of(out: &RunOutput, row: usize, index: usize) -> Result<&DrivingLog> {
    let tr = &out.traces[row][index];
    if let Some(log) = out.episode_logs.get(row).and_then(|r| r.get(index)) {
        return Ok(log);
    }
    out.logs
        .iter()
        .find(|l| l.name == tr.scene)
        .with_context(|| format!("the run output has no log for scene {}", tr.scene))
}

/// The root entity path of episode `index` of planner row `row`.
pub fn episode_root(out: &RunOutput, row: usize, index: usize) -> Result<String> {
    let tr = out
        .traces
        .get(row)
        .and_then(|t| t.get(index))
        .with_context(|| format!("no episode {index} in planner row {row}"))?;
    let log = log_of(out, row, index)?;
    let tail = format!(
        "{}/{}",
        sanitize(&tr.scene),
        t0_label(log, tr.t0_us, tr.mirrored)
    );
    Ok(if out.traces.len() > 1 {
        format!("episodes/{}/{tail}", row_names(out)[row])
    } else {
        format!("episodes/{tail}")
    })
}

/// Every entity path [`record_run`] writes for `out` and `opts` (without a leading `/`), in
/// recording order: [`EPISODES_ENTITY`], then per episode [`STATIC_ENTITIES`] and
/// [`TEMPORAL_ENTITIES`] under its root, less those the episode has no data for (no map:
/// no `map/drivable_area` nor `metrics/offroad`; no open-loop plans: no `plan/open_loop`;
/// `obs/*` only for the scene groups the planner's observations hold).
pub fn expected_entity_paths(out: &RunOutput, opts: &RecordOptions) -> Result<Vec<String>> {
    let mut paths = vec![EPISODES_ENTITY.to_string()];
    for (r, i) in selected_episodes(out, opts) {
        let root = episode_root(out, r, i)?;
        let tr = &out.traces[r][i];
        let has_map = log_of(out, r, i)?.map.is_some();
        for e in STATIC_ENTITIES.iter().chain(TEMPORAL_ENTITIES.iter()) {
            let skip = match *e {
                "map/drivable_area" => !has_map,
                "plan/open_loop" => !tr.replans.iter().any(|p| !p.open_loop.is_empty()),
                "metrics/offroad" => tr.steps.iter().all(|s| s.offroad.is_none()),
                "obs/route" => !reads(tr, InputGroup::Route),
                "obs/agents" | "obs/agent_velocities" => !reads(tr, InputGroup::Agents),
                "obs/rays" => !reads(tr, InputGroup::Drivable),
                _ => false,
            };
            if !skip {
                paths.push(format!("{root}/{e}"));
            }
        }
    }
    Ok(paths)
}

/// Whether some replan of `tr` holds an observation with group `g` built (what the `obs/*`
/// entities draw).
fn reads(tr: &EpisodeTrace, g: InputGroup) -> bool {
    tr.replans
        .iter()
        .filter_map(|p| p.obs.as_ref())
        .any(|o| obs_has(o, g))
}

fn obs_has(o: &Observation, g: InputGroup) -> bool {
    o.inputs.has(g)
        && match g {
            InputGroup::Ego => true,
            InputGroup::Route => o.scene.route.is_some(),
            InputGroup::Agents => o.scene.agents.is_some(),
            InputGroup::Drivable => o.scene.rays.is_some(),
        }
}

/// Check the framing of a finished `.rrd` file: it starts with [`RRD_MAGIC`] and ends with
/// the stream footer ([`RRD_STREAM_FOOTER_TAG`]), i.e. it was written to the end. Returns its
/// size in bytes. (A cheap check; `rerun rrd verify` decodes everything.)
pub fn check_rrd_file(path: &Path) -> Result<u64> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f =
        std::fs::File::open(path).with_context(|| format!("cannot read {}", path.display()))?;
    let len = f
        .metadata()
        .with_context(|| format!("cannot read {}", path.display()))?
        .len();
    if len < 16 {
        bail!("{} is not an RRD file: only {len} bytes", path.display());
    }
    let mut head = [0u8; 4];
    f.read_exact(&mut head)
        .with_context(|| format!("cannot read {}", path.display()))?;
    if head != RRD_MAGIC {
        bail!(
            "{} is not an RRD file: it starts with {head:?}, not {:?}",
            path.display(),
            RRD_MAGIC
        );
    }
    let mut tail = [0u8; 12];
    f.seek(SeekFrom::End(-12))
        .and_then(|_| f.read_exact(&mut tail))
        .with_context(|| format!("cannot read {}", path.display()))?;
    if tail[..8] != RRD_STREAM_FOOTER_TAG {
        bail!(
            "{} is truncated: no RRD stream footer at its end",
            path.display()
        );
    }
    Ok(len)
}

/// Removes the temporary file unless committed.
struct TempGuard {
    path: PathBuf,
    armed: bool,
}

impl Drop for TempGuard {
    fn drop(&mut self) {
        if self.armed {
            let _ = std::fs::remove_file(&self.path);
        }
    }
}

/// Record a finished run into an `.rrd` file at `path`, atomically: the recording streams
/// into [`crate::util::io::temp_for`]`(path)`, is flushed and finished (footer written), then
/// renamed onto `path` by [`crate::util::io::commit_temp`]. On any error nothing is left at `path`
/// (an older file there is untouched) and the temporary file is removed. Returns the number
/// of episodes recorded ([`selected_episodes`]).
pub fn record_run(
    path: &Path,
    app_id: &str,
    out: &RunOutput,
    opts: &RecordOptions,
) -> Result<usize> {
    let ctx = || format!("cannot record to {}", path.display());
    if opts.max_episodes == 0 {
        bail!(
            "cannot record to {}: max_episodes is 0, nothing to record",
            path.display()
        );
    }
    let selected = selected_episodes(out, opts);
    if selected.is_empty() {
        bail!(
            "cannot record to {}: the run has no episodes",
            path.display()
        );
    }
    let roots: Vec<String> = selected
        .iter()
        .map(|&(r, i)| episode_root(out, r, i))
        .collect::<Result<_>>()
        .with_context(ctx)?;
    let tmp = temp_for(path).with_context(ctx)?;
    let mut guard = TempGuard {
        path: tmp.clone(),
        armed: true,
    };
    let name = format!("{} — {}", out.report.scenario, NUSCENES_ATTRIBUTION);
    let app = rerun::ApplicationId::try_new(app_id).map_err(|e| {
        anyhow::anyhow!(
            "cannot record to {}: invalid application id {app_id:?}: {e}",
            path.display()
        )
    })?;
    let rec = RecordingStreamBuilder::new(app)
        .enabled(true)
        .recording_name(name)
        .with_blueprint(blueprint(&roots))
        .save(&tmp)
        .map_err(anyhow::Error::from)
        .with_context(ctx)?;
    rec.set_log_time_enabled(false);
    rec.set_log_tick_enabled(false);
    let logged = (|| -> Result<()> {
        rec.log_static(
            EPISODES_ENTITY,
            &Transform3D::from_scale([1.0f32, -1.0, 1.0]),
        )?;
        for (&(r, i), root) in selected.iter().zip(&roots) {
            let tr = &out.traces[r][i];
            record_episode(&rec, root, tr, log_of(out, r, i)?)
                .with_context(|| format!("recording episode {root}"))?;
        }
        // No explicit flush: rerun's `FileSink::flush_blocking` waits for ever when its writer
        // thread dies (e.g. on a full disk) after the flush was queued. Dropping the stream
        // below flushes all the same, and only joins the threads.
        Ok(())
    })();
    // Dropping the last handle finishes the file (the footer is written by the writer thread).
    drop(rec);
    logged.with_context(ctx)?;
    // A writer that failed (it only logs why) leaves a file without its footer.
    check_rrd_file(&tmp)
        .with_context(|| {
            format!(
                "the recording's writer thread could not finish {} (is the disk full?)",
                tmp.display()
            )
        })
        .with_context(ctx)?;
    commit_temp(&tmp, path).with_context(ctx)?;
    guard.armed = false;
    Ok(selected.len())
}

/// One tab per episode: the bird's-eye 2D view (origin `/`, so that the y-flip at
/// [`EPISODES_ENTITY`] applies) next to a time-series view of the episode's metrics.
fn blueprint(roots: &[String]) -> Blueprint {
    let tabs = roots.iter().map(|root| {
        let label = root
            .strip_prefix("episodes/")
            .unwrap_or(root)
            .replace('/', " ");
        Horizontal::new([
            Spatial2DView::new(label.clone())
                .with_origin("/")
                .with_contents([format!("+ /{root}/**")])
                .into(),
            TimeSeriesView::new(format!("{label} metrics"))
                .with_origin(format!("{root}/metrics"))
                .into(),
        ])
        .with_column_shares([2.0, 1.0])
        .with_name(label)
        .into()
    });
    Blueprint::new(Tabs::new(tabs.collect::<Vec<_>>()))
        .with_time_panel(TimePanel::new().with_timeline(TIMELINE_SIM_TIME))
}

fn f32x2(p: [f64; 2]) -> [f32; 2] {
    [p[0] as f32, p[1] as f32]
}

/// Closed rectangle of a box, plus a tick from the centre to the middle of the front edge.
fn box_strips(pose: &Pose2, length: f64, width: f64, tick: bool) -> Vec<Vec<[f32; 2]>> {
    let c = Obb::from_pose(pose, length, width).corners();
    let mut out = vec![vec![
        f32x2(c[0]),
        f32x2(c[1]),
        f32x2(c[2]),
        f32x2(c[3]),
        f32x2(c[0]),
    ]];
    if tick {
        let front = [0.5 * (c[0][0] + c[3][0]), 0.5 * (c[0][1] + c[3][1])];
        out.push(vec![f32x2(pose.xy()), f32x2(front)]);
    }
    out
}

/// Join consecutive segments that share an end point into polylines.
fn chain_segments(segs: &[[[f64; 2]; 2]]) -> Vec<Vec<[f32; 2]>> {
    let mut strips: Vec<Vec<[f32; 2]>> = Vec::new();
    let mut last: Option<[f64; 2]> = None;
    for &[a, b] in segs {
        match (last, strips.last_mut()) {
            (Some(l), Some(s)) if l == a => s.push(f32x2(b)),
            _ => strips.push(vec![f32x2(a), f32x2(b)]),
        }
        last = Some(b);
    }
    strips
}

fn rgba(c: [u8; 4]) -> rerun::Color {
    rerun::Color::from_unmultiplied_rgba(c[0], c[1], c[2], c[3])
}

fn strips(
    strips: Vec<Vec<[f32; 2]>>,
    color: [u8; 4],
    radius_ui: f32,
    draw_order: f32,
) -> LineStrips2D {
    LineStrips2D::new(strips)
        .with_colors([rgba(color)])
        .with_radii([rerun::Radius::new_ui_points(radius_ui)])
        .with_draw_order(draw_order)
}

/// The box `(min, max)` around everything an episode draws (simulated and log poses, plans).
fn episode_bounds(tr: &EpisodeTrace) -> ([f64; 2], [f64; 2]) {
    let (mut min, mut max) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    let mut grow = |p: [f64; 2]| {
        for k in 0..2 {
            if p[k].is_finite() {
                min[k] = min[k].min(p[k]);
                max[k] = max[k].max(p[k]);
            }
        }
    };
    for s in &tr.steps {
        grow(s.sim.pose.xy());
        grow(s.log.xy());
    }
    for p in &tr.replans {
        p.closed_loop
            .iter()
            .chain(&p.open_loop)
            .for_each(|&q| grow(q));
    }
    (min, max)
}

/// Static map geometry near the episode: drivable-area edges, or lane lines for sources
/// without a drivable-area polygon.
fn record_map(
    rec: &RecordingStream,
    root: &str,
    log: &DrivingLog,
    bounds: ([f64; 2], [f64; 2]),
) -> Result<()> {
    let (min, max) = bounds;
    if let Some(map) = &log.map {
        let lo = [min[0] - MAP_MARGIN_M, min[1] - MAP_MARGIN_M];
        let hi = [max[0] + MAP_MARGIN_M, max[1] + MAP_MARGIN_M];
        let edges = map.edges_near(lo, hi);
        rec.log_static(
            format!("{root}/map/drivable_area"),
            &strips(chain_segments(&edges), COLOR_DRIVABLE_AREA, 0.75, 0.0),
        )?;
    }
    if let (None, Some(lanes)) = (&log.map, &log.lanes) {
        // Sources without a drivable-area polygon (ScenarioNet, highway-env): lane lines.
        let lo = [min[0] - MAP_MARGIN_M, min[1] - MAP_MARGIN_M];
        let hi = [max[0] + MAP_MARGIN_M, max[1] + MAP_MARGIN_M];
        let lines: Vec<Vec<[f32; 2]>> = lanes
            .lines_near(lo, hi)
            .iter()
            .map(|l| l.iter().map(|&q| f32x2(q)).collect())
            .collect();
        if !lines.is_empty() {
            rec.log_static(
                format!("{root}/map/lanes"),
                &strips(lines, COLOR_DRIVABLE_AREA, 0.5, 0.0),
            )?;
        }
    }
    Ok(())
}

/// The agents near the ego at step `s` (collision partners within 60 m), those in collision
/// highlighted.
fn record_agents(
    rec: &RecordingStream,
    root: &str,
    log: &DrivingLog,
    s: &StepRecord,
) -> Result<()> {
    let mut boxes: Vec<Vec<[f32; 2]>> = Vec::new();
    let mut hits: Vec<bool> = Vec::new();
    for (id, a) in log
        .agents
        .iter()
        .enumerate()
        .filter(|(_, a)| a.class.is_collision_partner())
    {
        let Some(pose) = a.pose_at(s.t_us) else {
            continue;
        };
        if (pose.x - s.sim.pose.x).hypot(pose.y - s.sim.pose.y) > AGENT_RADIUS_M {
            continue;
        }
        boxes.extend(box_strips(&pose, a.size[1], a.size[0], false));
        hits.push(s.collided_with.contains(&id));
    }
    // One colour for all boxes, unless some agent is in collision at this step.
    let colors: Vec<rerun::Color> = if hits.iter().any(|&h| h) {
        hits.iter()
            .map(|&h| {
                rgba(if h {
                    COLOR_AGENT_IN_COLLISION
                } else {
                    COLOR_AGENTS
                })
            })
            .collect()
    } else {
        vec![rgba(COLOR_AGENTS)]
    };
    rec.log(
        format!("{root}/agents"),
        &LineStrips2D::new(boxes)
            .with_colors(colors)
            .with_radii([rerun::Radius::new_ui_points(1.0)])
            .with_draw_order(2.5),
    )?;
    Ok(())
}

fn finite2(p: [f64; 2]) -> bool {
    p[0].is_finite() && p[1].is_finite()
}

/// The observation's route points, in the world frame (non-finite ones left out).
fn obs_route_world(obs: &Observation) -> Option<Vec<[f64; 2]>> {
    if !obs_has(obs, InputGroup::Route) {
        return None;
    }
    let route = obs.scene.route?;
    Some(
        route
            .iter()
            .map(|&p| obs.to_world(p))
            .filter(|&p| finite2(p))
            .collect(),
    )
}

/// The valid agent slots of the observation, in the world frame: `(pose, length, width,
/// velocity)` (slots with a non-finite value left out).
fn obs_agents_world(obs: &Observation) -> Option<Vec<(Pose2, f64, f64, [f64; 2])>> {
    if !obs_has(obs, InputGroup::Agents) {
        return None;
    }
    let slots = obs.scene.agents?;
    Some(
        slots
            .iter()
            .filter(|f| f[8] > 0.5 && f.iter().all(|v| v.is_finite()))
            .map(|f| {
                // The frame maps points affinely, so directions come back as differences.
                let c = obs.to_world([f[0], f[1]]);
                let ahead = obs.to_world([f[0] + f[2], f[1] + f[3]]);
                let tip = obs.to_world([f[0] + f[4], f[1] + f[5]]);
                let yaw = (ahead[1] - c[1]).atan2(ahead[0] - c[0]);
                (
                    Pose2::new(c[0], c[1], yaw),
                    f[6],
                    f[7],
                    [tip[0] - c[0], tip[1] - c[1]],
                )
            })
            .collect(),
    )
}

/// The observation's rays in the world frame: `(end point, distance)`, from the ego along
/// ray k's direction by |distance| (rays are cast in the world frame from the ego's pose).
fn obs_rays_world(obs: &Observation) -> Option<Vec<([f64; 2], f64)>> {
    if !obs_has(obs, InputGroup::Drivable) {
        return None;
    }
    let rays = obs.scene.rays?;
    let o = obs.origin;
    Some(
        (0..N_RAYS)
            .filter(|&k| rays[k].is_finite())
            .map(|k| {
                let d = ray_direction(o.yaw, k);
                let r = rays[k].abs();
                ([o.x + r * d[0], o.y + r * d[1]], rays[k])
            })
            .collect(),
    )
}

/// What the planner saw at one replan: its route points, agent boxes (with velocity arrows)
/// and drivable-area rays, in the world frame; nothing for groups it does not read.
fn record_obs(rec: &RecordingStream, root: &str, obs: &Observation) -> Result<()> {
    if let Some(route) = obs_route_world(obs) {
        rec.log(
            format!("{root}/obs/route"),
            &Points2D::new(route.into_iter().map(f32x2))
                .with_colors([rgba(COLOR_OBS_ROUTE)])
                .with_radii([rerun::Radius::new_ui_points(3.0)])
                .with_draw_order(3.2),
        )?;
    }
    if let Some(agents) = obs_agents_world(obs) {
        let boxes: Vec<Vec<[f32; 2]>> = agents
            .iter()
            .flat_map(|(pose, l, w, _)| box_strips(pose, *l, *w, true))
            .collect();
        rec.log(
            format!("{root}/obs/agents"),
            &strips(boxes, COLOR_OBS_AGENTS, 2.0, 2.6),
        )?;
        rec.log(
            format!("{root}/obs/agent_velocities"),
            &Arrows2D::from_vectors(
                agents
                    .iter()
                    .map(|a| f32x2([a.3[0] * VELOCITY_ARROW_S, a.3[1] * VELOCITY_ARROW_S])),
            )
            .with_origins(agents.iter().map(|a| f32x2(a.0.xy())))
            .with_colors([rgba(COLOR_OBS_AGENTS)])
            .with_radii([rerun::Radius::new_ui_points(1.5)])
            .with_draw_order(2.7),
        )?;
    }
    if let Some(rays) = obs_rays_world(obs) {
        let from = f32x2(obs.origin.xy());
        rec.log(
            format!("{root}/obs/rays"),
            &LineStrips2D::new(rays.iter().map(|&(end, _)| vec![from, f32x2(end)]))
                .with_colors(rays.iter().map(|&(_, d)| {
                    rgba(if d < 0.0 {
                        COLOR_OBS_RAY_OFFROAD
                    } else {
                        COLOR_OBS_RAY
                    })
                }))
                .with_radii([rerun::Radius::new_ui_points(0.75)])
                .with_draw_order(1.5),
        )?;
    }
    Ok(())
}

/// Per-step scalars, one column per metric (see the module docs for units).
fn record_scalars(
    rec: &RecordingStream,
    root: &str,
    steps: &[StepRecord],
    secs: &[f64],
) -> Result<()> {
    let flag = |b: bool| f64::from(u8::from(b));
    let mut series: Vec<(&str, Vec<f64>)> = vec![
        (
            "d",
            steps
                .iter()
                .map(|s| (s.sim.pose.x - s.log.x).hypot(s.sim.pose.y - s.log.y))
                .collect(),
        ),
        (
            "heading_error",
            steps
                .iter()
                .map(|s| wrap_angle(s.sim.pose.yaw - s.log.yaw).abs())
                .collect(),
        ),
        ("speed", steps.iter().map(|s| s.sim.speed).collect()),
        ("accel", steps.iter().map(|s| s.applied.accel).collect()),
        ("steer", steps.iter().map(|s| s.applied.steer).collect()),
        (
            "collision",
            steps.iter().map(|s| flag(s.collision)).collect(),
        ),
    ];
    if steps.iter().any(|s| s.offroad.is_some()) {
        series.push((
            "offroad",
            steps
                .iter()
                .map(|s| flag(s.offroad == Some(true)))
                .collect(),
        ));
    }
    for (name, values) in series {
        rec.send_columns(
            format!("{root}/metrics/{name}"),
            [
                TimeColumn::new_sequence(TIMELINE_STEP, 0..steps.len() as i64),
                TimeColumn::new_duration_secs(TIMELINE_SIM_TIME, secs.iter().copied()),
            ],
            Scalars::new(values).columns_of_unit_batches()?,
        )?;
    }
    Ok(())
}

fn record_episode(
    rec: &RecordingStream,
    root: &str,
    tr: &EpisodeTrace,
    log: &DrivingLog,
) -> Result<()> {
    let steps = &tr.steps;
    if steps.is_empty() {
        bail!("the episode has no steps");
    }
    // Static: attribution, map, expert path.
    rec.log_static(
        format!("{root}/attribution"),
        &TextDocument::new(format!(
            "{NUSCENES_ATTRIBUTION}\n\nscene {} ({}), t0 = {} µs, {} steps of 0.1 s",
            tr.scene,
            log.location,
            tr.t0_us,
            steps.len() - 1
        )),
    )?;
    record_map(rec, root, log, episode_bounds(tr))?;
    let log_path: Vec<[f32; 2]> = steps.iter().map(|s| f32x2(s.log.xy())).collect();
    rec.log_static(
        format!("{root}/log/path"),
        &strips(vec![log_path], COLOR_EXPERT_LOG, 1.5, 1.0),
    )?;

    // Per step.
    let secs: Vec<f64> = steps
        .iter()
        .map(|s| (s.t_us - tr.t0_us) as f64 / US_PER_S)
        .collect();
    let has_ol = tr.replans.iter().any(|p| !p.open_loop.is_empty());
    let mut replans = tr.replans.iter().peekable();
    let mut trail: Vec<[f32; 2]> = Vec::with_capacity(steps.len());
    for (i, s) in steps.iter().enumerate() {
        rec.set_time_sequence(TIMELINE_STEP, i as i64);
        rec.set_duration_secs(TIMELINE_SIM_TIME, secs[i]);
        rec.log(
            format!("{root}/log/box"),
            &strips(
                box_strips(&s.log, EGO_LENGTH, EGO_WIDTH, true),
                COLOR_EXPERT_LOG,
                1.0,
                2.0,
            ),
        )?;
        rec.log(
            format!("{root}/ego/box"),
            &strips(
                box_strips(&s.sim.pose, EGO_LENGTH, EGO_WIDTH, true),
                COLOR_SIM_EGO,
                1.5,
                5.0,
            ),
        )?;
        trail.push(f32x2(s.sim.pose.xy()));
        rec.log(
            format!("{root}/ego/trail"),
            &strips(vec![trail.clone()], COLOR_SIM_EGO, 1.5, 4.0),
        )?;
        while let Some(p) = replans.next_if(|p| p.t_us <= s.t_us) {
            rec.log(
                format!("{root}/plan/closed_loop"),
                &strips(
                    vec![p.closed_loop.iter().map(|&q| f32x2(q)).collect()],
                    COLOR_CLOSED_LOOP,
                    1.5,
                    3.5,
                ),
            )?;
            if has_ol {
                rec.log(
                    format!("{root}/plan/open_loop"),
                    &strips(
                        vec![p.open_loop.iter().map(|&q| f32x2(q)).collect()],
                        COLOR_OPEN_LOOP,
                        1.5,
                        3.0,
                    ),
                )?;
            }
            if let Some(obs) = &p.obs {
                record_obs(rec, root, obs)?;
            }
        }
        // Agents at 2 Hz, and at every step in (or just after) a collision.
        let after_collision = i > 0 && steps[i - 1].collision;
        if i % AGENT_UPDATE_STEPS != 0 && !s.collision && !after_collision {
            continue;
        }
        record_agents(rec, root, log, s)?;
    }
    record_scalars(rec, root, steps, &secs)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_sanitised() {
        assert_eq!(sanitize("scene-0103"), "scene-0103");
        assert_eq!(sanitize("a b/c"), "a_b_c");
        assert_eq!(sanitize(""), "_");
    }

    #[test]
    fn segments_chain_into_polylines() {
        let segs = [
            [[0.0, 0.0], [1.0, 0.0]],
            [[1.0, 0.0], [1.0, 1.0]],
            [[5.0, 5.0], [6.0, 5.0]],
        ];
        let s = chain_segments(&segs);
        assert_eq!(s.len(), 2);
        assert_eq!(s[0], vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]]);
        assert_eq!(s[1].len(), 2);
    }

    /// An observation in the ego frame of an ego at (10, 5) heading +y (yaw 90°).
    fn ego_frame_obs(inputs: crate::observation::InputSet) -> Observation {
        use crate::observation::scene::{AGENT_FEATURES, MAX_AGENTS, ROUTE_POINTS};
        use crate::observation::{Command, Frame, PlannerInput, SceneObs};
        let mut route = [[0.0; 2]; ROUTE_POINTS];
        for (k, p) in route.iter_mut().enumerate() {
            *p = [4.0 * (k + 1) as f64, 1.5];
        }
        let mut agents = [[0.0; AGENT_FEATURES]; MAX_AGENTS];
        // 10 m ahead, heading as the ego, 2 m/s forward, 4.5 × 1.8 m; slot 1 padding.
        agents[0] = [10.0, 0.0, 1.0, 0.0, 2.0, 0.0, 4.5, 1.8, 1.0];
        let mut rays = [5.0; N_RAYS];
        rays[0] = 3.0;
        rays[4] = -2.0;
        rays[8] = f64::NAN;
        Observation {
            t_us: 0,
            origin: Pose2::new(10.0, 5.0, std::f64::consts::FRAC_PI_2),
            frame: Frame::Ego,
            inputs,
            input: PlannerInput {
                past: [[0.0; 2]; 4],
                speed: 0.0,
                accel: 0.0,
                yaw_rate: 0.0,
                heading: 0.0,
                command: Command::Forward,
            },
            scene: SceneObs {
                route: inputs.has(InputGroup::Route).then_some(route),
                agents: inputs.has(InputGroup::Agents).then_some(agents),
                rays: inputs.has(InputGroup::Drivable).then_some(rays),
            },
        }
    }

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9
    }

    #[test]
    fn obs_groups_come_back_to_the_world_frame() {
        let obs = ego_frame_obs(crate::observation::InputSet::all());
        // Route point k at 4(k+1) m ahead, 1.5 m left: ahead is +y, left is −x.
        let route = obs_route_world(&obs).unwrap();
        assert_eq!(route.len(), 10);
        assert!(close(route[0], [8.5, 9.0]), "{:?}", route[0]);
        assert!(close(route[9], [8.5, 45.0]), "{:?}", route[9]);
        // The one valid agent: 10 m ahead → (10, 15), heading +y, 2 m/s along +y.
        let agents = obs_agents_world(&obs).unwrap();
        assert_eq!(agents.len(), 1, "padding slots are not drawn");
        let (pose, l, w, v) = agents[0];
        assert!(close(pose.xy(), [10.0, 15.0]), "{pose:?}");
        assert!((pose.yaw - std::f64::consts::FRAC_PI_2).abs() < 1e-9);
        assert_eq!((l, w), (4.5, 1.8));
        assert!(close(v, [0.0, 2.0]), "{v:?}");
        // Ray 0 along the heading (+y) 3 m; ray 4 a quarter turn left (−x), −2 m (off the
        // road: drawn 2 m long); ray 8 (NaN) left out.
        let rays = obs_rays_world(&obs).unwrap();
        assert_eq!(rays.len(), 15);
        assert!(close(rays[0].0, [10.0, 8.0]), "{:?}", rays[0]);
        assert!(
            close(rays[4].0, [8.0, 5.0]) && rays[4].1 == -2.0,
            "{:?}",
            rays[4]
        );
    }

    #[test]
    fn groups_the_planner_does_not_read_are_not_drawn() {
        let obs = ego_frame_obs(crate::observation::InputSet::ego());
        assert!(obs_route_world(&obs).is_none());
        assert!(obs_agents_world(&obs).is_none());
        assert!(obs_rays_world(&obs).is_none());
        let obs = ego_frame_obs(crate::observation::InputSet::parse("ego,route").unwrap());
        assert!(obs_route_world(&obs).is_some());
        assert!(obs_agents_world(&obs).is_none() && obs_rays_world(&obs).is_none());
    }

    #[test]
    fn box_is_closed_and_centred() {
        let b = box_strips(
            &Pose2::new(10.0, 5.0, std::f64::consts::FRAC_PI_2),
            4.0,
            2.0,
            true,
        );
        assert_eq!(b.len(), 2);
        assert_eq!(b[0].first(), b[0].last());
        let cx: f32 = b[0][..4].iter().map(|p| p[0]).sum::<f32>() / 4.0;
        let cy: f32 = b[0][..4].iter().map(|p| p[1]).sum::<f32>() / 4.0;
        assert!((cx - 10.0).abs() < 1e-4 && (cy - 5.0).abs() < 1e-4);
        // Heading tick points along +y (yaw 90°), to the front edge 2 m ahead.
        assert!((b[1][1][1] - 7.0).abs() < 1e-4 && (b[1][1][0] - 10.0).abs() < 1e-4);
    }
}
