//! Loader for ScenarioNet scenarios (the unified format of MetaDrive and ScenarioNet, which
//! converts nuScenes, Waymo, nuPlan, Argoverse 2 and Lyft) into the same [`DrivingLog`] the
//! nuScenes loader produces.
//!
//! Scenario files are Python pickles of numpy arrays, so they are read by the embedded
//! interpreter through `python/sim_eval_scenarionet.py`, which returns plain lists and dicts
//! (it needs numpy in the venv; see [`crate::util::python`]). Everything else happens here.
//!
//! # What a scenario becomes
//!
//! * `name`: the scenario `id` (e.g. `scene-0103`); `token`: `metadata.scenario_token` when
//!   present (the nuScenes scene token), else the id; `location`: `metadata.map`.
//! * Times: step `i` is at `round((ts[i] − ts[e0]) · 10⁶)` µs, where `ts` is `metadata.ts`
//!   (else `i · metadata.sample_rate`) and `e0` is the ego's first valid step. So the ego
//!   starts at `t = 0` and the times keep the file's own spacing (0.1 s for nuScenes and
//!   Waymo, but nothing assumes it). There is no absolute time in a ScenarioNet file; where
//!   the nuScenes tables have real, slightly irregular keyframe times (scenes 0103 and 0916 of
//!   the mini split) the two loaders therefore differ in time by a few tens of ms, while
//!   poses and keyframe indices agree exactly.
//! * `ego`: the `metadata.sdc_id` track at every valid step, with speed, acceleration and yaw
//!   rate from [`derive_ego_states`].
//! * `keyframes`: the ego samples at 0.5 s spacing from the first one (for each `k`, the
//!   sample nearest to `k · 0.5 s`, when it is within half a step of it). For nuScenes-derived
//!   scenarios these are exactly the 2 Hz annotated samples, steps 0, 5, 10, … .
//! * `agents`: every other track with at least one valid step, poses only at valid steps (an
//!   invalid step is "absent"; [`crate::data::types::AgentTrack::pose_at`] interpolates only
//!   across gaps up to 1.1 s). `category` is the nuScenes category of `metadata.type` when it
//!   is one (dotted, e.g. `vehicle.car`), classed by [`AgentClass::from_nuscenes_category`];
//!   otherwise the ScenarioNet `type`, with `VEHICLE`, `PEDESTRIAN` and `CYCLIST` mapped to
//!   their classes and everything else (cones, barriers, …) to [`AgentClass::Other`]. `size`
//!   is `[width, length, height]` at the first valid step.
//! * `lanes`: the `LANE_*` centre lines and the `ROAD_LINE_*` / `ROAD_EDGE_*` / `BOUNDARY*`
//!   lines of `map_features` as a [`LaneMap`] (its off-road rule: farther than half a lane
//!   width + 0.3 m from every lane centre line, width 3.6 m unless the feature has one);
//!   `None` when there are no lanes. `map` (drivable area) is always `None`.
//! * Lane widths: ScenarioNet stores a lane's `width` in one of several layouts, all read:
//!   `(N, 2)` (its Waymo conversion) holds, per centre-line point, the distances to the left
//!   and to the right boundary, so the full width there is left + right (a side stored as 0
//!   has no boundary found and mirrors the other side, as ScenarioNet's converter itself
//!   fills it; a point with both 0 has no width); `(N,)` or `(N, 1)` is one full width per
//!   point; a scalar is the full width; no `width` means none. The lane's width is the median
//!   of its per-point full widths (the [`LaneMap`] keeps one per lane); a negative or
//!   non-finite entry is an error naming the feature.
//! * Attribution: `metadata.dataset` names the source (ScenarioNet writes `nuscenes`,
//!   `waymo`, `nuplan`, `av2`, …) and [`attribution_for_dataset`] gives its licence line,
//!   kept in [`ScenarioNetLog::attribution`]. A name it does not know (or a missing one) is
//!   not an error for loading: the attribution is then the explicit line
//!   `unknown dataset "<name>" (licence unknown: check it before sharing outputs)`, with a
//!   warning on stderr, so nothing silently claims to be nuScenes while converted data from
//!   other sources still loads; [`attribution_for_dataset`] itself is strict (an error), for
//!   callers that must refuse such data.
//!
//! ScenarioNet's nuScenes conversion swaps the ego's `length` and `width`; an ego whose length
//! is smaller than its width is swapped back, with one warning per file on stderr. The fixed
//! size is in [`ScenarioNetLog::ego_size`] (the simulator uses
//! [`crate::data::types::EGO_LENGTH`] / [`crate::data::types::EGO_WIDTH`]).
//!
//! # Input
//!
//! A single scenario file, or a folder: with ScenarioNet's `dataset_summary.pkl` the files it
//! lists (under the sub-folders of `dataset_mapping.pkl`), else every `*.pkl` in the folder.
//! Errors name the file: a missing path, a pickle that is not a ScenarioNet scenario, a
//! missing `sdc_id`, state arrays of mismatched lengths, non-finite values at valid steps,
//! positions (of tracks, lanes and lines) outside ±10⁷ m, times more than 2⁶¹ µs from the
//! ego's first step, lane widths of an unknown layout or with negative or non-finite
//! entries, and a venv without numpy (with the install command).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, anyhow, bail};
use pyo3::prelude::*;

