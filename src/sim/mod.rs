//! The simulator: the tracking controller, ego dynamics backends, worlds and the one rollout
//! loop that orders observation → planner → controller → world.

pub mod control;
pub mod dynamics;
pub mod env;
pub mod highway;
