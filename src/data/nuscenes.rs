//! Loader for nuScenes tables in the official JSON schema (`v1.0-mini`, `v1.0-trainval`).
//!
//! Reads `<dataroot>/<version>/{scene,sample,sample_data,ego_pose,sample_annotation,instance,
//! category,log,calibrated_sensor,sensor}.json` (and `map.json` when maps are loaded) and builds
//! one [`DrivingLog`] per scene.
//!
//! The tables of a full download are large (trainval's `sample_data.json` holds every camera,
//! radar and lidar sweep), so each table is parsed in one streaming pass into typed rows that
//! borrow from the file's bytes; only the fields used here are read, unknown fields are
//! ignored, and only the rows that are needed are kept. Every lookup goes through a hash map,
//! so the whole load is linear in the size of the tables.
//!
//! Bad input gives an error that names the file and, where possible, the row token, the
//! missing token, or the line and column of the problem.

use std::borrow::Cow;
use std::collections::{HashMap, HashSet};
use std::fmt;
use std::marker::PhantomData;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, anyhow, bail};
use serde::Deserialize;
use serde::de::{Deserializer as _, Error as _, SeqAccess, Visitor};

use crate::data::types::{
    AgentClass, AgentPose, AgentTrack, DrivingLog, Pose2, derive_ego_states, quaternion_yaw,
};
use crate::map::DrivableArea;

/// The sensor channel whose `sample_data` chain gives the ego track.
pub const EGO_CHANNEL: &str = "LIDAR_TOP";

/// What [`load_nuscenes`] reads.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LoadOptions {
    /// Table folder under the data root, e.g. `v1.0-mini` (the default) or `v1.0-trainval`.
    pub version: String,
    /// Only the scenes with these names (e.g. `scene-0103`); `None` loads every scene.
    /// A name that is not in `scene.json` is an error.
    pub scenes: Option<Vec<String>>,
    /// Load each location's drivable area from `<dataroot>/maps/drivable_area/<location>.geojson`
    /// (default `true`). A missing file gives `map: None` and one warning per location.
    pub load_maps: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self {
            version: "v1.0-mini".to_owned(),
            scenes: None,
            load_maps: true,
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Table rows: only the fields used, borrowed from the file's bytes where possible.

#[derive(Deserialize)]
struct SceneRow {
    token: String,
    name: String,
    log_token: String,
    first_sample_token: String,
}

#[derive(Deserialize)]
struct LogRow {
    token: String,
    location: String,
}

#[derive(Deserialize)]
struct MapRow {
    #[serde(default)]
    log_tokens: Vec<String>,
    #[serde(default)]
    filename: String,
}

#[derive(Deserialize)]
struct SampleRow<'a> {
    #[serde(borrow)]
    token: Cow<'a, str>,
    timestamp: i64,
    #[serde(borrow)]
    scene_token: Cow<'a, str>,
}

#[derive(Deserialize)]
struct SensorRow {
    token: String,
    channel: String,
}

#[derive(Deserialize)]
struct CalibratedSensorRow {
    token: String,
    sensor_token: String,
}

#[derive(Deserialize)]
struct SampleDataRow<'a> {
    #[serde(borrow)]
    token: Cow<'a, str>,
    #[serde(borrow)]
    sample_token: Cow<'a, str>,
    #[serde(borrow)]
    ego_pose_token: Cow<'a, str>,
    #[serde(borrow)]
    calibrated_sensor_token: Cow<'a, str>,
    is_key_frame: bool,
    #[serde(borrow)]
    prev: Cow<'a, str>,
    #[serde(borrow)]
    next: Cow<'a, str>,
}

#[derive(Deserialize)]
struct EgoPoseRow<'a> {
    #[serde(borrow)]
    token: Cow<'a, str>,
    timestamp: i64,
    translation: [f64; 3],
    rotation: [f64; 4],
}

#[derive(Deserialize)]
struct AnnotationRow<'a> {
    #[serde(borrow)]
    token: Cow<'a, str>,
    #[serde(borrow)]
    sample_token: Cow<'a, str>,
    #[serde(borrow)]
    instance_token: Cow<'a, str>,
    translation: [f64; 3],
    size: [f64; 3],
    rotation: [f64; 4],
}

#[derive(Deserialize)]
struct InstanceRow {
    token: String,
    category_token: String,
}

#[derive(Deserialize)]
struct CategoryRow {
    token: String,
    name: String,
}