use crate::data::types::{
    AgentClass, AgentPose, AgentTrack, DrivingLog, NUSCENES_ATTRIBUTION, Pose2, derive_ego_states,
};
use crate::map::lanes::{Lane, LaneMap, RoadLine};
use crate::util::python::{PythonEnv, import};

/// Environment variable the tests (and, if wired, the CLI) read for the ScenarioNet folder.
pub const SCENARIONET_ENV: &str = "SCENARIONET_PATH";
/// The Python bridge module (in `python/`).
pub const PY_MODULE: &str = "sim_eval_scenarionet";
/// Keyframe spacing, µs (nuScenes samples are at 2 Hz).
pub const KEYFRAME_SPACING_US: i64 = 500_000;
/// Largest accepted |coordinate| of a track position or map point, metres.
pub const MAX_ABS_COORDINATE_M: f64 = crate::map::MAX_ABS_COORDINATE_M;
/// Largest accepted |time − time of the ego's first step|, µs (2⁶¹, so differences of two
/// times cannot overflow an `i64`).
pub const MAX_ABS_TIME_US: i64 = 1 << 61;

/// The licence line of the data set that ScenarioNet's `metadata.dataset` names
/// (case-insensitive): `nuscenes`, `waymo`, `nuplan`, `av2` (or `argoverse2`), `lyft` (or
/// `l5`). Any other name, or an empty one, is an error that names it.
pub fn attribution_for_dataset(name: &str) -> Result<String> {
    let line = match name.trim().to_ascii_lowercase().as_str() {
        "nuscenes" => NUSCENES_ATTRIBUTION,
        "waymo" => {
            "Waymo Open Dataset, Waymo LLC, Waymo Dataset License Agreement for Non-Commercial Use"
        }
        "nuplan" => "nuPlan, Motional, CC BY-NC-SA 4.0",
        "av2" | "argoverse2" => "Argoverse 2, Argo AI, CC BY-NC-SA 4.0",
        "lyft" | "l5" => "Lyft Level 5, Lyft, CC BY-NC-SA 4.0",
        "" => bail!(
            "no dataset name (ScenarioNet metadata.dataset is missing or empty): the source of \
             the data and its licence are unknown"
        ),
        _ => bail!(
            "unknown dataset {name:?} in ScenarioNet metadata.dataset (known: nuscenes, waymo, \
             nuplan, av2, lyft): its licence is unknown"
        ),
    };
    Ok(line.to_owned())
}

/// The attribution line of a scenario whose dataset [`attribution_for_dataset`] does not know.
fn unknown_dataset_attribution(name: &str) -> String {
    format!("unknown dataset {name:?} (licence unknown: check it before sharing outputs)")
}

/// A loaded scenario with what the [`DrivingLog`] has no field for.
#[derive(Clone, Debug)]
pub struct ScenarioNetLog {
    pub log: DrivingLog,
    /// The scenario file.
    pub file: PathBuf,
    /// `metadata.dataset`, e.g. `nuscenes`, `waymo` (empty when absent).
    pub dataset: String,
    /// The licence line of `dataset` ([`attribution_for_dataset`]), or the explicit
    /// "unknown dataset … (licence unknown: check it before sharing outputs)" line.
    pub attribution: String,
    /// Median step of the scenario's times, seconds.
    pub step_s: f64,
    /// The ego box `[width, length, height]`, metres, after the length/width fix.
    pub ego_size: [f64; 3],
    /// Whether the file had the ego's length and width swapped (and they were fixed).
    pub ego_size_swapped: bool,
}

// ---------------------------------------------------------------------------------------------
// What the Python side returns (plain values; see python/sim_eval_scenarionet.py).

#[derive(FromPyObject, Debug, Clone)]
#[pyo3(from_item_all)]
struct RawScenario {
    id: String,
    token: String,
    location: String,
    dataset: String,
    ts: Vec<f64>,
    sample_rate: Option<f64>,
    sdc_id: String,
    tracks: Vec<RawTrack>,
    lanes: Vec<RawLane>,
    road_lines: Vec<RawLine>,
}

#[derive(FromPyObject, Debug, Clone)]
#[pyo3(from_item_all)]
struct RawTrack {
    id: String,
    #[pyo3(item("type"))]
    kind: String,
    category: Option<String>,
    /// Valid steps, ascending.
    steps: Vec<usize>,
    x: Vec<f64>,
    y: Vec<f64>,
    heading: Vec<f64>,
    /// `[width, length, height]` at the first valid step.
    size: [f64; 3],
}

