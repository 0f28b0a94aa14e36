//! sim-eval: a closed-loop evaluator for learned driving planners.
//!
//! Data flows one way: `data` → `samples` → `planner` (encoding, model, train) → sim
//! (`dynamics`, `control`, `env`) → `metrics` → `report` / recording. Modules are named
//! for what they hold, after Waymax's split (datatypes, dynamics, metrics, agents, env,
//! visualization).

pub mod bench;
pub mod check;
pub mod cli;
pub mod compare;
pub mod control;
pub mod data;
pub mod datatypes;
pub mod dynamics;
pub mod encoding;
pub mod env;
pub mod geometry;
pub mod highway;
pub mod io;
pub mod lanes;
pub mod map;
pub mod metrics;
pub mod mlp_fast;
pub mod model;
pub mod openloop;
pub mod planner;
pub mod plot;
pub mod python;
pub mod run;
pub mod samples;
pub mod scenario;
pub mod stats;
pub mod train;
pub mod visualization;