/// A kept LIDAR_TOP `sample_data` row.
struct LidarRow {
    token: String,
    /// Index into the full scene list of the scene of this row's sample.
    scene: usize,
    ego_pose_token: String,
    is_key_frame: bool,
    prev: String,
    next: String,
}

struct EgoPose {
    t_us: i64,
    translation: [f64; 3],
    rotation: [f64; 4],
}

/// Annotations of one instance in one scene: (sample time, pose, size).
type AnnotationAcc = Vec<(i64, Pose2, [f64; 3])>;

// ---------------------------------------------------------------------------------------------
// Reading tables.

/// The table folder `<dataroot>/<version>`.
struct Tables {
    dir: PathBuf,
}

impl Tables {
    fn path(&self, name: &str) -> PathBuf {
        self.dir.join(name)
    }

    /// Read a whole table file; a missing file is an error that names its path.
    fn read(&self, name: &str) -> Result<(PathBuf, Vec<u8>)> {
        let path = self.path(name);
        match std::fs::read(&path) {
            Ok(bytes) => Ok((path, bytes)),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
                bail!("missing nuScenes table file {}", path.display())
            }
            Err(e) => Err(e).with_context(|| format!("cannot read {}", path.display())),
        }
    }

    /// Read and parse a small table into owned rows.
    fn owned<R: for<'de> Deserialize<'de>>(&self, name: &str) -> Result<(PathBuf, Vec<R>)> {
        let (path, bytes) = self.read(name)?;
        let mut rows = Vec::new();
        parse_rows(&path, &bytes, |r: R| {
            rows.push(r);
            Ok(())
        })?;
        Ok((path, rows))
    }
}

/// Stream the rows of a JSON array table through `on_row`, one at a time. A JSON error names
/// the file, line and column (and non-finite numbers as such); an error from `on_row` is
/// returned as it is.
fn parse_rows<'de, R, F>(path: &Path, bytes: &'de [u8], mut on_row: F) -> Result<()>
where
    R: Deserialize<'de>,
    F: FnMut(R) -> Result<()>,
{
    struct RowVisitor<'f, R, F> {
        on_row: &'f mut F,
        failed: &'f mut Option<anyhow::Error>,
        row: PhantomData<fn() -> R>,
    }
    impl<'de, R, F> Visitor<'de> for RowVisitor<'_, R, F>
    where
        R: Deserialize<'de>,
        F: FnMut(R) -> Result<()>,
    {
        type Value = ();
        fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
            f.write_str("a JSON array of table rows")
        }
        fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<(), A::Error> {
            while let Some(row) = seq.next_element::<R>()? {
                if let Err(e) = (self.on_row)(row) {
                    *self.failed = Some(e);
                    return Err(A::Error::custom("row rejected"));
                }
            }
            Ok(())
        }
    }

    let mut failed = None;
    let mut de = serde_json::Deserializer::from_slice(bytes);
    let res = (&mut de)
        .deserialize_seq(RowVisitor {
            on_row: &mut on_row,
            failed: &mut failed,
            row: PhantomData,
        })
        .and_then(|()| de.end());
    if let Some(e) = failed {
        return Err(e);
    }
    res.map_err(|e| json_error(path, bytes, &e))
}

/// Turn a serde_json error into a message with file, line and column; recognise Python's
/// `NaN` / `Infinity` / `-Infinity` tokens and numbers that overflow `f64`.
fn json_error(path: &Path, bytes: &[u8], e: &serde_json::Error) -> anyhow::Error {
    let file = path.display();
    let (line, col) = (e.line(), e.column());
    let offset = byte_offset(bytes, line, col);
    let row = offset
        .and_then(|o| enclosing_row_token(bytes, o))
        .map(|t| format!(" (row token {t:?})"))
        .unwrap_or_default();
    let full = e.to_string();
    let suffix = format!(" at line {line} column {col}");
    let msg = full.strip_suffix(&suffix).unwrap_or(&full);
    if let (true, Some(o)) = (e.is_syntax(), offset) {
        if let Some((lit, start)) = non_finite_literal(bytes, o) {
            let c = col.saturating_sub(o - start);
            return anyhow!(
                "non-finite number ({lit}) in {file} at line {line} column {c}{row}: \
                 NaN and infinite values are not valid"
            );
        }
        if msg.starts_with("number out of range") {
            let (start, end) = number_span(bytes, o);
            let lit = String::from_utf8_lossy(&bytes[start..end]);
            let c = col.saturating_sub(o - start);
            return anyhow!(
                "non-finite number ({lit} overflows to infinity) in {file} at line {line} \
                 column {c}{row}"
            );
        }
    }
    if e.is_eof() {
        anyhow!(
            "malformed JSON in {file} at line {line} column {col}: {msg} (is the file truncated?)"
        )
    } else if e.is_data() {
        anyhow!("invalid row in {file} at line {line} column {col}{row}: {msg}")
    } else {
        anyhow!("malformed JSON in {file} at line {line} column {col}{row}: {msg}")
    }
}

