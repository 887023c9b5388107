//! The telemetry record: one per tick, a flat row of f64 so it crosses the SPSC ring as a
//! plain slice. Python turns rows into a numpy structured array using `fields()`.

/// Bits of the `flags` field; [`flags::ALL`] says what each means.
pub mod flags {
    pub const STALE: u32 = 1 << 0;
    pub const SATURATED: u32 = 1 << 1;
    pub const VOLUME_GUARD: u32 = 1 << 2;
    pub const FAULT: u32 = 1 << 3;
    pub const DEVICE: u32 = 1 << 4;
    pub const OVERRUN: u32 = 1 << 5;
    pub const KNOT: u32 = 1 << 6;
    pub const ONLINE: u32 = 1 << 7;
    pub const PRESSURE_GUARD: u32 = 1 << 8;

    /// One bit of the `flags` field: its name (as Python spells the constant), bit and meaning.
    #[derive(Debug, Clone, Copy, PartialEq, Eq)]
    pub struct Flag {
        pub name: &'static str,
        pub bit: u32,
        pub meaning: &'static str,
    }

    /// Every flag in bit order: the one list (Python's `softforce.telemetry` reads it).
    pub const ALL: [Flag; 9] = [
        Flag {
            name: "STALE",
            bit: STALE,
            meaning: "no new sample arrived for this tick; the previous one was used",
        },
        Flag {
            name: "SATURATED",
            bit: SATURATED,
            meaning: "the flow command hit the flow limit (or a volume or pressure guard) on \
                      some channel",
        },
        Flag {
            name: "VOLUME_GUARD",
            bit: VOLUME_GUARD,
            meaning: "a pump is at the configured volume limit; flow further out was refused",
        },
        Flag {
            name: "FAULT",
            bit: FAULT,
            meaning: "a fault is latched; the command is zero flow",
        },
        Flag {
            name: "DEVICE",
            bit: DEVICE,
            meaning: "the device reported status or fault bits (see plant::device_flags)",
        },
        Flag {
            name: "OVERRUN",
            bit: OVERRUN,
            meaning: "this tick started after its deadline had passed by a whole period \
                      (real-time clock)",
        },
        Flag {
            name: "KNOT",
            bit: KNOT,
            meaning: "a knot of the trajectory being played was reached at this tick",
        },
        Flag {
            name: "ONLINE",
            bit: ONLINE,
            meaning: "the online re-calibration updated K_V's diagonal and P_0 at this tick",
        },
        Flag {
            name: "PRESSURE_GUARD",
            bit: PRESSURE_GUARD,
            meaning: "the pressure guard held a pump's inflow below what the mode asked: its \
                      pressure (predicted) is near pressure_max_kpa (limits.pressure_guard_kpa)",
        },
    ];
}

/// How a field is stored and how Python should type it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldKind {
    Float,
    Int,
}

impl FieldKind {
    /// As Python names it: "float" | "int".
    pub fn name(&self) -> &'static str {
        match self {
            FieldKind::Float => "float",
            FieldKind::Int => "int",
        }
    }
}

/// How many values a field holds in one record.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldSize {
    /// One value (Python gives it no axis, even where n or m is 1).
    Scalar,
    /// One per actuator (n).
    PerActuator,
    /// One per Cartesian axis (m).
    PerAxis,
    /// Three (about x, y, z), whatever m: the reference sensor's torque.
    Xyz,
}

impl FieldSize {
    /// As Python names it: "1" | "n" | "m" | "3".
    pub fn name(&self) -> &'static str {
        match self {
            FieldSize::Scalar => "1",
            FieldSize::PerActuator => "n",
            FieldSize::PerAxis => "m",
            FieldSize::Xyz => "3",
        }
    }
}

/// What a field is, whatever n and m: name, kind, size and unit ("" for counts and codes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldSpec {
    pub name: &'static str,
    pub kind: FieldKind,
    pub size: FieldSize,
    pub unit: &'static str,
}

