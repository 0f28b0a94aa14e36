//! Learning: the burn MLP and its training step ([`model`]), behaviour-cloning training and
//! checkpoints ([`train`]), and open-loop evaluation on log windows ([`openloop`]).

pub mod checkpoint;
pub mod mlp_fast;
pub mod model;
pub mod openloop;
pub mod train;
