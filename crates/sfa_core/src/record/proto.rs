//! `/telemetry` as protobuf: the message `softforce.Telemetry`, its `.proto` text and its
//! FileDescriptorSet (the MCAP schema of a `protobuf` channel), all built from
//! `telemetry::FIELDS`, so the encoder, the schema and the checked-in
//! `crates/sfa_core/proto/telemetry.proto` cannot disagree (a test holds the file to
//! `telemetry_proto()`). Hand-written: the wire format of one flat proto3 message is a few
//! lines, and no `protoc` is needed to build.
//!
//! The message: field number = the field's place in `FIELDS` + 1 (never renumber: append new
//! fields at the end). How each field is carried is `PROTO_FIELDS`, one line per field of
//! `FIELDS` in the same order (a test holds them in step):
//! - integer fields (tick, codes, flags): `int64`;
//! - the two timing fields (`lateness_ns`, `compute_ns`): `int64` in whole microseconds
//!   (`lateness_us`), a scaled integer: the record's ns vary in their low digits every tick on
//!   the real-time clock, digits no compressor removes, and the loop's timing is judged in us
//!   (its histograms, cyclictest);
//! - scalar float fields (`t_s`): `double`, so the time is exact;
//! - per-actuator / per-axis float fields (the measurements and estimates): packed
//!   `repeated sint32` (zigzag varints) of fixed-point integers, named with their integer unit
//!   (`pressure_raw_kpa` is carried as `pressure_raw_pa`). Each unit is at or below the wire's
//!   resolution for what a plant reports over a wire (pressure, volume, flow, the Net F/T's
//!   counts) and far below every sensor's and every estimate's accuracy for the rest: the
//!   reason is beside each line of the table and in the `.proto` comments. A float32 kept its
//!   low mantissa bits, noise no compressor removes; an integer at a stated resolution drops
//!   them. A reader gets `count / per_unit` (the recording's `softforce.recording` metadata
//!   holds `per_unit` per field, `protobuf_fixed_point`), within `0.5 / per_unit` of what the
//!   loop held; the JSON encoding keeps every bit.
//! - non-finite values of a fixed-point field: a vector that is all NaN (not measured: no
//!   reference sensor, or stale) is left out of the message; a NaN beside finite values is the
//!   count `i32::MIN`, +inf `i32::MAX`, -inf `-i32::MAX`; finite counts saturate at
//!   +-`FIXED_MAX` (2^31 - 2: 2147 ml in nl, 2147 kN in mN, 2147 N m in uN m). 32 bits, not
//!   64: the same bytes on the wire for these values, and a JavaScript decoder (Foxglove's)
//!   gives a number, not a BigInt.
//!
//! proto3 leaves a scalar equal to 0 out of the message (a reader sees 0): an idle record
//! without lateness is shorter.

use crate::runtime::telemetry::{self, Field, FieldSize, FIELDS};
#[cfg(test)]
use crate::runtime::telemetry::{FieldKind, FieldSpec};

/// The package and message names: the MCAP schema name is `softforce.Telemetry`.
pub const PACKAGE: &str = "softforce";
pub const MESSAGE: &str = "Telemetry";
/// The file name the descriptor set gives the schema (as `protoc` would from the repo).
pub const PROTO_FILE: &str = "softforce/telemetry.proto";

/// The counts of a fixed-point NaN, +inf and -inf beside finite values (see the module doc).
pub const NAN_COUNT: i32 = i32::MIN;
pub const POS_INF_COUNT: i32 = i32::MAX;
pub const NEG_INF_COUNT: i32 = -i32::MAX;
/// Finite counts saturate here, clear of the three above.
pub const FIXED_MAX: i32 = i32::MAX - 1;

/// How a field of `FIELDS` is typed in the message.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ProtoType {
    Int64,
    /// `int64`: an integer field times `per_unit`, rounded (ns carried as us: 1e-3).
    ScaledInt64 {
        /// The integer's unit (1 count = 1 `unit`).
        unit: &'static str,
        /// Counts per unit of the record field (1e-3 for ns carried in us).
        per_unit: f64,
        /// Why this resolution (the .proto comment).
        why: &'static str,
    },
    Double,
    /// Packed `repeated sint32`: the value times `per_unit`, rounded (see the module doc).
    Fixed {
        /// The integer's unit (1 count = 1 `unit`).
        unit: &'static str,
        /// Counts per unit of the record field (1000 for kPa carried in Pa).
        per_unit: f64,
        /// Why this resolution: the wire's and the sensors' beside it (the .proto comment).
        why: &'static str,
    },
}

