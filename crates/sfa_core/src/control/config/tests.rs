//! The field table's round trip, the paper configs and the rules' refusals.

use super::*;

#[test]
fn paper_configs_validate() {
    ControllerConfig::sfa_paper().validate().unwrap();
    ControllerConfig::see_paper().validate().unwrap();
}

#[test]
fn see_h_columns_are_unit_and_inclined() {
    let h = see_h(30.0);
    for col in h.column_iter() {
        assert!((col.norm() - 1.0).abs() < 1e-12);
        assert!((col[2] - 30f64.to_radians().cos()).abs() < 1e-12);
    }
}

#[test]
fn bad_values_name_their_field() {
    let mut c = ControllerConfig::see_paper();
    c.law.rate_hz = 0.0;
    assert_eq!(c.validate().unwrap_err().field, "rate_hz");

    let mut c = ControllerConfig::see_paper();
    c.law.k_v[(1, 2)] = f64::NAN;
    assert_eq!(c.validate().unwrap_err().field, "k_v");

    let mut c = ControllerConfig::see_paper();
    c.law.h = DMatrix::from_row_slice(3, 3, &[1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]);
    let e = c.validate().unwrap_err();
    assert_eq!(e.field, "h");
    assert!(e.rule.contains("rank"));

    let mut c = ControllerConfig::see_paper();
    c.law.g_i = DVector::from_element(2, 0.1);
    assert_eq!(c.validate().unwrap_err().field, "g_i");

    let mut c = ControllerConfig::sfa_paper();
    c.limits.flow_limit_ml_s = -1.0;
    assert_eq!(c.validate().unwrap_err().field, "flow_limit_ml_s");

    // The pressure guard's band and taper must fit between the pressure limits; 0 is off.
    let mut c = ControllerConfig::sfa_paper();
    c.limits.pressure_guard_kpa = 0.0;
    c.validate().unwrap();
    for guard_kpa in [-1.0, 440.0, f64::NAN] {
        c.limits.pressure_guard_kpa = guard_kpa;
        assert_eq!(c.validate().unwrap_err().field, "pressure_guard_kpa");
    }
    let mut c = ControllerConfig::sfa_paper();
    c.limits.pressure_guard_horizon_s = 2.0;
    assert_eq!(c.validate().unwrap_err().field, "pressure_guard_horizon_s");
}

/// The calibration's physical ranges, each refusal naming its field and rule.
#[test]
fn calibrations_out_of_their_physical_ranges_are_refused() {
    let refused = |edit: &dyn Fn(&mut ControllerConfig)| {
        let mut c = ControllerConfig::see_paper();
        edit(&mut c);
        let e = c.validate().unwrap_err();
        (e.field, e.rule)
    };
    let (field, rule) = refused(&|c| c.law.h.column_mut(1).neg_mut());
    assert_eq!(field, "h");
    assert!(
        rule.contains("column 1") && rule.contains("z component > 0"),
        "{rule}"
    );
    // Off-diagonals the size of the diagonal: the symmetric part has a negative eigenvalue.
    let (field, rule) = refused(&|c| {
        c.law.k_v[(0, 1)] = 100.0;
        c.law.k_v[(1, 0)] = 100.0;
    });
    assert_eq!(field, "k_v");
    assert!(rule.contains("positive definite"), "{rule}");
    assert_eq!(refused(&|c| c.law.k_v[(2, 2)] = 1e308).0, "k_v");
    assert_eq!(refused(&|c| c.law.d_v[(1, 1)] = -1.0).0, "d_v");
    assert_eq!(refused(&|c| c.law.p0[0] = 5e3).0, "p0");
    assert_eq!(refused(&|c| c.law.a = 48.5).0, "a");
    let (field, rule) = refused(&|c| c.law.ema_cutoff_hz = 0.99);
    assert_eq!(field, "ema_cutoff_hz");
    assert!(rule.contains(">= 1 Hz"), "{rule}");
    // The estimate's terms beyond the law: each bounded, so none can overflow the estimate.
    assert_eq!(
        refused(&|c| c.limits.volume_max_ml = 1e300).0,
        "volume_max_ml"
    );
    assert_eq!(
        refused(&|c| c.limits.pressure_max_kpa = 1e308).0,
        "pressure_max_kpa"
    );
    assert_eq!(
        refused(&|c| c.limits.flow_limit_ml_s = 1e6).0,
        "flow_limit_ml_s"
    );
    let (field, rule) = refused(&|c| c.compensated.a_scale = DMatrix::from_element(1, 2, 1e308));
    assert_eq!(field, "a_scale");
    assert!(rule.contains("within +/- 1e2"), "{rule}");
    assert_eq!(
        refused(&|c| c.compensated.hysteresis_kpa = DVector::from_element(1, 1e300)).0,
        "hysteresis_kpa"
    );
    assert_eq!(
        refused(&|c| c.compensated.damping_slope_out = DVector::from_element(1, 1e9)).0,
        "damping_slope_out"
    );
    // The paper's K_V is not symmetric, and positive definite; its H comfortably conditioned.
    let see = ControllerConfig::see_paper();
    assert!(symmetric_part_eigenvalues(&see.law.k_v).min() > 40.0);
    assert!(condition_number(&see.law.h) < 3.0);
}