/// Byte offset of serde_json's 1-based (line, column) position, clamped to the data.
fn byte_offset(bytes: &[u8], line: usize, col: usize) -> Option<usize> {
    if bytes.is_empty() || line == 0 {
        return None;
    }
    let mut start = 0;
    if line > 1 {
        let mut seen = 0;
        let nl = bytes.iter().position(|&b| {
            if b == b'\n' {
                seen += 1;
            }
            seen == line - 1
        })?;
        start = nl + 1;
    }
    Some((start + col.saturating_sub(1)).min(bytes.len() - 1))
}

/// A `NaN`, `Infinity` or `-Infinity` literal at (or just before) `offset`: its text and start.
fn non_finite_literal(bytes: &[u8], offset: usize) -> Option<(&'static str, usize)> {
    for s in [offset, offset.saturating_sub(1)] {
        let t = &bytes[s..];
        if t.starts_with(b"-Infinity") {
            return Some(("-Infinity", s));
        }
        if t.starts_with(b"Infinity") {
            return Some(if s > 0 && bytes[s - 1] == b'-' {
                ("-Infinity", s - 1)
            } else {
                ("Infinity", s)
            });
        }
        if t.starts_with(b"NaN") {
            return Some(("NaN", s));
        }
        if t.starts_with(b"-NaN") {
            return Some(("-NaN", s));
        }
    }
    None
}

/// The span of the number literal around `offset`.
fn number_span(bytes: &[u8], offset: usize) -> (usize, usize) {
    let is_num = |b: u8| b.is_ascii_digit() || matches!(b, b'.' | b'e' | b'E' | b'+' | b'-');
    let mut start = offset;
    while start > 0 && is_num(bytes[start - 1]) {
        start -= 1;
    }
    let mut end = offset;
    while end < bytes.len() && is_num(bytes[end]) {
        end += 1;
    }
    (start, end.max(start))
}

/// Best effort: the `"token"` value of the table row (a flat JSON object) around `offset`.
fn enclosing_row_token(bytes: &[u8], offset: usize) -> Option<String> {
    // Walk back to the row's opening brace; a closing brace first means we are between rows.
    let mut open = None;
    for i in (0..=offset.min(bytes.len().saturating_sub(1))).rev() {
        match bytes[i] {
            b'{' => {
                open = Some(i);
                break;
            }
            b'}' if i < offset => return None,
            _ => {}
        }
    }
    let open = open?;
    // The row runs to its closing brace, or to the end of the data when it is truncated.
    let close = bytes[open..]
        .iter()
        .position(|&b| b == b'}')
        .map_or(bytes.len(), |p| open + p);
    let row = &bytes[open..close];
    let key = b"\"token\"";
    let at = row.windows(key.len()).position(|w| w == key)?;
    let mut rest = &row[at + key.len()..];
    let skip_ws = |r: &mut &[u8]| {
        while let Some((&b, tail)) = r.split_first() {
            if b.is_ascii_whitespace() {
                *r = tail;
            } else {
                break;
            }
        }
    };
    skip_ws(&mut rest);
    rest = rest.strip_prefix(b":")?;
    skip_ws(&mut rest);
    rest = rest.strip_prefix(b"\"")?;
    let end = rest.iter().position(|&b| b == b'"')?;
    Some(String::from_utf8_lossy(&rest[..end]).into_owned())
}

/// Reject NaN or infinite values of a row's field (serde_json cannot produce them from valid
/// JSON, but the check keeps the promise whatever the parser).
fn check_finite(path: &Path, token: &str, field: &str, values: &[f64]) -> Result<()> {
    if let Some(v) = values.iter().find(|v| !v.is_finite()) {
        bail!(
            "non-finite number ({v}) in {}: row {token:?} field `{field}` = {values:?}",
            path.display()
        );
    }
    Ok(())
}

fn file_name(path: &Path) -> Cow<'_, str> {
    path.file_name()
        .map_or_else(|| path.to_string_lossy(), |n| n.to_string_lossy())
}

// ---------------------------------------------------------------------------------------------
// Loading.