#[derive(FromPyObject, Debug, Clone)]
#[pyo3(from_item_all)]
struct RawLane {
    id: String,
    #[pyo3(item("type"))]
    kind: String,
    polyline: Vec<[f64; 2]>,
    /// Full widths: one per point (`(N,)` / `(N, 1)`), or one for the lane (a scalar).
    width: Option<Vec<f64>>,
    /// Distances to the left and right boundary per point (`(N, 2)`).
    width_lr: Option<Vec<[f64; 2]>>,
}

#[derive(FromPyObject, Debug, Clone)]
#[pyo3(from_item_all)]
struct RawLine {
    id: String,
    #[pyo3(item("type"))]
    kind: String,
    polyline: Vec<[f64; 2]>,
}

// ---------------------------------------------------------------------------------------------
// Loading.

/// Load ScenarioNet scenarios from `path` (one scenario file, or a dataset folder) as driving
/// logs, sorted by name. See the module docs for the mapping and the errors.
pub fn load_scenarionet(path: &Path, py_env: &PythonEnv) -> Result<Vec<DrivingLog>> {
    Ok(load_scenarionet_detailed(path, py_env)?
        .into_iter()
        .map(|s| s.log)
        .collect())
}

/// [`load_scenarionet`] with per-scenario details (file, dataset, step, ego size).
pub fn load_scenarionet_detailed(path: &Path, py_env: &PythonEnv) -> Result<Vec<ScenarioNetLog>> {
    if !path.exists() {
        bail!(
            "ScenarioNet path {} does not exist (expected a scenario .pkl file or a folder of them)",
            path.display()
        );
    }
    let raws: Vec<(PathBuf, RawScenario)> = Python::attach(|py| -> Result<_> {
        let module = import(py, py_env, PY_MODULE)?;
        let files: Vec<PathBuf> = if path.is_dir() {
            let list = module
                .call_method1("scenario_files", (path.to_string_lossy().into_owned(),))
                .map_err(|e| {
                    anyhow!(
                        "cannot list the ScenarioNet scenarios in {}: {e}",
                        path.display()
                    )
                })?;
            let names: Vec<String> = list.extract().map_err(|e| {
                anyhow!("{PY_MODULE}.scenario_files returned an unexpected value: {e}")
            })?;
            if names.is_empty() {
                bail!(
                    "no ScenarioNet scenario files (*.pkl, or a dataset_summary.pkl) in {}",
                    path.display()
                );
            }
            names.into_iter().map(PathBuf::from).collect()
        } else {
            vec![path.to_path_buf()]
        };
        let mut out = Vec::with_capacity(files.len());
        for f in files {
            let obj = module
                .call_method1("load_scenario", (f.to_string_lossy().into_owned(),))
                .map_err(|e| anyhow!("cannot read ScenarioNet scenario {}: {e}", f.display()))?;
            let raw: RawScenario = obj.extract().map_err(|e| {
                anyhow!(
                    "cannot read ScenarioNet scenario {}: unexpected value from {PY_MODULE}: {e}",
                    f.display()
                )
            })?;
            out.push((f, raw));
        }
        Ok(out)
    })?;

    let mut logs = Vec::with_capacity(raws.len());
    let mut seen: HashMap<String, PathBuf> = HashMap::new();
    for (file, raw) in raws {
        let s = build(raw, &file)
            .with_context(|| format!("in ScenarioNet scenario {}", file.display()))?;
        if attribution_for_dataset(&s.dataset).is_err() {
            eprintln!(
                "warning: {}: metadata.dataset {:?} is not a known dataset; its outputs are \
                 attributed as \"{}\"",
                file.display(),
                s.dataset,
                s.attribution
            );
        }
        if s.ego_size_swapped {
            eprintln!(
                "warning: {}: the ego track's length ({:.3} m) is smaller than its width ({:.3} m); \
                 swapped them (a known quirk of ScenarioNet's nuScenes conversion)",
                file.display(),
                s.ego_size[0],
                s.ego_size[1]
            );
        }
        if let Some(prev) = seen.insert(s.log.name.clone(), file.clone()) {
            bail!(
                "two ScenarioNet scenarios are named {:?}: {} and {}",
                s.log.name,
                prev.display(),
                file.display()
            );
        }
        logs.push(s);
    }
    logs.sort_by(|a, b| a.log.name.cmp(&b.log.name));
    Ok(logs)
}

/// Agent class of a ScenarioNet object type (used when there is no nuScenes category).
pub fn class_of_scenarionet_type(kind: &str) -> AgentClass {
    match kind {
        "VEHICLE" => AgentClass::Vehicle,
        "PEDESTRIAN" => AgentClass::Pedestrian,
        "CYCLIST" => AgentClass::Cyclist,
        _ => AgentClass::Other,
    }
}

