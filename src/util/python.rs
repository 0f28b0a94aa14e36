//! The embedded CPython (pyo3, `auto-initialize`) used by the highway-env backend and the
//! ScenarioNet importer: finding the venv, making it and `python/` importable, and turning
//! a missing interpreter or package into one clear error that names the install command.
//!
//! `VIRTUAL_ENV` alone does not make a venv visible to an embedded interpreter, so its
//! `lib/python3.X/site-packages` is put on `sys.path` explicitly.
//!
//! The venv is `--python-env`, else `$VIRTUAL_ENV`, else the repository's `.venv` (the one
//! `scripts/test` makes). The last default lets the test command run without exporting
//! `VIRTUAL_ENV`: pyo3's build script reads that variable, so exporting it would make
//! `cargo test` rebuild what `cargo run` built.

use anyhow::{Result, bail};
use pyo3::prelude::*;
use pyo3::types::PyModule;
use std::path::{Path, PathBuf};

/// The install command quoted in errors.
pub const INSTALL_HINT: &str = "python3.11 -m venv .venv && .venv/bin/pip install -r python/requirements.txt in the repository (found as .venv there), or set VIRTUAL_ENV or pass --python-env to another venv";

/// A resolved Python environment.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PythonEnv {
    /// The venv root (holds `lib/python3.X/site-packages`).
    pub venv: PathBuf,
    /// The venv's site-packages.
    pub site_packages: PathBuf,
    /// This project's `python/` folder (the bridge modules).
    pub python_dir: PathBuf,
}

/// The project's `python/` folder: `./python` when run from the repository root, else the
/// one beside the crate's manifest.
pub fn python_dir() -> PathBuf {
    let here = PathBuf::from("python");
    if here.join("requirements.txt").is_file() {
        return here;
    }
    Path::new(env!("CARGO_MANIFEST_DIR")).join("python")
}

/// The repository's venv: the `.venv` beside [`python_dir`] (`./.venv` from the repository
/// root, else the one beside the crate's manifest).
pub fn default_venv() -> PathBuf {
    python_dir().with_file_name(".venv")
}

/// The venv from `flag` (the command line's `--python-env`), else `$VIRTUAL_ENV`, else
/// [`default_venv`] when it exists.
pub fn resolve_python_env(flag: Option<&Path>) -> Result<PythonEnv> {
    resolve_from(flag, std::env::var_os("VIRTUAL_ENV"), &default_venv())
}

/// [`resolve_python_env`] with its environment passed in.
fn resolve_from(
    flag: Option<&Path>,
    virtual_env: Option<std::ffi::OsString>,
    default: &Path,
) -> Result<PythonEnv> {
    let venv = match (flag, virtual_env) {
        (Some(p), _) => p.to_path_buf(),
        (None, Some(v)) if !v.is_empty() => PathBuf::from(v),
        _ if default.is_dir() => default.to_path_buf(),
        _ => bail!(
            "no Python environment: {} does not exist, VIRTUAL_ENV is unset and no --python-env was given. To create one: {INSTALL_HINT}",
            default.display()
        ),
    };
    if venv.exists() && !venv.is_dir() {
        bail!(
            "Python environment {} is a file, not a venv folder (pass the folder that holds lib/python3.*/site-packages). To create one: {INSTALL_HINT}",
            venv.display()
        );
    }
    if !venv.is_dir() {
        bail!(
            "Python environment {} does not exist. To create it: {INSTALL_HINT}",
            venv.display()
        );
    }
    let lib = venv.join("lib");
    let site = std::fs::read_dir(&lib)
        .ok()
        .into_iter()
        .flatten()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.file_name()
                .is_some_and(|n| n.to_string_lossy().starts_with("python3"))
        })
        .map(|p| p.join("site-packages"))
        .find(|p| p.is_dir());
    let Some(site_packages) = site else {
        bail!(
            "{} is not a Python venv (no lib/python3.*/site-packages). To create one: {INSTALL_HINT}",
            venv.display()
        );
    };
    Ok(PythonEnv {
        venv,
        site_packages,
        python_dir: python_dir(),
    })
}

