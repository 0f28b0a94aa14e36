//! Named scenarios: `scenarios/<name>.toml`. Every table rejects unknown keys, and errors
//! name the file, the line and the key.

use anyhow::{Context, Result, bail};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

use crate::learn::train::TrainSpec;
use crate::planner::encoding::Encoding;
use crate::sim::control::ControllerParams;

/// Folder of the shipped scenarios, relative to the working directory.
pub const SCENARIO_DIR: &str = "scenarios";

/// A scenario file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    /// One line shown by `sim-eval list`.
    pub description: String,
    /// Log source (not used by `dynamics.model = "highway-env"`).
    #[serde(default)]
    pub source: Source,
    /// Closed-loop horizon H, seconds.
    #[serde(default = "default_horizon")]
    pub horizon_s: f64,
    pub planner: PlannerSpec,
    #[serde(default)]
    pub dynamics: DynamicsSpec,
    #[serde(default)]
    pub controller: ControllerParams,
    #[serde(default)]
    pub perturbation: Perturbation,
    #[serde(default)]
    pub thresholds: Thresholds,
    /// Recording options.
    #[serde(default)]
    pub record: RecordSpec,
    /// highway-env settings (with `dynamics.model = "highway-env"`).
    #[serde(default)]
    pub highway: Option<crate::sim::highway::HighwayConfig>,
    /// Which comparisons and metrics carry the verdicts that may be headlined.
    #[serde(default)]
    pub verdicts: VerdictSpec,
}

/// The scenario's declared tests (docs/metrics.md, "Verdicts").
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct VerdictSpec {
    /// The primary metrics: their verdicts on the compared pairs form one family,
    /// Holm-adjusted, and only they may be headlined; every other verdict is exploratory.
    pub primary: Vec<crate::metrics::Metric>,
    /// The compared `[row, reference]` pairs; default: every row against the first.
    pub comparisons: Option<Vec<[String; 2]>>,
}

fn default_horizon() -> f64 {
    8.0
}

/// Where episodes come from.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Source {
    /// nuScenes version folder (`v1.0-mini`, `v1.0-trainval`).
    #[serde(default = "default_version")]
    pub version: String,
    /// A named split (`mini_val`, `mini_train`, `val`, `train`), or…
    #[serde(default)]
    pub split: Option<String>,
    /// …explicit scene names (with `scenarionet`: an optional subset of its scenarios).
    #[serde(default)]
    pub scenes: Option<Vec<String>>,
    /// A ScenarioNet scenario file or dataset folder (Waymo, nuPlan, Argoverse 2, Lyft,
    /// nuScenes conversions) instead of the nuScenes tables.
    #[serde(default)]
    pub scenarionet: Option<PathBuf>,
    /// Every `start_every_s` seconds, starting at the first keyframe with 2 s of history,
    /// while at least `horizon_s` of log remains after the start. Must be a multiple of 0.5.
    #[serde(default = "default_start_every")]
    pub start_every_s: f64,
    /// Episodes per scene at most (`None`: all starts).
    #[serde(default)]
    pub max_starts_per_scene: Option<usize>,
}

fn default_version() -> String {
    "v1.0-mini".into()
}

impl Default for Source {
    fn default() -> Self {
        Source {
            version: default_version(),
            split: None,
            scenes: None,
            scenarionet: None,
            start_every_s: default_start_every(),
            max_starts_per_scene: None,
        }
    }
}
fn default_start_every() -> f64 {
    0.5
}