/// One field of the message: the field of `FIELDS` it carries and its name and type there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ProtoField {
    /// The record field (`FIELDS[i].name`, same place).
    pub field: &'static str,
    /// The name in the message (for a fixed-point field, ending in its integer unit).
    pub name: &'static str,
    pub ty: ProtoType,
}

const fn plain(field: &'static str, ty: ProtoType) -> ProtoField {
    ProtoField {
        field,
        name: field,
        ty,
    }
}

const fn micros(field: &'static str, name: &'static str, why: &'static str) -> ProtoField {
    ProtoField {
        field,
        name,
        ty: ProtoType::ScaledInt64 {
            unit: "us",
            per_unit: 1e-3,
            why,
        },
    }
}

const fn fixed(
    field: &'static str,
    name: &'static str,
    unit: &'static str,
    per_unit: f64,
    why: &'static str,
) -> ProtoField {
    ProtoField {
        field,
        name,
        ty: ProtoType::Fixed {
            unit,
            per_unit,
            why,
        },
    }
}

/// THE table of how `/telemetry` is carried in protobuf, in `FIELDS` order: the encoder, the
/// `.proto` text, the FileDescriptorSet and the recording's `protobuf_fixed_point` metadata
/// (what Python's decoder divides by) are all made from it.
pub const PROTO_FIELDS: [ProtoField; 20] = {
    use ProtoType::{Double, Int64};
    [
        plain("t_s", Double),
        plain("tick", Int64),
        plain("mode", Int64),
        plain("flags", Int64),
        plain("fault", Int64),
        micros(
            "lateness_ns",
            "lateness_us",
            "the loop's timing is judged in us (its histograms, cyclictest)",
        ),
        micros(
            "compute_ns",
            "compute_us",
            "the loop's timing is judged in us (its histograms, cyclictest)",
        ),
        fixed(
            "pressure_raw_kpa",
            "pressure_raw_pa",
            "Pa",
            1e3,
            "the serial wire carries hPa (100 Pa): exact for a serial plant",
        ),
        fixed(
            "pressure_kpa",
            "pressure_pa",
            "Pa",
            1e3,
            "the filtered pressure; 1 Pa is 1/100 of the wire's hPa",
        ),
        fixed(
            "volume_ml",
            "volume_nl",
            "nl",
            1e6,
            "the serial wire's unit: exact for a serial plant",
        ),
        fixed(
            "flow_ml_s",
            "flow_ul_s",
            "ul/s",
            1e3,
            "the serial wire's unit (SAMPLE's flow): exact for a serial plant",
        ),
        fixed(
            "force_act_n",
            "force_act_mn",
            "mN",
            1e3,
            "an estimate; the estimators are good to ~10 mN at best",
        ),
        fixed(
            "flow_cmd_ml_s",
            "flow_cmd_ul_s",
            "ul/s",
            1e3,
            "the serial wire's unit for the flow command: what a serial plant's pump is sent",
        ),
        fixed(
            "force_n",
            "force_mn",
            "mN",
            1e3,
            "an estimate; the estimators are good to ~10 mN at best",
        ),
        fixed(
            "force_setpoint_n",
            "force_setpoint_mn",
            "mN",
            1e3,
            "a setpoint, as the estimate it is compared with",
        ),
        fixed(
            "force_true_n",
            "force_true_mn",
            "mN",
            1e3,
            "the reference F/T sensor; a Nano17 (ATI, SI-12-0.12) resolves 1/320 N = 3 mN",
        ),
        fixed(
            "extension_true_mm",
            "extension_true_um",
            "um",
            1e3,
            "a displacement reference (laser, LVDT, encoder) resolves ~1-10 um",
        ),
        fixed(
            "torque_true_nm",
            "torque_true_un_m",
            "uN m",
            1e6,
            "the Net F/T wire's count at its usual 1e6 counts/(N m): exact for it",
        ),
        fixed(
            "k_v_diag_kpa_per_ml",
            "k_v_diag_pa_per_ml",
            "Pa/ml",
            1e3,
            "0.5 Pa/ml over a few ml moves a pressure by ~1 Pa, 1/100 of the wire's hPa",
        ),
        fixed(
            "p0_kpa",
            "p0_pa",
            "Pa",
            1e3,
            "as the pressures: 1 Pa is 1/100 of the wire's hPa",
        ),
    ]
};

