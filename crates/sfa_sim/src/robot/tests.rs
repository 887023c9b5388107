//! Unit tests of the simulated robot: parameters, linearisation, physics, determinism.

use nalgebra::{DMatrix, DVector};
use sfa_core::environment::{SimCommand, SimRobot};
use sfa_core::plant::{device_flags, Plant, Sample};

use super::model::Model;
use super::params::{COUNT, SPECS};
use super::solver::{equilibrium, EnvLin};
use super::*;
use crate::rng::Rng;

const TICK: f64 = 0.004;

/// Noise, drift and quantisation of the transducer off.
fn quiet(mut p: SimParams) -> SimParams {
    p.set("pressure_noise_kpa", &[0.0]).unwrap();
    p.set("pressure_drift_kpa", &[0.0]).unwrap();
    p.set("pressure_resolution_kpa", &[0.0]).unwrap();
    p
}

/// Only the named effects of the body left (hysteresis and relaxation off unless kept).
fn ideal_body(mut p: SimParams) -> SimParams {
    p.set("hysteresis_force_n", &[0.0]).unwrap();
    p.set("relaxation_fraction", &[0.0]).unwrap();
    p
}

fn starting_at(mut p: SimParams, volume_ml: f64) -> SimParams {
    p.set("initial_volume_ml", &[volume_ml]).unwrap();
    p
}

fn plant(p: SimParams) -> SimPlant {
    SimPlant::new(p, 1).unwrap()
}

/// Run at a constant flow command for `secs`; returns the last sample.
fn run(p: &mut SimPlant, cmd: &[f64], secs: f64) -> Sample {
    let mut s = Sample::default();
    for _ in 0..(secs / TICK).round() as usize {
        p.write(cmd, TICK);
    }
    p.read(&mut s);
    s
}

/// Hold the pump volumes at `target` with a proportional volume loop (no overshoot), for
/// `secs`; returns the last sample.
fn hold(p: &mut SimPlant, target: &[f64], secs: f64) -> Sample {
    let n = p.channels();
    let mut s = Sample::default();
    for _ in 0..(secs / TICK).round() as usize {
        p.read(&mut s);
        let mut q = [0.0; N];
        for i in 0..n {
            let t = target[if target.len() == 1 { 0 } else { i }];
            q[i] = (10.0 * (t - s.volume_ml[i])).clamp(-5.0, 5.0);
        }
        p.write(&q[..n], TICK);
    }
    p.read(&mut s);
    s
}

fn close(x: f64, want: f64, rel: f64) -> bool {
    (x - want).abs() <= rel * want.abs()
}

fn bits(s: &Sample) -> Vec<u64> {
    let mut v: Vec<u64> = s.pressure_kpa.iter().map(|x| x.to_bits()).collect();
    v.extend(s.volume_ml.iter().map(|x| x.to_bits()));
    v.extend(s.force_true_n.iter().map(|x| x.to_bits()));
    v.push(s.device_flags as u64);
    v
}

// ---------------------------------------------------------------- parameters

#[test]
fn spec_table_is_indexed_by_id_and_names_are_unique() {
    for (i, s) in SPECS.iter().enumerate() {
        assert_eq!(s.id as usize, i, "{}", s.name);
    }
    let names = SimParams::names();
    assert_eq!(names.len(), COUNT + 2);
    for (i, a) in names.iter().enumerate() {
        assert!(!names[i + 1..].contains(a), "{a} twice");
    }
    let p = SimParams::see();
    for name in names {
        assert!(p.get(name).is_some(), "{name}");
    }
}

#[test]
fn presets_are_valid_and_sized() {
    let sfa = SimParams::sfa();
    let see = SimParams::see();
    sfa.validate().unwrap();
    see.validate().unwrap();
    assert_eq!((sfa.n(), sfa.axes()), (1, 1));
    assert_eq!((see.n(), see.axes()), (3, 3));
    assert_eq!(see.get("n"), Some(vec![3.0]));
    // Built a few degrees off the 120-degree spacing the paper's H assumes.
    assert_eq!(see.get("azimuth_deg"), Some(vec![4.0, 120.0 + 2.0, 235.0]));
    assert_eq!(see.get("backbone_stiffness_n_mm").unwrap().len(), 3);
    assert_eq!(see.get("pump_lag_s"), Some(vec![0.015; 3]));
    assert_eq!(see.get("flow_limit_ml_s"), Some(vec![5.0]));
}

