//! Helpers shared by the integration tests: the data root, a run context, the Python venv,
//! and writing scenario files. Each test binary compiles its own copy (`mod common;`), so
//! not every helper is used by every binary.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::sync::{Mutex, MutexGuard};

use sim_eval::data::DATAROOT_ENV;
use sim_eval::eval::RunContext;
use sim_eval::util::python::{PythonEnv, resolve_python_env};

/// The nuScenes data root (`$NUSCENES_DATAROOT`): the folder that holds v1.0-mini/ and maps/.
pub fn dataroot() -> PathBuf {
    match std::env::var_os(DATAROOT_ENV) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => panic!(
            "these tests need the nuScenes mini data: set {DATAROOT_ENV} to the folder that holds \
             v1.0-mini/ and maps/"
        ),
    }
}

/// A run context on the mini data with the planner cache in `cache` (2 threads, no progress
/// bars, the venv from `$VIRTUAL_ENV`, else the repository's `.venv`).
pub fn ctx(cache: &Path) -> RunContext {
    RunContext {
        dataroot: dataroot(),
        cache_dir: cache.to_path_buf(),
        threads: 2,
        progress: false,
        python_env: None,
        shard: sim_eval::eval::shard::Shard::ALL,
    }
}

/// Write `dir/NAME.toml` and return its path.
pub fn write_scenario(dir: &Path, name: &str, body: &str) -> String {
    let p = dir.join(format!("{name}.toml"));
    std::fs::write(&p, body).unwrap();
    p.to_string_lossy().into_owned()
}

static PYTHON: Mutex<()> = Mutex::new(());

/// The venv from `$VIRTUAL_ENV`, else the repository's `.venv` (highway-env, numpy), with a
/// lock that serialises the tests of one binary that use the embedded interpreter.
pub fn venv() -> (MutexGuard<'static, ()>, PythonEnv) {
    let guard = PYTHON.lock().unwrap_or_else(|e| e.into_inner());
    let env = resolve_python_env(None).unwrap_or_else(|e| {
        panic!("these tests need a venv with python/requirements.txt installed (scripts/test makes .venv): {e:#}")
    });
    (guard, env)
}

/// Path of the built `sim-eval` binary.
pub fn sim_eval_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_sim-eval"))
}