impl ProtoType {
    /// The type of the `i`-th field of `FIELDS` (`PROTO_FIELDS[i]`).
    pub fn of(i: usize) -> Self {
        PROTO_FIELDS[i].ty
    }

    fn proto_text(self) -> &'static str {
        match self {
            ProtoType::Int64 | ProtoType::ScaledInt64 { .. } => "int64",
            ProtoType::Double => "double",
            ProtoType::Fixed { .. } => "repeated sint32",
        }
    }

    /// Whether this type can carry a field of that kind and size (a test holds the table to it).
    #[cfg(test)]
    fn fits(self, spec: &FieldSpec) -> bool {
        let scalar = spec.size == FieldSize::Scalar;
        match self {
            ProtoType::Int64 | ProtoType::ScaledInt64 { .. } => {
                spec.kind == FieldKind::Int && scalar
            }
            ProtoType::Double => spec.kind == FieldKind::Float && scalar,
            ProtoType::Fixed { .. } => spec.kind == FieldKind::Float && !scalar,
        }
    }
}

/// A value of a fixed-point field as its count (see the module doc for the non-finite ones).
pub fn fixed_count(x: f64, per_unit: f64) -> i32 {
    if x.is_nan() {
        NAN_COUNT
    } else if x == f64::INFINITY {
        POS_INF_COUNT
    } else if x == f64::NEG_INFINITY {
        NEG_INF_COUNT
    } else {
        let limit = FIXED_MAX as f64;
        (x * per_unit).round().clamp(-limit, limit) as i32
    }
}

/// A scaled integer field's value as its count: `v * per_unit`, rounded half away from zero.
pub fn scaled_count(v: i64, per_unit: f64) -> i64 {
    (v as f64 * per_unit).round() as i64
}

impl ProtoField {
    /// (integer unit, counts per record unit, why) of a fixed-point or scaled integer field.
    pub fn scale(&self) -> Option<(&'static str, f64, &'static str)> {
        match self.ty {
            ProtoType::Fixed {
                unit,
                per_unit,
                why,
            }
            | ProtoType::ScaledInt64 {
                unit,
                per_unit,
                why,
            } => Some((unit, per_unit, why)),
            _ => None,
        }
    }
}

