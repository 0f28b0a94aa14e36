//! Criterion benchmarks: one closed-loop episode (kinematic, rapier2d) with a learned planner
//! replanning at 2 Hz, and one training step of the default MLP (batch 256).
//!
//!     NUSCENES_DATAROOT=/path/to/nuscenes-mini cargo bench --bench closed_loop
//!
//! Sample sizes are small so the whole run takes well under two minutes; for the issue's
//! throughput numbers (and PyTorch side by side) use `sim-eval bench`.

use std::hint::black_box;
use std::path::PathBuf;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use sim_eval::data::{DATAROOT_ENV, LoadOptions, load_nuscenes, split_scenes};
use sim_eval::data::types::DrivingLog;
use sim_eval::sim::dynamics::DynamicsKind;
use sim_eval::planner::encoding::{Encoding, Loss};
use sim_eval::sim::env::{LoopConfig, Policy, episode_starts, run_episode};
use sim_eval::learn::model::{OptimConfig, Trainer};
use sim_eval::planner::{LearnedPlanner, Planner};
use sim_eval::observation::{N_FEATURES, N_OUT};
use sim_eval::learn::train::{DataSpec, TrainSpec, train};

const VERSION: &str = "v1.0-mini";
const HORIZON_S: f64 = 8.0;

fn dataroot() -> PathBuf {
    match std::env::var_os(DATAROOT_ENV) {
        Some(v) if !v.is_empty() => PathBuf::from(v),
        _ => panic!(
            "the closed_loop benchmarks need nuScenes v1.0-mini: set {DATAROOT_ENV} to the folder that holds \
             v1.0-mini/ and maps/"
        ),
    }
}

fn load(split: &str, maps: bool) -> Vec<DrivingLog> {
    let root = dataroot();
    let scenes = split_scenes(VERSION, split).expect("known split");
    load_nuscenes(
        &root,
        &LoadOptions {
            version: VERSION.into(),
            scenes: Some(scenes),
            load_maps: maps,
        },
    )
    .unwrap_or_else(|e| panic!("cannot load {split} from {}: {e:#}", root.display()))
}

/// A small planner (default network, a few epochs on mini_train): its weights do not change
/// the cost of a forward pass.
fn planner() -> LearnedPlanner {
    let logs = load("mini_train", false);
    let spec = TrainSpec {
        epochs: 5,
        ..TrainSpec::default()
    };
    let data = DataSpec {
        version: VERSION.into(),
        train_scenes: logs.iter().map(|l| l.name.clone()).collect(),
        val_scenes: Vec::new(),
    };
    train(&spec, &logs, data, None)
        .expect("training the benchmark planner")
        .planner
}

fn loop_config(dynamics: DynamicsKind) -> LoopConfig {
    LoopConfig::unperturbed(HORIZON_S, dynamics)
}

fn closed_loop_episode(c: &mut Criterion) {
    let planner = planner();
    let logs = load("mini_val", true);
    let (log, t0) = logs
        .iter()
        .find_map(|l| {
            episode_starts(l, HORIZON_S, 0.5, Some(1))
                .first()
                .map(|&t| (l, t))
        })
        .expect("mini_val has an 8 s episode");
    let policy = Policy::Planner(&planner as &dyn Planner);
    let mut group = c.benchmark_group("closed_loop_episode_8s");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    for kind in DynamicsKind::ALL {
        let cfg = loop_config(kind);
        group.bench_function(kind.as_str(), |b| {
            b.iter(|| black_box(run_episode(log, t0, &policy, &cfg).expect("episode runs")))
        });
    }
    group.finish();
}

fn training_step(c: &mut Criterion) {
    const BATCH: usize = 256;
    let spec = TrainSpec::default();
    let mut trainer = Trainer::new(
        &spec.model_config(),
        &OptimConfig {
            lr: spec.lr,
            weight_decay: spec.weight_decay,
        },
        Encoding::Relative,
        Loss::L1,
        0,
    );
    let mut rng = StdRng::seed_from_u64(0);
    let unit = Normal::new(0.0f32, 1.0).expect("valid normal");
    let x: Vec<f32> = (0..BATCH * N_FEATURES)
        .map(|_| unit.sample(&mut rng))
        .collect();
    let y: Vec<f32> = (0..BATCH * N_OUT)
        .map(|_| 5.0 * unit.sample(&mut rng))
        .collect();
    let mut group = c.benchmark_group("train_step");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    group.bench_function("mlp_16_256_256_12_batch256", |b| {
        b.iter(|| black_box(trainer.step(x.clone(), y.clone())))
    });
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = training_step, closed_loop_episode
}
criterion_main!(benches);
