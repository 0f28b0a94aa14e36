//! A planner that keeps to its first plan: the reference of the compounding factor.
//!
//! [`KeepFirstPlan`] asks the planner it wraps once, at the first replan, and at every later
//! replan returns what is left of that same plan (in the world frame): the waypoints not
//! yet due, then the last segment carried on. Driven from the same start through the same
//! controller, dynamics and noise, it shows where the ego would be had it kept its first
//! decision, so the closed loop's distance over it measures what replanning added: exactly
//! 1 for a planner whose replans continue its first plan, and a start offset sits in both.

use std::sync::Mutex;

use super::{Plan, Planner};
use crate::observation::{DT_WP_US, Frame, InputSet, N_FUT, Observation};

/// See the module docs. One wrapper drives one episode.
pub struct KeepFirstPlan<'a> {
    inner: &'a dyn Planner,
    /// The time of the first replan and its plan, world frame.
    first: Mutex<Option<(i64, Vec<[f64; 2]>)>>,
}

impl<'a> KeepFirstPlan<'a> {
    pub fn new(inner: &'a dyn Planner) -> Self {
        KeepFirstPlan {
            inner,
            first: Mutex::new(None),
        }
    }
}

/// The waypoints of `plan` (made at `t0`) due after `t`, padded to [`N_FUT`] by carrying
/// its last segment on.
fn remaining(t0: i64, plan: &[[f64; 2]], t: i64) -> Vec<[f64; 2]> {
    let passed = ((t - t0) / DT_WP_US).clamp(0, plan.len() as i64) as usize;
    let mut out: Vec<[f64; 2]> = plan[passed..].to_vec();
    let n = plan.len();
    let (a, b) = match n {
        0 => ([0.0, 0.0], [0.0, 0.0]),
        1 => (plan[0], plan[0]),
        _ => (plan[n - 2], plan[n - 1]),
    };
    let step = [b[0] - a[0], b[1] - a[1]];
    let mut k = 1.0;
    while out.len() < N_FUT {
        out.push([b[0] + k * step[0], b[1] + k * step[1]]);
        k += 1.0;
    }
    out
}

impl Planner for KeepFirstPlan<'_> {
    fn name(&self) -> String {
        format!("{} (first plan kept)", self.inner.name())
    }
    fn frame(&self) -> Frame {
        self.inner.frame()
    }
    fn inputs(&self) -> InputSet {
        self.inner.inputs()
    }
    fn plan(&self, obs: &Observation) -> Plan {
        let w = self.plan_world(obs);
        std::array::from_fn(|k| obs.frame.to_frame(&obs.origin, w[k]))
    }
    fn plan_world(&self, obs: &Observation) -> Vec<[f64; 2]> {
        let mut first = self.first.lock().expect("no panic while holding the plan");
        match first.as_ref() {
            Some((t0, plan)) => remaining(*t0, plan, obs.t_us),
            None => {
                let plan = self.inner.plan_world(obs);
                *first = Some((obs.t_us, plan.clone()));
                plan
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_is_left_of_a_plan_is_carried_on() {
        let plan: Vec<[f64; 2]> = (1..=6).map(|k| [k as f64, 0.0]).collect();
        assert_eq!(remaining(0, &plan, 0), plan);
        let later = remaining(0, &plan, 2 * DT_WP_US);
        assert_eq!(later[0], [3.0, 0.0]);
        assert_eq!(later[5], [8.0, 0.0]);
        assert_eq!(remaining(0, &plan, 100 * DT_WP_US)[0], [7.0, 0.0]);
    }
}
