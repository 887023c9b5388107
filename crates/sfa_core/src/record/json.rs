//! The recording's messages as JSON, and a JSON Schema per channel. The telemetry schema is
//! built from `telemetry::FIELDS` (names, kinds, units): no field list is written here.

use std::fmt::Write;

use crate::environment::{SimCommand, TransducerFault};
use crate::runtime::telemetry::{self, Field, FieldKind, FieldSize, Layout, FIELDS};
use crate::runtime::{Command, Queued, QueuedCommand};
use crate::{Fault, Mode};

fn size_text(size: FieldSize) -> &'static str {
    match size {
        FieldSize::Scalar => "one value",
        FieldSize::PerActuator => "one value per actuator",
        FieldSize::PerAxis => "one value per Cartesian axis",
        FieldSize::Xyz => "three values (about x, y, z)",
    }
}

/// The JSON Schema of a telemetry record for `layout`: one property per field of `FIELDS`,
/// each with its unit (`unit`, and in the description).
pub fn telemetry_schema(layout: &Layout) -> String {
    let names: Vec<&str> = FIELDS.iter().map(|f| f.name).collect();
    fields_schema(
        layout,
        "softforce.Telemetry",
        "One tick of the softforce loop",
        &names,
    )
}

/// The JSON Schema of an object holding the fields `names` of a record (any of `FIELDS`, in
/// record order), each with its type, length and unit from `FIELDS`: the recording's
/// `/telemetry` is all of them, a live view's topics are subsets.
pub fn fields_schema(layout: &Layout, title: &str, description: &str, names: &[&str]) -> String {
    let mut properties = String::new();
    let chosen = FIELDS
        .iter()
        .zip(layout.fields())
        .filter(|(spec, _)| names.contains(&spec.name));
    for (spec, field) in chosen {
        let scalar_type = match spec.kind {
            FieldKind::Int => r#""integer""#,
            FieldKind::Float => r#"["number", "null"]"#,
        };
        let unit_text = if spec.unit.is_empty() {
            "no unit".to_string()
        } else {
            format!("unit {}", spec.unit)
        };
        let description = format!("{}, {}", size_text(spec.size), unit_text);
        if !properties.is_empty() {
            properties.push(',');
        }
        if field.scalar {
            let _ = write!(
                properties,
                r#""{}":{{"type":{},"unit":"{}","description":"{}"}}"#,
                spec.name, scalar_type, spec.unit, description
            );
        } else {
            let _ = write!(
                properties,
                r#""{}":{{"type":"array","items":{{"type":{}}},"minItems":{},"maxItems":{},"unit":"{}","description":"{}"}}"#,
                spec.name, scalar_type, field.len, field.len, spec.unit, description
            );
        }
    }
    let required: Vec<String> = FIELDS
        .iter()
        .filter(|f| names.contains(&f.name))
        .map(|f| format!("\"{}\"", f.name))
        .collect();
    format!(
        r#"{{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"{}","description":"{} (n = {}, m = {})","type":"object","properties":{{{}}},"required":[{}]}}"#,
        title,
        description,
        layout.n,
        layout.m,
        properties,
        required.join(",")
    )
}

/// The schema of a mode or fault change: the tick and time it was first seen, its code and name.
pub fn change_schema(title: &str) -> String {
    format!(
        r#"{{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"{title}","type":"object","properties":{{"tick":{{"type":"integer"}},"t_s":{{"type":"number","unit":"s","description":"unit s"}},"code":{{"type":"integer"}},"name":{{"type":["string","null"]}}}},"required":["tick","t_s","code","name"]}}"#
    )
}

/// The schema of a queued command.
pub fn command_schema() -> String {
    let numbers = r#"{"type":"array","items":{"type":"number"}}"#;
    format!(
        r#"{{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"softforce.Command","description":"A command as queued: tick = ticks done then (it applies at that tick or soon after)","type":"object","properties":{{"tick":{{"type":"integer"}},"t_s":{{"type":"number","unit":"s","description":"unit s"}},"command":{{"type":"string"}},"kind":{{"type":"string"}},"values":{numbers},"unit":{{"type":"string"}},"g_p":{numbers},"g_i":{numbers},"g_d":{numbers}}},"required":["tick","t_s","command"]}}"#
    )
}

