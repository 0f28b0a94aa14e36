//! Driving data: the nuScenes loader ([`load_nuscenes`]), the official scene splits
//! ([`split_scenes`]) and the choice of data root ([`resolve_dataroot`]).
//!
//! The data root is the folder that holds `<version>/` (e.g. `v1.0-mini/`) and `maps/`. The
//! project never ships nuScenes data: users point it at their own download.

pub mod nuscenes;
pub mod scenarionet;
pub mod splits;
pub mod types;

pub use nuscenes::{EGO_CHANNEL, LoadOptions, load_nuscenes};
pub use splits::split_scenes;

use std::ffi::OsString;
use std::path::{Path, PathBuf};

/// Where nuScenes is downloaded (free registration).
pub const NUSCENES_DOWNLOAD_URL: &str = "https://www.nuscenes.org/download";

/// Environment variable that names the nuScenes data root when no `--dataroot` flag is given.
pub const DATAROOT_ENV: &str = "NUSCENES_DATAROOT";

/// The nuScenes data root: the `--dataroot` flag if given, else `$NUSCENES_DATAROOT`, else an
/// error that names both. The folder itself is checked by [`load_nuscenes`].
pub fn resolve_dataroot(flag: Option<&Path>) -> anyhow::Result<PathBuf> {
    resolve_dataroot_from(flag, std::env::var_os(DATAROOT_ENV))
}

/// [`resolve_dataroot`] with the environment value passed in (testable without touching the
/// process environment).
fn resolve_dataroot_from(flag: Option<&Path>, env: Option<OsString>) -> anyhow::Result<PathBuf> {
    if let Some(p) = flag {
        return Ok(p.to_path_buf());
    }
    match env {
        Some(v) if !v.is_empty() => Ok(PathBuf::from(v)),
        _ => anyhow::bail!(
            "no nuScenes data root: pass --dataroot <DIR> or set {DATAROOT_ENV} to the folder \
             that holds v1.0-mini/ (or v1.0-trainval/) and maps/. nuScenes v1.0-mini is a free \
             download after registration at {NUSCENES_DOWNLOAD_URL}. To try sim-eval without \
             it, run `sim-eval run highway-fast` (it needs only python/requirements.txt)"
        ),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dataroot_flag_wins_over_env() {
        let p = resolve_dataroot_from(Some(Path::new("/a")), Some("/b".into())).unwrap();
        assert_eq!(p, PathBuf::from("/a"));
    }

    #[test]
    fn dataroot_from_env() {
        let p = resolve_dataroot_from(None, Some("/b".into())).unwrap();
        assert_eq!(p, PathBuf::from("/b"));
    }

    #[test]
    fn dataroot_missing_names_flag_and_env() {
        for env in [None, Some(OsString::new())] {
            let e = resolve_dataroot_from(None, env).unwrap_err().to_string();
            assert!(e.contains("--dataroot") && e.contains(DATAROOT_ENV), "{e}");
            assert!(
                e.contains(NUSCENES_DOWNLOAD_URL) && e.contains("sim-eval run highway-fast"),
                "{e}"
            );
        }
    }

    #[test]
    fn public_resolve_uses_flag() {
        let p = resolve_dataroot(Some(Path::new("/x/y"))).unwrap();
        assert_eq!(p, PathBuf::from("/x/y"));
    }
}
