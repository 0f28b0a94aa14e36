//! Criterion benchmarks of the map queries the closed loop makes every step: drivable-area
//! point-in-polygon and distance (the real nuScenes maps), and the lane map's off-road and
//! nearest-lane queries (a synthetic city of 800 lanes).
//!
//!     NUSCENES_DATAROOT=/path/to/nuscenes-mini cargo bench --bench map

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};

use sim_eval::data::DATAROOT_ENV;
use sim_eval::map::DrivableArea;
use sim_eval::map::lanes::grid_city;

fn dataroot() -> PathBuf {
    match std::env::var_os(DATAROOT_ENV) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => panic!("the map benchmarks need {DATAROOT_ENV} (the folder that holds maps/)"),
    }
}

/// Deterministic points: half uniform in the bounds, half near vertices.
fn points(area: &DrivableArea, n: usize) -> Vec<[f64; 2]> {
    let (lo, hi) = area.bounds();
    let mut seed = 7u64;
    let mut rng = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let verts: Vec<[f64; 2]> = area
        .polygons()
        .iter()
        .flatten()
        .flatten()
        .copied()
        .collect();
    (0..n)
        .map(|k| {
            if k % 2 == 0 {
                [
                    lo[0] + rng() * (hi[0] - lo[0]),
                    lo[1] + rng() * (hi[1] - lo[1]),
                ]
            } else {
                let v = verts[(rng() * verts.len() as f64) as usize % verts.len()];
                [v[0] + rng() - 0.5, v[1] + rng() - 0.5]
            }
        })
        .collect()
}

fn drivable(c: &mut Criterion) {
    let path = dataroot().join("maps/drivable_area/boston-seaport.geojson");
    let area = DrivableArea::load(&path).expect("the boston-seaport drivable area");
    let pts = points(&area, 4096);
    let mut group = c.benchmark_group("drivable_area_boston_4096_points");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(2));
    group.bench_function("contains", |b| {
        b.iter(|| pts.iter().filter(|&&p| area.contains(black_box(p))).count())
    });
    group.bench_function("outside_by", |b| {
        b.iter(|| {
            pts.iter()
                .map(|&p| area.outside_by(black_box(p)).min(1e3))
                .sum::<f64>()
        })
    });
    group.finish();
}

fn lanes(c: &mut Criterion) {
    let m = grid_city();
    let mut seed = 3u64;
    let mut rng = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let pts: Vec<[f64; 2]> = (0..4096)
        .map(|_| [rng() * 320.0 - 10.0, rng() * 320.0 - 10.0])
        .collect();
    let mut group = c.benchmark_group("lane_map_800_lanes_4096_points");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(2));
    group.bench_function("offroad", |b| {
        b.iter(|| pts.iter().filter(|&&p| m.offroad(black_box(p))).count())
    });
    group.bench_function("distance_to_centreline", |b| {
        b.iter(|| {
            pts.iter()
                .filter_map(|&p| m.distance_to_centreline(black_box(p)))
                .sum::<f64>()
        })
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = drivable, lanes
}
criterion_main!(benches);
