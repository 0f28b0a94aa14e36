//! Learning: the burn MLP and its training step ([`model`]), training and checkpoints
//! ([`train`]), the on-policy data of the `perturb` and `dagger` modes ([`onpolicy`]), and
//! open-loop evaluation on log windows ([`openloop`]).

pub mod checkpoint;
pub mod mlp_fast;
pub mod model;
pub mod onpolicy;
pub mod openloop;
pub mod train;