/// The planner(s) a scenario drives with.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlannerSpec {
    /// A checkpoint folder written by `sim-eval train`…
    #[serde(default)]
    pub checkpoint: Option<PathBuf>,
    /// …or an inline training spec, trained once and cached.
    #[serde(default)]
    pub train: Option<TrainSpec>,
    /// Split the inline spec trains on (nuScenes).
    #[serde(default = "default_train_split")]
    pub train_split: String,
    /// Where the inline spec's demonstrations come from: `nuscenes` (the `train_split`
    /// scenes) or `highway-env` (IDM/MOBIL expert episodes).
    #[serde(default = "default_train_source")]
    pub train_source: String,
    /// highway-env expert episodes to train on (`train_source = "highway-env"`).
    #[serde(default = "default_demo_episodes")]
    pub demo_episodes: usize,
    /// First seed of those episodes (keep them apart from the evaluation seeds).
    #[serde(default = "default_demo_seed")]
    pub demo_seed: u64,
    /// Compare these encodings on identical starts (one planner each); default: the spec's own.
    #[serde(default)]
    pub encodings: Option<Vec<Encoding>>,
    /// Or compare these named variants of the inline spec (`[[planner.rows]]`, each with a
    /// `name` and a `train` table of fields that override `[planner.train]`, e.g.
    /// `train = { inputs = ["ego", "route"] }`). Exclusive with `encodings`.
    #[serde(default)]
    pub rows: Option<Vec<RowSpec>>,
    /// Scene-level cross-validation: every scene of `source` is driven by a planner trained
    /// on the other folds' scenes (one planner per fold and encoding). 0: off.
    #[serde(default)]
    pub cv_folds: usize,
    /// Drive the log itself (the expert as the planner): validates the loop, and beside
    /// `train` or `checkpoint` adds its row as the table's floor (what the loop itself costs
    /// a perfect planner). In highway-env: the IDM/MOBIL expert's row, its plan queried from
    /// every visited state and tracked by the same controller.
    #[serde(default)]
    pub expert: bool,
    /// Training seeds of every learned row (with an inline `train` spec): each episode's
    /// figure is its mean over these seeds. Default: the spec's own `seed` alone.
    #[serde(default)]
    pub seeds: Option<Vec<u64>>,
    /// Add the constant-velocity and linear-regression rows, driven by the same controller and
    /// dynamics (default true; fitted on the same training scenes as the learned rows).
    #[serde(default = "default_true")]
    pub baselines: bool,
    /// A second, disjoint set of training seeds: every learned row is trained and driven again
    /// with them, and every comparison says whether its verdict replicated there.
    #[serde(default)]
    pub replicate_seeds: Option<Vec<u64>>,
}

/// One named variant of the inline training spec.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RowSpec {
    pub name: String,
    /// `[planner.train]` fields this row changes (any field but `seed`).
    #[serde(default)]
    pub train: toml::Table,
}

impl RowSpec {
    /// `base` with this row's fields applied.
    pub fn spec(&self, base: &TrainSpec) -> Result<TrainSpec> {
        if self.train.contains_key("seed") {
            bail!(
                "planner.rows {:?}: `seed` cannot differ per row (the rows share planner.seeds)",
                self.name
            );
        }
        let mut t = toml::Table::try_from(base)
            .with_context(|| format!("planner.rows {:?}: base spec", self.name))?;
        for (k, v) in &self.train {
            t.insert(k.clone(), v.clone());
        }
        let spec: TrainSpec = toml::Value::Table(t)
            .try_into()
            .map_err(|e| anyhow::anyhow!("planner.rows {:?}: train: {e}", self.name))?;
        spec.validate()
            .with_context(|| format!("planner.rows {:?}", self.name))?;
        Ok(spec)
    }
}

fn default_true() -> bool {
    true
}

fn default_train_split() -> String {
    "train".into()
}
fn default_train_source() -> String {
    "nuscenes".into()
}
fn default_demo_episodes() -> usize {
    20
}
fn default_demo_seed() -> u64 {
    1000
}

/// The highway-env dynamics name.
pub const HIGHWAY_ENV: &str = "highway-env";

/// Simulator backend.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DynamicsSpec {
    /// `kinematic` | `rapier2d`.
    #[serde(default = "default_dynamics")]
    pub model: String,
}

impl Default for DynamicsSpec {
    fn default() -> Self {
        DynamicsSpec {
            model: default_dynamics(),
        }
    }
}

fn default_dynamics() -> String {
    "kinematic".into()
}

/// Perturbations of the start state and the actuation.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Perturbation {
    /// Initial lateral offset (to the left), metres.
    pub lateral_m: f64,
    /// Initial heading offset (counter-clockwise), degrees.
    pub heading_deg: f64,
    /// Initial speed multiplier.
    pub speed_scale: f64,
    /// Per-step Gaussian noise on the commanded acceleration, m/s² (standard deviation).
    pub accel_noise_std: f64,
    /// Per-step Gaussian noise on the commanded steering, rad (standard deviation).
    pub steer_noise_std: f64,
    /// Seed of the actuation noise.
    pub seed: u64,
    /// Drive every offset start twice: as given, and mirrored (−lateral_m, −heading_deg),
    /// so a planner is not judged on one side only (ignored without an offset).
    pub both_sides: bool,
}

