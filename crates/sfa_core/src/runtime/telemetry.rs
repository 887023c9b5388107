//! The telemetry record: one per tick, a flat row of f64 so it crosses the SPSC ring as a
//! plain slice. Python turns rows into a numpy structured array using `fields()`.

/// Bits of the `flags` field.
pub mod flags {
    /// No new sample arrived for this tick; the previous one was used.
    pub const STALE: u32 = 1 << 0;
    /// The flow command hit the flow limit (or a volume guard) on some channel.
    pub const SATURATED: u32 = 1 << 1;
    /// A pump is at the configured volume limit; flow further out was refused.
    pub const VOLUME_GUARD: u32 = 1 << 2;
    /// A fault is latched; the command is zero flow.
    pub const FAULT: u32 = 1 << 3;
    /// The device reported status or fault bits (see plant::device_flags).
    pub const DEVICE: u32 = 1 << 4;
    /// This tick started after its deadline had passed by a whole period (real-time clock).
    pub const OVERRUN: u32 = 1 << 5;
}

/// How a field is stored and how Python should type it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldKind {
    Float,
    Int,
}

/// One field of the record: name (with unit), offset and length in f64 slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Field {
    pub name: &'static str,
    pub offset: usize,
    pub len: usize,
    pub kind: FieldKind,
}

/// Offsets of every field for n actuators and m axes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub n: usize,
    pub m: usize,
}

// Scalar slots, in order.
pub const T_S: usize = 0;
pub const TICK: usize = 1;
pub const MODE: usize = 2;
pub const FLAGS: usize = 3;
pub const FAULT: usize = 4;
pub const LATENESS_NS: usize = 5;
pub const COMPUTE_NS: usize = 6;
const SCALARS: usize = 7;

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

    /// One scalar field (e.g. `TICK`) of every record in `flat` (records back to back, as
    /// `LoopHandle::take_telemetry` returns them).
    pub fn column(&self, flat: &[f64], slot: usize) -> Vec<f64> {
        flat.chunks_exact(self.width()).map(|r| r[slot]).collect()
    }

    /// Record width in f64 slots.
    pub fn width(&self) -> usize {
        SCALARS + 7 * self.n + 3 * self.m
    }

    pub fn fields(&self) -> Vec<Field> {
        use FieldKind::{Float, Int};
        let scalar = |name, offset, kind| Field {
            name,
            offset,
            len: 1,
            kind,
        };
        let (n, m) = (self.n, self.m);
        let vector = |name, offset, len| Field {
            name,
            offset,
            len,
            kind: Float,
        };
        vec![
            scalar("t_s", T_S, Float),
            scalar("tick", TICK, Int),
            scalar("mode", MODE, Int),
            scalar("flags", FLAGS, Int),
            scalar("fault", FAULT, Int),
            scalar("lateness_ns", LATENESS_NS, Int),
            scalar("compute_ns", COMPUTE_NS, Int),
            vector("pressure_raw_kpa", self.pressure_raw_kpa(), n),
            vector("pressure_kpa", self.pressure_kpa(), n),
            vector("volume_ml", self.volume_ml(), n),
            vector("flow_ml_s", self.flow_ml_s(), n),
            vector("force_act_n", self.force_act_n(), n),
            vector("flow_cmd_ml_s", self.flow_cmd_ml_s(), n),
            vector("force_n", self.force_n(), m),
            vector("force_setpoint_n", self.force_setpoint_n(), m),
            vector("force_true_n", self.force_true_n(), m),
            vector("extension_true_mm", self.extension_true_mm(), n),
        ]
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
}