/// Keyframes: for each `k`, the index of the sample nearest to `t0 + k · 0.5 s` when it lies
/// within half the median step (at most 0.25 s) of it.
fn keyframes_of(times: &[i64]) -> Vec<usize> {
    let Some(&t0) = times.first() else {
        return Vec::new();
    };
    let step = median_step_us(times).unwrap_or(KEYFRAME_SPACING_US);
    let tol = (step / 2).min(KEYFRAME_SPACING_US / 2);
    let mut best: Vec<(i64, usize, i64)> = Vec::new(); // (k, index, |dt|)
    for (i, &t) in times.iter().enumerate() {
        let rel = t - t0;
        let k = (rel as f64 / KEYFRAME_SPACING_US as f64).round() as i64;
        let dt = (rel - k * KEYFRAME_SPACING_US).abs();
        if dt > tol {
            continue;
        }
        match best.last_mut() {
            Some(last) if last.0 == k => {
                if dt < last.2 {
                    *last = (k, i, dt);
                }
            }
            _ => best.push((k, i, dt)),
        }
    }
    best.into_iter().map(|(_, i, _)| i).collect()
}

fn median_step_us(times: &[i64]) -> Option<i64> {
    let mut d: Vec<i64> = times.windows(2).map(|w| w[1] - w[0]).collect();
    if d.is_empty() {
        return None;
    }
    d.sort_unstable();
    Some(d[d.len() / 2])
}

/// Check a track's per-valid-step lists and return its poses at `times[step]`.
fn poses_of(tr: &RawTrack, times: &[i64]) -> Result<Vec<(i64, Pose2)>> {
    let n = tr.steps.len();
    if tr.x.len() != n || tr.y.len() != n || tr.heading.len() != n {
        bail!(
            "track {:?}: state arrays have mismatched lengths (valid steps {n}, x {}, y {}, heading {})",
            tr.id,
            tr.x.len(),
            tr.y.len(),
            tr.heading.len()
        );
    }
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let s = tr.steps[k];
        let Some(&t) = times.get(s) else {
            bail!(
                "track {:?}: valid step {s} is beyond the scenario's {} time steps",
                tr.id,
                times.len()
            );
        };
        let (x, y, h) = (tr.x[k], tr.y[k], tr.heading[k]);
        if !(x.is_finite() && y.is_finite() && h.is_finite()) {
            bail!(
                "track {:?}: non-finite state at valid step {s}: position ({x}, {y}), heading {h}",
                tr.id
            );
        }
        if x.abs() > MAX_ABS_COORDINATE_M || y.abs() > MAX_ABS_COORDINATE_M {
            bail!(
                "track {:?}: position ({x:?}, {y:?}) at valid step {s} is outside the physical \
                 range: positions must lie within ±{MAX_ABS_COORDINATE_M:e} m",
                tr.id
            );
        }
        if let Some(&(tp, _)) = out.last()
            && t <= tp
        {
            bail!(
                "track {:?}: time at step {s} ({t} µs) does not follow the previous valid step ({tp} µs)",
                tr.id
            );
        }
        out.push((t, Pose2::new(x, y, h)));
    }
    Ok(out)
}

/// Step times in µs relative to `base` (s), each checked to be within ±[`MAX_ABS_TIME_US`]
/// before the conversion to an integer (so no cast saturates silently).
fn relative_times_us(ts: &[f64], base: f64) -> Result<Vec<i64>> {
    let mut out = Vec::with_capacity(ts.len());
    for (i, &t) in ts.iter().enumerate() {
        let us = ((t - base) * 1e6).round();
        if !(us.abs() <= MAX_ABS_TIME_US as f64) {
            bail!(
                "metadata.ts[{i}] = {t:?} s is {:?} s from the ego's first step ({base:?} s): more \
                 than the accepted 2^61 µs",
                t - base
            );
        }
        out.push(us as i64);
    }
    Ok(out)
}

/// Reject a map polyline with a point outside ±[`MAX_ABS_COORDINATE_M`].
fn check_polyline(what: &str, id: &str, points: &[[f64; 2]]) -> Result<()> {
    if let Some((i, p)) = points
        .iter()
        .enumerate()
        .find(|(_, p)| p.iter().any(|v| !(v.abs() <= MAX_ABS_COORDINATE_M)))
    {
        bail!(
            "map feature {id:?} ({what}): polyline point {i} = {p:?} is outside the physical \
             range: positions must lie within ±{MAX_ABS_COORDINATE_M:e} m"
        );
    }
    Ok(())
}

