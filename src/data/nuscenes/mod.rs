//! Loader for nuScenes tables in the official JSON schema (`v1.0-mini`, `v1.0-trainval`).
//!
//! Reads `<dataroot>/<version>/{scene,sample,sample_data,ego_pose,sample_annotation,instance,
//! category,log,calibrated_sensor,sensor}.json` (and `map.json` when maps are loaded) and builds
//! one [`DrivingLog`] per scene.
//!
//! The tables of a full download are large (trainval's `sample_data.json` holds every camera,
//! radar and lidar sweep: 1.3 GB), so [`load_nuscenes`] first tries a fast path (`fast.rs`,
//! `scan.rs`): the three big tables are streamed in 128 KiB chunks, in parts on threads, and
//! only the rows used are kept, compactly. It declines anything outside its subset of JSON or
//! any check that fails, and then the reference loader ([`load_nuscenes_reference`]) runs:
//! each table parsed by serde_json in one pass into typed rows that borrow from the file's
//! bytes, only the fields used read, unknown fields ignored, only the rows needed kept. Both
//! give the same logs; errors are always the reference's. Every lookup goes through a hash
//! map, so either load is linear in the size of the tables. A UTF-8 byte-order mark at the
//! start of a table is skipped (line and column numbers then count from after it, as editors
//! show them); a UTF-16 one is an error.
//!
//! Bad input gives an error that names the file and, where possible, the row token, the
//! missing token, or the line and column of the problem.
//!
//! # Cross-checks between the tables
//!
//! The tables are checked against each other for the selected scenes (rows of other scenes
//! are only looked up, not checked), and each failure names the table, the token(s) and both
//! values:
//!
//! * **Sample chain.** From the scene's `first_sample_token`, the `next` links visit every
//!   sample of the scene (and no other), each `prev` points back, the times strictly increase,
//!   and the chain ends at `last_sample_token` (when the scene row has one).
//! * **Samples against ego poses.** Every sample has exactly one `LIDAR_TOP` key frame on the
//!   scene's lidar chain, and the timestamp of that key frame's ego pose is within
//!   [`MAX_SAMPLE_EGO_OFFSET_US`] (50 ms) of the sample's timestamp.
//! * **Ego track.** Ego-pose times strictly increase along the lidar chain.
//! * **Annotations.** `sample_annotation` rows carry no timestamp of their own: an annotation's
//!   time *is* its sample's time, so what can be checked is that this time is consistent. The
//!   `next` link of an annotation leads to an annotation of the same instance, in the same
//!   scene, at a strictly later sample, whose `prev` points back (and `prev` links likewise);
//!   an instance has at most one annotation per sample; and all annotations of an instance
//!   (in any scene) lie in one scene.
//! * **Time arithmetic** is checked (`checked_sub`, no wrapping casts). Every timestamp used
//!   must lie within ±[`MAX_ABS_TIMESTAMP_US`] (2⁶¹ µs, about 73 000 years around 1970), so no
//!   difference of two of them can overflow in later code either.
//!
//! # Physical ranges
//!
//! Finite but impossible values of the rows that are used are refused with the file, token,
//! field and value: coordinates (`translation`) outside ±[`MAX_ABS_COORDINATE_M`] (10⁷ m),
//! rotations that are not unit quaternions within [`UNIT_QUATERNION_TOLERANCE`]
//! (`| |q| − 1 | ≤ 10⁻³`), and box sizes outside (0, [`MAX_BOX_SIZE_M`]) (50 m).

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

mod digest;
mod fast;
mod scan;
pub use digest::{log_digest, logs_digest};

/// The sensor channel whose `sample_data` chain gives the ego track.
pub const EGO_CHANNEL: &str = "LIDAR_TOP";
/// Largest accepted |coordinate| of a `translation`, metres (the GeoJSON maps use the same).
pub const MAX_ABS_COORDINATE_M: f64 = crate::map::MAX_ABS_COORDINATE_M;
/// Largest accepted `| |q| − 1 |` of a rotation quaternion.
pub const UNIT_QUATERNION_TOLERANCE: f64 = 1e-3;
/// Box sizes must be positive and below this, metres.
pub const MAX_BOX_SIZE_M: f64 = 50.0;
/// Largest accepted |sample time − time of the ego pose of its LIDAR_TOP key frame|, µs.
pub const MAX_SAMPLE_EGO_OFFSET_US: i64 = 50_000;
/// Largest accepted |timestamp|, µs (2⁶¹): any difference of two fits an `i64` with room.
pub const MAX_ABS_TIMESTAMP_US: i64 = 1 << 61;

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
    #[serde(default)]
    last_sample_token: String,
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
    #[serde(borrow)]
    prev: Cow<'a, str>,
    #[serde(borrow)]
    next: Cow<'a, str>,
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
    #[serde(borrow)]
    prev: Cow<'a, str>,
    #[serde(borrow)]
    next: Cow<'a, str>,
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

/// A sample: its time, scene (index into the scene list) and chain links.
struct Sample {
    t_us: i64,
    scene: usize,
    prev: String,
    next: String,
}