/// A transducer fault's values as recorded: channel, then kPa and duration_s where it has them.
fn transducer_record(channel: usize, fault: &TransducerFault) -> [f64; 3] {
    let ch = channel as f64;
    match *fault {
        TransducerFault::Healthy => [ch, 0.0, 0.0],
        TransducerFault::StuckAt { kpa } => [ch, kpa, 0.0],
        TransducerFault::Offset { kpa, duration_s } => [ch, kpa, duration_s],
    }
}

/// Write `x` as a JSON number. Numbers are written with Rust's shortest round-trip form (`{:?}`),
/// so a reader gets every f64 back bit for bit. JSON has no NaN or infinity: a non-finite value is
/// written as `null` (a reader turns it into NaN; the telemetry's non-finite values are the NaN of
/// a missing reference sensor).
fn number(out: &mut String, x: f64) {
    if x.is_finite() {
        let _ = write!(out, "{x:?}");
    } else {
        out.push_str("null");
    }
}

fn numbers(out: &mut String, xs: &[f64]) {
    out.push('[');
    for (i, &x) in xs.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        number(out, x);
    }
    out.push(']');
}

/// One record (`layout.width()` slots) as a JSON object, appended to `out`; `fields` is
/// `layout.fields()`, made once by the caller.
pub fn encode_record(fields: &[Field], record: &[f64], out: &mut String) {
    out.push('{');
    for (i, field) in fields.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        let _ = write!(out, "\"{}\":", field.name);
        let slots = &record[field.offset..field.offset + field.len];
        match (field.kind, field.scalar) {
            (FieldKind::Int, true) => {
                let _ = write!(out, "{}", telemetry::slot_int(slots[0]));
            }
            (FieldKind::Int, false) => {
                out.push('[');
                for (j, &s) in slots.iter().enumerate() {
                    if j > 0 {
                        out.push(',');
                    }
                    let _ = write!(out, "{}", telemetry::slot_int(s));
                }
                out.push(']');
            }
            (FieldKind::Float, true) => number(out, slots[0]),
            (FieldKind::Float, false) => numbers(out, slots),
        }
    }
    out.push('}');
}

/// A mode change (`code` of `Mode::NAMES`) as JSON.
pub fn encode_mode(tick: u64, t_s: f64, code: i64, out: &mut String) {
    let name = u8::try_from(code).ok().and_then(Mode::name_of);
    encode_change(tick, t_s, code, name, out);
}

/// A fault change (0: cleared) as JSON.
pub fn encode_fault(tick: u64, t_s: f64, code: i64, out: &mut String) {
    let name = u8::try_from(code)
        .ok()
        .and_then(Fault::from_code)
        .map(|f| f.name());
    encode_change(tick, t_s, code, name, out);
}

