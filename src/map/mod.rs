//! Road geometry and routes: the nuScenes drivable-area polygons ([`drivable`]) and lane centre lines
//! ([`lanes`], for ScenarioNet and highway-env sources), both indexed by the one uniform grid
//! of [`grid`].

pub mod drivable;
pub mod grid;
pub mod lanes;
pub mod route;

pub use drivable::{DrivableArea, MAX_ABS_COORDINATE_M};
pub use lanes::LaneMap;
pub use route::{Frenet, Route};
