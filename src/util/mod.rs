//! Infrastructure below every pipeline stage: atomic file output, statistics, planar
//! geometry, and the embedded CPython that both the ScenarioNet importer (data) and the
//! highway-env bridge (sim) use. Nothing here imports another module of the crate.

pub mod geometry;
pub mod hash;
pub mod io;
pub mod par;
pub mod progress;
pub mod python;
pub mod search;
pub mod stats;