#[test]
fn set_broadcasts_and_checks_length_and_rule() {
    let mut p = SimParams::see();
    p.set("pump_lag_s", &[0.02]).unwrap();
    assert_eq!(p.get("pump_lag_s"), Some(vec![0.02; 3]));
    p.set("stiffness_n_mm", &[0.01, 0.02, 0.03]).unwrap();
    assert_eq!(p.get("stiffness_n_mm"), Some(vec![0.01, 0.02, 0.03]));
    p.set("backbone_stiffness_n_mm", &[0.5]).unwrap();
    assert_eq!(p.get("backbone_stiffness_n_mm"), Some(vec![0.5; 3]));

    let before = p.clone();
    let e = p.set("pump_lag_s", &[0.0]).unwrap_err();
    assert_eq!(e.field, "pump_lag_s");
    assert!(e.rule.starts_with("must be > 0 and finite"), "{}", e.rule);
    let e = p.set("pump_lag_s", &[f64::NAN]).unwrap_err();
    assert_eq!(e.field, "pump_lag_s");
    let e = p.set("stiffness_n_mm", &[0.01, 0.02]).unwrap_err();
    assert_eq!(e.field, "stiffness_n_mm");
    assert!(e.rule.contains("expects 3"), "{}", e.rule);
    let e = p.set("flow_limit_ml_s", &[1.0, 2.0]).unwrap_err();
    assert_eq!(e.field, "flow_limit_ml_s");
    let e = p.set("area_beta", &[1.0]).unwrap_err();
    assert_eq!(e.rule, "must be >= 0 and < 1 (got 1)");
    let e = p.set("inclination_deg", &[90.0]).unwrap_err();
    assert_eq!(e.field, "inclination_deg");
    assert_eq!(p, before, "a refused set changes nothing");

    let e = p.set("pump_lag", &[0.1]).unwrap_err();
    assert_eq!(e.field, "pump_lag");
    assert!(e
        .rule
        .starts_with("unknown parameter; known: n, axes, azimuth_deg"));
    assert!(e.rule.contains("pump_lag_s"));
    let e = p.set("n", &[2.0]).unwrap_err();
    assert_eq!(e.field, "n");
    assert!(e.rule.starts_with("read-only"));
    assert_eq!(p.get("nope"), None);
}

#[test]
fn validate_catches_cross_field_rules() {
    let mut p = SimParams::see();
    p.set("compliance_coupling_ml_kpa", &[-4e-4]).unwrap();
    let e = p.validate().unwrap_err();
    assert_eq!(e.field, "compliance_coupling_ml_kpa");
    assert!(SimPlant::new(p, 1).is_err());

    let mut p = SimParams::sfa();
    p.set("backbone_stiffness_n_mm", &[0.0]).unwrap();
    assert_eq!(p.validate().unwrap_err().field, "backbone_stiffness_n_mm");
    // The SEE's three inclined actuators restrain the plate on their own...
    let mut p = SimParams::see();
    p.set("backbone_stiffness_n_mm", &[0.0]).unwrap();
    p.validate().unwrap();
    // ...but not when they are all parallel.
    p.set("inclination_deg", &[0.0]).unwrap();
    p.set("tilt_deg_per_ml", &[0.0]).unwrap();
    assert_eq!(p.validate().unwrap_err().field, "backbone_stiffness_n_mm");
    // A tilt that would stand an actuator past vertical by the syringe's capacity.
    let mut p = SimParams::see();
    p.set("tilt_deg_per_ml", &[-10.0]).unwrap();
    let e = p.validate().unwrap_err();
    assert_eq!(e.field, "tilt_deg_per_ml");
    assert!(e.rule.contains("[0, 90)"), "{}", e.rule);

    let mut p = SimParams::sfa();
    p.set("initial_volume_ml", &[6.0]).unwrap();
    assert_eq!(p.validate().unwrap_err().field, "initial_volume_ml");
}

#[test]
fn vary_stays_within_the_fraction_and_leaves_specs_alone() {
    let base = SimParams::see();
    let mut p = base.clone();
    p.vary(&mut Rng::new(3), 0.1);
    p.validate().unwrap();
    assert_ne!(p, base);
    for s in &SPECS {
        let (b, v) = (base.get(s.name).unwrap(), p.get(s.name).unwrap());
        for (b, v) in b.iter().zip(&v) {
            if s.varied {
                assert!(
                    (v - b).abs() <= 0.1 * b.abs() + 1e-15,
                    "{}: {b} -> {v}",
                    s.name
                );
            } else {
                assert_eq!(b, v, "{} must not be varied", s.name);
            }
        }
    }
    let k = p.get("stiffness_n_mm").unwrap();
    assert!(
        k[0] / 0.01803 != k[1] / 0.02031,
        "independent factors per actuator"
    );
    assert_ne!(
        p.get("inclination_deg").unwrap()[0],
        30.0,
        "the inclination is varied"
    );
    let mut q = base.clone();
    q.vary(&mut Rng::new(3), 0.1);
    assert_eq!(p, q, "same seed, same robot");
    // The linear model follows the varied robot.
    let l = SimPlant::new(p, 1).unwrap().linearised();
    assert!((l.k_v[(0, 0)] - 43.31).abs() > 1e-3);
}

// ---------------------------------------------------------------- linear model

#[test]
fn sfa_linearisation_hits_the_paper() {
    let plant = SimPlant::sfa(1);
    let l = plant.linearised();
    assert!(close(l.k_v[(0, 0)], 44.0, 0.02), "k_v {}", l.k_v);
    // The transmission swells with inflation: 48.5 kPa/N is its mean over 2.5..5 ml.
    assert!(
        close(1.0 / mean_inv_a(&plant)[0], 48.5, 0.01),
        "1/a {}",
        1.0 / l.a
    );
    assert_eq!(l.a_per_actuator.len(), 1);
    assert_eq!(l.h, DMatrix::from_element(1, 1, 1.0));
    // Without smoothing the slope through the origin over [-5, 5] would be
    // (12.5 (13.10 + 16.82) + 125/3 (1.66 + 3.00)) / (250/3) = 6.82; smoothing lowers it.
    let d = l.d_v[(0, 0)];
    assert!(d > 6.5 && d < 6.82, "d_v {d}");
    // The pre-stretched mount puts the pressure ~20 kPa below K_V V (the paper's model has no
    // intercept): this is the offset the paper's configuration cannot see.
    assert!(l.p0[0] < -15.0 && l.p0[0] > -30.0, "p0 {}", l.p0[0]);
}

