//! Road geometry: the nuScenes drivable-area polygons ([`drivable`]) and lane centre lines
//! ([`lanes`], for ScenarioNet and highway-env sources), each with a spatial grid index.

pub mod drivable;
pub mod lanes;

pub use drivable::{DrivableArea, MAX_ABS_COORDINATE_M};
pub use lanes::LaneMap;
