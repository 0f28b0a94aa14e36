//! sim-eval: a closed-loop evaluator for learned driving planners.
//!
//! Data flows one way, and each module folder is one stage of it; a module imports only from
//! the stages listed before it:
//!
//! 1. [`util`] — atomic files, statistics, geometry, stable hashes, the embedded CPython;
//! 2. [`map`] — drivable-area polygons and lane centre lines over one grid index;
//! 3. [`data`] — driving logs from the nuScenes tables or ScenarioNet, and the splits;
//! 4. [`observation`] — what a planner sees, built by one function, and training windows;
//! 5. [`planner`] — the `Planner` trait, the learned MLP, the baselines, the log expert;
//! 6. [`sim`] — worlds (log replay, open-loop counterpart, highway-env), the controller, the
//!    dynamics, and the one rollout loop that writes a trace;
//! 7. [`metrics`] (read a finished trace), [`learn`] (training, checkpoints, open-loop
//!    evaluation) and [`output`] (reports, plots, recordings);
//! 8. [`eval`] — the jobs: scenarios, `run`, `compare`, `check`, `train`;
//! 9. [`cli`] — argument parsing and thin commands; `main.rs` only parses.
//!
//! `docs/architecture.md` says where a new world, metric or planner goes.

pub mod cli;
pub mod data;
pub mod eval;
pub mod learn;
pub mod map;
pub mod metrics;
pub mod observation;
pub mod output;
pub mod planner;
pub mod sim;
pub mod util;