/// Mean over 2.5..5 ml of each actuator's 1/a, returned as a (kPa/N -> N/kPa) per actuator.
fn mean_inv_a(plant: &SimPlant) -> Vec<f64> {
    let n = plant.params().n();
    let mut sum = vec![0.0; n];
    let volumes = [2.5, 3.0, 3.5, 4.0, 4.5, 5.0];
    for v in volumes {
        let a = plant.linearised_at(&[v]).unwrap().a_per_actuator;
        for i in 0..n {
            sum[i] += 1.0 / a[i];
        }
    }
    sum.iter().map(|s| volumes.len() as f64 / s).collect()
}

#[test]
fn see_linearisation_hits_the_paper() {
    let plant = SimPlant::see(1);
    let l = plant.linearised();
    let want = [43.31, 48.64, 44.18];
    let a = mean_inv_a(&plant);
    for i in 0..3 {
        assert!(close(l.k_v[(i, i)], want[i], 0.03), "k_v {}", l.k_v);
        assert!(close(a[i], 1.0 / 48.5, 0.01), "a {a:?}");
        for j in 0..3 {
            if i != j {
                let k = l.k_v[(i, j)];
                assert!(k > 0.5 && k < 2.5, "off-diagonal {i}{j}: {k}");
            }
        }
    }
    // The axes at 3.0 ml: each deflated inclination stood up by tilt_deg_per_ml times its
    // chamber volume (a little under 3.0 ml: part of the pumped liquid compresses the air and
    // swells the line).
    let p = plant.params();
    let (azimuth, incline) = (
        p.get("azimuth_deg").unwrap(),
        p.get("inclination_deg").unwrap(),
    );
    let tilt = p.get("tilt_deg_per_ml").unwrap();
    for j in 0..3 {
        let tilted = l.h[(2, j)].acos().to_degrees();
        assert!(
            tilted > incline[j] + tilt[j] * 3.0 - 0.05 && tilted < incline[j] + tilt[j] * 2.9,
            "actuator {j}: {tilted} deg at 3 ml from {} deg deflated",
            incline[j]
        );
        let az = l.h[(1, j)]
            .atan2(l.h[(0, j)])
            .to_degrees()
            .rem_euclid(360.0);
        assert!((az - azimuth[j]).abs() < 1e-9, "azimuth {j}: {az}");
    }
    assert_eq!(l.d_v.shape(), (3, 3));
    assert_eq!(l.d_v[(0, 1)], 0.0);
}

#[test]
fn transmission_is_nonlinear_below_2_5_ml() {
    for plant in [SimPlant::sfa(1), SimPlant::see(1)] {
        let a3 = plant.linearised().a_per_actuator;
        let a1 = plant.linearised_at(&[1.0]).unwrap().a_per_actuator;
        let a25 = plant.linearised_at(&[2.5]).unwrap().a_per_actuator;
        for i in 0..a3.len() {
            assert!(
                (a1[i] - a3[i]).abs() >= 0.20 * a3[i],
                "a(1) {} a(3) {}",
                a1[i],
                a3[i]
            );
            // Above 2.5 ml it only swells slowly: within the paper's +/- 3.25 of 48.5 kPa/N.
            assert!((a25[i] - a3[i]).abs() <= 0.07 * a3[i], "a(2.5) {}", a25[i]);
        }
    }
}

#[test]
fn linearised_at_checks_its_input() {
    let p = SimPlant::see(1);
    assert_eq!(p.linearised_at(&[3.0, 3.0]).unwrap_err().field, "volume_ml");
    assert_eq!(p.linearised_at(&[f64::NAN]).unwrap_err().field, "volume_ml");
    let l = p.linearised_at(&[3.0, 3.0, 3.0]).unwrap();
    assert_eq!(l, p.linearised());
}

/// The linear model is what the running plant does: pump a little more into one actuator,
/// let it settle, and compare the pressure change with k_v.
#[test]
fn linearisation_matches_the_running_plant() {
    for p in [SimParams::sfa(), SimParams::see()] {
        let mut plant = plant(starting_at(ideal_body(quiet(p)), 3.0));
        let n = plant.channels();
        let l = plant.linearised();
        let before = plant.truth().pressure_kpa;
        let mut target = [3.0; N];
        target[0] = 3.05;
        let s = hold(&mut plant, &target[..n], 2.0);
        assert!((s.volume_ml[0] - 3.05).abs() < 1e-9);
        let after = plant.truth().pressure_kpa;
        for i in 0..n {
            let dp = (after[i] - before[i]) / 0.05;
            let tol = if i == 0 { 0.01 * l.k_v[(0, 0)] } else { 0.1 };
            assert!(
                (dp - l.k_v[(i, 0)]).abs() < tol,
                "dP{i}/dV0 {dp} vs {}",
                l.k_v[(i, 0)]
            );
        }
        // p0 + k_v V is the pressure at the operating point.
        let p_lin = l.p0[0] + (0..n).map(|j| l.k_v[(0, j)] * 3.0).sum::<f64>();
        assert!((before[0] - p_lin).abs() < 1e-6);
    }
}

