//! Outputs read from finished runs: PNG plots and rerun recordings.

pub mod plot;
pub mod recording;