/// A lane's width from the layouts of the module docs: the median of the per-point full
/// widths, `None` when there are none.
fn lane_width(
    id: &str,
    width: Option<&[f64]>,
    width_lr: Option<&[[f64; 2]]>,
) -> Result<Option<f64>> {
    let bad = |what: String, v: f64| -> anyhow::Error {
        anyhow!(
            "map feature {id:?}: {what} = {v:?} (a lane width must be finite and not negative; 0 \
             means no boundary found)"
        )
    };
    let mut full: Vec<f64> = Vec::new();
    if let Some(w) = width {
        for (i, &v) in w.iter().enumerate() {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(format!("width[{i}]"), v));
            }
            if v > 0.0 {
                full.push(v);
            }
        }
    }
    if let Some(lr) = width_lr {
        for (i, &[l, r]) in lr.iter().enumerate() {
            for (side, v) in [("0 (left)", l), ("1 (right)", r)] {
                if !(v.is_finite() && v >= 0.0) {
                    return Err(bad(format!("width[{i}, {side}]"), v));
                }
            }
            match (l > 0.0, r > 0.0) {
                (true, true) => full.push(l + r),
                (true, false) => full.push(2.0 * l),
                (false, true) => full.push(2.0 * r),
                (false, false) => {}
            }
        }
    }
    if full.is_empty() {
        return Ok(None);
    }
    full.sort_by(f64::total_cmp);
    let n = full.len();
    Ok(Some(if n % 2 == 1 {
        full[n / 2]
    } else {
        0.5 * (full[n / 2 - 1] + full[n / 2])
    }))
}

/// The lane map of a scenario's lanes and road lines (`None` without lanes), with the checks
/// of the module docs.
fn lane_map(raw_lanes: Vec<RawLane>, raw_lines: Vec<RawLine>) -> Result<Option<Arc<LaneMap>>> {
    let mut lanes: Vec<Lane> = Vec::with_capacity(raw_lanes.len());
    for l in raw_lanes {
        check_polyline("lane", &l.id, &l.polyline)?;
        lanes.push(Lane {
            width: lane_width(&l.id, l.width.as_deref(), l.width_lr.as_deref())?,
            id: l.id,
            kind: l.kind,
            centreline: l.polyline,
        });
    }
    let mut lines: Vec<RoadLine> = Vec::with_capacity(raw_lines.len());
    for r in raw_lines {
        check_polyline("road line", &r.id, &r.polyline)?;
        lines.push(RoadLine {
            id: r.id,
            kind: r.kind,
            points: r.polyline,
        });
    }
    if lanes.is_empty() {
        return Ok(None);
    }
    Ok(Some(Arc::new(
        LaneMap::from_lanes(lanes, lines).context("map_features")?,
    )))
}