/// A Cartesian load on the free SEE is what H a (P - P_free) estimates.
#[test]
fn see_load_is_recovered_by_the_linear_model() {
    let mut plant = plant(starting_at(ideal_body(quiet(SimParams::see())), 3.0));
    let l = plant.linearised();
    let before = plant.truth().pressure_kpa;
    let load = [1.5, -1.0, 4.0];
    assert!(plant.sim_command(&SimCommand::Load { force_n: load }));
    let s = run(&mut plant, &[0.0; 3], 0.5);
    let after = plant.truth().pressure_kpa;
    let f_act = DVector::from_fn(3, |i, _| l.a_per_actuator[i] * (after[i] - before[i]));
    let f = &l.h * f_act;
    for k in 0..3 {
        assert!(
            (f[k] - load[k]).abs() < 0.05 * 4.0,
            "axis {k}: {} vs {}",
            f[k],
            load[k]
        );
        assert_eq!(s.force_true_n[k], load[k]);
    }
    assert!(s.force_true_n[3].is_nan());
}

// ---------------------------------------------------------------- determinism

#[test]
fn same_seed_same_samples_bit_for_bit() {
    let trace = |seed: u64| {
        let mut p = SimPlant::see(seed);
        let mut s = Sample::default();
        let mut out = Vec::new();
        for k in 0..1000 {
            p.read(&mut s);
            out.push(bits(&s));
            let q = (k as f64 * 0.05).sin() * 2.0;
            p.write(&[q, -0.5 * q, 1.0], TICK);
            if k == 500 {
                p.sim_command(&SimCommand::Clamp);
            }
        }
        out
    };
    let a = trace(7);
    assert_eq!(a, trace(7));
    let b = trace(8);
    assert_ne!(a, b);
    let differing = a.iter().zip(&b).filter(|(x, y)| x[0] != y[0]).count();
    assert!(
        differing > 900,
        "noise differs in most samples ({differing})"
    );
}

#[test]
fn noise_has_the_set_size() {
    let mut params = SimParams::sfa();
    params.set("pressure_drift_kpa", &[0.0]).unwrap();
    let mut p = plant(params);
    let truth = p.truth().pressure_kpa[0];
    let mut s = Sample::default();
    let xs: Vec<f64> = (0..4000)
        .map(|_| {
            p.write(&[0.0], TICK);
            p.read(&mut s);
            s.pressure_kpa[0] - truth
        })
        .collect();
    let mean = xs.iter().sum::<f64>() / xs.len() as f64;
    let sd = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / xs.len() as f64).sqrt();
    assert!(
        mean.abs() < 0.03 && close(sd, 0.3, 0.1),
        "mean {mean} sd {sd}"
    );
    for x in &xs {
        let q = (x + truth) / 0.05;
        assert!((q - q.round()).abs() < 1e-6, "quantised to 0.05 kPa");
    }
}

#[test]
fn read_marks_stale_samples() {
    let mut p = SimPlant::sfa(1);
    let mut s = Sample::default();
    p.read(&mut s);
    assert!(s.fresh);
    p.read(&mut s);
    assert!(!s.fresh);
    p.write(&[0.0], TICK);
    p.read(&mut s);
    assert!(s.fresh);
    assert!(s.force_true_n[0] == 0.0 && s.force_true_n[1].is_nan());
    assert!((p.time_s() - TICK).abs() < 1e-15);
}

// ---------------------------------------------------------------- pumps

#[test]
fn pump_flow_is_clipped_and_lags() {
    let mut p = plant(SimParams::sfa());
    p.write(&[1.0], 0.015);
    let q = p.truth().flow_ml_s[0];
    assert!(
        close(q, 1.0 - (-1.0f64).exp(), 0.01),
        "63 % after one lag: {q}"
    );
    // The volume is the integral of the lagged flow: t - tau (1 - e^-1) ml at 1 ml/s.
    let v = p.truth().pump_volume_ml[0];
    assert!(
        (v - (0.015 - 0.015 * (1.0 - (-1.0f64).exp()))).abs() < 1.5e-4,
        "{v}"
    );
    p.write(&[20.0], 0.3);
    let q = p.truth().flow_ml_s[0];
    assert!(q <= 5.0 && q > 4.99, "clipped at 5 ml/s: {q}");
    p.write(&[-20.0], 0.2);
    assert!(p.truth().flow_ml_s[0] >= -5.0);
}

#[test]
fn pump_volume_stays_in_range_with_the_flag_set_at_the_limit() {
    let mut p = plant(starting_at(SimParams::sfa(), 4.9));
    let s = run(&mut p, &[5.0], 0.5);
    assert_eq!(s.volume_ml[0], 5.0);
    assert_ne!(s.device_flags & device_flags::VOLUME_LIMIT, 0);
    assert_eq!(s.device_flags & device_flags::FAULT_MASK, 0);
    assert_eq!(p.truth().flow_ml_s[0], 0.0, "the pump stopped");
    let s = run(&mut p, &[-1.0], 0.1);
    assert_eq!(s.device_flags, 0, "moving away clears it");
    assert!(s.volume_ml[0] < 5.0);
    let s = run(&mut p, &[-5.0], 2.0);
    assert_eq!(s.volume_ml[0], 0.0);
    assert_ne!(s.device_flags & device_flags::VOLUME_LIMIT, 0);
    let s = run(&mut p, &[0.0], 0.1);
    assert_eq!(
        s.device_flags, 0,
        "resting at a limit is not being stopped by it"
    );
}

#[test]
fn pump_volume_is_quantised_to_steps() {
    let mut p = plant(SimParams::sfa());
    let mut s = Sample::default();
    for k in 0..200 {
        p.write(&[0.1234 + 0.01 * (k % 7) as f64], 0.0037);
        p.read(&mut s);
        let steps = s.volume_ml[0] / 1e-4;
        assert!((steps - steps.round()).abs() < 1e-6, "{}", s.volume_ml[0]);
    }
    let t = p.truth();
    assert_eq!(t.pump_volume_ml[0], s.volume_ml[0]);
    assert!((t.pump_volume_ml[0] - p.st.pump_pos[0]).abs() <= 0.5e-4 + 1e-12);
}

