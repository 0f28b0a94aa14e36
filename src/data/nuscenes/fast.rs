//! The fast path of [`load_nuscenes`](super::load_nuscenes): the same logs as the serde_json
//! path of the parent module (the *reference*), at trainval scale.
//!
//! * The three big tables (`sample_data`, `ego_pose`, `sample_annotation`: 2.5 GB in
//!   v1.0-trainval) are streamed in 128 KiB chunks by [`scan`](super::scan), so they are never
//!   held in memory whole; only the rows that are used are kept, in compact form (tokens as
//!   `u128`, numbers parsed only for the rows that are used).
//! * `sample_data` and then `ego_pose` are read on one thread, `instance` and
//!   `sample_annotation` on another.
//! * The small tables are read by the reference's own functions.
//!
//! Every check of the reference runs here too, on the same rows, as a yes/no question: where
//! any check fails, or the input leaves the scanner's subset (see [`scan`](super::scan)), this
//! path *declines* and the reference loads the tables again from the start, so that it is
//! the reference that accepts the data or words the error (file, row, line and column). The
//! fast path thus never accepts what the reference refuses, and it gives the reference's
//! logs bit for bit (`tests/loader_trainval.rs` compares the two).
//!
//! Only the drivable-area maps are loaded after every table check has passed, with the
//! reference's function, and their errors are returned as they are (the reference, which
//! loads them scene by scene in the same order, would stop at the same one).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};
use std::path::Path;
use std::sync::Arc;

use super::scan::{
    self, Cursor, NO_TOKEN, Scan, Stop, Table, for_each_row_in, parse_f64s, token_of,
};
use super::{
    LoadOptions, MAX_ABS_COORDINATE_M, MAX_ABS_TIMESTAMP_US, MAX_BOX_SIZE_M,
    MAX_SAMPLE_EGO_OFFSET_US, Scenes, Tables, UNIT_QUATERNION_TOLERANCE, lidar_calibrations,
    map_files_by_log, open_tables, read_instances, read_locations, read_samples, read_scenes,
    sample_chain, scene_map,
};
use crate::data::types::{
    AgentClass, AgentPose, AgentTrack, DrivingLog, Pose2, derive_ego_states, quaternion_yaw,
};
use crate::map::DrivableArea;

/// Why the fast path handed the load to the reference.
#[derive(Debug)]
pub(super) struct Declined(pub(super) String);

/// How the fast path ended without logs.
pub(super) enum Failure {
    /// Declined: the reference must load (and word any error).
    Declined(Declined),
    /// A map failed to load after every table check had passed: the reference's own error.
    Map(anyhow::Error),
}

type Fast<T> = Result<T, Declined>;

impl From<Declined> for Failure {
    fn from(d: Declined) -> Self {
        Failure::Declined(d)
    }
}

fn decline<T>(why: impl Into<String>) -> Fast<T> {
    Err(Declined(why.into()))
}

/// An error of a reference function used here: declines (the reference will say it again).
fn declined(e: anyhow::Error) -> Declined {
    Declined(format!("{e:#}"))
}

// ---------------------------------------------------------------------------------------------
// Maps keyed by tokens.

/// A hasher for `u128` tokens (and `u32` indices): a multiply-xorshift, deterministic.
#[derive(Default, Clone, Copy)]
struct TokenHasher(u64);

impl Hasher for TokenHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = (self.0 ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    #[inline]
    fn write_u128(&mut self, v: u128) {
        let h = ((v as u64) ^ ((v >> 64) as u64).rotate_left(29) ^ self.0)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15);
        self.0 = h ^ (h >> 32);
    }
    #[inline]
    fn write_u32(&mut self, v: u32) {
        self.write_u128(u128::from(v));
    }
    #[inline]
    fn write_usize(&mut self, v: usize) {
        self.write_u128(v as u128);
    }
    #[inline]
    fn finish(&self) -> u64 {
        self.0
    }
}

type TokenMap<V> = HashMap<u128, V, BuildHasherDefault<TokenHasher>>;
type TokenSet = std::collections::HashSet<u128, BuildHasherDefault<TokenHasher>>;

fn token_map<V>(capacity: usize) -> TokenMap<V> {
    TokenMap::with_capacity_and_hasher(capacity, Default::default())
}

/// A set of tokens that answers "surely not in it" from a bit array small enough for the
/// cache (16 bits per token, one probe: about 6 % false "maybe"s, which a map lookup settles).
struct TokenFilter {
    bits: Vec<u64>,
    shift: u32,
}