/// Put the venv's site-packages and `python/` at the front of `sys.path` (once).
pub fn prepare(py: Python<'_>, env: &PythonEnv) -> PyResult<()> {
    let sys = py.import("sys")?;
    let path = sys.getattr("path")?;
    for p in [&env.site_packages, &env.python_dir] {
        let s = p.to_string_lossy().into_owned();
        if !path.contains(&s)? {
            path.call_method1("insert", (0, s))?;
        }
    }
    Ok(())
}

/// Import `name` after [`prepare`], with an error naming the venv and the install command
/// when it (or one of its dependencies) is missing.
pub fn import<'py>(py: Python<'py>, env: &PythonEnv, name: &str) -> Result<Bound<'py, PyModule>> {
    prepare(py, env)
        .map_err(|e| anyhow::anyhow!("cannot set up sys.path for {}: {e}", env.venv.display()))?;
    py.import(name).map_err(|e| {
        if e.is_instance_of::<pyo3::exceptions::PyImportError>(py) {
            anyhow::anyhow!(
                "Python module {name:?} cannot be imported from {} ({e}). Install the requirements: {INSTALL_HINT}",
                env.venv.display()
            )
        } else {
            anyhow::anyhow!("importing Python module {name:?} failed: {e}")
        }
    })
}

/// A Python exception as an anyhow error with context.
pub fn py_err(context: &str) -> impl Fn(PyErr) -> anyhow::Error + '_ {
    move |e| anyhow::anyhow!("{context}: {e}")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn venv_in(d: &Path) -> PathBuf {
        let v = d.join(".venv");
        std::fs::create_dir_all(v.join("lib/python3.11/site-packages")).unwrap();
        v
    }

    #[test]
    fn the_repository_venv_is_the_last_default() {
        let d = tempfile::tempdir().unwrap();
        let default = venv_in(d.path());
        let other = tempfile::tempdir().unwrap();
        let other = venv_in(other.path());
        // Neither flag nor VIRTUAL_ENV: the repository's .venv.
        assert_eq!(resolve_from(None, None, &default).unwrap().venv, default);
        assert_eq!(
            resolve_from(None, Some("".into()), &default).unwrap().venv,
            default
        );
        // VIRTUAL_ENV before it, the flag before both.
        assert_eq!(
            resolve_from(None, Some(other.clone().into()), &default)
                .unwrap()
                .venv,
            other
        );
        assert_eq!(
            resolve_from(Some(&default), Some(other.clone().into()), &other)
                .unwrap()
                .venv,
            default
        );
    }

    #[test]
    fn no_venv_anywhere_names_the_default_and_the_install_command() {
        let d = tempfile::tempdir().unwrap();
        let missing = d.path().join(".venv");
        let e = resolve_from(None, None, &missing).unwrap_err().to_string();
        assert!(
            e.contains(&missing.display().to_string())
                && e.contains("VIRTUAL_ENV")
                && e.contains("pip install -r python/requirements.txt"),
            "{e}"
        );
    }

    #[test]
    fn missing_venv_names_the_install_command() {
        let e = resolve_python_env(Some(Path::new("/nonexistent/venv")))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("/nonexistent/venv") && e.contains("pip install -r python/requirements.txt"),
            "{e}"
        );
    }

    #[test]
    fn a_file_is_not_reported_as_missing() {
        let f = tempfile::NamedTempFile::new().unwrap();
        let e = resolve_python_env(Some(f.path())).unwrap_err().to_string();
        assert!(
            e.contains("is a file, not a venv folder") && !e.contains("does not exist"),
            "{e}"
        );
    }

    #[test]
    fn a_folder_without_site_packages_is_rejected() {
        let d = tempfile::tempdir().unwrap();
        let e = resolve_python_env(Some(d.path())).unwrap_err().to_string();
        assert!(e.contains("not a Python venv"), "{e}");
    }

    #[test]
    fn missing_module_gives_the_install_hint() {
        let d = tempfile::tempdir().unwrap();
        let site = d.path().join("lib/python3.11/site-packages");
        std::fs::create_dir_all(&site).unwrap();
        let env = resolve_python_env(Some(d.path())).unwrap();
        let e = Python::attach(|py| import(py, &env, "surely_not_a_module_x").map(|_| ()))
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("surely_not_a_module_x") && e.contains("pip install"),
            "{e}"
        );
    }
}
