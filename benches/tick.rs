//! Tick compute: one ControlStep::step (EMA, estimator, H, PID, record) for n = 1, 3, 6, 12
//! actuators, in force control, on a fixed changing sample. The plant is left out so that the
//! figure is the controller's own cost; `sim_write` times the simulated SEE's physics step.

// H is n x n (m = n axes) up to n = MAX_AXES = 6; for n = 12 it is 6 x 12 (six wrench axes,
// twelve pumps: redundant actuation). `tick_compute_compensated` is the same step with the
// compensated estimator as calibrate leaves it (10-knot P(V) table and force-per-kPa table
// per actuator, hysteresis), beside the paper's in the same run.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use nalgebra::{DMatrix, DVector};
use sfa_core::control::config::Estimator;
use sfa_core::control::{ControlStep, Mode};
use sfa_core::plant::{Plant, Sample, MAX_AXES};
use sfa_core::ControllerConfig;
use sfa_sim::robot::SimPlant;

fn config(n: usize) -> ControllerConfig {
    let m = n.min(MAX_AXES);
    let mut cfg = ControllerConfig::see_paper();
    cfg.law.k_v = DMatrix::from_fn(n, n, |i, j| if i == j { 44.0 } else { 1.2 });
    cfg.law.p0 = DVector::zeros(n);
    cfg.law.d_v = DMatrix::from_diagonal_element(n, n, 4.46);
    cfg.law.h = DMatrix::from_fn(m, n, |i, j| if i == j % m { 1.0 } else { 0.1 });
    cfg.law.g_p = DVector::from_element(n, 1.97);
    cfg.law.g_i = DVector::from_element(n, 0.02);
    cfg.law.g_d = DVector::from_element(n, 0.2);
    cfg.validate().expect("bench config is valid");
    cfg
}

/// `config(n)` with the compensated estimator and full-size tables.
fn compensated(n: usize) -> ControllerConfig {
    let mut cfg = config(n);
    cfg.compensated.estimator = Estimator::Compensated;
    cfg.compensated.pv_residual_kpa = DMatrix::from_fn(n, 10, |i, k| (i + k) as f64 * 0.3 - 1.0);
    cfg.compensated.a_scale = DMatrix::from_fn(n, 10, |_, k| 0.6 + 0.05 * k as f64);
    // as calibrate leaves it: each actuator's force per kPa over the knots, and hysteresis
    let m = cfg.m();
    cfg.compensated.ha_table =
        DMatrix::from_fn(m * n, 10, |row, k| 0.02 + 0.001 * (row + k) as f64);
    cfg.compensated.hysteresis_kpa = DVector::from_element(1, 3.3);
    cfg.validate().expect("bench config is valid");
    cfg
}

fn tick(c: &mut Criterion) {
    for (name, make) in [
        ("tick_compute", config as fn(usize) -> ControllerConfig),
        ("tick_compute_compensated", compensated),
    ] {
        tick_group(c, name, make);
    }

    let mut plant = SimPlant::see(1);
    let flow = [0.1, -0.1, 0.05];
    c.bench_function("sim_write_see_4ms", |b| {
        b.iter(|| plant.write(black_box(&flow), 0.004))
    });
}

fn tick_group(c: &mut Criterion, name: &str, make: fn(usize) -> ControllerConfig) {
    let mut group = c.benchmark_group(name);
    for n in [1usize, 3, 6, 12] {
        let cfg = make(n);
        let mut step = ControlStep::new(cfg.clone().into());
        step.set_mode(Mode::force(&vec![1.0; cfg.m()], &cfg).unwrap());
        let mut record = vec![0.0; step.layout().width()];
        let mut sample = Sample {
            fresh: true,
            ..Sample::default()
        };
        let mut k = 0u64;
        group.bench_with_input(BenchmarkId::from_parameter(n), &n, |b, &n| {
            b.iter(|| {
                k += 1;
                sample.time_s = k as f64 * 0.004; // a new sample every tick: the full path
                let wobble = (k % 17) as f64 * 0.01;
                for i in 0..n {
                    sample.pressure_kpa[i] = 130.0 + wobble + i as f64;
                    sample.volume_ml[i] = 3.0 + wobble * 0.001;
                }
                step.step(black_box(&sample), &mut record);
                black_box(step.flow_cmd()[0])
            })
        });
    }
    group.finish();
}

criterion_group!(benches, tick);
criterion_main!(benches);