/// A kept LIDAR_TOP `sample_data` row.
struct LidarRow {
    token: String,
    /// Index into the full scene list of the scene of this row's sample.
    scene: usize,
    sample: String,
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

/// One annotation of an instance in a scene.
struct Annotation {
    token: String,
    t_us: i64,
    pose: Pose2,
    size: [f64; 3],
}

/// Annotations of one scene by instance token.
type SceneAnnotations = HashMap<String, Vec<Annotation>>;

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

    let bytes = strip_bom(path, bytes)?;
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

/// A table's bytes without a leading UTF-8 byte-order mark; a UTF-16 mark is an error.
fn strip_bom<'a>(path: &Path, bytes: &'a [u8]) -> Result<&'a [u8]> {
    if let Some(rest) = bytes.strip_prefix(b"\xEF\xBB\xBF") {
        return Ok(rest);
    }
    if bytes.starts_with(b"\xFF\xFE") || bytes.starts_with(b"\xFE\xFF") {
        bail!(
            "{} starts with a UTF-16 byte-order mark: nuScenes tables must be UTF-8 JSON",
            path.display()
        );
    }
    Ok(bytes)
}

/// Reject coordinates outside ±[`MAX_ABS_COORDINATE_M`].
fn check_coordinates(path: &Path, token: &str, field: &str, values: &[f64]) -> Result<()> {
    if values.iter().any(|v| v.abs() > MAX_ABS_COORDINATE_M) {
        bail!(
            "{}: row {token:?} field `{field}` = {values:?} is outside the physical range: \
             coordinates must lie within ±{MAX_ABS_COORDINATE_M:e} m",
            path.display()
        );
    }
    Ok(())
}

/// Reject a rotation that is not a unit quaternion within [`UNIT_QUATERNION_TOLERANCE`].
fn check_rotation(path: &Path, token: &str, field: &str, q: &[f64; 4]) -> Result<()> {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    if !((norm - 1.0).abs() <= UNIT_QUATERNION_TOLERANCE) {
        bail!(
            "{}: row {token:?} field `{field}` = {q:?} is not a unit quaternion (norm {norm}; \
             | |q| - 1 | must be at most {UNIT_QUATERNION_TOLERANCE:e})",
            path.display()
        );
    }
    Ok(())
}

/// Reject box sizes that are not in (0, [`MAX_BOX_SIZE_M`]).
fn check_size(path: &Path, token: &str, field: &str, size: &[f64; 3]) -> Result<()> {
    if size.iter().any(|&v| !(v > 0.0 && v < MAX_BOX_SIZE_M)) {
        bail!(
            "{}: row {token:?} field `{field}` = {size:?} is outside the physical range: box \
             sizes must be > 0 and < {MAX_BOX_SIZE_M} m",
            path.display()
        );
    }
    Ok(())
}

/// Reject timestamps outside ±[`MAX_ABS_TIMESTAMP_US`].
fn check_timestamp(path: &Path, token: &str, field: &str, t_us: i64) -> Result<()> {
    if t_us.checked_abs().is_none_or(|a| a > MAX_ABS_TIMESTAMP_US) {
        bail!(
            "{}: row {token:?} field `{field}` = {t_us} is outside the accepted range of \
             ±{MAX_ABS_TIMESTAMP_US} µs (2^61)",
            path.display()
        );
    }
    Ok(())
}