impl TokenFilter {
    fn new(tokens: impl ExactSizeIterator<Item = u128>) -> Self {
        let n_bits = (tokens.len() * 16).next_power_of_two().max(64);
        let mut f = TokenFilter {
            bits: vec![0; n_bits / 64],
            shift: 64 - n_bits.trailing_zeros(),
        };
        for t in tokens {
            let b = f.bit(t);
            f.bits[b / 64] |= 1 << (b % 64);
        }
        f
    }
    #[inline]
    fn bit(&self, t: u128) -> usize {
        let h =
            ((t as u64) ^ ((t >> 64) as u64).rotate_left(29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        (h >> self.shift) as usize
    }
    #[inline]
    fn may_contain(&self, t: u128) -> bool {
        let b = self.bit(t);
        self.bits[b / 64] & (1 << (b % 64)) != 0
    }
}

fn token(s: &str, what: &str) -> Fast<u128> {
    token_of(s).ok_or_else(|| Declined(format!("{what} {s:?} is not 32 lower-case hex digits")))
}

fn row_token(s: &[u8]) -> Result<u128, &'static str> {
    scan::hex_token(s).ok_or("a token that is not 32 lower-case hex digits")
}

fn row_link(s: &[u8]) -> Result<u128, &'static str> {
    if s.is_empty() {
        Ok(NO_TOKEN)
    } else {
        row_token(s)
    }
}

// ---------------------------------------------------------------------------------------------
// The value checks of the reference, as yes/no.

fn coordinates_ok(v: &[f64]) -> bool {
    v.iter()
        .all(|v| v.is_finite() && v.abs() <= MAX_ABS_COORDINATE_M)
}

fn rotation_ok(q: &[f64; 4]) -> bool {
    let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
    q.iter().all(|v| v.is_finite()) && (norm - 1.0).abs() <= UNIT_QUATERNION_TOLERANCE
}

fn size_ok(s: &[f64; 3]) -> bool {
    s.iter().all(|&v| v > 0.0 && v < MAX_BOX_SIZE_M)
}

fn timestamp_ok(t: i64) -> bool {
    t.checked_abs().is_some_and(|a| a <= MAX_ABS_TIMESTAMP_US)
}

// ---------------------------------------------------------------------------------------------
// Row types of the big tables.

/// Each known field once: a second one declines (serde rejects duplicate fields).
#[inline]
fn first<T>(slot: &mut Option<T>, v: Scan<T>) -> Scan<()> {
    if slot.is_some() {
        return Err(Stop::Decline("a duplicate field"));
    }
    *slot = Some(v?);
    Ok(())
}

fn required<T>(v: Option<T>) -> Scan<T> {
    v.ok_or(Stop::Decline("a missing field"))
}

/// The fields of the big tables in the devkit's order (the scanner matches a key at its
/// expected place with one comparison; any order is read).
const SAMPLE_DATA_KEYS: &[&[u8]] = &[
    b"\"token\"",
    b"\"sample_token\"",
    b"\"ego_pose_token\"",
    b"\"calibrated_sensor_token\"",
    b"\"timestamp\"",
    b"\"fileformat\"",
    b"\"is_key_frame\"",
    b"\"height\"",
    b"\"width\"",
    b"\"filename\"",
    b"\"prev\"",
    b"\"next\"",
];
const EGO_POSE_KEYS: &[&[u8]] = &[
    b"\"token\"",
    b"\"timestamp\"",
    b"\"rotation\"",
    b"\"translation\"",
];
const ANNOTATION_KEYS: &[&[u8]] = &[
    b"\"token\"",
    b"\"sample_token\"",
    b"\"instance_token\"",
    b"\"visibility_token\"",
    b"\"attribute_tokens\"",
    b"\"translation\"",
    b"\"size\"",
    b"\"rotation\"",
    b"\"prev\"",
    b"\"next\"",
    b"\"num_lidar_pts\"",
    b"\"num_radar_pts\"",
];

struct SampleDataTable;
struct SampleDataRow<'a> {
    token: &'a [u8],
    sample: &'a [u8],
    ego_pose: &'a [u8],
    calibrated_sensor: u128,
    is_key_frame: bool,
    prev: &'a [u8],
    next: &'a [u8],
}

fn string<'a>(c: &mut Cursor<'a>) -> Scan<&'a [u8]> {
    c.string()
}

impl Table for SampleDataTable {
    type Row<'a> = SampleDataRow<'a>;
    #[inline]
    fn parse<'a>(c: &mut Cursor<'a>) -> Scan<SampleDataRow<'a>> {
        let (mut token, mut sample, mut ego, mut calib, mut key, mut prev, mut next) =
            (None, None, None, None, None, None, None);
        c.object_keyed(SAMPLE_DATA_KEYS, |c, k| match k {
            0 => first(&mut token, string(c)),
            1 => first(&mut sample, string(c)),
            2 => first(&mut ego, string(c)),
            3 => first(&mut calib, c.token()),
            6 => first(&mut key, c.boolean()),
            10 => first(&mut prev, string(c)),
            11 => first(&mut next, string(c)),
            _ => c.skip_value(0),
        })?;
        Ok(SampleDataRow {
            token: required(token)?,
            sample: required(sample)?,
            ego_pose: required(ego)?,
            calibrated_sensor: required(calib)?,
            is_key_frame: required(key)?,
            prev: required(prev)?,
            next: required(next)?,
        })
    }
}