/// Every field of the record, in record order: the one list (`Layout::fields` places them;
/// Python's `softforce.telemetry` reads it for units and for which fields are scalars).
pub const FIELDS: [FieldSpec; 20] = {
    use FieldKind::{Float, Int};
    use FieldSize::{PerActuator, PerAxis, Scalar, Xyz};
    const fn spec(
        name: &'static str,
        kind: FieldKind,
        size: FieldSize,
        unit: &'static str,
    ) -> FieldSpec {
        FieldSpec {
            name,
            kind,
            size,
            unit,
        }
    }
    [
        spec("t_s", Float, Scalar, "s"),
        spec("tick", Int, Scalar, ""),
        spec("mode", Int, Scalar, ""),
        spec("flags", Int, Scalar, ""),
        spec("fault", Int, Scalar, ""),
        spec("lateness_ns", Int, Scalar, "ns"),
        spec("compute_ns", Int, Scalar, "ns"),
        spec("pressure_raw_kpa", Float, PerActuator, "kPa"),
        spec("pressure_kpa", Float, PerActuator, "kPa"),
        spec("volume_ml", Float, PerActuator, "ml"),
        spec("flow_ml_s", Float, PerActuator, "ml/s"),
        spec("force_act_n", Float, PerActuator, "N"),
        spec("flow_cmd_ml_s", Float, PerActuator, "ml/s"),
        spec("force_n", Float, PerAxis, "N"),
        spec("force_setpoint_n", Float, PerAxis, "N"),
        spec("force_true_n", Float, PerAxis, "N"),
        spec("extension_true_mm", Float, PerActuator, "mm"),
        spec("torque_true_nm", Float, Xyz, "N m"),
        // The K_V diagonal and P_0 the estimate used at this tick: the configuration's, as
        // the online re-calibration has moved them (constant while it is off).
        spec("k_v_diag_kpa_per_ml", Float, PerActuator, "kPa/ml"),
        spec("p0_kpa", Float, PerActuator, "kPa"),
    ]
};

/// One field of the record for a given n and m: its spec placed at an offset (f64 slots).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub len: usize,
    pub kind: FieldKind,
    pub unit: &'static str,
    /// One value per record (`FieldSize::Scalar`), as opposed to a vector that has length 1.
    pub scalar: bool,
}

/// Offsets of every field for n actuators and m axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub n: usize,
    pub m: usize,
}

/// An integer field's slot: the bits of the i64, not the number as a float. Every record is then
/// byte for byte the memory of a numpy structured array whose integer fields are int64, so
/// Python views the records without converting a value (`softforce.telemetry.to_structured`).
/// The integers stored (ticks, codes, flags, nanoseconds) are far below 2^62, so a slot is never
/// a NaN pattern, and moving it copies its bits.
pub fn int_slot(value: i64) -> f64 {
    f64::from_bits(value as u64)
}

/// The integer in an integer field's slot (see `int_slot`).
pub fn slot_int(slot: f64) -> i64 {
    slot.to_bits() as i64
}

// Scalar slots, in order. T_S is a float; the others hold integers (`int_slot`).
pub const T_S: usize = 0;
pub const TICK: usize = 1;
pub const MODE: usize = 2;
pub const FLAGS: usize = 3;
pub const FAULT: usize = 4;
pub const LATENESS_NS: usize = 5;
pub const COMPUTE_NS: usize = 6;
const SCALARS: usize = 7;
/// Slots of an `Xyz` field.
const XYZ: usize = 3;

impl Layout {
    pub fn new(n: usize, m: usize) -> Self {
        Self { n, m }
    }

    pub fn pressure_raw_kpa(&self) -> usize {
        SCALARS
    }
    pub fn pressure_kpa(&self) -> usize {
        SCALARS + self.n
    }
    pub fn volume_ml(&self) -> usize {
        SCALARS + 2 * self.n
    }
    pub fn flow_ml_s(&self) -> usize {
        SCALARS + 3 * self.n
    }
    pub fn force_act_n(&self) -> usize {
        SCALARS + 4 * self.n
    }
    pub fn flow_cmd_ml_s(&self) -> usize {
        SCALARS + 5 * self.n
    }
    pub fn force_n(&self) -> usize {
        SCALARS + 6 * self.n
    }
    pub fn force_setpoint_n(&self) -> usize {
        SCALARS + 6 * self.n + self.m
    }
    pub fn force_true_n(&self) -> usize {
        SCALARS + 6 * self.n + 2 * self.m
    }
    pub fn extension_true_mm(&self) -> usize {
        SCALARS + 6 * self.n + 3 * self.m
    }
    pub fn torque_true_nm(&self) -> usize {
        SCALARS + 7 * self.n + 3 * self.m
    }
    pub fn k_v_diag_kpa_per_ml(&self) -> usize {
        SCALARS + 7 * self.n + 3 * self.m + XYZ
    }
    pub fn p0_kpa(&self) -> usize {
        SCALARS + 8 * self.n + 3 * self.m + XYZ
    }