#[test]
fn redundant_actuation_is_allowed_but_a_rank_deficient_wide_h_is_not() {
    let mut c = ControllerConfig::see_paper();
    let n = 12;
    c.law.k_v = DMatrix::from_diagonal_element(n, n, 44.0);
    c.law.p0 = DVector::zeros(n);
    c.law.d_v = DMatrix::from_diagonal_element(n, n, 4.46);
    c.law.g_p = DVector::from_element(n, 1.97);
    c.law.g_i = DVector::from_element(n, 0.02);
    c.law.g_d = DVector::zeros(n);
    c.law.h = DMatrix::from_fn(6, n, |i, j| if i == j % 6 { 1.0 } else { 0.1 });
    c.validate().unwrap();
    let hp = pseudo_inverse(&c.law.h);
    assert!((&c.law.h * &hp - DMatrix::<f64>::identity(6, 6)).norm() < 1e-9);
    let row4 = c.law.h.row(4).clone_owned();
    c.law.h.row_mut(5).copy_from(&row4);
    assert!(c.validate().unwrap_err().rule.contains("rank"));
}

#[test]
fn pseudo_inverse_of_square_h_is_its_inverse() {
    let h = see_h(30.0);
    let hp = pseudo_inverse(&h);
    assert!((&h * &hp - DMatrix::<f64>::identity(3, 3)).norm() < 1e-12);
}

/// A value of `spec`'s kind unlike `value`: a number moved, every entry of an array moved (an
/// empty one given a row), a choice's next name. Derived from the kind alone, so a new field needs no line
/// here.
fn unlike(spec: &FieldSpec, value: FieldValue) -> FieldValue {
    match value {
        FieldValue::Scalar(x) => FieldValue::Scalar(x + 0.5),
        FieldValue::Int(i) => FieldValue::Int(i + 1),
        FieldValue::Vector(v) if v.is_empty() => FieldValue::Vector(DVector::from_element(1, 0.5)),
        FieldValue::Vector(v) => FieldValue::Vector(v.add_scalar(0.5)),
        FieldValue::Matrix(m) if m.is_empty() => {
            FieldValue::Matrix(DMatrix::from_element(1, m.ncols().max(1), 0.5))
        }
        FieldValue::Matrix(m) => FieldValue::Matrix(m.add_scalar(0.5)),
        FieldValue::Name(name) => match spec.kind {
            ValueKind::Choice(names) => {
                let i = names.iter().position(|n| *n == name).expect(spec.name);
                FieldValue::Name(names[(i + 1) % names.len()].to_string())
            }
            _ => panic!("{} holds a name but is a {}", spec.name, spec.kind.name()),
        },
    }
}

#[test]
fn the_field_table_names_every_field_once() {
    let paper = ControllerConfig::sfa_paper();
    let mut copy = ControllerConfig::sfa_paper();
    for (i, spec) in ControllerConfig::FIELDS.iter().enumerate() {
        let names = ControllerConfig::FIELDS.iter().map(|f| f.name);
        assert_eq!(
            names.filter(|n| *n == spec.name).count(),
            1,
            "{}",
            spec.name
        );
        assert_eq!(ControllerConfig::field(spec.name), Some(spec), "{i}");
        let value = paper.get(spec.name).expect(spec.name);
        let kind_matches = matches!(
            (&value, spec.kind),
            (FieldValue::Scalar(_), ValueKind::Scalar)
                | (FieldValue::Int(_), ValueKind::Int)
                | (FieldValue::Vector(_), ValueKind::Vector(_))
                | (FieldValue::Matrix(_), ValueKind::Matrix(..))
                | (FieldValue::Name(_), ValueKind::Choice(_))
        );
        assert!(kind_matches, "{} is not a {}", spec.name, spec.kind.name());
        // `set` writes this field and no other: the config changes, and `get` reads it back.
        let other = unlike(spec, value.clone());
        assert_ne!(other, value, "{}", spec.name);
        let before = copy.clone();
        copy.set(spec.name, other.clone()).unwrap();
        assert_ne!(copy, before, "{}", spec.name);
        assert_eq!(copy.get(spec.name), Some(other.clone()), "{}", spec.name);
        for rest in ControllerConfig::FIELDS
            .iter()
            .filter(|f| f.name != spec.name)
        {
            assert_eq!(copy.get(rest.name), before.get(rest.name), "{}", spec.name);
        }
    }
    // Every field now differs from the paper's; setting them all back restores it.
    for spec in ControllerConfig::FIELDS {
        assert_ne!(copy.get(spec.name), paper.get(spec.name), "{}", spec.name);
        copy.set(spec.name, paper.get(spec.name).unwrap()).unwrap();
    }
    assert_eq!(copy, paper);
}