struct EgoPoseTable;
struct EgoPoseRow<'a> {
    token: u128,
    timestamp: i64,
    translation: &'a [u8],
    rotation: &'a [u8],
}

impl Table for EgoPoseTable {
    type Row<'a> = EgoPoseRow<'a>;
    #[inline]
    fn parse<'a>(c: &mut Cursor<'a>) -> Scan<EgoPoseRow<'a>> {
        let (mut token, mut t, mut tr, mut rot) = (None, None, None, None);
        c.object_keyed(EGO_POSE_KEYS, |c, k| match k {
            0 => first(&mut token, c.token()),
            1 => first(&mut t, c.int()),
            2 => first(&mut rot, c.f64_array::<4>()),
            3 => first(&mut tr, c.f64_array::<3>()),
            _ => c.skip_value(0),
        })?;
        Ok(EgoPoseRow {
            token: required(token)?,
            timestamp: required(t)?,
            translation: required(tr)?,
            rotation: required(rot)?,
        })
    }
}

struct AnnotationTable;
struct AnnotationRow<'a> {
    token: &'a [u8],
    sample: u128,
    instance: u128,
    translation: [f64; 3],
    size: [f64; 3],
    rotation: [f64; 4],
    prev: &'a [u8],
    next: &'a [u8],
}

impl Table for AnnotationTable {
    type Row<'a> = AnnotationRow<'a>;
    #[inline]
    fn parse<'a>(c: &mut Cursor<'a>) -> Scan<AnnotationRow<'a>> {
        let (mut token, mut sample, mut instance, mut tr, mut size, mut rot, mut prev, mut next) =
            (None, None, None, None, None, None, None, None);
        c.object_keyed(ANNOTATION_KEYS, |c, k| match k {
            0 => first(&mut token, string(c)),
            1 => first(&mut sample, c.token()),
            2 => first(&mut instance, c.token()),
            5 => first(&mut tr, c.f64_values::<3>()),
            6 => first(&mut size, c.f64_values::<3>()),
            7 => first(&mut rot, c.f64_values::<4>()),
            8 => first(&mut prev, string(c)),
            9 => first(&mut next, string(c)),
            _ => c.skip_value(0),
        })?;
        Ok(AnnotationRow {
            token: required(token)?,
            sample: required(sample)?,
            instance: required(instance)?,
            translation: required(tr)?,
            size: required(size)?,
            rotation: required(rot)?,
            prev: required(prev)?,
            next: required(next)?,
        })
    }
}

/// Read a big table in up to `threads` parts at once ([`scan::split`]): each part's rows go
/// through `on_row` with that part's own state from `init`; the states in file order.
fn scan_parts<T: Table, S: Send>(
    tables: &Tables,
    name: &str,
    threads: usize,
    init: impl Fn() -> S + Sync,
    on_row: impl Fn(&mut S, T::Row<'_>) -> Result<(), &'static str> + Sync,
) -> Fast<Vec<S>> {
    let path = tables.path(name);
    let named = |why: &str| Declined(format!("{name}: {why}"));
    let parts = scan::split(&path, threads).map_err(named)?;
    let (init, on_row, path) = (&init, &on_row, &path);
    let results: Vec<Result<S, &'static str>> = std::thread::scope(|sc| {
        let handles: Vec<_> = parts
            .iter()
            .map(|&part| {
                sc.spawn(move || {
                    let mut state = init();
                    for_each_row_in::<T>(path, part, |r| on_row(&mut state, r))?;
                    Ok(state)
                })
            })
            .collect();
        handles
            .into_iter()
            .map(|h| h.join().unwrap_or(Err("a reading thread panicked")))
            .collect()
    });
    results.into_iter().map(|r| r.map_err(named)).collect()
}

// ---------------------------------------------------------------------------------------------
// Samples.

struct Sample {
    token: u128,
    t_us: i64,
    scene: usize,
}

/// The samples (from the reference's [`read_samples`]), in scene and time order, and an index
/// by token. Rows that follow one another in the big tables tend to name samples that follow
/// one another, so [`Samples::near`] tries the neighbours of the last one before the index.
struct Samples {
    list: Vec<Sample>,
    index: TokenMap<u32>,
}

impl Samples {
    fn new(samples: &super::Samples) -> Fast<Self> {
        let mut list = Vec::with_capacity(samples.rows.len());
        for (t, s) in &samples.rows {
            list.push(Sample {
                token: token(t, "sample token")?,
                t_us: s.t_us,
                scene: s.scene,
            });
        }
        list.sort_unstable_by_key(|s| (s.scene, s.t_us, s.token));
        let index = list
            .iter()
            .enumerate()
            .map(|(i, s)| (s.token, i as u32))
            .collect();
        Ok(Samples { list, index })
    }

