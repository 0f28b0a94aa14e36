//! sim-eval: a closed-loop evaluator for learned driving planners.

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
