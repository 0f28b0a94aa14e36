//! Road geometry: the nuScenes drivable-area polygons ([`drivable`]) and lane centre lines
//! ([`lanes`], for ScenarioNet and highway-env sources), both indexed by the one uniform grid
//! of [`grid`].

pub mod drivable;
pub mod grid;
pub mod lanes;

pub use drivable::{DrivableArea, MAX_ABS_COORDINATE_M};
pub use lanes::LaneMap;