#[test]
fn safe_stop_halts_the_pumps() {
    let mut p = SimPlant::see(1);
    run(&mut p, &[2.0, 2.0, 2.0], 0.2);
    p.safe_stop();
    assert_eq!(p.truth().flow_ml_s[..3], [0.0; 3]);
    let v = p.truth().pump_volume_ml;
    p.write(&[], TICK);
    assert_eq!(p.truth().pump_volume_ml, v, "no command is zero flow");
    p.write(&[f64::NAN, f64::INFINITY, 0.0], TICK);
    assert_eq!(
        p.truth().pump_volume_ml,
        v,
        "a non-finite command is zero flow"
    );
}

// ---------------------------------------------------------------- environment

#[test]
fn clamp_turns_volume_into_force() {
    let params = starting_at(ideal_body(quiet(SimParams::sfa())), 3.0);
    let mut p = plant(params.clone());
    assert!(p.sim_command(&SimCommand::Clamp));
    run(&mut p, &[0.0], 0.2);
    let (f0, z0) = (p.truth().force_n[2], p.truth().tip_mm[2]);
    assert!(f0.abs() < 1e-9);
    hold(&mut p, &[3.1], 2.0);
    let t = p.truth();
    let (df, dz) = (t.force_n[2] - f0, t.tip_mm[2] - z0);
    // A/c per ml, softened by the air (dV_air/dP at the mean pressure) and the fixture in
    // series with the actuator's own stiffness at fixed volume (A^2/c + k_tangent).
    let act = &p.model.act[0];
    let a = act.transmission(t.volume_ml[0]);
    let p_mean = 0.5 * (t.pressure_kpa[0] + p.st.pressure[0].min(t.pressure_kpa[0]));
    let c = 7.076e-4 + 0.02 * 101.325 / (101.325 + p_mean).powi(2);
    // The swelling area takes liquid too: V = A(V) x + c P, so at fixed x the chamber's
    // compliance is c / (1 - x dA/dV).
    let v = t.volume_ml[0];
    let da_dv = (act.transmission(v + 1e-4) - act.transmission(v - 1e-4)) / 2e-4;
    let c = c / (1.0 - t.extension_mm[0] * da_dv);
    let k_tangent = act.elastic(t.extension_mm[0]).1;
    let series = 20.0 / (20.0 + a * a / c + k_tangent);
    let want = a / c * 0.1 * series;
    assert!(
        close(df, want, 0.05),
        "dF {df} vs {want} (A/c * 0.1 = {})",
        a / 7.076e-4 * 0.1
    );
    assert!(
        dz > 0.0 && dz < 0.2,
        "tip barely moves: {dz} mm (free: ~4.8 mm)"
    );
    assert!((t.force_n[2] - p.sample.force_true_n[0]).abs() < 1e-12);
    // Free again: no contact force.
    p.sim_command(&SimCommand::Free);
    let s = run(&mut p, &[0.0], 0.1);
    assert_eq!(s.force_true_n[0], 0.0);
}

#[test]
fn load_raises_the_pressure_by_force_over_a() {
    let mut params = starting_at(quiet(SimParams::sfa()), 3.0);
    params.set("pulley_friction_fraction", &[0.0]).unwrap();
    let mut p = plant(params);
    let a = p.linearised().a;
    let before = run(&mut p, &[0.0], 0.2).pressure_kpa[0];
    assert!(p.sim_command(&SimCommand::Load {
        force_n: [3.0, -2.0, 4.0]
    }));
    let s = run(&mut p, &[0.0], 0.5);
    let dp = s.pressure_kpa[0] - before;
    // Hysteresis (0.06 N against the compression) takes ~1.5 % of it.
    assert!(close(dp, 4.0 / a, 0.03), "dP {dp} vs 4/a = {}", 4.0 / a);
    assert_eq!(s.force_true_n[0], 4.0, "only z counts for the SFA");
    assert!(
        p.truth().tip_mm[0].abs() < 1e-9,
        "the guide carries no lateral load"
    );
}

/// The load's cable runs over a pulley as the actuator gives way: the actuator feels the weight
/// less the pulley's friction (at most 1.25 % of it; a little less here, where the solver's
/// correction after the instant load step moved the plate back and the cable sticks), while
/// the sensor reports the weight.
#[test]
fn pulley_friction_takes_its_fraction_of_the_load() {
    let dp = |friction: f64| {
        let mut params = starting_at(ideal_body(quiet(SimParams::sfa())), 3.0);
        params.set("pulley_friction_fraction", &[friction]).unwrap();
        let mut p = plant(params);
        let before = run(&mut p, &[0.0], 0.2).pressure_kpa[0];
        p.sim_command(&SimCommand::Load {
            force_n: [0.0, 0.0, 6.0],
        });
        let s = run(&mut p, &[0.0], 0.5);
        assert_eq!(s.force_true_n[0], 6.0, "the sensor reports the weight");
        s.pressure_kpa[0] - before
    };
    let (with, without) = (dp(0.0125), dp(0.0));
    let shortfall = 1.0 - with / without;
    assert!(
        shortfall > 0.004 && shortfall <= 0.0125 * 1.05,
        "dP {with} with friction, {without} without"
    );
}