    fn len(&self) -> usize {
        self.list.len()
    }

    fn get(&self, t: u128) -> Option<&Sample> {
        self.index.get(&t).map(|&i| &self.list[i as usize])
    }

    /// [`Samples::get`], trying the last found sample (`last`) and the next one first.
    #[inline]
    fn near(&self, t: u128, last: &mut usize) -> Option<&Sample> {
        for i in [*last, *last + 1] {
            if let Some(s) = self.list.get(i)
                && s.token == t
            {
                *last = i;
                return Some(s);
            }
        }
        let &i = self.index.get(&t)?;
        *last = i as usize;
        Some(&self.list[i as usize])
    }
}

// ---------------------------------------------------------------------------------------------
// sample_data and ego_pose.

struct LidarRow {
    token: u128,
    scene: usize,
    sample: u128,
    /// Index into [`EgoTrack::poses`].
    ego: u32,
    is_key_frame: bool,
    prev: u128,
    next: u128,
}

/// What one part of `ego_pose.json` gives: the needed poses by slot.
#[derive(Default)]
struct EgoPosePart {
    poses: Vec<(u32, EgoPose)>,
    /// The slot after the last one found.
    next_slot: usize,
}

#[derive(Clone, Copy)]
struct EgoPose {
    t_us: i64,
    pose: Pose2,
}

/// The kept LIDAR_TOP rows and their ego poses.
struct EgoTrack {
    rows: Vec<LidarRow>,
    index: TokenMap<u32>,
    /// LIDAR_TOP rows outside the selection, to tell them from dangling tokens.
    other: TokenSet,
    keyframe_of_sample: TokenMap<u32>,
    /// The ego pose of each distinct ego_pose_token of the kept rows (`None`: not in the table).
    poses: Vec<Option<EgoPose>>,
}

/// A LIDAR_TOP row as one part of `sample_data.json` reads it.
struct PartLidarRow {
    token: u128,
    scene: usize,
    sample: u128,
    ego_pose: u128,
    is_key_frame: bool,
    prev: u128,
    next: u128,
}

#[derive(Default)]
struct SampleDataPart {
    /// The last calibrated sensor looked up (rows of one sensor's chain follow each other).
    last_calib: Option<(u128, bool)>,
    /// The last sample looked up ([`Samples::near`]).
    last: usize,
    rows: Vec<PartLidarRow>,
    /// LIDAR_TOP rows of scenes outside the selection.
    other: Vec<u128>,
}

fn read_ego_track(
    tables: &Tables,
    scenes: &Scenes,
    samples: &Samples,
    threads: usize,
) -> Fast<EgoTrack> {
    let (_, is_lidar) = lidar_calibrations(tables).map_err(declined)?;
    let mut calib: TokenMap<bool> = token_map(is_lidar.len());
    for (t, l) in &is_lidar {
        calib.insert(token(t, "calibrated_sensor token")?, *l);
    }
    let parts = scan_parts::<SampleDataTable, SampleDataPart>(
        tables,
        "sample_data.json",
        threads,
        SampleDataPart::default,
        |part, r| {
            let lidar = match part.last_calib {
                Some((t, l)) if t == r.calibrated_sensor => l,
                _ => {
                    let l = *calib
                        .get(&r.calibrated_sensor)
                        .ok_or("a calibrated_sensor_token that is not in calibrated_sensor.json")?;
                    part.last_calib = Some((r.calibrated_sensor, l));
                    l
                }
            };
            if !lidar {
                return Ok(());
            }
            let sample = row_token(r.sample)?;
            let scene = samples
                .near(sample, &mut part.last)
                .ok_or("a sample_token that is not in sample.json")?
                .scene;
            let token = row_token(r.token)?;
            if scenes.sel_of[scene].is_none() {
                part.other.push(token);
                return Ok(());
            }
            part.rows.push(PartLidarRow {
                token,
                scene,
                sample,
                ego_pose: row_token(r.ego_pose)?,
                is_key_frame: r.is_key_frame,
                prev: row_link(r.prev)?,
                next: row_link(r.next)?,
            });
            Ok(())
        },
    )?;

    // The parts in file order, as the reference reads the rows.
    let n: usize = parts.iter().map(|p| p.rows.len()).sum();
    let mut tr = EgoTrack {
        rows: Vec::with_capacity(n),
        index: token_map(n),
        other: parts.iter().flat_map(|p| p.other.iter().copied()).collect(),
        keyframe_of_sample: token_map(samples.len()),
        poses: Vec::new(),
    };
    let mut ego_slot: TokenMap<u32> = token_map(n);
    for r in parts.into_iter().flat_map(|p| p.rows) {
        let i = u32::try_from(tr.rows.len()).map_err(|_| Declined("too many rows".into()))?;
        if r.is_key_frame {
            tr.keyframe_of_sample.entry(r.sample).or_insert(i);
        }
        if tr.index.insert(r.token, i).is_some() {
            return decline("sample_data.json: a token in two rows");
        }
        let next_slot = ego_slot.len() as u32;
        let ego = *ego_slot.entry(r.ego_pose).or_insert(next_slot);
        tr.rows.push(LidarRow {
            token: r.token,
            scene: r.scene,
            sample: r.sample,
            ego,
            is_key_frame: r.is_key_frame,
            prev: r.prev,
            next: r.next,
        });
    }

    tr.poses = read_ego_poses(tables, threads, &ego_slot)?;
    Ok(tr)
}

