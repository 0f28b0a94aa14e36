//! Safety: collisions and leaving the road.
//!
//! - collision: the ego box overlaps any agent box (vehicle, pedestrian, cyclist) at some
//!   step; at-fault and non-fault collisions count alike (log agents are non-reactive).
//! - off-road: some ego box corner more than 0.3 m outside the drivable area at some step
//!   (`None` when the source has no map).

use serde::{Deserialize, Serialize};

use crate::sim::trace::{EpisodeTrace, SIM_DT};

/// The safety family of one episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Safety {
    pub collision: bool,
    pub first_collision_s: Option<f64>,
    pub offroad: Option<bool>,
}

/// Safety of one trace (see the module docs).
pub fn safety(tr: &EpisodeTrace) -> Safety {
    let steps = &tr.steps;
    let first_collision_s = steps
        .iter()
        .position(|s| s.collision)
        .map(|i| i as f64 * SIM_DT);
    let offroad = if steps.iter().all(|s| s.offroad.is_none()) {
        None
    } else {
        Some(steps.iter().any(|s| s.offroad == Some(true)))
    };
    Safety {
        collision: first_collision_s.is_some(),
        first_collision_s,
        offroad,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::metrics::testing::straight_drive;

    #[test]
    fn a_clean_drive_has_no_collision_and_no_map_means_no_offroad() {
        let s = safety(&straight_drive(5.0, 4.0));
        assert!(!s.collision && s.first_collision_s.is_none());
        assert_eq!(s.offroad, None);
    }

    #[test]
    fn the_first_contact_and_any_offroad_step_count() {
        let mut tr = straight_drive(5.0, 4.0);
        for s in tr.steps.iter_mut() {
            s.offroad = Some(false);
        }
        tr.steps[13].collision = true;
        tr.steps[20].collision = true;
        tr.steps[30].offroad = Some(true);
        let s = safety(&tr);
        assert!(s.collision);
        assert!((s.first_collision_s.unwrap() - 1.3).abs() < 1e-9);
        assert_eq!(s.offroad, Some(true));
    }
}
