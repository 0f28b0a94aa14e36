//! Criterion benchmarks: one closed-loop episode (kinematic, rapier2d) with a learned planner
//! replanning at 2 Hz, one dynamics step of each backend (rapier2d with 0 and 20 agent
//! boxes), and one training step of the default MLP (batch 256).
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

use sim_eval::data::types::DrivingLog;
use sim_eval::data::types::Pose2;
use sim_eval::data::{DATAROOT_ENV, LoadOptions, load_nuscenes, split_scenes};
use sim_eval::learn::model::{OptimConfig, Trainer};
use sim_eval::learn::train::{DataSpec, TrainSpec, train};
use sim_eval::observation::{LogScene, N_FEATURES, N_OUT};
use sim_eval::planner::LearnedPlanner;
use sim_eval::planner::encoding::{Encoding, Loss};
use sim_eval::sim::dynamics::DynamicsKind;
use sim_eval::sim::dynamics::{Actuation, AgentBox, Limits, VehicleState, make_dynamics};
use sim_eval::sim::log_replay::{LoopConfig, drive_log, episode_starts};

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
    let scene = LogScene::new(log);
    let mut group = c.benchmark_group("closed_loop_episode_8s");
    group
        .sample_size(10)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(3));
    for kind in DynamicsKind::ALL {
        let cfg = loop_config(kind);
        group.bench_function(kind.as_str(), |b| {
            b.iter(|| black_box(drive_log(&scene, t0, &planner, &cfg).expect("episode runs")))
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

/// One 0.1 s step of each backend on a weaving path (rapier2d also with 20 agent boxes).
fn dynamics_step(c: &mut Criterion) {
    let mut group = c.benchmark_group("dynamics_step");
    group
        .sample_size(20)
        .warm_up_time(Duration::from_secs(1))
        .measurement_time(Duration::from_secs(2));
    for kind in DynamicsKind::ALL {
        for n_agents in [0usize, 20] {
            if kind == DynamicsKind::Kinematic && n_agents > 0 {
                continue; // the kinematic bicycle ignores agents
            }
            let mut d = make_dynamics(kind, Limits::default());
            d.reset(VehicleState::new(Pose2::new(100.0, 200.0, 0.0), 10.0));
            let mut i = 0u64;
            group.bench_function(format!("{}_{n_agents}_agents", kind.as_str()), |b| {
                b.iter(|| {
                    i += 1;
                    let x0 = d.state().pose.x;
                    let agents: Vec<AgentBox> = (0..n_agents)
                        .map(|j| AgentBox {
                            id: j,
                            pose: Pose2::new(
                                x0 + 6.0 * (j as f64 - 10.0),
                                204.0 + (j % 3) as f64 * 4.0,
                                0.0,
                            ),
                            length: 4.5,
                            width: 1.9,
                        })
                        .collect();
                    let steer = if (i / 50) % 2 == 0 { 0.05 } else { -0.05 };
                    black_box(d.step(Actuation { accel: 0.0, steer }, 0.1, &agents))
                })
            });
        }
    }
    group.finish();
}

criterion_group! {
    name = benches;
    config = Criterion::default().without_plots();
    targets = training_step, closed_loop_episode, dynamics_step
}
criterion_main!(benches);