fn encode_change(tick: u64, t_s: f64, code: i64, name: Option<&str>, out: &mut String) {
    let _ = write!(out, r#"{{"tick":{tick},"t_s":"#);
    number(out, t_s);
    let _ = write!(out, r#","code":{code},"name":"#);
    match name {
        Some(name) => {
            let _ = write!(out, "\"{name}\"");
        }
        None => out.push_str("null"),
    }
    out.push('}');
}

/// A queued command as JSON: its name as the Python API spells it, and its values (n per
/// actuator or m per axis, the fixed arrays cut to size).
pub fn encode_command(queued: &QueuedCommand, n: usize, m: usize, out: &mut String) {
    let _ = write!(out, r#"{{"tick":{},"t_s":"#, queued.tick);
    number(out, queued.t_s);
    match &queued.command {
        Queued::Command(command) => loop_command(command, n, m, out),
        Queued::Sim(sim) => sim_command(sim, out),
    }
    out.push('}');
}

/// The fields of a loop command after its tick and time.
fn loop_command(command: &Command, n: usize, m: usize, out: &mut String) {
    let values = |name: &str, unit: &str, xs: &[f64], out: &mut String| {
        let _ = write!(out, r#","command":"{name}","unit":"{unit}","values":"#);
        numbers(out, xs);
    };
    match *command {
        Command::SetMode(Mode::Idle) => out.push_str(r#","command":"idle""#),
        Command::SetMode(Mode::VolumeHold { volume_ml }) => {
            values("set_volume", "ml", &volume_ml[..n], out)
        }
        Command::SetMode(Mode::Force { force_n }) => values("set_force", "N", &force_n[..m], out),
        Command::SetMode(Mode::Flow { flow_ml_s }) => {
            values("set_flow", "ml/s", &flow_ml_s[..n], out)
        }
        Command::HoldCurrent => out.push_str(r#","command":"hold""#),
        Command::SetGains { g_p, g_i, g_d } => {
            out.push_str(r#","command":"set_gains","g_p":"#);
            numbers(out, &g_p[..n]);
            out.push_str(r#","g_i":"#);
            numbers(out, &g_i[..n]);
            out.push_str(r#","g_d":"#);
            numbers(out, &g_d[..n]);
        }
        Command::SetContact(true) => out.push_str(r#","command":"in_contact""#),
        Command::SetContact(false) => out.push_str(r#","command":"free_space""#),
        Command::ClearFault => out.push_str(r#","command":"clear_fault""#),
        Command::Play { id } => {
            let _ = write!(out, r#","command":"play","values":[{id}]"#);
        }
        Command::Shutdown => out.push_str(r#","command":"stop""#),
        #[cfg(feature = "test-hooks")]
        Command::InjectPanic => out.push_str(r#","command":"_inject_panic""#),
        #[cfg(feature = "test-hooks")]
        Command::InjectStall { periods } => {
            let _ = write!(out, r#","command":"_inject_stall","values":[{periods}]"#);
        }
    }
}

/// The fields of a change to a simulated robot's environment: "command":"sim", its kind as
/// Python names it, the unit and the values.
fn sim_command(sim: &SimCommand, out: &mut String) {
    let transducer_values: [f64; 3];
    let (kind, unit, xs): (&str, &str, &[f64]) = match sim {
        SimCommand::Free => ("free", "", &[]),
        SimCommand::Clamp => ("clamp", "", &[]),
        SimCommand::Load { force_n } => ("load", "N", force_n),
        SimCommand::Displace { offset_mm } => ("displace", "mm", offset_mm),
        SimCommand::AirVolume { ml } => ("air", "ml", std::slice::from_ref(ml)),
        SimCommand::Transducer { channel, fault } => {
            transducer_values = transducer_record(*channel, fault);
            let (kind, len) = match fault {
                TransducerFault::Healthy => ("sensor_healthy", 1),
                TransducerFault::StuckAt { .. } => ("sensor_stuck", 2),
                TransducerFault::Offset { .. } => ("sensor_offset", 3),
            };
            (kind, "channel, kPa, s", &transducer_values[..len])
        }
    };
    let _ = write!(
        out,
        r#","command":"sim","kind":"{kind}","unit":"{unit}","values":"#
    );
    numbers(out, xs);
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_round_trip_and_non_finite_is_null() {
        let mut out = String::new();
        numbers(
            &mut out,
            &[0.1 + 0.2, 1e-300, -3.0, f64::NAN, f64::INFINITY, 1e21],
        );
        assert_eq!(out, "[0.30000000000000004,1e-300,-3.0,null,null,1e21]");
        for text in out.trim_matches(['[', ']']).split(',').take(3) {
            let x: f64 = text.parse().unwrap();
            assert_eq!(format!("{x:?}"), text);
        }
    }

    #[test]
    fn a_record_names_every_field_once() {
        let layout = Layout::new(3, 3);
        let record = vec![0.5; layout.width()];
        let mut out = String::new();
        encode_record(&layout.fields(), &record, &mut out);
        for spec in FIELDS {
            assert_eq!(
                out.matches(&format!("\"{}\":", spec.name)).count(),
                1,
                "{out}"
            );
        }
        let schema = telemetry_schema(&layout);
        assert!(
            schema.contains(r#""pressure_kpa":{"type":"array""#),
            "{schema}"
        );
        assert!(schema.contains(r#""unit":"kPa""#), "{schema}");
    }
}