/// `softforce.recording`'s `protobuf_fixed_point`: a JSON object, record field -> counts per
/// unit, for every fixed-point and scaled integer field (a reader divides a count by it, and
/// rounds an integer field's quotient).
pub fn fixed_point_metadata() -> String {
    let entries: Vec<String> = PROTO_FIELDS
        .iter()
        .filter_map(|p| {
            p.scale()
                .map(|(_, per_unit, _)| format!(r#""{}":{:?}"#, p.field, per_unit))
        })
        .collect();
    format!("{{{}}}", entries.join(","))
}

// Wire types of the protobuf encoding.
const VARINT: u32 = 0;
const FIXED64: u32 = 1;
const LEN: u32 = 2;

fn varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8 & 0x7f) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn key(out: &mut Vec<u8>, number: u32, wire: u32) {
    varint(out, u64::from(number << 3 | wire));
}

fn len_prefixed(out: &mut Vec<u8>, number: u32, bytes: &[u8]) {
    key(out, number, LEN);
    varint(out, bytes.len() as u64);
    out.extend_from_slice(bytes);
}

fn string(out: &mut Vec<u8>, number: u32, text: &str) {
    len_prefixed(out, number, text.as_bytes());
}

fn int(out: &mut Vec<u8>, number: u32, v: u64) {
    key(out, number, VARINT);
    varint(out, v);
}

/// sint32's zigzag: 0, -1, 1, -2... -> 0, 1, 2, 3...
fn zigzag(v: i32) -> u32 {
    ((v << 1) ^ (v >> 31)) as u32
}

/// One record (`layout.width()` slots) as a `softforce.Telemetry` message, appended to `out`;
/// `fields` is `layout.fields()`, in `FIELDS` order, made once by the caller.
pub fn encode_record(fields: &[Field], record: &[f64], out: &mut Vec<u8>) {
    let mut packed = Vec::with_capacity(64);
    for (i, field) in fields.iter().enumerate() {
        let number = i as u32 + 1;
        let slots = &record[field.offset..field.offset + field.len];
        match ProtoType::of(i) {
            ProtoType::Int64 => {
                let v = telemetry::slot_int(slots[0]);
                if v != 0 {
                    int(out, number, v as u64);
                }
            }
            ProtoType::ScaledInt64 { per_unit, .. } => {
                let v = scaled_count(telemetry::slot_int(slots[0]), per_unit);
                if v != 0 {
                    int(out, number, v as u64);
                }
            }
            ProtoType::Double => {
                // -0.0 and NaN are not the default: only the bits of +0.0 are left out
                if slots[0].to_bits() != 0 {
                    key(out, number, FIXED64);
                    out.extend_from_slice(&slots[0].to_le_bytes());
                }
            }
            ProtoType::Fixed { per_unit, .. } => {
                // all NaN (not measured): left out, the reader's NaN
                if slots.iter().all(|x| x.is_nan()) {
                    continue;
                }
                packed.clear();
                for &x in slots {
                    varint(&mut packed, u64::from(zigzag(fixed_count(x, per_unit))));
                }
                len_prefixed(out, number, &packed);
            }
        }
    }
}

/// `google.protobuf.FileDescriptorSet` holding `softforce/telemetry.proto` (proto3, package
/// `softforce`, message `Telemetry`): the schema data of a `protobuf` MCAP channel, which
/// Foxglove and the `mcap` tools decode with.
pub fn descriptor_set() -> Vec<u8> {
    // FieldDescriptorProto: name 1, number 3, label 4 (1 optional, 3 repeated), type 5
    // (1 double, 3 int64, 17 sint32), json_name 10.
    let mut message = Vec::new();
    string(&mut message, 1, MESSAGE);
    for (i, proto) in PROTO_FIELDS.iter().enumerate() {
        let (label, kind) = match proto.ty {
            ProtoType::Int64 | ProtoType::ScaledInt64 { .. } => (1, 3),
            ProtoType::Double => (1, 1),
            ProtoType::Fixed { .. } => (3, 17),
        };
        let mut field = Vec::new();
        string(&mut field, 1, proto.name);
        int(&mut field, 3, i as u64 + 1);
        int(&mut field, 4, label);
        int(&mut field, 5, kind);
        string(&mut field, 10, &json_name(proto.name));
        len_prefixed(&mut message, 2, &field); // DescriptorProto.field = 2
    }
    // FileDescriptorProto: name 1, package 2, message_type 4, syntax 12.
    let mut file = Vec::new();
    string(&mut file, 1, PROTO_FILE);
    string(&mut file, 2, PACKAGE);
    len_prefixed(&mut file, 4, &message);
    string(&mut file, 12, "proto3");
    let mut set = Vec::new();
    len_prefixed(&mut set, 1, &file); // FileDescriptorSet.file = 1
    set
}

/// protoc's json_name: lowerCamelCase of the field name (`force_true_n` -> `forceTrueN`).
fn json_name(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    let mut upper = false;
    for c in name.chars() {
        if c == '_' {
            upper = true;
        } else if upper {
            out.extend(c.to_uppercase());
            upper = false;
        } else {
            out.push(c);
        }
    }
    out
}

fn size_text(size: FieldSize) -> &'static str {
    match size {
        FieldSize::Scalar => "one value",
        FieldSize::PerActuator => "one value per actuator (n)",
        FieldSize::PerAxis => "one value per Cartesian axis (m)",
        FieldSize::Xyz => "three values (about x, y, z)",
    }
}

