//! Outputs read from finished runs: the report and its table ([`report`]), PNG plots
//! ([`plot`]) and rerun recordings ([`recording`]).

pub mod plot;
pub mod recording;
pub mod report;