/// The ego poses of `ego_slot`'s tokens from ego_pose.json, by slot.
fn read_ego_poses(
    tables: &Tables,
    threads: usize,
    ego_slot: &TokenMap<u32>,
) -> Fast<Vec<Option<EgoPose>>> {
    let filter = TokenFilter::new(ego_slot.keys().copied());
    // The needed tokens by slot: the order of the LIDAR_TOP rows, which ego_pose.json tends to
    // follow, so the slot after the last one found is tried before the map.
    let mut by_slot = vec![0u128; ego_slot.len()];
    for (&t, &slot) in ego_slot {
        by_slot[slot as usize] = t;
    }
    let parts = scan_parts::<EgoPoseTable, EgoPosePart>(
        tables,
        "ego_pose.json",
        threads,
        EgoPosePart::default,
        |part, r| {
            if !filter.may_contain(r.token) {
                return Ok(());
            }
            let slot = match by_slot.get(part.next_slot) {
                Some(&t) if t == r.token => part.next_slot as u32,
                _ => match ego_slot.get(&r.token) {
                    Some(&slot) => slot,
                    None => return Ok(()),
                },
            };
            part.next_slot = slot as usize + 1;
            let part = &mut part.poses;
            let translation = parse_f64s::<3>(r.translation);
            let rotation = parse_f64s::<4>(r.rotation);
            if !(coordinates_ok(&translation)
                && rotation_ok(&rotation)
                && timestamp_ok(r.timestamp))
            {
                return Err("a value outside its range");
            }
            part.push((
                slot,
                EgoPose {
                    t_us: r.timestamp,
                    pose: Pose2::new(translation[0], translation[1], quaternion_yaw(rotation)),
                },
            ));
            Ok(())
        },
    )?;
    let mut poses = vec![None; ego_slot.len()];
    for (slot, pose) in parts.into_iter().flat_map(|p| p.poses) {
        let p = &mut poses[slot as usize];
        if p.is_some() {
            return decline("ego_pose.json: a token in two rows");
        }
        *p = Some(pose);
    }
    Ok(poses)
}

impl EgoTrack {
    fn pose(&self, ri: usize) -> Fast<EgoPose> {
        match self.poses[self.rows[ri].ego as usize] {
            Some(p) => Ok(p),
            None => decline("an ego_pose_token that is not in ego_pose.json"),
        }
    }

    /// The reference's `lidar_chain`.
    fn chain(&self, first_sample: u128, si: usize) -> Fast<Vec<usize>> {
        let Some(&first) = self.keyframe_of_sample.get(&first_sample) else {
            return decline("no LIDAR_TOP key frame for the first sample of a scene");
        };
        // `near`: the row next to `from` in the file, where the link usually points.
        let follow = |link: u128, near: Option<usize>| -> Fast<Option<usize>> {
            if link == NO_TOKEN {
                return Ok(None);
            }
            if let Some(n) = near.filter(|&n| self.rows.get(n).is_some_and(|r| r.token == link))
                && self.rows[n].scene == si
            {
                return Ok(Some(n));
            }
            match self.index.get(&link) {
                Some(&i) if self.rows[i as usize].scene == si => Ok(Some(i as usize)),
                Some(_) => Ok(None),
                None if self.other.contains(&link) => Ok(None),
                None => decline("a dangling LIDAR_TOP link"),
            }
        };
        let limit = self.rows.len();
        let mut start = first as usize;
        for steps in 0.. {
            if steps > limit {
                return decline("a cycle of prev links");
            }
            match follow(self.rows[start].prev, start.checked_sub(1))? {
                Some(p) => start = p,
                None => break,
            }
        }
        let mut chain = vec![start];
        let mut cur = start;
        while let Some(n) = follow(self.rows[cur].next, Some(cur + 1))? {
            if chain.len() > limit {
                return decline("a cycle of next links");
            }
            chain.push(n);
            cur = n;
        }
        Ok(chain)
    }
}

