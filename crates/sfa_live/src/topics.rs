//! The live view's topics: which fields of the record each carries, and their JSON and JSON
//! Schemas, built by `sfa_core::record::json` from the one field table (`telemetry::FIELDS`):
//! no field, type or unit is written here.

use sfa_core::record::json;
use sfa_core::runtime::telemetry::{self, Field, Layout};

/// A topic that carries some fields of every record it publishes.
///
/// Every message carries the loop's `tick` and `t_s`, so a reader matches it to the
/// `telemetry()` record of the same tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RecordTopic {
    pub topic: &'static str,
    pub schema_name: &'static str,
    pub description: &'static str,
    /// Fields of `telemetry::FIELDS`, in record order.
    pub fields: &'static [&'static str],
}

/// `/force`: the estimate, the demand and the simulator's true force per Cartesian axis.
pub const FORCE: RecordTopic = RecordTopic {
    topic: "/force",
    schema_name: "softforce.LiveForce",
    description: "Force per Cartesian axis: estimate, demand (setpoint) and true (simulator)",
    fields: &["t_s", "tick", "force_n", "force_setpoint_n", "force_true_n"],
};

/// `/actuators`: per actuator, filtered pressure, pumped volume, flow and the flow commanded.
pub const ACTUATORS: RecordTopic = RecordTopic {
    topic: "/actuators",
    schema_name: "softforce.LiveActuators",
    description: "Per actuator: filtered pressure, volume, measured and commanded flow",
    fields: &[
        "t_s",
        "tick",
        "pressure_kpa",
        "volume_ml",
        "flow_ml_s",
        "flow_cmd_ml_s",
    ],
};

/// The topics published on every new record.
pub const RECORD_TOPICS: [RecordTopic; 2] = [FORCE, ACTUATORS];

/// `/mode` and `/fault`: published when the published record's mode or fault differs from
/// the last one published (and once at the start), with the tick it was first seen at.
pub const MODE: &str = "/mode";
pub const FAULT: &str = "/fault";

impl RecordTopic {
    /// The JSON Schema of this topic's messages for `layout`.
    pub fn schema(&self, layout: &Layout) -> String {
        json::fields_schema(layout, self.schema_name, self.description, self.fields)
    }

    /// This topic's fields placed for `layout` (what `encode` takes).
    pub fn placed(&self, layout: &Layout) -> Vec<Field> {
        layout
            .fields()
            .into_iter()
            .filter(|f| self.fields.contains(&f.name))
            .collect()
    }
}

/// One record's message for a topic whose `placed` fields are `fields`, appended to `out`.
pub fn encode(fields: &[Field], record: &[f64], out: &mut String) {
    json::encode_record(fields, record, out);
}

/// The mode and fault schemas (the recording's: tick, t_s, code, name).
pub fn change_schema(title: &str) -> String {
    json::change_schema(title)
}

/// The record's tick, mode and fault.
pub fn tick_mode_fault(record: &[f64]) -> (u64, i64, i64) {
    (
        telemetry::slot_int(record[telemetry::TICK]) as u64,
        telemetry::slot_int(record[telemetry::MODE]),
        telemetry::slot_int(record[telemetry::FAULT]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use sfa_core::runtime::telemetry::FIELDS;

    #[test]
    fn every_topic_field_is_a_telemetry_field_and_in_its_schema() {
        let layout = Layout::new(3, 3);
        for topic in RECORD_TOPICS {
            let schema = topic.schema(&layout);
            for name in topic.fields {
                assert!(FIELDS.iter().any(|f| f.name == *name), "{name}");
                assert!(schema.contains(&format!("\"{name}\":{{")), "{schema}");
            }
            assert_eq!(topic.placed(&layout).len(), topic.fields.len());
            let record = vec![0.25; layout.width()];
            let mut out = String::new();
            encode(&topic.placed(&layout), &record, &mut out);
            for name in topic.fields {
                assert_eq!(out.matches(&format!("\"{name}\":")).count(), 1, "{out}");
            }
        }
    }
}