impl Default for Perturbation {
    fn default() -> Self {
        Perturbation {
            lateral_m: 0.0,
            heading_deg: 0.0,
            speed_scale: 1.0,
            accel_noise_std: 0.0,
            steer_noise_std: 0.0,
            seed: 0,
            both_sides: true,
        }
    }
}

/// Regression tolerances used by `sim-eval check`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Thresholds {
    /// Relative tolerance on drift metrics (mean and final d(t), time-to-divergence).
    pub drift_rel: f64,
    /// Absolute tolerance on collision and off-road rates (fractions of episodes).
    pub rate_abs: f64,
}

impl Default for Thresholds {
    fn default() -> Self {
        Thresholds {
            drift_rel: 0.05,
            rate_abs: 0.02,
        }
    }
}

/// Recording options (`--rrd`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RecordSpec {
    /// Episodes per recording at most (keeps checked-in artifacts small).
    pub max_episodes: usize,
}

impl Default for RecordSpec {
    fn default() -> Self {
        RecordSpec {
            max_episodes: crate::output::recording::DEFAULT_MAX_EPISODES,
        }
    }
}

/// A loaded scenario with its name, file and content hash.
#[derive(Clone, Debug)]
pub struct LoadedScenario {
    pub name: String,
    pub path: PathBuf,
    pub scenario: Scenario,
    /// SHA-256 of the file's bytes (hex).
    pub hash: String,
}

/// `NAME` → `scenarios/NAME.toml`; a path ending in `.toml` is used as it is.
pub fn resolve(name_or_path: &str) -> Result<PathBuf> {
    let p = Path::new(name_or_path);
    let not_a_file = |p: &Path| {
        anyhow::anyhow!(
            "scenario {} is a directory, not a scenario file (give a .toml file or a name from {SCENARIO_DIR}/)",
            p.display()
        )
    };
    if name_or_path.ends_with(".toml") {
        if p.is_dir() {
            return Err(not_a_file(p));
        }
        if !p.is_file() {
            bail!("scenario file {} does not exist", p.display());
        }
        return Ok(p.to_path_buf());
    }
    let path = Path::new(SCENARIO_DIR).join(format!("{name_or_path}.toml"));
    if path.is_dir() {
        return Err(not_a_file(&path));
    }
    if !path.is_file() && p.is_dir() {
        return Err(not_a_file(p));
    }
    if !path.is_file() {
        let known = list()?
            .into_iter()
            .map(|(n, _)| n)
            .collect::<Vec<_>>()
            .join(", ");
        bail!(
            "unknown scenario {name_or_path:?} (no {}); known scenarios: {known}",
            path.display()
        );
    }
    Ok(path)
}

/// Parse and check a scenario file.
pub fn load(name_or_path: &str) -> Result<LoadedScenario> {
    let path = resolve(name_or_path)?;
    let bytes =
        std::fs::read(&path).with_context(|| format!("cannot read scenario {}", path.display()))?;
    let text = String::from_utf8(bytes.clone())
        .with_context(|| format!("{} is not UTF-8", path.display()))?;
    let scenario = parse(&text, &path)?;
    let name = path
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    let hash = hex(&Sha256::digest(&bytes));
    Ok(LoadedScenario {
        name,
        path,
        scenario,
        hash,
    })
}

/// Parse scenario text; `path` names the file in errors (with line and key). A leading
/// UTF-8 byte-order mark is accepted (editors on Windows write one).
pub fn parse(text: &str, path: &Path) -> Result<Scenario> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let s: Scenario = toml::from_str(text).map_err(|e| {
        let (line, col) = e
            .span()
            .map(|sp| line_col(text, sp.start))
            .unwrap_or((0, 0));
        anyhow::anyhow!("{}:{line}:{col}: {}", path.display(), e.message())
    })?;
    validate(&s).with_context(|| format!("{}: invalid scenario", path.display()))?;
    Ok(s)
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// Longest closed-loop horizon, seconds (a nuScenes scene is 20 s long; the bound keeps a
/// typo such as `1e13` from running for ever).
pub const MAX_HORIZON_S: f64 = 60.0;
/// Largest initial lateral offset, metres (a few lane widths).
pub const MAX_LATERAL_M: f64 = 20.0;

