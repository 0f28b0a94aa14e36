//! A bit-exact digest of driving logs: SHA-256 over every field of every [`DrivingLog`], in
//! order, floats by their bits. Two loads that give the same digest gave the same logs (ego
//! states, keyframes, agents with their poses and sizes, locations, which map each log has).
//!
//! The maps are identified by the file name of their GeoJSON (not the folder, so the digest
//! does not depend on where the data root is), edge, polygon and vertex counts:
//! their contents are [`DrivableArea::load`](crate::map::DrivableArea::load)'s business, not
//! the table loader's.

use sha2::{Digest, Sha256};

use crate::data::types::{AgentClass, DrivingLog};
use crate::util::hash::hex;

/// Lower-case hex SHA-256 of `logs` (see the module docs).
pub fn logs_digest(logs: &[DrivingLog]) -> String {
    let mut h = Sha256::new();
    h.update(b"sim-eval-logs-v1");
    put_len(&mut h, logs.len());
    for l in logs {
        put_log(&mut h, l);
    }
    hex(&h.finalize())
}

/// Lower-case hex SHA-256 of one log (the same fields as [`logs_digest`]).
pub fn log_digest(log: &DrivingLog) -> String {
    let mut h = Sha256::new();
    put_log(&mut h, log);
    hex(&h.finalize())
}

fn put_len(h: &mut Sha256, n: usize) {
    h.update((n as u64).to_le_bytes());
}

fn put_str(h: &mut Sha256, s: &str) {
    put_len(h, s.len());
    h.update(s.as_bytes());
}

fn put_f64(h: &mut Sha256, v: f64) {
    h.update(v.to_bits().to_le_bytes());
}

fn put_log(h: &mut Sha256, l: &DrivingLog) {
    put_str(h, &l.name);
    put_str(h, &l.token);
    put_str(h, &l.location);
    put_len(h, l.ego.len());
    for e in &l.ego {
        h.update(e.t_us.to_le_bytes());
        for v in [e.pose.x, e.pose.y, e.pose.yaw, e.speed, e.accel, e.yaw_rate] {
            put_f64(h, v);
        }
    }
    put_len(h, l.keyframes.len());
    for &k in &l.keyframes {
        put_len(h, k);
    }
    put_len(h, l.agents.len());
    for a in &l.agents {
        put_str(h, &a.id);
        put_str(h, &a.category);
        h.update([match a.class {
            AgentClass::Vehicle => 0u8,
            AgentClass::Pedestrian => 1,
            AgentClass::Cyclist => 2,
            AgentClass::Other => 3,
        }]);
        for v in a.size {
            put_f64(h, v);
        }
        put_len(h, a.poses.len());
        for p in &a.poses {
            h.update(p.t_us.to_le_bytes());
            for v in [p.pose.x, p.pose.y, p.pose.yaw] {
                put_f64(h, v);
            }
        }
    }
    match &l.map {
        None => h.update([0u8]),
        Some(m) => {
            h.update([1u8]);
            let name = std::path::Path::new(m.name()).file_name();
            put_str(
                h,
                &name.map_or_else(|| m.name().into(), |n| n.to_string_lossy()),
            );
            put_len(h, m.num_edges());
            put_len(h, m.polygons().len());
            put_len(h, m.polygons().iter().flatten().map(Vec::len).sum());
        }
    }
    h.update([u8::from(l.lanes.is_some())]);
}