/// `a − b` in µs, or an error saying which difference overflows.
fn time_diff(a: i64, b: i64, what: impl FnOnce() -> String) -> Result<i64> {
    a.checked_sub(b).ok_or_else(|| {
        anyhow!(
            "time difference overflows an i64 ({a} - {b} µs): {}",
            what()
        )
    })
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
/// version folder or table file, malformed JSON, non-finite numbers, values outside the
/// physical ranges, tables that disagree with each other (see the module docs), dangling or
/// duplicate tokens, and unknown scene names in [`LoadOptions::scenes`].
///
/// Valid tables are read by a streaming fast path (`fast.rs`: the big tables in chunks, only
/// the rows used kept, two threads); on anything unusual or wrong it hands over to
/// [`load_nuscenes_reference`], which gives the same logs or the error.
pub fn load_nuscenes(dataroot: &Path, opts: &LoadOptions) -> Result<Vec<DrivingLog>> {
    match fast::load(dataroot, opts, fast::default_threads()) {
        Ok(logs) => Ok(logs),
        Err(fast::Failure::Map(e)) => Err(e),
        Err(fast::Failure::Declined(_)) => load_nuscenes_reference(dataroot, opts),
    }
}

/// What [`load_nuscenes_fast`] did.
#[derive(Debug)]
pub enum FastLoad {
    /// The fast path loaded the tables.
    Loaded(Vec<DrivingLog>),
    /// It declined, for this reason; [`load_nuscenes`] would now run the reference.
    Declined(String),
}

/// The fast path of [`load_nuscenes`] alone (for tests and benchmarks), reading each big
/// table in up to `threads` parts at once: the logs, or why it declined. An error is a map
/// that failed to load after every table check passed.
#[doc(hidden)]
pub fn load_nuscenes_fast(dataroot: &Path, opts: &LoadOptions, threads: usize) -> Result<FastLoad> {
    match fast::load(dataroot, opts, threads.max(1)) {
        Ok(logs) => Ok(FastLoad::Loaded(logs)),
        Err(fast::Failure::Map(e)) => Err(e),
        Err(fast::Failure::Declined(d)) => Ok(FastLoad::Declined(d.0)),
    }
}

/// The reference loader: every table parsed by serde_json in one pass from a whole-file
/// buffer, every error worded with its file, row, line and column. [`load_nuscenes`] runs it
/// when its fast path declines; the two give the same logs (`tests/loader_trainval.rs`).
/// Same contract as [`load_nuscenes`]; it holds a whole big table in memory at a time
/// (1.3 GB for trainval's `sample_data.json`).
pub fn load_nuscenes_reference(dataroot: &Path, opts: &LoadOptions) -> Result<Vec<DrivingLog>> {
    let tables = open_tables(dataroot, opts)?;
    let scenes = read_scenes(&tables, opts)?;
    let locations = read_locations(&tables)?;
    let samples = read_samples(&tables, &scenes)?;
    let sample_chains = scenes
        .selected
        .iter()
        .map(|&si| sample_chain(&scenes, si, &samples))
        .collect::<Result<Vec<_>>>()?;
    let lidar = read_lidar(&tables, &scenes, &samples)?;
    let ego_poses = read_ego_poses(&tables, &lidar)?;
    let instances = read_instances(&tables)?;
    let mut annotations = read_annotations(&tables, &scenes, &samples, &instances)?;
    let map_files = if opts.load_maps {
        map_files_by_log(&tables)?
    } else {
        HashMap::new()
    };

    let mut maps: HashMap<String, Option<Arc<DrivableArea>>> = HashMap::new();
    let mut out = Vec::with_capacity(scenes.selected.len());
    for (k, &si) in scenes.selected.iter().enumerate() {
        let scene = &scenes.rows[si];
        let location = locations.of(scene, &scenes.path)?;
        let (ego, keyframes) =
            ego_track(si, &scenes, &samples, &sample_chains[k], &lidar, &ego_poses)?;
        let agents = agent_tracks(std::mem::take(&mut annotations[k]), &instances)?;
        let map = if opts.load_maps {
            let from_map_json = map_files.get(&scene.log_token).map(String::as_str);
            scene_map(dataroot, location, from_map_json, &mut maps)?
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
            source: crate::data::types::LogSource::Nuscenes,
        });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// The table folder, after checking the data root and version folder.
fn open_tables(dataroot: &Path, opts: &LoadOptions) -> Result<Tables> {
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
    Ok(Tables { dir })
}

// --- scenes and logs.

/// `scene.json` and the selection.
struct Scenes {
    path: PathBuf,
    rows: Vec<SceneRow>,
    index: HashMap<String, usize>,
    /// Indices into `rows` of the selected scenes, in selection order.
    selected: Vec<usize>,
    /// Position in `selected` of each scene, by index into `rows`.
    sel_of: Vec<Option<usize>>,
}

fn read_scenes(tables: &Tables, opts: &LoadOptions) -> Result<Scenes> {
    let (path, rows) = tables.owned::<SceneRow>("scene.json")?;
    let mut index = HashMap::with_capacity(rows.len());
    let mut by_name: HashMap<&str, usize> = HashMap::with_capacity(rows.len());
    for (i, s) in rows.iter().enumerate() {
        if index.insert(s.token.clone(), i).is_some() {
            bail!(
                "{}: token {:?} appears in two rows",
                path.display(),
                s.token
            );
        }
        if let Some(j) = by_name.insert(s.name.as_str(), i) {
            bail!(
                "{}: rows {:?} and {:?} have the same name {:?}",
                path.display(),
                rows[j].token,
                s.token,
                s.name
            );
        }
    }
    let selected: Vec<usize> = match &opts.scenes {
        None => (0..rows.len()).collect(),
        Some(names) => {
            let mut seen = HashSet::new();
            let mut out = Vec::new();
            for name in names {
                let &i = by_name.get(name.as_str()).ok_or_else(|| {
                    anyhow!(
                        "unknown scene name {name:?}: not in {} ({} scenes in {})",
                        path.display(),
                        rows.len(),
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
    let mut sel_of = vec![None; rows.len()];
    for (k, &i) in selected.iter().enumerate() {
        sel_of[i] = Some(k);
    }
    Ok(Scenes {
        path,
        rows,
        index,
        selected,
        sel_of,
    })
}

/// `log.json`: the location of each log.
struct Locations {
    path: PathBuf,
    of: HashMap<String, String>,
}

fn read_locations(tables: &Tables) -> Result<Locations> {
    let (path, logs) = tables.owned::<LogRow>("log.json")?;
    let of = logs.into_iter().map(|l| (l.token, l.location)).collect();
    Ok(Locations { path, of })
}

impl Locations {
    fn of(&self, scene: &SceneRow, scene_path: &Path) -> Result<&str> {
        self.of
            .get(&scene.log_token)
            .map(String::as_str)
            .ok_or_else(|| {
                anyhow!(
                    "{} row {:?} ({}): log_token {:?} is not in {}",
                    scene_path.display(),
                    scene.token,
                    scene.name,
                    scene.log_token,
                    file_name(&self.path)
                )
            })
    }
}

// --- samples.

/// `sample.json`: every sample, and the number of samples of each scene.
struct Samples {
    path: PathBuf,
    rows: HashMap<String, Sample>,
    per_scene: Vec<usize>,
}

fn read_samples(tables: &Tables, scenes: &Scenes) -> Result<Samples> {
    let (path, bytes) = tables.read("sample.json")?;
    let mut rows: HashMap<String, Sample> = HashMap::new();
    let mut per_scene = vec![0; scenes.rows.len()];
    parse_rows(&path, &bytes, |r: SampleRow<'_>| {
        let &scene = scenes.index.get(r.scene_token.as_ref()).ok_or_else(|| {
            anyhow!(
                "{} row {:?}: scene_token {:?} is not in {}",
                path.display(),
                r.token,
                r.scene_token,
                file_name(&scenes.path)
            )
        })?;
        if scenes.sel_of[scene].is_some() {
            check_timestamp(&path, &r.token, "timestamp", r.timestamp)?;
        }
        per_scene[scene] += 1;
        let sample = Sample {
            t_us: r.timestamp,
            scene,
            prev: r.prev.into_owned(),
            next: r.next.into_owned(),
        };
        if rows.insert(r.token.to_string(), sample).is_some() {
            bail!(
                "{}: token {:?} appears in two rows",
                path.display(),
                r.token
            );
        }
        Ok(())
    })?;
    Ok(Samples {
        path,
        rows,
        per_scene,
    })
}

/// The samples of scene `si` in chain order (`first_sample_token` → `next` …), checked as the
/// module docs say.
fn sample_chain(scenes: &Scenes, si: usize, samples: &Samples) -> Result<Vec<String>> {
    let scene = &scenes.rows[si];
    let (sp, name) = (samples.path.display(), &scene.name);
    let first = &scene.first_sample_token;
    let mut cur_s = match samples.rows.get(first) {
        None => bail!(
            "{} row {:?} ({name}): first_sample_token {first:?} is not in {}",
            scenes.path.display(),
            scene.token,
            file_name(&samples.path)
        ),
        Some(s) if s.scene != si => bail!(
            "{} row {:?} ({name}): first_sample_token {first:?} belongs to another scene",
            scenes.path.display(),
            scene.token
        ),
        Some(s) if !s.prev.is_empty() => bail!(
            "{sp} row {first:?}: the first sample of scene {name} has prev {:?} (should be empty)",
            s.prev
        ),
        Some(s) => s,
    };
    let mut chain = vec![first.clone()];
    while !cur_s.next.is_empty() {
        let (cur, next) = (chain.last().unwrap_or(first), &cur_s.next);
        let Some(n) = samples.rows.get(next) else {
            bail!(
                "{sp} row {cur:?}: next {next:?} is not in {}",
                file_name(&samples.path)
            );
        };
        if n.scene != si {
            bail!(
                "{sp} row {cur:?}: next {next:?} belongs to scene {}, not to scene {name}",
                scenes.rows[n.scene].name
            );
        }
        // Strictly increasing times also rule out cycles.
        if n.t_us <= cur_s.t_us {
            bail!(
                "{sp}: on the sample chain of scene {name}, row {next:?} (timestamp {}) follows \
                 row {cur:?} (timestamp {}) but is not later; sample times must strictly increase \
                 along first_sample_token -> next",
                n.t_us,
                cur_s.t_us
            );
        }
        if n.prev != *cur {
            bail!(
                "{sp} row {next:?}: prev is {:?}, but the row is the next of {cur:?}",
                n.prev
            );
        }
        chain.push(next.clone());
        cur_s = n;
    }
    let last = chain.last().unwrap_or(first);
    if !scene.last_sample_token.is_empty() && scene.last_sample_token != *last {
        bail!(
            "{} row {:?} ({name}): last_sample_token is {:?}, but the sample chain from \
             first_sample_token ends at {last:?} in {}",
            scenes.path.display(),
            scene.token,
            scene.last_sample_token,
            file_name(&samples.path)
        );
    }
    if chain.len() != samples.per_scene[si] {
        let on: HashSet<&str> = chain.iter().map(String::as_str).collect();
        let off = samples
            .rows
            .iter()
            .filter(|(t, s)| s.scene == si && !on.contains(t.as_str()))
            .map(|(t, _)| t.as_str())
            .min()
            .unwrap_or("?");
        bail!(
            "{sp} row {off:?} belongs to scene {name} but is not on its sample chain \
             (first_sample_token -> next visits {} of its {} samples)",
            chain.len(),
            samples.per_scene[si]
        );
    }
    Ok(chain)
}

// --- sensors, sample_data and ego poses.

/// The kept LIDAR_TOP `sample_data` rows.
struct Lidar {
    path: PathBuf,
    rows: Vec<LidarRow>,
    index: HashMap<String, usize>,
    /// Tokens of LIDAR_TOP rows outside the selection, to tell them from dangling tokens.
    other: HashSet<String>,
    /// The first LIDAR_TOP key-frame row of each sample of the selection.
    keyframe_of_sample: HashMap<String, usize>,
}

/// Whether each calibrated sensor is a LIDAR_TOP one, with the path of its table.
fn lidar_calibrations(tables: &Tables) -> Result<(PathBuf, HashMap<String, bool>)> {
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
    let mut is_lidar = HashMap::with_capacity(calibs.len());
    for c in calibs {
        let channel = channel_of.get(c.sensor_token.as_str()).ok_or_else(|| {
            anyhow!(
                "{} row {:?}: sensor_token {:?} is not in {}",
                calib_path.display(),
                c.token,
                c.sensor_token,
                file_name(&sensor_path)
            )
        })?;
        is_lidar.insert(c.token, *channel == EGO_CHANNEL);
    }
    Ok((calib_path, is_lidar))
}

fn read_lidar(tables: &Tables, scenes: &Scenes, samples: &Samples) -> Result<Lidar> {
    let (calib_path, is_lidar) = lidar_calibrations(tables)?;
    let (path, bytes) = tables.read("sample_data.json")?;
    let mut l = Lidar {
        path: path.clone(),
        rows: Vec::new(),
        index: HashMap::new(),
        other: HashSet::new(),
        keyframe_of_sample: HashMap::new(),
    };
    parse_rows(&path, &bytes, |r: SampleDataRow<'_>| {
        let &lidar_row = is_lidar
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
        let scene = samples
            .rows
            .get(r.sample_token.as_ref())
            .map(|s| s.scene)
            .ok_or_else(|| {
                anyhow!(
                    "{} row {:?}: sample_token {:?} is not in {}",
                    path.display(),
                    r.token,
                    r.sample_token,
                    file_name(&samples.path)
                )
            })?;
        if scenes.sel_of[scene].is_none() {
            l.other.insert(r.token.into_owned());
            return Ok(());
        }
        if r.is_key_frame && !l.keyframe_of_sample.contains_key(r.sample_token.as_ref()) {
            l.keyframe_of_sample
                .insert(r.sample_token.to_string(), l.rows.len());
        }
        if l.index.insert(r.token.to_string(), l.rows.len()).is_some() {
            bail!(
                "{}: token {:?} appears in two rows",
                path.display(),
                r.token
            );
        }
        l.rows.push(LidarRow {
            token: r.token.into_owned(),
            scene,
            sample: r.sample_token.into_owned(),
            ego_pose_token: r.ego_pose_token.into_owned(),
            is_key_frame: r.is_key_frame,
            prev: r.prev.into_owned(),
            next: r.next.into_owned(),
        });
        Ok(())
    })?;
    Ok(l)
}

/// The ego poses referenced by the kept LIDAR_TOP rows.
struct EgoPoses {
    path: PathBuf,
    rows: HashMap<String, EgoPose>,
}

fn read_ego_poses(tables: &Tables, lidar: &Lidar) -> Result<EgoPoses> {
    let needed: HashSet<&str> = lidar
        .rows
        .iter()
        .map(|r| r.ego_pose_token.as_str())
        .collect();
    let mut rows: HashMap<String, EgoPose> = HashMap::with_capacity(needed.len());
    let (path, bytes) = tables.read("ego_pose.json")?;
    parse_rows(&path, &bytes, |r: EgoPoseRow<'_>| {
        if !needed.contains(r.token.as_ref()) {
            return Ok(());
        }
        check_finite(&path, &r.token, "translation", &r.translation)?;
        check_finite(&path, &r.token, "rotation", &r.rotation)?;
        check_coordinates(&path, &r.token, "translation", &r.translation)?;
        check_rotation(&path, &r.token, "rotation", &r.rotation)?;
        check_timestamp(&path, &r.token, "timestamp", r.timestamp)?;
        let pose = EgoPose {
            t_us: r.timestamp,
            translation: r.translation,
            rotation: r.rotation,
        };
        if rows.insert(r.token.to_string(), pose).is_some() {
            bail!(
                "{}: token {:?} appears in two rows",
                path.display(),
                r.token
            );
        }
        Ok(())
    })?;
    Ok(EgoPoses { path, rows })
}

impl EgoPoses {
    /// The ego pose of a LIDAR_TOP row; a dangling token names both tables.
    fn of(&self, row: &LidarRow, sd_path: &Path) -> Result<&EgoPose> {
        self.rows.get(&row.ego_pose_token).ok_or_else(|| {
            anyhow!(
                "{} row {:?}: ego_pose_token {:?} is not in {}",
                sd_path.display(),
                row.token,
                row.ego_pose_token,
                file_name(&self.path)
            )
        })
    }
}

/// The ego track and key-frame indices of scene `si`, with the checks of the module docs
/// (ego times increase along the chain; each sample of `sample_chain` has exactly one key frame
/// on the chain, with an ego pose within 50 ms of the sample's time).
fn ego_track(
    si: usize,
    scenes: &Scenes,
    samples: &Samples,
    sample_chain: &[String],
    lidar: &Lidar,
    ego_poses: &EgoPoses,
) -> Result<(Vec<crate::data::types::EgoState>, Vec<usize>)> {
    let scene = &scenes.rows[si];
    let sd = lidar.path.display();
    let rows = lidar_chain(scene, si, lidar)?;
    let mut track: Vec<(i64, Pose2)> = Vec::with_capacity(rows.len());
    let mut keyframes = Vec::new();
    for (j, &ri) in rows.iter().enumerate() {
        let row = &lidar.rows[ri];
        let ep = ego_poses.of(row, &lidar.path)?;
        if let Some(&(t_prev, _)) = track.last()
            && ep.t_us <= t_prev
        {
            bail!(
                "{sd} row {:?} of scene {}: ego pose {:?} has timestamp {} which does not \
                 follow the previous one ({t_prev}) along the {EGO_CHANNEL} chain",
                row.token,
                scene.name,
                row.ego_pose_token,
                ep.t_us
            );
        }
        track.push((
            ep.t_us,
            Pose2::new(
                ep.translation[0],
                ep.translation[1],
                quaternion_yaw(ep.rotation),
            ),
        ));
        if row.is_key_frame {
            let first = lidar.keyframe_of_sample.get(&row.sample).copied();
            if first != Some(ri) {
                bail!(
                    "{sd} row {:?} of scene {}: a second {EGO_CHANNEL} key frame of sample {:?} \
                     (the first is {:?})",
                    row.token,
                    scene.name,
                    row.sample,
                    first.map_or("?", |f| lidar.rows[f].token.as_str())
                );
            }
            keyframes.push(j);
        }
    }
    let on_chain: HashSet<usize> = keyframes.iter().map(|&j| rows[j]).collect();
    for s in sample_chain {
        check_sample_keyframe(s, &scene.name, samples, lidar, &on_chain, ego_poses)?;
    }
    Ok((derive_ego_states(&track), keyframes))
}

/// Sample `s` has its LIDAR_TOP key frame on the scene's chain, and the ego pose of that key
/// frame is within [`MAX_SAMPLE_EGO_OFFSET_US`] of the sample's time.
fn check_sample_keyframe(
    s: &str,
    scene_name: &str,
    samples: &Samples,
    lidar: &Lidar,
    on_chain: &HashSet<usize>,
    ego_poses: &EgoPoses,
) -> Result<()> {
    let sd = lidar.path.display();
    let Some(&kf) = lidar.keyframe_of_sample.get(s) else {
        bail!("{sd}: no {EGO_CHANNEL} key frame for sample {s:?} of scene {scene_name}");
    };
    let row = &lidar.rows[kf];
    if !on_chain.contains(&kf) {
        bail!(
            "{sd} row {:?}: the {EGO_CHANNEL} key frame of sample {s:?} is not on the \
             {EGO_CHANNEL} prev/next chain of scene {scene_name}",
            row.token
        );
    }
    let ep = ego_poses.of(row, &lidar.path)?;
    let t_s = samples.rows[s].t_us;
    let d = time_diff(t_s, ep.t_us, || {
        format!("sample {s:?} against ego pose {:?}", row.ego_pose_token)
    })?;
    if d.unsigned_abs() > MAX_SAMPLE_EGO_OFFSET_US.unsigned_abs() {
        bail!(
            "{} row {s:?} (timestamp {t_s}) and {} row {:?} (timestamp {}), the ego pose of its \
             {EGO_CHANNEL} key frame {:?} in {}, are {} µs apart: a sample must be within \
             {} ms of its key frame's ego pose",
            samples.path.display(),
            ego_poses.path.display(),
            row.ego_pose_token,
            ep.t_us,
            row.token,
            file_name(&lidar.path),
            d.unsigned_abs(),
            MAX_SAMPLE_EGO_OFFSET_US / 1000
        );
    }
    Ok(())
}

/// Rows (indices into `lidar.rows`) of a scene's LIDAR_TOP chain: from the key frame of the
/// scene's first sample (checked by [`sample_chain`]) walk `prev` back to the start of the
/// chain, then `next` forward, staying inside the scene.
fn lidar_chain(scene: &SceneRow, scene_idx: usize, lidar: &Lidar) -> Result<Vec<usize>> {
    let sd_path = &lidar.path;
    let Some(&first) = lidar
        .keyframe_of_sample
        .get(scene.first_sample_token.as_str())
    else {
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
        match lidar.index.get(link) {
            Some(&i) if lidar.rows[i].scene == scene_idx => Ok(Some(i)),
            Some(_) => Ok(None),
            None if lidar.other.contains(link) => Ok(None),
            None => bail!(
                "{} row {:?}: {which} {link:?} is not in {} ({EGO_CHANNEL} rows)",
                sd_path.display(),
                lidar.rows[from].token,
                file_name(sd_path)
            ),
        }
    };
    let limit = lidar.rows.len();
    let mut start = first;
    for steps in 0.. {
        if steps > limit {
            bail!(
                "{}: prev links of scene {} form a cycle at row {:?}",
                sd_path.display(),
                scene.name,
                lidar.rows[start].token
            );
        }
        match follow(start, &lidar.rows[start].prev, "prev")? {
            Some(p) => start = p,
            None => break,
        }
    }
    let mut chain = vec![start];
    let mut cur = start;
    while let Some(n) = follow(cur, &lidar.rows[cur].next, "next")? {
        if chain.len() > limit {
            bail!(
                "{}: next links of scene {} form a cycle at row {:?}",
                sd_path.display(),
                scene.name,
                lidar.rows[n].token
            );
        }
        chain.push(n);
        cur = n;
    }
    Ok(chain)
}

// --- instances, categories and annotations.

/// `instance.json` and `category.json`: the category token of each instance, and the name of
/// each category.
struct Instances {
    path: PathBuf,
    category_path: PathBuf,
    category_of: HashMap<String, String>,
    category_name: HashMap<String, String>,
}

fn read_instances(tables: &Tables) -> Result<Instances> {
    let (category_path, categories) = tables.owned::<CategoryRow>("category.json")?;
    let (path, instances) = tables.owned::<InstanceRow>("instance.json")?;
    Ok(Instances {
        path,
        category_path,
        category_of: instances
            .into_iter()
            .map(|i| (i.token, i.category_token))
            .collect(),
        category_name: categories.into_iter().map(|c| (c.token, c.name)).collect(),
    })
}

/// A kept annotation row (of a selected scene) and its sample's time.
struct KeptAnnotation<'a> {
    row: AnnotationRow<'a>,
    /// Position of the scene in the selection.
    k: usize,
    t_us: i64,
}

/// The annotations of the selected scenes, grouped per scene (by selection position) and
/// instance, each instance's sorted by time; with the checks of the module docs.
fn read_annotations(
    tables: &Tables,
    scenes: &Scenes,
    samples: &Samples,
    instances: &Instances,
) -> Result<Vec<SceneAnnotations>> {
    let (path, bytes) = tables.read("sample_annotation.json")?;
    let mut kept: Vec<KeptAnnotation<'_>> = Vec::new();
    // Scene and first annotation of every instance, over all rows.
    let mut scene_of_instance: HashMap<Cow<'_, str>, (usize, Cow<'_, str>)> = HashMap::new();
    parse_rows(&path, &bytes, |r: AnnotationRow<'_>| {
        let sample = samples.rows.get(r.sample_token.as_ref()).ok_or_else(|| {
            anyhow!(
                "{} row {:?}: sample_token {:?} is not in {}",
                path.display(),
                r.token,
                r.sample_token,
                file_name(&samples.path)
            )
        })?;
        match scene_of_instance.get(&r.instance_token) {
            Some((s, first)) if *s != sample.scene => bail!(
                "{} row {:?}: instance {:?} is annotated in scene {} (row {first:?}) and in \
                 scene {}; an instance belongs to one scene",
                path.display(),
                r.token,
                r.instance_token,
                scenes.rows[*s].name,
                scenes.rows[sample.scene].name
            ),
            Some(_) => {}
            None => {
                scene_of_instance.insert(r.instance_token.clone(), (sample.scene, r.token.clone()));
            }
        }
        let Some(k) = scenes.sel_of[sample.scene] else {
            return Ok(());
        };
        if !instances
            .category_of
            .contains_key(r.instance_token.as_ref())
        {
            bail!(
                "{} row {:?}: instance_token {:?} is not in {}",
                path.display(),
                r.token,
                r.instance_token,
                file_name(&instances.path)
            );
        }
        check_annotation_values(&path, &r)?;
        kept.push(KeptAnnotation {
            row: r,
            k,
            t_us: sample.t_us,
        });
        Ok(())
    })?;
    check_annotation_links(&path, &kept, scenes)?;

    let mut out: Vec<SceneAnnotations> =
        (0..scenes.selected.len()).map(|_| HashMap::new()).collect();
    for a in kept {
        let entry = Annotation {
            token: a.row.token.into_owned(),
            t_us: a.t_us,
            pose: Pose2::new(
                a.row.translation[0],
                a.row.translation[1],
                quaternion_yaw(a.row.rotation),
            ),
            size: a.row.size,
        };
        out[a.k]
            .entry(a.row.instance_token.into_owned())
            .or_default()
            .push(entry);
    }
    for scene in &mut out {
        let mut by_instance: Vec<_> = scene.iter_mut().collect();
        by_instance.sort_by(|a, b| a.0.cmp(b.0));
        for (instance, anns) in by_instance {
            anns.sort_by_key(|a| a.t_us);
            if let Some(w) = anns.windows(2).find(|w| w[0].t_us == w[1].t_us) {
                bail!(
                    "{}: rows {:?} and {:?} both annotate instance {instance:?} at time {} (the \
                     same sample); an instance has at most one annotation per sample",
                    path.display(),
                    w[0].token,
                    w[1].token,
                    w[0].t_us
                );
            }
        }
    }
    Ok(out)
}

/// Finite values in the physical ranges.
fn check_annotation_values(path: &Path, r: &AnnotationRow<'_>) -> Result<()> {
    check_finite(path, &r.token, "translation", &r.translation)?;
    check_finite(path, &r.token, "size", &r.size)?;
    check_finite(path, &r.token, "rotation", &r.rotation)?;
    check_coordinates(path, &r.token, "translation", &r.translation)?;
    check_size(path, &r.token, "size", &r.size)?;
    check_rotation(path, &r.token, "rotation", &r.rotation)
}

/// The `prev`/`next` links of the kept annotations: same instance, same scene, strictly later
/// sample for `next`, and each link answered by the other row's opposite link.
fn check_annotation_links(path: &Path, kept: &[KeptAnnotation<'_>], scenes: &Scenes) -> Result<()> {
    let file = path.display();
    let mut index: HashMap<&str, usize> = HashMap::with_capacity(kept.len());
    for (i, a) in kept.iter().enumerate() {
        if index.insert(a.row.token.as_ref(), i).is_some() {
            bail!("{file}: token {:?} appears in two rows", a.row.token);
        }
    }
    for a in kept {
        let (tok, scene) = (&a.row.token, &scenes.rows[scenes.selected[a.k]].name);
        for (which, link, back) in [("next", &a.row.next, "prev"), ("prev", &a.row.prev, "next")] {
            if link.is_empty() {
                continue;
            }
            let Some(&j) = index.get(link.as_ref()) else {
                bail!(
                    "{file} row {tok:?}: {which} {link:?} is not an annotation of scene {scene} \
                     (it is not in {} or belongs to another scene)",
                    file_name(path)
                );
            };
            let b = &kept[j];
            if b.k != a.k {
                bail!(
                    "{file} row {tok:?} (scene {scene}): {which} {link:?} belongs to scene {}",
                    scenes.rows[scenes.selected[b.k]].name
                );
            }
            if b.row.instance_token != a.row.instance_token {
                bail!(
                    "{file} row {tok:?} (instance {:?}): {which} {link:?} annotates another \
                     instance ({:?})",
                    a.row.instance_token,
                    b.row.instance_token
                );
            }
            let (later, earlier) = if which == "next" { (b, a) } else { (a, b) };
            if later.t_us <= earlier.t_us {
                bail!(
                    "{file}: row {:?} (sample {:?}, timestamp {}) is the next of row {:?} \
                     (sample {:?}, timestamp {}) but not later: an instance's annotations must \
                     follow increasing sample times",
                    later.row.token,
                    later.row.sample_token,
                    later.t_us,
                    earlier.row.token,
                    earlier.row.sample_token,
                    earlier.t_us
                );
            }
            let answer = if back == "prev" {
                &b.row.prev
            } else {
                &b.row.next
            };
            if answer != tok {
                bail!(
                    "{file} row {tok:?}: {which} is {link:?}, but that row's {back} is {answer:?}"
                );
            }
        }
    }
    Ok(())
}

/// One track per instance of a scene, sorted by instance token.
fn agent_tracks(annotations: SceneAnnotations, instances: &Instances) -> Result<Vec<AgentTrack>> {
    let mut by_id: Vec<(String, Vec<Annotation>)> = annotations.into_iter().collect();
    by_id.sort_by(|a, b| a.0.cmp(&b.0));
    let mut agents = Vec::with_capacity(by_id.len());
    for (id, anns) in by_id {
        let cat_token = instances
            .category_of
            .get(&id)
            .ok_or_else(|| anyhow!("{} has no row {id:?}", instances.path.display()))?;
        let category = instances.category_name.get(cat_token).ok_or_else(|| {
            anyhow!(
                "{} row {id:?}: category_token {cat_token:?} is not in {}",
                instances.path.display(),
                file_name(&instances.category_path)
            )
        })?;
        agents.push(AgentTrack {
            class: AgentClass::from_nuscenes_category(category),
            category: category.clone(),
            size: anns[0].size,
            poses: anns
                .iter()
                .map(|a| AgentPose {
                    t_us: a.t_us,
                    pose: a.pose,
                })
                .collect(),
            id,
        });
    }
    Ok(agents)
}

// --- maps.

/// The drivable area of a scene's location, loaded once per location.
fn scene_map(
    dataroot: &Path,
    location: &str,
    from_map_json: Option<&str>,
    cache: &mut HashMap<String, Option<Arc<DrivableArea>>>,
) -> Result<Option<Arc<DrivableArea>>> {
    if let Some(m) = cache.get(location) {
        return Ok(m.clone());
    }
    let m = load_map(dataroot, location, from_map_json)?;
    cache.insert(location.to_owned(), m.clone());
    Ok(m)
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
