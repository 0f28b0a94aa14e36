//! Evaluation jobs: scenario files, `run`, `compare` and `check`.

pub mod check;
pub mod compare;
pub mod run;
pub mod scenario;