/// A hung weight at rest on a drawn SEE whose plate the liquid holds softly along the cable
/// (seed 113, variation 0.25): the friction the actuators miss stays within its limit. Before
/// the friction was solved by return mapping it chattered between +/- the limit every substep,
/// and the pressures a tick samples showed 0.45 N the weight never had.
#[test]
fn a_pulley_at_rest_takes_no_more_than_its_friction() {
    let load = [0.0, 1.5, 3.0];
    let pressures = |friction: f64| {
        let mut params = ideal_body(quiet(SimParams::see().drawn(113, 0.25).unwrap()));
        params.set("pulley_friction_fraction", &[friction]).unwrap();
        let mut p = plant(params);
        hold(&mut p, &[2.0, 1.9, 1.8], 5.0);
        p.sim_command(&SimCommand::Load { force_n: load });
        let s = run(&mut p, &[0.0; 3], 2.0);
        (s.pressure_kpa, p.linearised_at(&[2.0, 1.9, 1.8]).unwrap())
    };
    let friction = SimParams::see()
        .drawn(113, 0.25)
        .unwrap()
        .get("pulley_friction_fraction")
        .unwrap()[0];
    let ((with, lin), (without, _)) = (pressures(friction), pressures(0.0));
    let mut missed = [0.0; 3];
    for i in 0..3 {
        for (r, m) in missed.iter_mut().enumerate() {
            *m += lin.h[(r, i)] * lin.a_per_actuator[i] * (without[i] - with[i]);
        }
    }
    let missed_n = missed.iter().map(|m| m * m).sum::<f64>().sqrt();
    let limit_n = friction * load.iter().map(|f| f * f).sum::<f64>().sqrt();
    assert!(
        missed_n <= 1.2 * limit_n,
        "the actuators miss {missed_n:.3} N of the weight; the pulley holds at most {limit_n:.3} N"
    );
}

#[test]
fn displace_pushes_through_the_fixture() {
    // Without the line's compliance the chamber's liquid cannot change, so neither can its area.
    let mut params = starting_at(ideal_body(quiet(SimParams::sfa())), 3.0);
    params.set("line_compliance_ml_kpa", &[0.0]).unwrap();
    let mut p = plant(params);
    p.sim_command(&SimCommand::Clamp);
    run(&mut p, &[0.0], 0.1);
    let z0 = p.truth().tip_mm[2];
    p.sim_command(&SimCommand::Displace {
        offset_mm: [5.0, 0.0, -1.0],
    });
    let s = run(&mut p, &[0.0], 0.1);
    let t = p.truth();
    // The actuator at fixed volume is a spring A^2/(c + c_air) + k_tangent in series with the
    // 20 N/mm fixture; pushed 1 mm, the tip follows by 20 / (20 + spring) mm.
    let act = &p.model.act[0];
    let a = act.transmission(t.volume_ml[0]);
    let c_air = 0.02 * 101.325 / (101.325 + t.pressure_kpa[0]).powi(2);
    let spring = a * a / (p.model.c[0][0] + c_air) + act.elastic(t.extension_mm[0]).1;
    let want = spring * 20.0 / (20.0 + spring);
    assert!(
        close(s.force_true_n[0], want, 0.03),
        "{} vs {want}",
        s.force_true_n[0]
    );
    assert!(
        (t.tip_mm[2] - z0 + 20.0 / (20.0 + spring)).abs() < 0.01,
        "{}",
        t.tip_mm[2] - z0
    );
    assert!(
        t.tip_mm[0].abs() < 1e-9,
        "no lateral displacement for the SFA"
    );
    // A second displacement is from the clamp anchor, not cumulative.
    p.sim_command(&SimCommand::Displace {
        offset_mm: [0.0, 0.0, -1.0],
    });
    let s2 = run(&mut p, &[0.0], 0.1);
    assert!((s2.force_true_n[0] - s.force_true_n[0]).abs() < 1e-6);
    assert!(!p.sim_command(&SimCommand::Displace {
        offset_mm: [f64::NAN, 0.0, 0.0]
    }));
}

// ---------------------------------------------------------------- named effects

/// Clamped at constant volume the body relaxes: the contact force rises with the
/// relaxation time constant while the pressure (and so the estimate) stays put.
#[test]
fn stress_relaxation_makes_the_contact_force_drift() {
    let mut params = quiet(SimParams::sfa());
    params.set("hysteresis_force_n", &[0.0]).unwrap();
    let mut p = plant(params);
    hold(&mut p, &[3.0], 1.0); // inflate fast: the Maxwell element is stretched
    p.sim_command(&SimCommand::Clamp);
    let force = |p: &SimPlant| p.truth().force_n[2];
    let (f0, p0) = (force(&p), p.truth().pressure_kpa[0]);
    run(&mut p, &[0.0], 20.0);
    let f_tau = force(&p);
    run(&mut p, &[0.0], 100.0);
    let (f_inf, p_inf) = (force(&p), p.truth().pressure_kpa[0]);
    let rise = f_inf - f0;
    // k_r (x - x_r): 0.04 * 0.0188 N/mm * ~140 mm stretched during the 1 s inflation.
    assert!(rise > 0.07 && rise < 0.12, "rise {rise} N");
    let frac = (f_tau - f0) / rise;
    assert!(close(frac, 1.0 - (-1.0f64).exp(), 0.05), "at tau: {frac}");
    // The pressure stays put: it moves by less than a tenth of what the rise would read as.
    assert!((p_inf - p0).abs() < 0.1 * rise * 48.5, "dP {}", p_inf - p0);
}