/// The reference's `ego_track` for scene `si` (selection position `k`). `stamp` marks the
/// key-frame rows on the chain (`k + 1`), shared over the scenes.
fn ego_states(
    tr: &EgoTrack,
    scenes: &Scenes,
    k: usize,
    si: usize,
    chain_samples: &[String],
    samples: &Samples,
    stamp: &mut [u32],
) -> Fast<(Vec<crate::data::types::EgoState>, Vec<usize>)> {
    let scene = &scenes.rows[si];
    let rows = tr.chain(token(&scene.first_sample_token, "first_sample_token")?, si)?;
    let mut track: Vec<(i64, Pose2)> = Vec::with_capacity(rows.len());
    let mut keyframes = Vec::new();
    let mark = k as u32 + 1;
    for (j, &ri) in rows.iter().enumerate() {
        let row = &tr.rows[ri];
        let ep = tr.pose(ri)?;
        if track.last().is_some_and(|&(t_prev, _)| ep.t_us <= t_prev) {
            return decline("ego pose times that do not increase along the LIDAR_TOP chain");
        }
        track.push((ep.t_us, ep.pose));
        if row.is_key_frame {
            if tr.keyframe_of_sample.get(&row.sample).copied() != Some(ri as u32) {
                return decline("a second LIDAR_TOP key frame of a sample");
            }
            keyframes.push(j);
            stamp[ri] = mark;
        }
    }
    for s in chain_samples {
        let s = token(s, "sample token")?;
        let Some(&kf) = tr.keyframe_of_sample.get(&s) else {
            return decline("a sample without a LIDAR_TOP key frame");
        };
        if stamp[kf as usize] != mark {
            return decline("a LIDAR_TOP key frame that is not on the scene's chain");
        }
        let ep = tr.pose(kf as usize)?;
        let t_s = samples
            .get(s)
            .ok_or_else(|| Declined("a chain sample that is not in sample.json".into()))?
            .t_us;
        let d = t_s
            .checked_sub(ep.t_us)
            .ok_or_else(|| Declined("a time difference that overflows".into()))?;
        if d.unsigned_abs() > MAX_SAMPLE_EGO_OFFSET_US.unsigned_abs() {
            return decline("a sample more than 50 ms from its key frame's ego pose");
        }
    }
    Ok((derive_ego_states(&track), keyframes))
}

// ---------------------------------------------------------------------------------------------
// instance, category and sample_annotation.

/// An instance: its token and category name (`None`: the category is not in category.json).
struct Instance<'a> {
    token: &'a str,
    category: Option<&'a String>,
}

/// A kept annotation (of a selected scene).
struct Kept {
    token: u128,
    prev: u128,
    next: u128,
    t_us: i64,
    /// Index into the instances, which are in token order.
    instance: u32,
    pose: Pose2,
    size: [f64; 3],
}

/// Scene of nothing yet.
const NO_SCENE: u32 = u32::MAX;

/// What one part of `sample_annotation.json` gives.
struct AnnotationPart {
    kept: Vec<Kept>,
    /// The scene of each instance's annotations in this part ([`NO_SCENE`]: none).
    scene_of: Vec<u32>,
    /// The same for instances that are not in instance.json (an error only where used).
    unknown: TokenMap<u32>,
    /// The last instance looked up (rows of one instance tend to follow each other).
    last: Option<(u128, Option<u32>)>,
    /// The last sample looked up ([`Samples::near`]).
    last_sample: usize,
}

/// The scene of each instance over all parts ([`NO_SCENE`]: not annotated); an instance
/// annotated in two scenes declines the fast path.
fn merged_scene_of(parts: &[AnnotationPart], n_instances: usize) -> Fast<Vec<u32>> {
    let mut scene_of = vec![NO_SCENE; n_instances];
    let mut unknown: TokenMap<u32> = token_map(0);
    for part in parts {
        let pairs = part.scene_of.iter().zip(scene_of.iter_mut());
        for (&s, merged) in pairs.filter(|(s, _)| **s != NO_SCENE) {
            if *merged == NO_SCENE {
                *merged = s;
            } else if *merged != s {
                return decline("an instance annotated in two scenes");
            }
        }
        for (&t, &s) in &part.unknown {
            if *unknown.entry(t).or_insert(s) != s {
                return decline("an instance annotated in two scenes");
            }
        }
    }
    Ok(scene_of)
}

/// Every kept annotation token once.
fn no_duplicate_tokens(parts: &[AnnotationPart]) -> Fast<()> {
    let mut tokens: Vec<u128> = parts
        .iter()
        .flat_map(|p| p.kept.iter().map(|a| a.token))
        .collect();
    tokens.sort_unstable();
    if tokens.windows(2).any(|w| w[0] == w[1]) {
        return decline("sample_annotation.json: a token in two rows");
    }
    Ok(())
}