    /// One float field's slot (e.g. `T_S`) of every record in `flat` (records back to back, as
    /// `LoopHandle::take_telemetry` returns them).
    pub fn column(&self, flat: &[f64], slot: usize) -> Vec<f64> {
        flat.chunks_exact(self.width()).map(|r| r[slot]).collect()
    }

    /// One integer field (e.g. `TICK`) of every record in `flat`.
    pub fn int_column(&self, flat: &[f64], slot: usize) -> Vec<i64> {
        flat.chunks_exact(self.width())
            .map(|r| slot_int(r[slot]))
            .collect()
    }

    /// Record width in f64 slots.
    pub fn width(&self) -> usize {
        SCALARS + 9 * self.n + 3 * self.m + XYZ
    }

    /// Every field of `FIELDS`, placed back to back in record order.
    pub fn fields(&self) -> Vec<Field> {
        let mut offset = 0;
        FIELDS
            .iter()
            .map(|spec| {
                let len = match spec.size {
                    FieldSize::Scalar => 1,
                    FieldSize::PerActuator => self.n,
                    FieldSize::PerAxis => self.m,
                    FieldSize::Xyz => XYZ,
                };
                let field = Field {
                    name: spec.name,
                    offset,
                    len,
                    kind: spec.kind,
                    unit: spec.unit,
                    scalar: spec.size == FieldSize::Scalar,
                };
                offset += len;
                field
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_tile_the_record_without_gaps() {
        for (n, m) in [(1, 1), (3, 3), (12, 6)] {
            let layout = Layout::new(n, m);
            let mut covered = vec![0u8; layout.width()];
            for f in layout.fields() {
                for slot in &mut covered[f.offset..f.offset + f.len] {
                    *slot += 1;
                }
            }
            assert!(covered.iter().all(|&c| c == 1), "n={n} m={m}: {covered:?}");
        }
    }

    #[test]
    fn fields_sit_where_the_step_writes_them() {
        let layout = Layout::new(3, 2);
        let at = |name: &str| {
            let f = layout.fields().into_iter().find(|f| f.name == name);
            f.unwrap_or_else(|| panic!("no field {name}")).offset
        };
        let slots = [
            ("t_s", T_S),
            ("tick", TICK),
            ("mode", MODE),
            ("flags", FLAGS),
            ("fault", FAULT),
            ("lateness_ns", LATENESS_NS),
            ("compute_ns", COMPUTE_NS),
            ("pressure_raw_kpa", layout.pressure_raw_kpa()),
            ("pressure_kpa", layout.pressure_kpa()),
            ("volume_ml", layout.volume_ml()),
            ("flow_ml_s", layout.flow_ml_s()),
            ("force_act_n", layout.force_act_n()),
            ("flow_cmd_ml_s", layout.flow_cmd_ml_s()),
            ("force_n", layout.force_n()),
            ("force_setpoint_n", layout.force_setpoint_n()),
            ("force_true_n", layout.force_true_n()),
            ("extension_true_mm", layout.extension_true_mm()),
            ("torque_true_nm", layout.torque_true_nm()),
            ("k_v_diag_kpa_per_ml", layout.k_v_diag_kpa_per_ml()),
            ("p0_kpa", layout.p0_kpa()),
        ];
        assert_eq!(slots.len(), FIELDS.len());
        for (name, slot) in slots {
            assert_eq!(at(name), slot, "{name}");
        }
        let scalars = layout.fields().iter().filter(|f| f.scalar).count();
        assert_eq!(scalars, SCALARS);
    }

    #[test]
    fn flags_are_distinct_bits_in_order() {
        for (i, flag) in flags::ALL.iter().enumerate() {
            assert_eq!(flag.bit, 1 << i, "{}", flag.name);
            assert!(!flag.meaning.is_empty());
        }
    }
}