fn validate(s: &Scenario) -> Result<()> {
    if !(s.horizon_s > 0.0 && s.horizon_s <= MAX_HORIZON_S) {
        bail!(
            "horizon_s must be in (0, {MAX_HORIZON_S}] seconds, got {}",
            s.horizon_s
        );
    }
    if s.source.max_starts_per_scene == Some(0) {
        bail!(
            "source.max_starts_per_scene = 0 drives no episode: give at least 1, or leave it out for every start"
        );
    }
    if s.source.scenes.as_ref().is_some_and(|v| v.is_empty()) {
        bail!("source.scenes is empty: list at least one scene, or use `split`");
    }
    s.controller.validate()?;
    let every = s.source.start_every_s;
    if !(every > 0.0) || ((every / 0.5) - (every / 0.5).round()).abs() > 1e-9 {
        bail!(
            "source.start_every_s must be a positive multiple of 0.5 s (keyframes are 2 Hz), got {every}"
        );
    }
    let highway = s.dynamics.model == HIGHWAY_ENV;
    if highway {
        let Some(h) = &s.highway else {
            bail!("dynamics.model = \"highway-env\" needs a [highway] table")
        };
        h.validate()?;
    } else {
        if s.highway.is_some() {
            bail!("a [highway] table needs dynamics.model = \"highway-env\"");
        }
        if s.source.scenarionet.is_some() {
            if s.source.split.is_some() {
                bail!("source.scenarionet takes `scenes` (a subset), not `split`");
            }
        } else if s.source.split.is_some() == s.source.scenes.is_some() {
            bail!("source needs exactly one of `split`, `scenes` or `scenarionet`");
        }
        s.dynamics
            .model
            .parse::<crate::sim::dynamics::DynamicsKind>()
            .map_err(|e| anyhow::anyhow!("{e}, {HIGHWAY_ENV}"))?;
    }
    if !["nuscenes", HIGHWAY_ENV].contains(&s.planner.train_source.as_str()) {
        bail!(
            "planner.train_source must be \"nuscenes\" or \"highway-env\", got {:?}",
            s.planner.train_source
        );
    }
    let p = &s.planner;
    let highway = s.dynamics.model == HIGHWAY_ENV;
    let planners = p.checkpoint.is_some() as u8 + p.train.is_some() as u8;
    if highway {
        // highway-env: the IDM expert is the reference; `expert = true` adds its row.
        if planners != 1 {
            bail!(
                "planner needs exactly one of `checkpoint` or `train` (an inline spec) in highway-env; `expert = true` adds the IDM expert's row beside them"
            );
        }
    } else if planners > 1 || planners + p.expert as u8 == 0 {
        bail!(
            "planner needs one of `checkpoint` or `train` (an inline spec), or `expert = true` alone; `expert = true` beside them adds the log expert's row"
        );
    }
    if p.cv_folds == 1 {
        bail!("planner.cv_folds must be 0 (off) or at least 2");
    }
    if (p.cv_folds > 0 || p.encodings.is_some() || p.rows.is_some() || p.seeds.is_some())
        && p.train.is_none()
    {
        bail!(
            "planner.cv_folds, planner.encodings, planner.rows and planner.seeds need an inline `train` spec"
        );
    }
    if p.encodings.is_some() && p.rows.is_some() {
        bail!(
            "planner.encodings and planner.rows are exclusive: give each row its encoding in `train = {{ encoding = ... }}`"
        );
    }
    if let (Some(rows), Some(base)) = (&p.rows, &p.train) {
        validate_rows(rows, base)?;
    }
    if p.encodings.as_ref().is_some_and(|e| e.is_empty()) {
        bail!("planner.encodings is empty: list at least one encoding, or leave it out");
    }
    if let Some(seeds) = &p.seeds {
        if seeds.is_empty() {
            bail!("planner.seeds is empty: list at least one training seed, or leave it out");
        }
        let mut sorted = seeds.clone();
        sorted.sort_unstable();
        sorted.dedup();
        if sorted.len() != seeds.len() {
            bail!("planner.seeds {seeds:?} lists a seed twice");
        }
    }
    if let Some(t) = &p.train {
        t.validate()?;
    }
    validate_replicate_seeds(p)?;
    validate_verdicts(&s.verdicts)?;
    validate_perturbation_and_thresholds(s)
}