/// Load the scenes of a nuScenes release under `dataroot` (the folder that holds `<version>/`
/// and `maps/`) as driving logs, sorted by scene name.
///
/// For each scene:
/// * `ego`: the ego pose of every `LIDAR_TOP` `sample_data` row of the scene, in chain
///   (prev/next) order, with speed, acceleration and yaw rate from finite differences over
///   time;
/// * `keyframes`: the indices in `ego` of the key frames (the 2 Hz samples);
/// * `agents`: one track per annotated instance, poses at the times of their samples;
/// * `location` from the scene's log, and `map` when [`LoadOptions::load_maps`] is set and
///   the location's GeoJSON drivable area exists (loaded once per location, shared).
///
/// Errors name the file and the offending row, token, or line and column: a missing data root,
/// version folder or table file, malformed JSON, non-finite numbers, dangling tokens, and
/// unknown scene names in [`LoadOptions::scenes`].
pub fn load_nuscenes(dataroot: &Path, opts: &LoadOptions) -> Result<Vec<DrivingLog>> {
    if !dataroot.is_dir() {
        bail!(
            "nuScenes data root {} does not exist or is not a directory",
            dataroot.display()
        );
    }
    let dir = dataroot.join(&opts.version);
    if !dir.is_dir() {
        bail!(
            "nuScenes version folder {} not found (version {:?}); versions present under {}: [{}]",
            dir.display(),
            opts.version,
            dataroot.display(),
            available_versions(dataroot).join(", ")
        );
    }
    let tables = Tables { dir };

    // --- scenes and the selection.
    let (scene_path, scenes) = tables.owned::<SceneRow>("scene.json")?;
    let scene_index: HashMap<&str, usize> = scenes
        .iter()
        .enumerate()
        .map(|(i, s)| (s.token.as_str(), i))
        .collect();
    let selected: Vec<usize> = match &opts.scenes {
        None => (0..scenes.len()).collect(),
        Some(names) => {
            let by_name: HashMap<&str, usize> = scenes
                .iter()
                .enumerate()
                .map(|(i, s)| (s.name.as_str(), i))
                .collect();
            let mut seen = HashSet::new();
            let mut out = Vec::new();
            for name in names {
                let &i = by_name.get(name.as_str()).ok_or_else(|| {
                    anyhow!(
                        "unknown scene name {name:?}: not in {} ({} scenes in {})",
                        scene_path.display(),
                        scenes.len(),
                        opts.version
                    )
                })?;
                if seen.insert(i) {
                    out.push(i);
                }
            }
            out
        }
    };
    // Selected position of each scene, by index into `scenes`.
    let mut sel_of: Vec<Option<usize>> = vec![None; scenes.len()];
    for (k, &i) in selected.iter().enumerate() {
        sel_of[i] = Some(k);
    }

    // --- logs.
    let (log_path, logs) = tables.owned::<LogRow>("log.json")?;
    let location_of: HashMap<&str, &str> = logs
        .iter()
        .map(|l| (l.token.as_str(), l.location.as_str()))
        .collect();

    // --- samples: time and scene of every sample.
    let mut samples: HashMap<String, (i64, usize)> = HashMap::new();
    {
        let (path, bytes) = tables.read("sample.json")?;
        parse_rows(&path, &bytes, |r: SampleRow<'_>| {
            let &scene = scene_index.get(r.scene_token.as_ref()).ok_or_else(|| {
                anyhow!(
                    "{} row {:?}: scene_token {:?} is not in {}",
                    path.display(),
                    r.token,
                    r.scene_token,
                    file_name(&scene_path)
                )
            })?;
            samples.insert(r.token.into_owned(), (r.timestamp, scene));
            Ok(())
        })?;
    }

    // --- sensors: the calibrated sensors of the LIDAR_TOP channel.
    let (sensor_path, sensors) = tables.owned::<SensorRow>("sensor.json")?;
    let channel_of: HashMap<&str, &str> = sensors
        .iter()
        .map(|s| (s.token.as_str(), s.channel.as_str()))
        .collect();
    if !sensors.iter().any(|s| s.channel == EGO_CHANNEL) {
        bail!(
            "{} has no sensor with channel {EGO_CHANNEL:?}",
            sensor_path.display()
        );
    }
    let (calib_path, calibs) = tables.owned::<CalibratedSensorRow>("calibrated_sensor.json")?;
    let mut is_lidar_calib: HashMap<&str, bool> = HashMap::with_capacity(calibs.len());
    for c in &calibs {
        let channel = channel_of.get(c.sensor_token.as_str()).ok_or_else(|| {
            anyhow!(
                "{} row {:?}: sensor_token {:?} is not in {}",
                calib_path.display(),
                c.token,
                c.sensor_token,
                file_name(&sensor_path)
            )
        })?;
        is_lidar_calib.insert(c.token.as_str(), *channel == EGO_CHANNEL);
    }

    // --- sample_data: keep the LIDAR_TOP rows of the selected scenes.
    let mut lidar: Vec<LidarRow> = Vec::new();
    let mut lidar_index: HashMap<String, usize> = HashMap::new();
    // Tokens of LIDAR_TOP rows outside the selection, to tell them from dangling tokens.
    let mut other_lidar: HashSet<String> = HashSet::new();
    // The first LIDAR_TOP key-frame row of each sample of the selection.
    let mut keyframe_of_sample: HashMap<String, usize> = HashMap::new();
    let sd_path = tables.path("sample_data.json");
    {
        let (path, bytes) = tables.read("sample_data.json")?;
        parse_rows(&path, &bytes, |r: SampleDataRow<'_>| {
            let &lidar_row = is_lidar_calib
                .get(r.calibrated_sensor_token.as_ref())
                .ok_or_else(|| {
                    anyhow!(
                        "{} row {:?}: calibrated_sensor_token {:?} is not in {}",
                        path.display(),
                        r.token,
                        r.calibrated_sensor_token,
                        file_name(&calib_path)
                    )
                })?;
            if !lidar_row {
                return Ok(());
            }
            let &(_, scene) = samples.get(r.sample_token.as_ref()).ok_or_else(|| {
                anyhow!(
                    "{} row {:?}: sample_token {:?} is not in sample.json",
                    path.display(),
                    r.token,
                    r.sample_token
                )
            })?;
            if sel_of[scene].is_none() {
                other_lidar.insert(r.token.into_owned());
                return Ok(());
            }
            if r.is_key_frame && !keyframe_of_sample.contains_key(r.sample_token.as_ref()) {
                keyframe_of_sample.insert(r.sample_token.into_owned(), lidar.len());
            }
            lidar_index.insert(r.token.to_string(), lidar.len());
            lidar.push(LidarRow {
                token: r.token.into_owned(),
                scene,
                ego_pose_token: r.ego_pose_token.into_owned(),
                is_key_frame: r.is_key_frame,
                prev: r.prev.into_owned(),
                next: r.next.into_owned(),
            });
            Ok(())
        })?;
    }

    // --- ego poses referenced by the kept rows.
    let needed: HashSet<&str> = lidar.iter().map(|r| r.ego_pose_token.as_str()).collect();
    let mut ego_poses: HashMap<String, EgoPose> = HashMap::with_capacity(needed.len());
    let ep_path = tables.path("ego_pose.json");
    {
        let (path, bytes) = tables.read("ego_pose.json")?;
        parse_rows(&path, &bytes, |r: EgoPoseRow<'_>| {
            if !needed.contains(r.token.as_ref()) {
                return Ok(());
            }
            check_finite(&path, &r.token, "translation", &r.translation)?;
            check_finite(&path, &r.token, "rotation", &r.rotation)?;
            ego_poses.insert(
                r.token.into_owned(),
                EgoPose {
                    t_us: r.timestamp,
                    translation: r.translation,
                    rotation: r.rotation,
                },
            );
            Ok(())
        })?;
    }

    // --- instances and categories.
    let (cat_path, categories) = tables.owned::<CategoryRow>("category.json")?;
    let category_name: HashMap<&str, &str> = categories
        .iter()
        .map(|c| (c.token.as_str(), c.name.as_str()))
        .collect();
    let (inst_path, instances) = tables.owned::<InstanceRow>("instance.json")?;
    let instance_category: HashMap<&str, &str> = instances
        .iter()
        .map(|i| (i.token.as_str(), i.category_token.as_str()))
        .collect();

    // --- annotations of the selected scenes, grouped per scene and instance.
    let mut annotations: Vec<HashMap<String, AnnotationAcc>> =
        (0..selected.len()).map(|_| HashMap::new()).collect();
    {
        let (path, bytes) = tables.read("sample_annotation.json")?;
        parse_rows(&path, &bytes, |r: AnnotationRow<'_>| {
            let &(t_us, scene) = samples.get(r.sample_token.as_ref()).ok_or_else(|| {
                anyhow!(
                    "{} row {:?}: sample_token {:?} is not in sample.json",
                    path.display(),
                    r.token,
                    r.sample_token
                )
            })?;
            let Some(k) = sel_of[scene] else {
                return Ok(());
            };
            if !instance_category.contains_key(r.instance_token.as_ref()) {
                bail!(
                    "{} row {:?}: instance_token {:?} is not in {}",
                    path.display(),
                    r.token,
                    r.instance_token,
                    file_name(&inst_path)
                );
            }
            check_finite(&path, &r.token, "translation", &r.translation)?;
            check_finite(&path, &r.token, "size", &r.size)?;
            check_finite(&path, &r.token, "rotation", &r.rotation)?;
            let pose = Pose2::new(
                r.translation[0],
                r.translation[1],
                quaternion_yaw(r.rotation),
            );
            let entry = (t_us, pose, r.size);
            match annotations[k].get_mut(r.instance_token.as_ref()) {
                Some(v) => v.push(entry),
                None => {
                    annotations[k].insert(r.instance_token.into_owned(), vec![entry]);
                }
            }
            Ok(())
        })?;
    }

    // --- maps.
    let mut maps: HashMap<String, Option<Arc<DrivableArea>>> = HashMap::new();
    let map_files: HashMap<String, String> = if opts.load_maps {
        map_files_by_log(&tables)?
    } else {
        HashMap::new()
    };

    // --- build the logs.
    let mut out = Vec::with_capacity(selected.len());
    for (k, &si) in selected.iter().enumerate() {
        let scene = &scenes[si];
        let location = *location_of.get(scene.log_token.as_str()).ok_or_else(|| {
            anyhow!(
                "{} row {:?} ({}): log_token {:?} is not in {}",
                scene_path.display(),
                scene.token,
                scene.name,
                scene.log_token,
                file_name(&log_path)
            )
        })?;
        let ego_rows = scene_chain(
            scene,
            si,
            &scene_path,
            &sd_path,
            &samples,
            &keyframe_of_sample,
            &lidar,
            &lidar_index,
            &other_lidar,
        )?;

        let mut track = Vec::with_capacity(ego_rows.len());
        let mut keyframes = Vec::new();
        for (j, &ri) in ego_rows.iter().enumerate() {
            let row = &lidar[ri];
            let ep = ego_poses.get(row.ego_pose_token.as_str()).ok_or_else(|| {
                anyhow!(
                    "{} row {:?}: ego_pose_token {:?} is not in {}",
                    sd_path.display(),
                    row.token,
                    row.ego_pose_token,
                    file_name(&ep_path)
                )
            })?;
            if let Some(&(t_prev, _)) = track.last()
                && ep.t_us <= t_prev
            {
                bail!(
                    "{} row {:?} of scene {}: ego pose {:?} has timestamp {} which does not \
                     follow the previous one ({t_prev}) along the {EGO_CHANNEL} chain",
                    sd_path.display(),
                    row.token,
                    scene.name,
                    row.ego_pose_token,
                    ep.t_us
                );
            }
            let yaw = quaternion_yaw(ep.rotation);
            track.push((
                ep.t_us,
                Pose2::new(ep.translation[0], ep.translation[1], yaw),
            ));
            if row.is_key_frame {
                keyframes.push(j);
            }
        }
        let ego = derive_ego_states(&track);

        let mut agents = Vec::with_capacity(annotations[k].len());
        for (id, mut anns) in std::mem::take(&mut annotations[k]) {
            anns.sort_by_key(|a| a.0);
            let cat_token = instance_category[id.as_str()];
            let category = *category_name.get(cat_token).ok_or_else(|| {
                anyhow!(
                    "{} row {id:?}: category_token {cat_token:?} is not in {}",
                    inst_path.display(),
                    file_name(&cat_path)
                )
            })?;
            agents.push(AgentTrack {
                class: AgentClass::from_nuscenes_category(category),
                category: category.to_owned(),
                size: anns[0].2,
                poses: anns
                    .iter()
                    .map(|&(t_us, pose, _)| AgentPose { t_us, pose })
                    .collect(),
                id,
            });
        }
        agents.sort_by(|a, b| a.id.cmp(&b.id));

        let map = if opts.load_maps {
            match maps.get(location) {
                Some(m) => m.clone(),
                None => {
                    let m = load_map(
                        dataroot,
                        location,
                        map_files.get(&scene.log_token).map(String::as_str),
                    )?;
                    maps.insert(location.to_owned(), m.clone());
                    m
                }
            }
        } else {
            None
        };

        out.push(DrivingLog {
            name: scene.name.clone(),
            token: scene.token.clone(),
            location: location.to_owned(),
            ego,
            keyframes,
            agents,
            map,
            lanes: None,
        });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Rows (indices into `lidar`) of a scene's LIDAR_TOP chain: from the scene's first key frame
/// walk `prev` back to the start of the chain, then `next` forward, staying inside the scene.
#[allow(clippy::too_many_arguments)]
fn scene_chain(
    scene: &SceneRow,
    scene_idx: usize,
    scene_path: &Path,
    sd_path: &Path,
    samples: &HashMap<String, (i64, usize)>,
    keyframe_of_sample: &HashMap<String, usize>,
    lidar: &[LidarRow],
    lidar_index: &HashMap<String, usize>,
    other_lidar: &HashSet<String>,
) -> Result<Vec<usize>> {
    match samples.get(scene.first_sample_token.as_str()) {
        None => bail!(
            "{} row {:?} ({}): first_sample_token {:?} is not in sample.json",
            scene_path.display(),
            scene.token,
            scene.name,
            scene.first_sample_token
        ),
        Some(&(_, s)) if s != scene_idx => bail!(
            "{} row {:?} ({}): first_sample_token {:?} belongs to another scene",
            scene_path.display(),
            scene.token,
            scene.name,
            scene.first_sample_token
        ),
        Some(_) => {}
    }
    let Some(&first) = keyframe_of_sample.get(scene.first_sample_token.as_str()) else {
        bail!(
            "{}: no {EGO_CHANNEL} key frame for sample {:?}, the first sample of scene {} \
             (token {:?})",
            sd_path.display(),
            scene.first_sample_token,
            scene.name,
            scene.token
        );
    };
    // Follow one link; `Ok(None)` ends the walk (empty link, or a row of another scene).
    let follow = |from: usize, link: &str, which: &str| -> Result<Option<usize>> {
        if link.is_empty() {
            return Ok(None);
        }
        match lidar_index.get(link) {
            Some(&i) if lidar[i].scene == scene_idx => Ok(Some(i)),
            Some(_) => Ok(None),
            None if other_lidar.contains(link) => Ok(None),
            None => bail!(
                "{} row {:?}: {which} {link:?} is not in {} ({EGO_CHANNEL} rows)",
                sd_path.display(),
                lidar[from].token,
                file_name(sd_path)
            ),
        }
    };
    let limit = lidar.len();
    let mut start = first;
    for steps in 0.. {
        if steps > limit {
            bail!(
                "{}: prev links of scene {} form a cycle at row {:?}",
                sd_path.display(),
                scene.name,
                lidar[start].token
            );
        }
        match follow(start, &lidar[start].prev, "prev")? {
            Some(p) => start = p,
            None => break,
        }
    }
    let mut chain = vec![start];
    let mut cur = start;
    while let Some(n) = follow(cur, &lidar[cur].next, "next")? {
        if chain.len() > limit {
            bail!(
                "{}: next links of scene {} form a cycle at row {:?}",
                sd_path.display(),
                scene.name,
                lidar[n].token
            );
        }
        chain.push(n);
        cur = n;
    }
    Ok(chain)
}

/// `map.json`: the GeoJSON file named for each log, when the row's filename is a GeoJSON.
fn map_files_by_log(tables: &Tables) -> Result<HashMap<String, String>> {
    let (_, rows) = tables.owned::<MapRow>("map.json")?;
    let mut out = HashMap::new();
    for m in rows {
        if m.filename.ends_with(".geojson") {
            for log in m.log_tokens {
                out.insert(log, m.filename.clone());
            }
        }
    }
    Ok(out)
}

/// The drivable area of `location`: the GeoJSON that `map.json` names for the log, else
/// `<dataroot>/maps/drivable_area/<location>.geojson`; `None` (with a warning) when neither
/// exists.
fn load_map(
    dataroot: &Path,
    location: &str,
    from_map_json: Option<&str>,
) -> Result<Option<Arc<DrivableArea>>> {
    let default = dataroot
        .join("maps")
        .join("drivable_area")
        .join(format!("{location}.geojson"));
    let candidates: Vec<PathBuf> = from_map_json
        .map(|f| dataroot.join(f))
        .into_iter()
        .chain([default.clone()])
        .collect();
    match candidates.iter().find(|p| p.is_file()) {
        Some(path) => {
            let area = DrivableArea::load(path).with_context(|| {
                format!(
                    "cannot load the drivable area of {location} from {}",
                    path.display()
                )
            })?;
            Ok(Some(Arc::new(area)))
        }
        None => {
            eprintln!(
                "warning: no drivable-area map for {location} ({} not found); its scenes have no map",
                default.display()
            );
            Ok(None)
        }
    }
}

/// Sub-folders of the data root that look like nuScenes versions (`v1.0-*`).
fn available_versions(dataroot: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dataroot)
        .into_iter()
        .flatten()
        .flatten()
        .filter(|e| e.path().is_dir())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with('v'))
        .collect();
    v.sort();
    v
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Deserialize)]
    struct Row {
        #[allow(dead_code)]
        token: String,
        #[allow(dead_code)]
        translation: [f64; 3],
    }

    fn parse_err(text: &str) -> String {
        let mut n = 0;
        let e = parse_rows(Path::new("/d/ego_pose.json"), text.as_bytes(), |_: Row| {
            n += 1;
            Ok(())
        })
        .unwrap_err();
        format!("{e:#}")
    }

    #[test]
    fn nan_and_infinities_are_named_with_position_and_row() {
        let pretty = "[\n{\n\"token\": \"aa\",\n\"translation\": [\n1.0,\nNaN,\n0.0\n]\n}\n]";
        let e = parse_err(pretty);
        assert!(e.contains("non-finite number (NaN)"), "{e}");
        assert!(e.contains("/d/ego_pose.json at line 6 column 1"), "{e}");
        assert!(e.contains("row token \"aa\""), "{e}");

        let compact = r#"[{"token": "a", "translation": [0, 0, 0]}, {"token": "bb", "translation": [1.0, -Infinity, 0]}]"#;
        let e = parse_err(compact);
        let col = compact.find("-Infinity").unwrap() + 1;
        assert!(
            e.contains(&format!(
                "non-finite number (-Infinity) in /d/ego_pose.json at line 1 column {col}"
            )),
            "{e}"
        );
        assert!(e.contains("row token \"bb\""), "{e}");

        let e = parse_err(r#"[{"token": "c", "translation": [Infinity, 0, 0]}]"#);
        assert!(
            e.contains("non-finite number (Infinity)") && e.contains("column 33"),
            "{e}"
        );
    }

    #[test]
    fn overflow_is_non_finite() {
        let text = r#"[{"token": "t1", "translation": [1e999, 0, 0]}]"#;
        let e = parse_err(text);
        let col = text.find("1e999").unwrap() + 1;
        assert!(e.contains(&format!("non-finite number (1e999 overflows to infinity) in /d/ego_pose.json at line 1 column {col}")), "{e}");
        assert!(e.contains("row token \"t1\""), "{e}");
    }

    #[test]
    fn truncation_and_bad_rows() {
        let e = parse_err("[\n{\n\"token\": \"x\",\n\"translation\": [1");
        assert!(
            e.contains("malformed JSON in /d/ego_pose.json at line 4") && e.contains("truncated"),
            "{e}"
        );
        let e = parse_err(r#"[{"token": "y", "translation": [1, 2]}]"#);
        assert!(
            e.contains("invalid row in /d/ego_pose.json at line 1"),
            "{e}"
        );
        let e = parse_err(r#"[{"token": "z"}]"#);
        assert!(
            e.contains("missing field `translation`") && e.contains("row token \"z\""),
            "{e}"
        );
        let e = parse_err(r#"{"token": "z"}"#);
        assert!(e.contains("/d/ego_pose.json") && e.contains("array"), "{e}");
        let e = parse_err("[] x");
        assert!(e.contains("trailing characters"), "{e}");
        let e = parse_err("");
        assert!(e.contains("/d/ego_pose.json"), "{e}");
    }

    #[test]
    fn unknown_fields_are_ignored_and_rows_streamed() {
        let text = r#"[{"token": "a", "x": {"n": [1, 2]}, "translation": [1, 2, 3]}, {"translation": [4, 5, 6], "token": "b"}]"#;
        let mut got = Vec::new();
        parse_rows(Path::new("t.json"), text.as_bytes(), |r: Row| {
            got.push(r.token);
            Ok(())
        })
        .unwrap();
        assert_eq!(got, ["a", "b"]);
    }

    #[test]
    fn row_errors_pass_through() {
        let text = r#"[{"token": "a", "translation": [1, 2, 3]}]"#;
        let e = parse_rows(Path::new("t.json"), text.as_bytes(), |_: Row| {
            bail!("custom problem")
        })
        .unwrap_err();
        assert_eq!(e.to_string(), "custom problem");
    }

    #[test]
    fn check_finite_names_row_and_field() {
        let e = check_finite(Path::new("/d/x.json"), "tok", "size", &[1.0, f64::NAN, 2.0])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/d/x.json")
                && e.contains("\"tok\"")
                && e.contains("size")
                && e.contains("NaN"),
            "{e}"
        );
    }
}