/// The kept rows' global indices grouped by instance: instance `i`'s are
/// `order[start[i]..start[i + 1]]`, in file order.
fn group_by_instance(
    parts: &[AnnotationPart],
    n_instances: usize,
    total: usize,
) -> (Vec<u32>, Vec<u32>) {
    let mut start = vec![0u32; n_instances + 1];
    for a in parts.iter().flat_map(|p| &p.kept) {
        start[a.instance as usize + 1] += 1;
    }
    for i in 0..n_instances {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut order = vec![0u32; total];
    for (g, a) in parts.iter().flat_map(|p| &p.kept).enumerate() {
        let f = &mut fill[a.instance as usize];
        order[*f as usize] = g as u32;
        *f += 1;
    }
    (start, order)
}

/// The instances in token order, and each token's index into them.
fn instances_in_token_order(inst: &super::Instances) -> Fast<(TokenMap<u32>, Vec<Instance<'_>>)> {
    let mut by_token: Vec<(u128, &str, &String)> = Vec::with_capacity(inst.category_of.len());
    for (t, cat) in &inst.category_of {
        by_token.push((token(t, "instance token")?, t.as_str(), cat));
    }
    by_token.sort_unstable_by_key(|e| e.0);
    let mut instance_index: TokenMap<u32> = token_map(by_token.len());
    let mut instances: Vec<Instance<'_>> = Vec::with_capacity(by_token.len());
    for (i, &(t, tok, cat)) in by_token.iter().enumerate() {
        instance_index.insert(t, i as u32);
        instances.push(Instance {
            token: tok,
            category: inst.category_name.get(cat),
        });
    }
    Ok((instance_index, instances))
}

/// One instance's `n` annotations in time order (`at(p)`): each links to its neighbours, and
/// no two share a sample.
fn check_links<'k>(n: usize, at: impl Fn(usize) -> &'k Kept) -> Fast<()> {
    for p in 0..n {
        let a = at(p);
        let prev = if p > 0 { at(p - 1).token } else { NO_TOKEN };
        let next = if p + 1 < n { at(p + 1).token } else { NO_TOKEN };
        if a.prev != prev || a.next != next {
            return decline("sample_annotation.json: links that are not the time order");
        }
        if p > 0 && at(p - 1).t_us == a.t_us {
            return decline("two annotations of one instance at one sample");
        }
    }
    Ok(())
}

/// The poses of kept rows `group` (global indices, time order).
fn agent_poses<'k>(group: &[u32], kept_at: impl Fn(u32) -> &'k Kept) -> Vec<AgentPose> {
    group
        .iter()
        .map(|&g| AgentPose {
            t_us: kept_at(g).t_us,
            pose: kept_at(g).pose,
        })
        .collect()
}