/// `planner.replicate_seeds`: with an inline spec, non-empty, no seed twice, disjoint from
/// `planner.seeds`.
fn validate_replicate_seeds(p: &PlannerSpec) -> Result<()> {
    let Some(rep) = &p.replicate_seeds else {
        return Ok(());
    };
    let Some(train) = &p.train else {
        bail!("planner.replicate_seeds needs an inline `train` spec (its rows are retrained)");
    };
    if rep.is_empty() {
        bail!("planner.replicate_seeds is empty: list a second seed set, or leave it out");
    }
    let mut sorted = rep.clone();
    sorted.sort_unstable();
    sorted.dedup();
    if sorted.len() != rep.len() {
        bail!("planner.replicate_seeds {rep:?} lists a seed twice");
    }
    let seeds = p.seeds.clone().unwrap_or_else(|| vec![train.seed]);
    if let Some(s) = rep.iter().find(|s| seeds.contains(s)) {
        bail!(
            "planner.replicate_seeds must be disjoint from planner.seeds {seeds:?}, but both list {s}"
        );
    }
    Ok(())
}

/// `[verdicts]`: primary metrics among the compared ones, each once; comparisons of two
/// different rows.
fn validate_verdicts(v: &VerdictSpec) -> Result<()> {
    let allowed = super::verdicts::PAIRED_RUN_METRICS;
    for (i, m) in v.primary.iter().enumerate() {
        if !allowed.contains(m) {
            bail!(
                "verdicts.primary: {} is not a compared metric (choose from {})",
                m.name(),
                allowed
                    .iter()
                    .map(|m| m.name())
                    .collect::<Vec<_>>()
                    .join(", ")
            );
        }
        if v.primary[..i].contains(m) {
            bail!("verdicts.primary lists {} twice", m.name());
        }
    }
    if let Some(c) = &v.comparisons {
        if c.is_empty() {
            bail!("verdicts.comparisons is empty: list [row, reference] pairs, or leave it out");
        }
        if let Some([a, _]) = c.iter().find(|[a, b]| a == b) {
            bail!("verdicts.comparisons compares the row {a:?} with itself");
        }
    }
    Ok(())
}

/// `[perturbation]` and `[thresholds]`: finite, in range.
fn validate_perturbation_and_thresholds(s: &Scenario) -> Result<()> {
    let q = &s.perturbation;
    for (name, v) in [
        ("lateral_m", q.lateral_m),
        ("heading_deg", q.heading_deg),
        ("speed_scale", q.speed_scale),
        ("accel_noise_std", q.accel_noise_std),
        ("steer_noise_std", q.steer_noise_std),
    ] {
        if !v.is_finite() {
            bail!("perturbation.{name} must be finite, got {v}");
        }
    }
    let t = &s.thresholds;
    for (name, v) in [("drift_rel", t.drift_rel), ("rate_abs", t.rate_abs)] {
        if !(v >= 0.0 && v.is_finite()) {
            bail!("thresholds.{name} must be ≥ 0 and finite, got {v}");
        }
    }
    if q.lateral_m.abs() > MAX_LATERAL_M {
        bail!(
            "perturbation.lateral_m must be within ±{MAX_LATERAL_M} m, got {}",
            q.lateral_m
        );
    }
    for (name, v) in [
        ("speed_scale", q.speed_scale),
        ("accel_noise_std", q.accel_noise_std),
        ("steer_noise_std", q.steer_noise_std),
    ] {
        if v < 0.0 {
            bail!("perturbation.{name} must be ≥ 0, got {v}");
        }
    }
    Ok(())
}

/// `[[planner.rows]]`: at least one, named uniquely, each a valid spec over `base`.
fn validate_rows(rows: &[RowSpec], base: &TrainSpec) -> Result<()> {
    if rows.is_empty() {
        bail!("planner.rows is empty: list at least one row, or leave it out");
    }
    let mut names = std::collections::BTreeSet::new();
    for r in rows {
        if r.name.trim().is_empty() {
            bail!("planner.rows: a row has an empty name");
        }
        if !names.insert(r.name.as_str()) {
            bail!("planner.rows: the name {:?} is used twice", r.name);
        }
        r.spec(base)?;
    }
    Ok(())
}

