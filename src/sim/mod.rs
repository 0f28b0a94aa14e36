//! The simulator: the [`World`](world::World)s a planner drives (log replay over any
//! [`dynamics`] backend, its open-loop counterpart, highway-env), the tracking [`control`]ler,
//! and the one [`rollout`] loop that orders observation → planner → controller → world and
//! writes the [`trace`] the metrics and recordings read.

pub mod control;
pub mod dynamics;
pub mod highway;
pub mod log_replay;
pub mod rollout;
pub mod trace;
pub mod world;