/// Turn one scenario's plain values into a log (`file` only for messages).
fn build(raw: RawScenario, file: &Path) -> Result<ScenarioNetLog> {
    let Some(ego_idx) = raw.tracks.iter().position(|t| t.id == raw.sdc_id) else {
        bail!(
            "metadata.sdc_id {:?} is not one of the {} tracks",
            raw.sdc_id,
            raw.tracks.len()
        );
    };
    let ego_track = &raw.tracks[ego_idx];
    let Some(&e0) = ego_track.steps.first() else {
        bail!(
            "the ego track {:?} (metadata.sdc_id) has no valid step",
            raw.sdc_id
        );
    };
    if let Some(ts) = raw.ts.iter().find(|t| !t.is_finite()) {
        bail!("metadata.ts holds a non-finite time ({ts})");
    }
    let Some(&base) = raw.ts.get(e0) else {
        bail!(
            "the ego's first valid step {e0} is beyond metadata.ts ({} entries)",
            raw.ts.len()
        );
    };
    let times = relative_times_us(&raw.ts, base)?;
    if let Some(w) = times.windows(2).position(|w| w[1] <= w[0]) {
        bail!(
            "metadata.ts is not strictly increasing at step {} ({} s then {} s)",
            w + 1,
            raw.ts[w],
            raw.ts[w + 1]
        );
    }

    let ego_samples = poses_of(ego_track, &times)?;
    let ego = derive_ego_states(&ego_samples);
    let ego_t: Vec<i64> = ego.iter().map(|e| e.t_us).collect();
    let keyframes = keyframes_of(&ego_t);
    let [w, l, h] = ego_track.size;
    let swapped = l < w;
    let ego_size = if swapped { [l, w, h] } else { [w, l, h] };

    let mut agents = Vec::with_capacity(raw.tracks.len().saturating_sub(1));
    for (i, tr) in raw.tracks.iter().enumerate() {
        if i == ego_idx || tr.steps.is_empty() {
            continue;
        }
        let poses = poses_of(tr, &times)?;
        if let Some(v) = tr.size.iter().find(|v| !v.is_finite()) {
            bail!(
                "track {:?}: non-finite size {v} at its first valid step",
                tr.id
            );
        }
        let (category, class) = match tr.category.as_deref() {
            Some(c) if c.contains('.') => (c.to_owned(), AgentClass::from_nuscenes_category(c)),
            _ => (tr.kind.clone(), class_of_scenarionet_type(&tr.kind)),
        };
        agents.push(AgentTrack {
            id: tr.id.clone(),
            category,
            class,
            size: tr.size,
            poses: poses
                .into_iter()
                .map(|(t_us, pose)| AgentPose { t_us, pose })
                .collect(),
        });
    }
    agents.sort_by(|a, b| a.id.cmp(&b.id));

    let lanes = lane_map(raw.lanes, raw.road_lines)?;

    let step_s = median_step_us(&times).map_or(raw.sample_rate.unwrap_or(0.0), |d| d as f64 / 1e6);
    Ok(ScenarioNetLog {
        log: DrivingLog {
            name: raw.id,
            token: raw.token,
            location: raw.location,
            ego,
            keyframes,
            agents,
            map: None,
            source: crate::data::types::LogSource::ScenarioNet,
            lanes,
        },
        file: file.to_path_buf(),
        attribution: attribution_for_dataset(&raw.dataset)
            .unwrap_or_else(|_| unknown_dataset_attribution(&raw.dataset)),
        dataset: raw.dataset,
        step_s,
        ego_size,
        ego_size_swapped: swapped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn track(
        id: &str,
        kind: &str,
        category: Option<&str>,
        steps: Vec<usize>,
        size: [f64; 3],
    ) -> RawTrack {
        let n = steps.len();
        RawTrack {
            id: id.into(),
            kind: kind.into(),
            category: category.map(Into::into),
            x: steps.iter().map(|&s| s as f64).collect(),
            y: vec![0.0; n],
            heading: vec![0.0; n],
            steps,
            size,
        }
    }

    fn scenario(ts: Vec<f64>, tracks: Vec<RawTrack>) -> RawScenario {
        RawScenario {
            id: "scene-x".into(),
            token: "tok".into(),
            location: "boston-seaport".into(),
            dataset: "nuscenes".into(),
            ts,
            sample_rate: Some(0.1),
            sdc_id: "ego".into(),
            tracks,
            lanes: vec![RawLane {
                id: "l".into(),
                kind: "LANE_SURFACE_STREET".into(),
                polyline: vec![[0.0, 0.0], [30.0, 0.0]],
                width: None,
                width_lr: None,
            }],
            road_lines: vec![],
        }
    }

    fn steps_ts(n: usize, dt: f64) -> Vec<f64> {
        (0..n).map(|i| i as f64 * dt).collect()
    }

    #[test]
    fn times_keyframes_agents_and_swap() {
        let tracks = vec![
            track(
                "ego",
                "VEHICLE",
                Some("vehicle.car"),
                (2..21).collect(),
                [4.08, 1.73, 1.56],
            ),
            track(
                "b",
                "PEDESTRIAN",
                Some("human.pedestrian.adult"),
                vec![0, 1, 2, 10],
                [0.6, 0.7, 1.8],
            ),
            track("a", "CYCLIST", None, vec![5], [0.5, 1.8, 1.5]),
            track(
                "c",
                "TRAFFIC_CONE",
                Some("movable_object.trafficcone"),
                vec![],
                [0.4, 0.4, 1.0],
            ),
            track("d", "VEHICLE", Some("VEHICLE"), vec![3, 4], [2.0, 5.0, 1.6]),
        ];
        let s = build(scenario(steps_ts(21, 0.1), tracks), Path::new("x.pkl")).unwrap();
        let log = &s.log;
        // Ego starts at its first valid step (2), at t = 0.
        assert_eq!(log.ego.len(), 19);
        assert_eq!(log.ego[0].t_us, 0);
        assert_eq!(log.ego[1].t_us, 100_000);
        assert_eq!(log.keyframes, vec![0, 5, 10, 15]);
        assert!(
            (log.ego[3].speed - 10.0).abs() < 1e-9,
            "{}",
            log.ego[3].speed
        );
        assert!(s.ego_size_swapped);
        assert_eq!(s.ego_size, [1.73, 4.08, 1.56]);
        assert!((s.step_s - 0.1).abs() < 1e-12);
        // Agents: sorted by id, the empty one dropped, poses only at valid steps.
        let ids: Vec<&str> = log.agents.iter().map(|a| a.id.as_str()).collect();
        assert_eq!(ids, ["a", "b", "d"]);
        let b = &log.agents[1];
        assert_eq!(b.class, AgentClass::Pedestrian);
        assert_eq!(b.category, "human.pedestrian.adult");
        let t: Vec<i64> = b.poses.iter().map(|p| p.t_us).collect();
        assert_eq!(t, [-200_000, -100_000, 0, 800_000]);
        // Gap of 0.8 s interpolated, not beyond the last valid step.
        assert!(b.pose_at(400_000).is_some() && b.pose_at(900_000).is_none());
        assert_eq!(log.agents[0].class, AgentClass::Cyclist);
        assert_eq!(log.agents[0].category, "CYCLIST");
        assert_eq!(log.agents[2].class, AgentClass::Vehicle);
        assert_eq!(log.agents[2].category, "VEHICLE");
        assert_eq!(log.agents[2].size, [2.0, 5.0, 1.6]);
        assert!(
            log.lanes
                .as_ref()
                .is_some_and(|l| !l.offroad([10.0, 1.0]) && l.offroad([10.0, 3.0]))
        );
        assert!(log.map.is_none());
    }

    #[test]
    fn keyframes_at_half_seconds_whatever_the_rate() {
        let t = |v: &[i64]| v.to_vec();
        // 0.1 s steps.
        assert_eq!(
            keyframes_of(&t(&(0..12).map(|i| i * 100_000).collect::<Vec<_>>())),
            [0, 5, 10]
        );
        // 0.25 s steps (4 Hz).
        assert_eq!(
            keyframes_of(&t(&(0..9).map(|i| i * 250_000).collect::<Vec<_>>())),
            [0, 2, 4, 6, 8]
        );
        // 0.05 s steps (20 Hz nuPlan).
        assert_eq!(
            keyframes_of(&t(&(0..21).map(|i| i * 50_000).collect::<Vec<_>>())),
            [0, 10, 20]
        );
        // Jittered 10 Hz: nearest sample wins.
        assert_eq!(
            keyframes_of(&[0, 99_000, 201_000, 302_000, 398_000, 497_000, 601_000]),
            [0, 5]
        );
        // 1 Hz: every sample.
        assert_eq!(keyframes_of(&[0, 1_000_000, 2_000_000]), [0, 1, 2]);
        assert!(keyframes_of(&[]).is_empty());
    }

    #[test]
    fn bad_tracks_are_named() {
        let mut bad = track("car1", "VEHICLE", None, vec![0, 1, 2], [2.0, 4.0, 1.5]);
        bad.heading.pop();
        let tracks = vec![
            track("ego", "VEHICLE", None, (0..5).collect(), [1.7, 4.0, 1.5]),
            bad,
        ];
        let e = format!(
            "{:#}",
            build(scenario(steps_ts(5, 0.1), tracks), Path::new("x.pkl")).unwrap_err()
        );
        assert!(
            e.contains("\"car1\"") && e.contains("mismatched lengths"),
            "{e}"
        );

        let mut nan = track("car2", "VEHICLE", None, vec![0, 1], [2.0, 4.0, 1.5]);
        nan.x[1] = f64::NAN;
        let tracks = vec![
            track("ego", "VEHICLE", None, (0..5).collect(), [1.7, 4.0, 1.5]),
            nan,
        ];
        let e = format!(
            "{:#}",
            build(scenario(steps_ts(5, 0.1), tracks), Path::new("x.pkl")).unwrap_err()
        );
        assert!(e.contains("\"car2\"") && e.contains("non-finite"), "{e}");

        let tracks = vec![track(
            "other",
            "VEHICLE",
            None,
            (0..5).collect(),
            [1.7, 4.0, 1.5],
        )];
        let e = format!(
            "{:#}",
            build(scenario(steps_ts(5, 0.1), tracks), Path::new("x.pkl")).unwrap_err()
        );
        assert!(
            e.contains("sdc_id \"ego\"") && e.contains("not one of the 1 tracks"),
            "{e}"
        );

        let tracks = vec![track("ego", "VEHICLE", None, vec![], [1.7, 4.0, 1.5])];
        let e = format!(
            "{:#}",
            build(scenario(steps_ts(5, 0.1), tracks), Path::new("x.pkl")).unwrap_err()
        );
        assert!(e.contains("no valid step"), "{e}");

        let tracks = vec![track(
            "ego",
            "VEHICLE",
            None,
            (0..5).collect(),
            [1.7, 4.0, 1.5],
        )];
        let e = format!(
            "{:#}",
            build(
                scenario(vec![0.0, 0.1, 0.1, 0.3, 0.4], tracks),
                Path::new("x.pkl")
            )
            .unwrap_err()
        );
        assert!(e.contains("not strictly increasing at step 2"), "{e}");

        let tracks = vec![track(
            "ego",
            "VEHICLE",
            None,
            (0..7).collect(),
            [1.7, 4.0, 1.5],
        )];
        let e = format!(
            "{:#}",
            build(scenario(steps_ts(5, 0.1), tracks), Path::new("x.pkl")).unwrap_err()
        );
        assert!(e.contains("beyond the scenario's 5 time steps"), "{e}");
    }

    #[test]
    fn no_lanes_means_no_lane_map_and_no_swap_for_a_proper_ego() {
        let mut s = scenario(
            steps_ts(5, 0.1),
            vec![track(
                "ego",
                "VEHICLE",
                None,
                (0..5).collect(),
                [1.9, 4.8, 1.5],
            )],
        );
        s.lanes.clear();
        let s = build(s, Path::new("x.pkl")).unwrap();
        assert!(s.log.lanes.is_none() && !s.ego_size_swapped);
        assert_eq!(s.ego_size, [1.9, 4.8, 1.5]);
    }

    #[test]
    fn lane_width_reads_every_layout() {
        // (N, 2): left + right per point; a zero side mirrors the other; both zero is skipped.
        let lr = [
            [1.5, 1.75],
            [1.5, 1.5],
            [0.0, 1.875],
            [0.0, 0.0],
            [2.0, 2.0],
        ];
        // full widths 3.25, 3.0, 3.75, 4.0 -> median of four = (3.25 + 3.75) / 2
        assert_eq!(lane_width("l", None, Some(&lr)).unwrap(), Some(3.5));
        // (N,) / (N, 1): one full width per point; zeros (no boundary) skipped.
        assert_eq!(
            lane_width("l", Some(&[3.0, 0.0, 3.5, 4.0]), None).unwrap(),
            Some(3.5)
        );
        // Scalar.
        assert_eq!(lane_width("l", Some(&[2.75]), None).unwrap(), Some(2.75));
        // None, or nothing known.
        assert_eq!(lane_width("l", None, None).unwrap(), None);
        assert_eq!(lane_width("l", Some(&[0.0, 0.0]), None).unwrap(), None);
        assert_eq!(lane_width("l", None, Some(&[])).unwrap(), None);
        // Corrupt entries name the feature, the index and the value.
        let e = lane_width("lane-7", None, Some(&[[1.0, 1.0], [1.0, -0.5]]))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"lane-7\"") && e.contains("width[1, 1 (right)] = -0.5"),
            "{e}"
        );
        let e = lane_width("lane-8", Some(&[3.0, f64::NAN]), None)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("\"lane-8\"") && e.contains("width[1] = NaN"),
            "{e}"
        );
    }

    #[test]
    fn attribution_follows_the_dataset() {
        assert_eq!(
            attribution_for_dataset("nuscenes").unwrap(),
            "nuScenes, Motional, CC BY-NC-SA 4.0"
        );
        let waymo = attribution_for_dataset("Waymo").unwrap();
        assert!(
            waymo.contains("Waymo Open Dataset") && waymo.contains("Non-Commercial"),
            "{waymo}"
        );
        for (name, part) in [
            ("nuplan", "nuPlan"),
            ("av2", "Argoverse 2"),
            ("argoverse2", "Argoverse 2"),
            ("lyft", "Lyft Level 5"),
        ] {
            let a = attribution_for_dataset(name).unwrap();
            assert!(a.contains(part) && !a.contains("nuScenes"), "{name}: {a}");
        }
        let e = attribution_for_dataset("kitti").unwrap_err().to_string();
        assert!(e.contains("unknown dataset \"kitti\""), "{e}");
        let e = attribution_for_dataset("").unwrap_err().to_string();
        assert!(e.contains("metadata.dataset is missing"), "{e}");

        // The loader keeps an explicit line instead of defaulting to nuScenes.
        let tracks = || {
            vec![track(
                "ego",
                "VEHICLE",
                None,
                (0..5).collect(),
                [1.7, 4.0, 1.5],
            )]
        };
        let mut raw = scenario(steps_ts(5, 0.1), tracks());
        raw.dataset = "waymo".into();
        let s = build(raw, Path::new("x.pkl")).unwrap();
        assert_eq!(s.attribution, waymo);
        for name in ["", "somewhere-else"] {
            let mut raw = scenario(steps_ts(5, 0.1), tracks());
            raw.dataset = name.into();
            let s = build(raw, Path::new("x.pkl")).unwrap();
            assert_eq!(
                s.attribution,
                format!(
                    "unknown dataset {name:?} (licence unknown: check it before sharing outputs)"
                )
            );
        }
    }

    #[test]
    fn nonsense_times_and_positions_are_refused() {
        let tracks = || {
            vec![track(
                "ego",
                "VEHICLE",
                None,
                (0..3).collect(),
                [1.7, 4.0, 1.5],
            )]
        };
        let e = format!(
            "{:#}",
            build(
                scenario(vec![0.0, 0.1, 1e300], tracks()),
                Path::new("x.pkl")
            )
            .unwrap_err()
        );
        assert!(
            e.contains("metadata.ts[2] = 1e300 s") && e.contains("2^61"),
            "{e}"
        );

        let mut far = tracks();
        far[0].y[1] = 1e300;
        let e = format!(
            "{:#}",
            build(scenario(steps_ts(3, 0.1), far), Path::new("x.pkl")).unwrap_err()
        );
        assert!(
            e.contains("track \"ego\"") && e.contains("(1.0, 1e300)") && e.contains("±1e7 m"),
            "{e}"
        );

        let mut raw = scenario(steps_ts(3, 0.1), tracks());
        raw.lanes[0].polyline[1] = [-2e7, 0.0];
        let e = format!("{:#}", build(raw, Path::new("x.pkl")).unwrap_err());
        assert!(
            e.contains("map feature \"l\" (lane): polyline point 1"),
            "{e}"
        );
    }

    #[test]
    fn scenarionet_types_map_to_classes() {
        assert_eq!(class_of_scenarionet_type("VEHICLE"), AgentClass::Vehicle);
        assert_eq!(
            class_of_scenarionet_type("PEDESTRIAN"),
            AgentClass::Pedestrian
        );
        assert_eq!(class_of_scenarionet_type("CYCLIST"), AgentClass::Cyclist);
        for t in ["TRAFFIC_CONE", "TRAFFIC_BARRIER", "UNSET", "OTHER", ""] {
            assert_eq!(class_of_scenarionet_type(t), AgentClass::Other);
        }
    }
}