/// Scenario names in `scenarios/` with their descriptions, sorted.
pub fn list() -> Result<Vec<(String, String)>> {
    let dir = Path::new(SCENARIO_DIR);
    let mut out = Vec::new();
    let entries = std::fs::read_dir(dir).with_context(|| {
        format!(
            "cannot list {} (run from the repository root)",
            dir.display()
        )
    })?;
    for e in entries {
        let path = e?.path();
        if path.extension().is_some_and(|x| x == "toml") {
            let name = path
                .file_stem()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default();
            let text = std::fs::read_to_string(&path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            let desc = parse(&text, &path)
                .map(|s| s.description)
                .unwrap_or_else(|e| format!("(invalid: {e:#})"));
            out.push((name, desc));
        }
    }
    out.sort();
    Ok(out)
}

/// Lower-case hex of bytes.
pub fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const MIN: &str = r#"
description = "test"
[source]
split = "mini_val"
[planner]
expert = true
"#;

    #[test]
    fn minimal_scenario_parses_with_defaults() {
        let s = parse(MIN, Path::new("t.toml")).unwrap();
        assert_eq!(s.horizon_s, 8.0);
        assert_eq!(s.dynamics.model, "kinematic");
        assert_eq!(s.source.start_every_s, 0.5);
    }

    #[test]
    fn unknown_key_names_file_line_and_key() {
        let text = MIN.replace("expert = true", "expert = true\nencodng = \"delta\"");
        let e = format!(
            "{:#}",
            parse(&text, Path::new("scenarios/x.toml")).unwrap_err()
        );
        assert!(
            e.contains("scenarios/x.toml:7") && e.contains("encodng"),
            "{e}"
        );
    }

    #[test]
    fn unknown_dynamics_is_rejected() {
        let text = format!("{MIN}[dynamics]\nmodel = \"bullet\"\n");
        let e = format!("{:#}", parse(&text, Path::new("t.toml")).unwrap_err());
        assert!(e.contains("bullet") && e.contains("kinematic"), "{e}");
    }

    fn parse_err(text: &str) -> String {
        format!("{:#}", parse(text, Path::new("bad.toml")).unwrap_err())
    }

    #[test]
    fn out_of_range_settings_name_the_field_and_value() {
        for (extra, want) in [
            (
                "horizon_s = 1e13\n",
                "horizon_s must be in (0, 60] seconds, got 10000000000000",
            ),
            (
                "horizon_s = 0.0\n",
                "horizon_s must be in (0, 60] seconds, got 0",
            ),
            (
                "horizon_s = nan\n",
                "horizon_s must be in (0, 60] seconds, got NaN",
            ),
            (
                "horizon_s = inf\n",
                "horizon_s must be in (0, 60] seconds, got inf",
            ),
        ] {
            let e = parse_err(&format!("{extra}{MIN}"));
            assert!(
                e.contains("bad.toml: invalid scenario") && e.contains(want),
                "{e}"
            );
        }
        assert!(parse(&format!("horizon_s = 60.0\n{MIN}"), Path::new("t.toml")).is_ok());
        for (table, want) in [
            (
                "[perturbation]\nlateral_m = 25.0\n",
                "perturbation.lateral_m must be within ±20 m, got 25",
            ),
            (
                "[perturbation]\nlateral_m = -20.5\n",
                "perturbation.lateral_m must be within ±20 m, got -20.5",
            ),
            (
                "[perturbation]\nspeed_scale = -1.0\n",
                "perturbation.speed_scale must be ≥ 0, got -1",
            ),
            (
                "[controller]\nspeed_kp = -3.0\n",
                "controller.speed_kp must be positive and finite, got -3",
            ),
            (
                "[controller]\nlookahead_gain = nan\n",
                "controller.lookahead_gain must be positive and finite, got NaN",
            ),
            (
                "[controller]\nlookahead_max = inf\n",
                "controller.lookahead_max must be positive and finite, got inf",
            ),
            (
                "[controller]\nlookahead_min = 16.0\n",
                "controller.lookahead_min (16) must be at most controller.lookahead_max (15)",
            ),
            (
                "[controller]\npreview = -0.5\n",
                "controller.preview must be ≥ 0 and finite, got -0.5",
            ),
            (
                "[thresholds]\ndrift_rel = nan\n",
                "thresholds.drift_rel must be ≥ 0 and finite, got NaN",
            ),
            (
                "[thresholds]\nrate_abs = -0.1\n",
                "thresholds.rate_abs must be ≥ 0 and finite, got -0.1",
            ),
        ] {
            let e = parse_err(&format!("{MIN}{table}"));
            assert!(e.contains(want), "{table}: {e}");
        }
        assert!(
            parse(
                &format!("{MIN}[perturbation]\nlateral_m = -20.0\n"),
                Path::new("t.toml")
            )
            .is_ok()
        );
    }

    #[test]
    fn empty_and_zero_selections_are_named_as_such() {
        let text = MIN.replace(
            "split = \"mini_val\"",
            "split = \"mini_val\"\nmax_starts_per_scene = 0",
        );
        let e = parse_err(&text);
        assert!(
            e.contains("source.max_starts_per_scene = 0 drives no episode"),
            "{e}"
        );
        assert!(!e.contains("history"), "{e}");
        let text = MIN.replace("split = \"mini_val\"", "scenes = []");
        let e = parse_err(&text);
        assert!(e.contains("source.scenes is empty"), "{e}");
        let text = MIN
            .replace("expert = true", "[planner.train]\nencoding = \"delta\"")
            .replace("[planner]\n", "[planner]\nencodings = []\n");
        let e = parse_err(&text);
        assert!(e.contains("planner.encodings is empty"), "{e}");
    }

    #[test]
    fn a_byte_order_mark_is_accepted() {
        let s = parse(&format!("\u{feff}{MIN}"), Path::new("t.toml")).unwrap();
        assert_eq!(s, parse(MIN, Path::new("t.toml")).unwrap());
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("bom.toml");
        std::fs::write(&p, format!("\u{feff}{MIN}")).unwrap();
        let l = load(p.to_str().unwrap()).unwrap();
        assert_eq!(l.scenario.description, "test");
        // A key error after a BOM still names the right line.
        let text = format!(
            "\u{feff}{}",
            MIN.replace("expert = true", "expert = true\nencodng = 1")
        );
        let e = parse_err(&text);
        assert!(e.contains("bad.toml:7") && e.contains("encodng"), "{e}");
    }

    #[test]
    fn a_directory_is_not_reported_as_missing() {
        let d = tempfile::tempdir().unwrap();
        let sub = d.path().join("x.toml");
        std::fs::create_dir(&sub).unwrap();
        for arg in [sub.to_str().unwrap(), d.path().to_str().unwrap()] {
            let e = format!("{:#}", resolve(arg).unwrap_err());
            assert!(
                e.contains("is a directory, not a scenario file") && !e.contains("does not exist"),
                "{e}"
            );
        }
        let e = format!(
            "{:#}",
            resolve(d.path().join("nope.toml").to_str().unwrap()).unwrap_err()
        );
        assert!(e.contains("does not exist"), "{e}");
    }

    const ROWS: &str = r#"
description = "test"
[source]
split = "mini_val"
[planner]
seeds = [0, 1]
[[planner.rows]]
name = "ego"
[[planner.rows]]
name = "seeing"
train = { inputs = ["ego", "route"], state_dropout = 0.2 }
[planner.train]
encoding = "delta"
epochs = 3
"#;

    #[test]
    fn rows_override_the_inline_spec_field_by_field() {
        let s = parse(ROWS, Path::new("t.toml")).unwrap();
        let base = s.planner.train.clone().unwrap();
        let rows = s.planner.rows.clone().unwrap();
        assert_eq!(rows[0].spec(&base).unwrap(), base);
        let seeing = rows[1].spec(&base).unwrap();
        assert_eq!(seeing.inputs.label(), "ego+route");
        assert_eq!(seeing.state_dropout, 0.2);
        assert_eq!((seeing.encoding, seeing.epochs), (base.encoding, 3));
        for (edit, want) in [
            (
                ("name = \"seeing\"", "name = \"ego\""),
                "the name \"ego\" is used twice",
            ),
            (
                ("state_dropout = 0.2", "seed = 3"),
                "`seed` cannot differ per row",
            ),
            (
                ("state_dropout = 0.2", "epoch = 3"),
                "planner.rows \"seeing\": train: unknown field `epoch`",
            ),
            (
                ("state_dropout = 0.2", "state_dropout = 1.5"),
                "state_dropout is a probability in [0, 1), got 1.5",
            ),
            (
                ("[planner]\n", "[planner]\nencodings = [\"relative\"]\n"),
                "planner.encodings and planner.rows are exclusive",
            ),
        ] {
            let e = parse_err(&ROWS.replace(edit.0, edit.1));
            assert!(e.contains(want), "{edit:?}: {e}");
        }
    }
}