/// The `.proto` text of the message, with each field's unit and size in its comment: what
/// `crates/sfa_core/proto/telemetry.proto` holds.
pub fn telemetry_proto() -> String {
    let mut out = String::from(
        "// softforce telemetry: one tick of the loop, the `/telemetry` channel of a recording\n\
         // made with encoding \"protobuf\". Generated from sfa_core's telemetry::FIELDS by\n\
         // record::proto::telemetry_proto() (the table PROTO_FIELDS); a test keeps this file\n\
         // equal to it. Field number = place in FIELDS + 1. Log time of each message = the\n\
         // loop's wall-clock origin + t_s.\n\
         //\n\
         // The repeated sint32 fields are fixed-point: the integer is the value in the unit its\n\
         // name ends with (pressure_raw_pa: Pa), rounded to the nearest; softforce reads it back\n\
         // in the record's unit (kPa) and the recording's metadata (softforce.recording,\n\
         // protobuf_fixed_point) holds the counts per record unit. Not measured (NaN, e.g. no\n\
         // reference sensor): the field is left out (empty). A NaN beside finite values is\n\
         // -2147483648 (i32::MIN), +inf 2147483647, -inf -2147483647; finite values saturate\n\
         // at +-2147483646. The int64 fields named in us (lateness_us, compute_us) carry the\n\
         // record's ns fields in whole microseconds, rounded (protobuf_fixed_point: 0.001).\n\n",
    );
    out.push_str("syntax = \"proto3\";\n\n");
    out.push_str(&format!("package {PACKAGE};\n\nmessage {MESSAGE} {{\n"));
    for (i, (spec, proto)) in FIELDS.iter().zip(PROTO_FIELDS.iter()).enumerate() {
        let unit = match proto.scale() {
            Some((unit, _, why)) => format!(
                "integer {unit} (record field {}, unit {}): {why}",
                spec.name, spec.unit
            ),
            None if spec.unit.is_empty() => "no unit".to_string(),
            None => format!("unit {}", spec.unit),
        };
        out.push_str(&format!(
            "  // {}, {}\n  {} {} = {};\n",
            size_text(spec.size),
            unit,
            proto.ty.proto_text(),
            proto.name,
            i + 1
        ));
    }
    out.push_str("}\n");
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::runtime::telemetry::Layout;

    #[test]
    fn the_checked_in_proto_file_is_the_one_the_encoder_follows() {
        // SFA_WRITE_PROTO=1 cargo test -p sfa_core proto: rewrite it after changing FIELDS
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/proto/telemetry.proto");
        if std::env::var_os("SFA_WRITE_PROTO").is_some() {
            std::fs::write(path, telemetry_proto()).unwrap();
        }
        let file = std::fs::read_to_string(path).unwrap();
        assert_eq!(
            file,
            telemetry_proto(),
            "regenerate crates/sfa_core/proto/telemetry.proto from telemetry_proto()"
        );
    }

    #[test]
    fn the_table_follows_fields_in_order_and_kind() {
        assert_eq!(PROTO_FIELDS.len(), FIELDS.len());
        for (spec, proto) in FIELDS.iter().zip(PROTO_FIELDS.iter()) {
            assert_eq!(proto.field, spec.name);
            assert!(proto.ty.fits(spec), "{}: {:?}", spec.name, proto.ty);
            if let ProtoType::Fixed { per_unit, .. } = proto.ty {
                // named with its integer unit, not the record's
                assert!(per_unit >= 1.0 && proto.name != spec.name, "{}", spec.name);
            }
            if proto.scale().is_some() {
                assert_ne!(proto.name, spec.name, "named with its integer unit");
            }
        }
    }

    /// The (field number, payload) of each length-delimited field of a message whose other
    /// fields are varints and fixed64 (what `encode_record` writes).
    fn packed_fields(mut msg: &[u8]) -> Vec<(u8, Vec<u8>)> {
        // a key or an int: a varint, its bytes up to the first below 0x80
        fn take_varint(msg: &mut &[u8]) -> u64 {
            let end = msg.iter().position(|&b| b < 0x80).unwrap();
            let v = msg[..=end]
                .iter()
                .rev()
                .fold(0u64, |v, &b| v << 7 | u64::from(b & 0x7f));
            *msg = &msg[end + 1..];
            v
        }
        let mut out = Vec::new();
        while !msg.is_empty() {
            let key = take_varint(&mut msg);
            let (key, wire) = ((key >> 3) as u8, key & 7);
            match wire {
                0 => {
                    take_varint(&mut msg);
                }
                1 => msg = &msg[8..],
                2 => {
                    let len = usize::from(msg[0]);
                    out.push((key, msg[1..1 + len].to_vec()));
                    msg = &msg[1 + len..];
                }
                _ => panic!("wire type {wire}"),
            }
        }
        out
    }

    #[test]
    fn a_fixed_point_count_rounds_and_keeps_the_non_finite_apart() {
        assert_eq!(fixed_count(101.3254, 1e3), 101_325);
        assert_eq!(fixed_count(-0.0000004, 1e6), 0);
        assert_eq!(fixed_count(-2.5e-6, 1e6), -3); // halves away from zero
        assert_eq!(fixed_count(f64::NAN, 1e3), NAN_COUNT);
        assert_eq!(fixed_count(f64::INFINITY, 1e3), POS_INF_COUNT);
        assert_eq!(fixed_count(f64::NEG_INFINITY, 1e3), NEG_INF_COUNT);
        assert_eq!(fixed_count(1e300, 1e3), FIXED_MAX);
        assert_eq!(fixed_count(-1e300, 1e3), -FIXED_MAX);
        assert_eq!(zigzag(0), 0);
        assert_eq!(zigzag(-1), 1);
        assert_eq!(zigzag(1), 2);
        assert_eq!(zigzag(i32::MIN), u32::MAX);
    }

    #[test]
    fn the_timing_fields_travel_in_whole_microseconds() {
        let layout = Layout::new(1, 1);
        let mut record = vec![0.0; layout.width()];
        record[telemetry::LATENESS_NS] = telemetry::int_slot(37_846);
        record[telemetry::COMPUTE_NS] = telemetry::int_slot(499);
        let mut out = Vec::new();
        encode_record(&layout.fields(), &record, &mut out);
        // lateness_us: field 6, varint 38 (37.846 us rounded); compute_us (field 7): 0.499 us
        // rounds to 0, left out, so pressure_raw_pa (field 8) follows
        assert_eq!(&out[..3], &[0x30, 38, 0x42]);
        assert_eq!(scaled_count(1_500, 1e-3), 2); // halves away from zero
        assert_eq!(scaled_count(-1_500, 1e-3), -2);
        let meta = fixed_point_metadata();
        assert!(meta.contains(r#""lateness_ns":0.001"#), "{meta}");
    }

    #[test]
    fn a_record_encodes_its_fields_by_number_and_type() {
        let layout = Layout::new(2, 1);
        let mut record = vec![0.0; layout.width()];
        record[telemetry::T_S] = 0.25;
        record[telemetry::TICK] = telemetry::int_slot(300);
        record[layout.pressure_kpa()] = 1.5;
        record[layout.pressure_kpa() + 1] = -0.001;
        let mut out = Vec::new();
        encode_record(&layout.fields(), &record, &mut out);
        // t_s: field 1, fixed64
        assert_eq!(&out[..9], &[0x09, 0, 0, 0, 0, 0, 0, 0xd0, 0x3f]);
        // tick: field 2, varint 300; mode, flags, fault, ns (0) left out
        assert_eq!(&out[9..12], &[0x10, 0xac, 0x02]);
        // pressure_raw_pa: field 8, packed 2 zeros
        assert_eq!(&out[12..16], &[0x42, 2, 0, 0]);
        // pressure_pa: field 9, [1500 Pa, -1 Pa] zigzag: 3000 = 0xb8 0x17, 1
        assert_eq!(&out[16..21], &[0x4a, 3, 0xb8, 0x17, 1]);
    }

    #[test]
    fn a_field_all_nan_is_left_out_and_a_lone_nan_is_its_count() {
        let layout = Layout::new(2, 1);
        let fields = layout.fields();
        let number = |name: &str| fields.iter().position(|f| f.name == name).unwrap() as u8 + 1;
        let offset = |name: &str| fields.iter().find(|f| f.name == name).unwrap().offset;
        let mut record = vec![0.0; layout.width()];
        record[offset("force_true_n")] = f64::NAN;
        record[offset("extension_true_mm")] = f64::NAN;
        let mut out = Vec::new();
        encode_record(&fields, &record, &mut out);
        let packed = packed_fields(&out);
        let payload = |name: &str| {
            let n = number(name);
            packed.iter().find(|(k, _)| *k == n).map(|(_, p)| p.clone())
        };
        assert_eq!(payload("force_true_n"), None);
        // extension_true_um: [NaN, 0] -> [zigzag(i32::MIN) = u32::MAX (5 bytes), 0]
        let mut nan_then_zero = vec![0xff; 4];
        nan_then_zero.extend([0x0f, 0]);
        assert_eq!(payload("extension_true_mm"), Some(nan_then_zero));
        assert_eq!(payload("volume_ml"), Some(vec![0, 0]));
    }

    #[test]
    fn json_names_are_lower_camel_case() {
        assert_eq!(json_name("force_true_n"), "forceTrueN");
        assert_eq!(json_name("t_s"), "tS");
    }
}