#[test]
fn set_refuses_unknown_names_other_kinds_and_overflow() {
    let mut c = ControllerConfig::sfa_paper();
    let e = c.set("rate", FieldValue::Scalar(1.0)).unwrap_err();
    assert_eq!(
        (e.field.as_str(), e.rule.as_str()),
        ("rate", "unknown configuration field")
    );
    let e = c.set("k_v", FieldValue::Scalar(1.0)).unwrap_err();
    assert_eq!(
        (e.field.as_str(), e.rule.as_str()),
        ("k_v", "must be a matrix")
    );
    let e = c.set("spin_us", FieldValue::Int(u64::MAX)).unwrap_err();
    assert_eq!(e.field, "spin_us");
    assert_eq!(c, ControllerConfig::sfa_paper());
    assert_eq!(c.get("rate"), None);
}

#[test]
fn summaries_show_shape_unit_and_note() {
    let line = |name| ControllerConfig::field(name).unwrap().summary();
    assert_eq!(line("rate_hz"), "loop rate (Hz)");
    assert_eq!(line("k_v"), "stiffness K_V, n x n (kPa/ml)");
    assert_eq!(line("h"), "actuator-to-Cartesian force map H, m x n");
    assert_eq!(
        line("spin_us"),
        "busy-wait before each deadline (us; 0 = sleep only)"
    );
    assert_eq!(
        line("overrun_fault_streak"),
        "overruns in a row that latch the fault overrun (0: never)"
    );
}

#[test]
fn paper_configs_by_name() {
    assert_eq!(
        ControllerConfig::paper("see").unwrap(),
        ControllerConfig::see_paper()
    );
    assert_eq!(
        ControllerConfig::paper("sfa").unwrap(),
        ControllerConfig::sfa_paper()
    );
    let e = ControllerConfig::paper("sea").unwrap_err();
    assert_eq!(e.field, "robot");
    assert_eq!(e.rule, "must be 'sfa' or 'see'; got \"sea\"");
}

#[test]
fn every_choice_name_round_trips_and_an_unknown_one_is_none() {
    for name in Estimator::NAMES {
        assert_eq!(Estimator::from_name(name).unwrap().name(), name);
    }
    for name in DampingLaw::NAMES {
        assert_eq!(DampingLaw::from_name(name).unwrap().name(), name);
    }
    for name in OnlineUpdate::NAMES {
        assert_eq!(OnlineUpdate::from_name(name).unwrap().name(), name);
    }
    assert_eq!(Estimator::NAMES, ["paper", "compensated"]);
    assert_eq!(Estimator::from_name("Paper"), None);
    assert_eq!(OnlineUpdate::from_name(""), None);
}

/// Values each within its own bound whose estimate at the limits is no force: a stiff line
/// (9000 kPa/ml) over a 500 ml stroke through a 1 N/kPa chamber can read 10^7 N. Refused,
/// naming the field with the largest part and the rule; the presets pass with room.
#[test]
fn a_config_whose_estimate_within_its_limits_is_no_force_is_refused() {
    let mut c = ControllerConfig::see_paper();
    c.law.k_v = DMatrix::from_diagonal_element(3, 3, 9e3);
    c.limits.volume_max_ml = 500.0;
    c.law.a = 1.0;
    let e = c.validate().unwrap_err();
    assert_eq!(e.field, "k_v");
    assert!(
        e.rule.contains("must stay finite and within +/- 1e5 N") && e.rule.contains("V <= 500 ml"),
        "{}",
        e.rule
    );
    c.limits.volume_max_ml = 5.0;
    c.law.a = 1.0 / 48.5;
    c.validate().unwrap();
    // The compensated estimator's terms count whichever estimator runs: a piecewise damping
    // offset within its own bound, through an a_scale within its own, is beyond any force.
    let mut c = ControllerConfig::sfa_paper();
    c.compensated.damping_law = DampingLaw::Piecewise;
    c.compensated.damping_offset_in_kpa = DVector::from_element(1, 999.0);
    c.compensated.a_scale = DMatrix::from_element(1, 2, 99.0);
    c.law.a = 5.0;
    let e = c.validate().unwrap_err();
    assert_eq!(e.field, "damping_offset_in_kpa", "{}", e.rule);
}
