//! Evaluation jobs: scenario files ([`scenario`]), where their logs come from ([`sources`]),
//! their planner rows ([`planners`]), and the `run`, `compare`, `check`, `train` and `eval`
//! commands.

pub mod calibrate;
pub mod check;
pub mod compare;
pub mod planners;
pub mod run;
pub mod scenario;
pub mod shard;
pub mod sources;
pub mod train;
pub mod verdicts;

use std::path::PathBuf;

use crate::util::python::{PythonEnv, resolve_python_env};

/// Where a run finds its data and caches its planners.
#[derive(Clone, Debug)]
pub struct RunContext {
    pub dataroot: PathBuf,
    pub cache_dir: PathBuf,
    pub threads: usize,
    pub progress: bool,
    /// The Python venv for highway-env and ScenarioNet (`--python-env`); `None`: `$VIRTUAL_ENV`,
    /// else the repository's `.venv`.
    pub python_env: Option<PathBuf>,
    /// The share of the work this process does (`--shard k/N`; [`shard::Shard::ALL`]: all).
    pub shard: shard::Shard,
}

impl RunContext {
    /// The Python environment of this run.
    pub fn python(&self) -> anyhow::Result<PythonEnv> {
        resolve_python_env(self.python_env.as_deref())
    }
}