#[test]
fn hysteresis_makes_the_pressure_history_dependent() {
    let gap = |f_h: f64| {
        let mut params = quiet(SimParams::sfa());
        params.set("relaxation_fraction", &[0.0]).unwrap();
        params.set("hysteresis_force_n", &[f_h]).unwrap();
        let mut p = plant(params);
        hold(&mut p, &[2.5], 2.0);
        let from_below = p.truth().pressure_kpa[0];
        hold(&mut p, &[3.5], 1.0);
        hold(&mut p, &[2.5], 2.0);
        let from_above = p.truth().pressure_kpa[0];
        (from_below - from_above, p.linearised_at(&[2.5]).unwrap().a)
    };
    let (d, a) = gap(0.06);
    // 2 F_h / a (a = A + k c / A, ~3 % above A_m).
    assert!(
        close(d, 2.0 * 0.06 / a, 0.05),
        "gap {d} kPa vs {}",
        2.0 * 0.06 / a
    );
    let a_m = 20e-3 * (1.0 - 0.6 * (-2.5f64 / 0.6).exp());
    assert!(close(d, 2.0 * 0.06 / a_m, 0.1));
    let (d0, _) = gap(0.0);
    assert!(d0.abs() < 0.05, "no hysteresis, no gap: {d0}");
}

#[test]
fn entrapped_air_softens_the_line() {
    let with_air = |ml: f64| {
        let mut p = SimParams::sfa();
        p.set("air_volume_ml", &[ml]).unwrap();
        SimPlant::new(p, 1).unwrap().linearised().k_v[(0, 0)]
    };
    let (k0, k_default, k_more) = (with_air(0.0), with_air(0.02), with_air(0.2));
    assert!(
        k0 > k_default && k_default > k_more,
        "{k0} {k_default} {k_more}"
    );
    assert!(k_more < 0.99 * k_default);

    // Against a clamp the fluid is most of the stiffness, so air shows far more.
    let clamped_force_per_01ml = |air: f64| {
        let mut p = plant(starting_at(ideal_body(quiet(SimParams::sfa())), 3.0));
        assert!(p.sim_command(&SimCommand::AirVolume { ml: air }));
        run(&mut p, &[0.0], 0.2);
        p.sim_command(&SimCommand::Clamp);
        let f0 = p.truth().force_n[2];
        hold(&mut p, &[3.1], 2.0);
        assert_eq!(p.truth().air_volume_ml[0], air);
        p.truth().force_n[2] - f0
    };
    let (f_default, f_more) = (clamped_force_per_01ml(0.02), clamped_force_per_01ml(0.2));
    assert!(f_more < 0.8 * f_default, "{f_more} vs {f_default}");
    let mut p = SimPlant::sfa(1);
    assert!(!p.sim_command(&SimCommand::AirVolume { ml: -0.1 }));
}

/// A lot of air against a clamp is where an explicit air law would oscillate (its loop gain
/// is |dV_air/dP| / c > 1); the linearised-implicit one settles.
#[test]
fn a_hard_pull_on_a_clamped_actuator_cavitates_instead_of_going_below_vacuum() {
    let mut p = plant(starting_at(SimParams::sfa(), 2.0));
    p.sim_command(&SimCommand::Clamp);
    let before = hold(&mut p, &[2.0], 1.0);
    let floor = -(1.0 - MIN_ABSOLUTE_FRACTION) * 101.325;
    let mut lowest = f64::INFINITY;
    for _ in 0..250 {
        p.write(&[-5.0], TICK); // 1 s: the pump empties towards 0 ml
        lowest = lowest.min(p.truth().pressure_kpa[0]);
    }
    assert!(
        lowest > floor - 1.0,
        "chamber at {lowest} kPa, below the cavitation floor"
    );
    assert!(
        lowest < floor + 5.0,
        "the pull never reached the floor: {lowest} kPa"
    );
    // The cavity closes as liquid returns: back at 2.0 ml, the pressure is what it was.
    let after = hold(&mut p, &[2.0], 3.0);
    assert!(
        (after.pressure_kpa[0] - before.pressure_kpa[0]).abs() < 10.0,
        "{} kPa before, {} after",
        before.pressure_kpa[0],
        after.pressure_kpa[0]
    );
}

#[test]
fn much_air_against_a_clamp_settles() {
    let mut params = starting_at(ideal_body(quiet(SimParams::sfa())), 3.0);
    params.set("air_volume_ml", &[1.0]).unwrap();
    let mut p = plant(params);
    p.sim_command(&SimCommand::Clamp);
    hold(&mut p, &[3.1], 2.0);
    let mut last = p.truth().pressure_kpa[0];
    for _ in 0..50 {
        p.write(&[0.0], TICK);
        let now = p.truth().pressure_kpa[0];
        assert!((now - last).abs() < 1e-3, "{last} -> {now}");
        last = now;
    }
    // The missing liquid is the air's isothermal compression, V_air0 (1 - Patm / (Patm + P)),
    // and what the swollen line holds at rest, line_c P.
    let t = p.truth();
    let compressed = 1.0 * (1.0 - 101.325 / (101.325 + t.pressure_kpa[0]))
        + p.model.act[0].line_c * t.pressure_kpa[0];
    let missing = t.pump_volume_ml[0] - t.volume_ml[0];
    assert!(
        (missing - compressed).abs() < 1e-6,
        "{missing} vs {compressed}"
    );
    // Compare with the static equilibrium of the same fixture and volume.
    let st = equilibrium(
        &p.model,
        &p.st.v_pump,
        &p.st.air,
        EnvLin::of(p.env, p.model.k_fix),
    );
    assert!(
        (st.pressure[0] - last).abs() < 0.01,
        "{} vs {last}",
        st.pressure[0]
    );
}