/// Per selected scene: its agent tracks, sorted by instance token.
///
/// The reference's link check (`next` leads to a later annotation of the same instance in the
/// same scene whose `prev` points back, and so on) is checked here in a stricter form that
/// needs no index of the tokens: sorted by time, each annotation of an instance links to its
/// neighbours and the first and last have empty links (as the devkit's tables always are);
/// tokens are unique over the kept rows.
fn read_agents(
    tables: &Tables,
    scenes: &Scenes,
    samples: &Samples,
    threads: usize,
) -> Fast<Vec<Vec<AgentTrack>>> {
    let inst = read_instances(tables).map_err(declined)?;
    let (instance_index, instances) = instances_in_token_order(&inst)?;
    let n_instances = instances.len();

    let parts = scan_parts::<AnnotationTable, AnnotationPart>(
        tables,
        "sample_annotation.json",
        threads,
        || AnnotationPart {
            kept: Vec::new(),
            scene_of: vec![NO_SCENE; n_instances],
            unknown: token_map(0),
            last: None,
            last_sample: 0,
        },
        |part, r| {
            let sample = samples
                .near(r.sample, &mut part.last_sample)
                .ok_or("a sample_token that is not in sample.json")?;
            let index = match part.last {
                Some((t, i)) if t == r.instance => i,
                _ => {
                    let i = instance_index.get(&r.instance).copied();
                    part.last = Some((r.instance, i));
                    i
                }
            };
            let scene = sample.scene as u32;
            let seen = match index {
                Some(i) => &mut part.scene_of[i as usize],
                None => part.unknown.entry(r.instance).or_insert(NO_SCENE),
            };
            if *seen == NO_SCENE {
                *seen = scene;
            } else if *seen != scene {
                return Err("an instance annotated in two scenes");
            }
            if scenes.sel_of[sample.scene].is_none() {
                return Ok(());
            }
            let instance = index.ok_or("an instance_token that is not in instance.json")?;
            if !(coordinates_ok(&r.translation) && size_ok(&r.size) && rotation_ok(&r.rotation)) {
                return Err("a value outside its range");
            }
            part.kept.push(Kept {
                token: row_token(r.token)?,
                prev: row_link(r.prev)?,
                next: row_link(r.next)?,
                t_us: sample.t_us,
                instance,
                pose: Pose2::new(
                    r.translation[0],
                    r.translation[1],
                    quaternion_yaw(r.rotation),
                ),
                size: r.size,
            });
            Ok(())
        },
    )?;
    drop(instance_index);

    // An instance's annotations lie in one scene, over all parts.
    let scene_of = merged_scene_of(&parts, n_instances)?;

    // All kept rows, addressed by their place in the file order over the parts.
    let offsets: Vec<usize> = parts
        .iter()
        .scan(0, |acc, p| {
            let o = *acc;
            *acc += p.kept.len();
            Some(o)
        })
        .collect();
    let total: usize = parts.iter().map(|p| p.kept.len()).sum();
    let kept_at = |g: u32| -> &Kept {
        let g = g as usize;
        let p = offsets.partition_point(|&o| o <= g) - 1;
        &parts[p].kept[g - offsets[p]]
    };

    no_duplicate_tokens(&parts)?;

    // The kept rows grouped by instance (a counting sort: instances are in token order).
    let (start, mut order) = group_by_instance(&parts, n_instances, total);

    let mut out: Vec<Vec<AgentTrack>> = (0..scenes.selected.len()).map(|_| Vec::new()).collect();
    for (i, instance) in instances.iter().enumerate() {
        let group = &mut order[start[i] as usize..start[i + 1] as usize];
        if group.is_empty() {
            continue;
        }
        if !group.is_sorted_by_key(|&g| kept_at(g).t_us) {
            group.sort_unstable_by_key(|&g| kept_at(g).t_us);
        }
        let at = |p: usize| kept_at(group[p]);
        check_links(group.len(), at)?;
        let Some(category) = instance.category else {
            return decline("an instance whose category is not in category.json");
        };
        let Some(k) = scenes.sel_of.get(scene_of[i] as usize).copied().flatten() else {
            return decline("a kept annotation outside the selection");
        };
        out[k].push(AgentTrack {
            id: instance.token.to_owned(),
            category: category.clone(),
            class: AgentClass::from_nuscenes_category(category),
            size: at(0).size,
            poses: agent_poses(group, kept_at),
        });
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// The load.

/// Threads per big table: the machine's, at most 8.
pub(super) fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .clamp(1, 8)
}

/// Load with up to `threads` threads per big table (the logs do not depend on it).
pub(super) fn load(
    dataroot: &Path,
    opts: &LoadOptions,
    threads: usize,
) -> Result<Vec<DrivingLog>, Failure> {
    let tables = open_tables(dataroot, opts).map_err(declined)?;
    let scenes = read_scenes(&tables, opts).map_err(declined)?;
    let locations = read_locations(&tables).map_err(declined)?;
    let samples_ref = read_samples(&tables, &scenes).map_err(declined)?;
    let chains = (scenes
        .selected
        .iter()
        .map(|&si| sample_chain(&scenes, si, &samples_ref))
        .collect::<anyhow::Result<Vec<_>>>()
        .map_err(declined))?;
    let samples = Samples::new(&samples_ref)?;
    drop(samples_ref);

    let (track, agents) = std::thread::scope(|s| {
        let agents = s.spawn(|| read_agents(&tables, &scenes, &samples, threads));
        let track = read_ego_track(&tables, &scenes, &samples, threads);
        let agents = agents
            .join()
            .unwrap_or_else(|_| decline("the annotation thread panicked"));
        (track, agents)
    });
    let track = track?;
    let mut agents = agents?;

    let mut logs = Vec::with_capacity(scenes.selected.len());
    let mut stamp = vec![0u32; track.rows.len()];
    for (k, &si) in scenes.selected.iter().enumerate() {
        let scene = &scenes.rows[si];
        let location = locations.of(scene, &scenes.path).map_err(declined)?;
        let (ego, keyframes) =
            (ego_states(&track, &scenes, k, si, &chains[k], &samples, &mut stamp))?;
        logs.push(DrivingLog {
            name: scene.name.clone(),
            token: scene.token.clone(),
            location: location.to_owned(),
            ego,
            keyframes,
            agents: std::mem::take(&mut agents[k]),
            map: None,
            lanes: None,
            source: crate::data::types::LogSource::Nuscenes,
        });
    }
    drop(track);

    if opts.load_maps {
        let map_files = map_files_by_log(&tables).map_err(declined)?;
        let mut maps: HashMap<String, Option<Arc<DrivableArea>>> = HashMap::new();
        for (log, &si) in logs.iter_mut().zip(&scenes.selected) {
            let from_map_json = map_files
                .get(&scenes.rows[si].log_token)
                .map(String::as_str);
            log.map = scene_map(dataroot, &log.location, from_map_json, &mut maps)
                .map_err(Failure::Map)?;
        }
    }
    logs.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(logs)
}
