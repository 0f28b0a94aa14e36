//! Where a scenario's logs come from: the nuScenes tables (a split or named scenes), a
//! ScenarioNet file or folder, or highway-env expert demonstrations for training.

use anyhow::{Context, Result, bail};
use std::path::{Path, PathBuf};

use super::RunContext;
use super::scenario::{HIGHWAY_ENV, LoadedScenario};
use crate::data::types::{DrivingLog, NUSCENES_ATTRIBUTION};
use crate::data::{LoadOptions, load_nuscenes, split_scenes};

/// Data version recorded for planners trained on ScenarioNet logs.
pub const SCENARIONET_VERSION: &str = "scenarionet";

/// Scene names of a nuScenes source.
pub fn source_scenes(sc: &LoadedScenario) -> Result<Vec<String>> {
    let src = &sc.scenario.source;
    match (&src.split, &src.scenes) {
        (Some(split), None) => split_scenes(&src.version, split),
        (None, Some(s)) => Ok(s.clone()),
        _ => bail!(
            "{}: source needs exactly one of `split` or `scenes`",
            sc.path.display()
        ),
    }
}

pub(crate) fn load_logs(
    ctx: &RunContext,
    version: &str,
    scenes: &[String],
    maps: bool,
) -> Result<Vec<DrivingLog>> {
    // An empty data root means none was given: let the resolver say how to give one.
    let root = if ctx.dataroot.as_os_str().is_empty() {
        crate::data::resolve_dataroot(None)?
    } else {
        ctx.dataroot.clone()
    };
    load_nuscenes(
        &root,
        &LoadOptions {
            version: version.to_string(),
            scenes: Some(scenes.to_vec()),
            load_maps: maps,
        },
    )
}

/// The logs a scenario drives, with a data label and the source's attribution.
pub struct SourceLogs {
    pub label: String,
    /// The licence line of the source's dataset(s).
    pub attribution: String,
    pub logs: Vec<DrivingLog>,
}

/// The logs a scenario drives: nuScenes tables, or a ScenarioNet file or folder (resolved
/// relative to the working directory), optionally restricted to `scenes`.
pub fn source_logs(ctx: &RunContext, sc: &LoadedScenario) -> Result<SourceLogs> {
    let src = &sc.scenario.source;
    if let Some(raw) = &src.scenarionet {
        let path = &expand_env(raw)
            .with_context(|| format!("{}: source.scenarionet", sc.path.display()))?;
        let env = ctx.python()?;
        let mut detailed = crate::data::scenarionet::load_scenarionet_detailed(path, &env)
            .with_context(|| format!("{}: source.scenarionet", sc.path.display()))?;
        if let Some(names) = &src.scenes {
            if let Some(missing) = names
                .iter()
                .find(|n| !detailed.iter().any(|l| &l.log.name == *n))
            {
                bail!(
                    "{}: scenario {missing:?} is not in {}",
                    sc.path.display(),
                    path.display()
                );
            }
            detailed.retain(|l| names.contains(&l.log.name));
        }
        let mut attributions: Vec<String> =
            detailed.iter().map(|l| l.attribution.clone()).collect();
        attributions.sort();
        attributions.dedup();
        let logs: Vec<DrivingLog> = detailed.into_iter().map(|l| l.log).collect();
        let label = format!(
            "ScenarioNet {} ({} scenarios; off-road from lane centre lines: > half lane width + 0.3 m)",
            raw.display(),
            logs.len()
        );
        return Ok(SourceLogs {
            label,
            attribution: attributions.join("; "),
            logs,
        });
    }
    let scenes = source_scenes(sc)?;
    let logs = load_logs(ctx, &src.version, &scenes, true)?;
    Ok(SourceLogs {
        label: format!("nuScenes {} ({})", src.version, scenes.join(", ")),
        attribution: NUSCENES_ATTRIBUTION.into(),
        logs,
    })
}

/// `${VAR}` at the start of a path is replaced by the environment variable (so scenario
/// files need not name a machine's data folder).
pub fn expand_env(p: &Path) -> Result<PathBuf> {
    let s = p.to_string_lossy();
    let Some(rest) = s.strip_prefix("${") else {
        return Ok(p.to_path_buf());
    };
    let Some((var, tail)) = rest.split_once('}') else {
        bail!("unterminated ${{…}} in {s:?}")
    };
    let value = std::env::var_os(var)
        .with_context(|| format!("{s:?} needs the environment variable {var}"))?;
    Ok(PathBuf::from(format!(
        "{}{tail}",
        PathBuf::from(value).display()
    )))
}

/// Logs an inline spec trains on when it does not cross-validate: the nuScenes
/// `train_split`, or highway-env expert demonstrations.
pub(crate) fn training_logs(
    ctx: &RunContext,
    sc: &LoadedScenario,
) -> Result<(String, String, Vec<DrivingLog>)> {
    let s = &sc.scenario;
    let p = &s.planner;
    if p.train_source == HIGHWAY_ENV {
        let cfg = s.highway.clone().unwrap_or_default();
        let env = ctx.python()?;
        let logs = crate::sim::highway::collect_demos(&env, &cfg, p.demo_episodes, p.demo_seed)?;
        let what = format!(
            "{} highway-env {} IDM expert episodes (seeds {}…)",
            p.demo_episodes, cfg.env_id, p.demo_seed
        );
        return Ok((HIGHWAY_ENV.to_string(), what, logs));
    }
    let version = &s.source.version;
    let names = split_scenes(version, &p.train_split)?;
    let logs = load_logs(ctx, version, &names, true)?;
    let what = format!(
        "nuScenes {version} {} ({} scenes)",
        p.train_split,
        logs.len()
    );
    Ok((version.clone(), what, logs))
}