#[test]
fn line_damping_adds_to_the_transducer_reading() {
    for (q, want) in [
        (2.0, 13.10 * (2.0f64 / 0.3).tanh() + 1.66 * 2.0),
        (-2.0, -16.82 * (2.0f64 / 0.3).tanh() - 3.00 * 2.0),
    ] {
        // The law itself, at the pump's flow: without the line's compliance the chamber takes
        // the pump's flow at once (the line's lag has its own test).
        let mut params = starting_at(quiet(SimParams::sfa()), 2.5);
        params.set("line_compliance_ml_kpa", &[0.0]).unwrap();
        let mut p = plant(params);
        let s = run(&mut p, &[q], 0.3);
        let t = p.truth();
        assert!((t.flow_ml_s[0] - q).abs() < 1e-6);
        let extra = s.pressure_kpa[0] - t.pressure_kpa[0];
        assert!((extra - want).abs() < 1e-6, "q {q}: {extra} vs {want}");
        assert!((t.damping_kpa[0] - extra).abs() < 1e-9);
    }
    // Smooth through zero flow: no step at q = 0.
    let a = Model::new(&SimParams::sfa()).act[0];
    assert!(a.damping(1e-6).abs() < 1e-4 && a.damping(-1e-6).abs() < 1e-4);
    assert!(a.damping(0.1) > 4.0 && a.damping(-0.1) < -5.0);
}

#[test]
fn substeps_do_not_change_the_physics_much() {
    let final_state = |period: f64| {
        let mut p = plant(quiet(SimParams::see()));
        for _ in 0..(2.0 / period).round() as usize {
            p.write(&[1.5, 1.0, 0.5], period);
        }
        p.truth()
    };
    let (a, b) = (final_state(0.004), final_state(0.001));
    for i in 0..3 {
        assert!((a.pressure_kpa[i] - b.pressure_kpa[i]).abs() < 0.05);
    }
}

#[test]
fn presets_by_name_and_drawn_robots() {
    assert_eq!(SimParams::preset("see").unwrap(), SimParams::see());
    assert_eq!(SimParams::preset("xyz").unwrap_err().field, "kind");
    for bad in [0.51, 1.0, -0.1, f64::NAN] {
        assert_eq!(
            SimParams::see().drawn(1, bad).unwrap_err().field,
            "variation"
        );
    }
    assert_eq!(SimParams::see().drawn(1, 0.0).unwrap(), SimParams::see());
    let a = SimParams::see().drawn(7, 0.1).unwrap();
    assert_eq!(
        a,
        SimParams::see().drawn(7, 0.1).unwrap(),
        "the same seed draws the same robot"
    );
    assert_ne!(a, SimParams::see().drawn(8, 0.1).unwrap());
}

/// The line between pump and chamber swells with its pressure, so the chamber's flow lags the
/// pump's through the damping: a pump step reaches the chamber after a few milliseconds, and
/// at a steady pump flow the chamber takes it less what the rising line pressure stores.
#[test]
fn the_line_delays_the_flow_into_the_chamber() {
    let mut p = plant(starting_at(ideal_body(quiet(SimParams::sfa())), 2.5));
    let line_c = p.model.act[0].line_c;
    assert!(line_c > 0.0);
    // One millisecond after a step to 2 ml/s the chamber has a fraction of it.
    p.write(&[2.0], 0.001);
    let early = p.st.q_line[0];
    let pump = p.st.flow[0];
    assert!(
        early > 0.0 && early < 0.9 * pump,
        "line {early} vs pump {pump}"
    );
    // After 0.3 s at 2 ml/s it takes the pump's flow less line_c dP_line/dt.
    for _ in 0..300 {
        p.write(&[2.0], 0.001);
    }
    let before = p.sample.pressure_kpa[0];
    for _ in 0..10 {
        p.write(&[2.0], 0.001);
    }
    let rate = (p.sample.pressure_kpa[0] - before) / 0.01;
    let want = p.st.flow[0] - line_c * rate;
    assert!(
        (p.st.q_line[0] - want).abs() < 0.01,
        "line {} vs {want}",
        p.st.q_line[0]
    );
    // Without compliance the chamber takes the pump's flow at once.
    let mut params = starting_at(ideal_body(quiet(SimParams::sfa())), 2.5);
    params.set("line_compliance_ml_kpa", &[0.0]).unwrap();
    let mut stiff = plant(params);
    stiff.write(&[2.0], 0.001);
    assert_eq!(stiff.line_flow(0), stiff.st.flow[0]);
}

#[test]
fn damping_and_its_slope_agree_with_the_law() {
    let a = Model::new(&SimParams::sfa()).act[0];
    for q in [-3.0, -0.2, -1e-3, 0.0, 1e-3, 0.2, 3.0] {
        let (p_d, slope) = a.damping_and_slope(q);
        assert!((p_d - a.damping(q)).abs() < 1e-12, "q {q}");
        let fd = (a.damping(q + 1e-6) - a.damping(q - 1e-6)) / 2e-6;
        // (at q = 0 the two branches have different slopes; the law's one-sided slope is taken)
        if q != 0.0 {
            assert!(
                (slope - fd).abs() < 1e-4 * fd.abs().max(1.0),
                "q {q}: {slope} vs {fd}"
            );
        }
    }
}
