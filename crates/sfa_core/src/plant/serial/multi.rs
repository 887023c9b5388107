//! `MultiSerialPlant`: one plant over several pump boards, each a `SerialPlant` on its own
//! port with its own I/O thread, watchdog and link supervision.

use std::sync::Arc;

use super::plant::SerialPlant;
use crate::control::{ControllerConfig, Fault};
use crate::error::{ConfigError, CoreError};
use crate::plant::{LinkControl, LinkStats, Plant, Sample, MAX_CHANNELS};

/// Several pump boards as one plant.
///
/// Channels map to boards in order: board 0 has the plant's first channels, board 1 the next,
/// and so on (two 3-channel boards make a 6-actuator robot: channels 0..3 and 3..6).
///
/// Invariants:
/// - per-board supervision: the merged sample's `host_time_ns` is the **oldest** board's, so
///   the loop's link-age check latches `link_lost` when any one board falls silent; its
///   `link_fault` is the first board's (in board order) that has one. Either way the loop
///   latches a fault and commands zero flow to every channel: any board's fault stops all;
/// - a merged sample is `fresh` when every board has delivered a new sample since the last
///   fresh merged one (tracked per board), and its `time_s` is the oldest board's newest
///   sample on the host clock (s): it advances exactly when every board has moved on;
/// - `read`, `write`, `link_fault` and `safe_stop` allocate nothing and never block: each is
///   the board's own, over a fixed array of boards built at `open`.
pub struct MultiSerialPlant {
    boards: Vec<SerialPlant>,
    /// First plant channel of each board.
    offsets: Vec<usize>,
    channels: usize,
    /// Per board: a new sample arrived since the last fresh merged sample.
    pending: Vec<bool>,
    /// Per board: its newest sample (kept between reads).
    latest: Vec<Sample>,
    link: Arc<MultiLink>,
}

impl MultiSerialPlant {
    /// Several open boards, in channel order (at least one; 12 channels in all at most).
    pub fn new(boards: Vec<SerialPlant>) -> Result<Self, CoreError> {
        if boards.is_empty() {
            return Err(ConfigError::new("ports", "needs at least one board").into());
        }
        let mut offsets = Vec::with_capacity(boards.len());
        let mut channels = 0;
        for b in &boards {
            offsets.push(channels);
            channels += b.channels();
        }
        if channels > MAX_CHANNELS {
            return Err(ConfigError::new(
                "channels",
                format!("the boards have {channels} channels in all; at most {MAX_CHANNELS}"),
            )
            .into());
        }
        check_distinct_serials(&boards)?;
        let links = boards.iter().filter_map(|b| b.link()).collect::<Vec<_>>();
        let name = boards
            .iter()
            .map(|b| b.port_name().to_string())
            .collect::<Vec<_>>()
            .join(" + ");
        let n = boards.len();
        Ok(Self {
            boards,
            offsets,
            channels,
            pending: vec![false; n],
            // filled by the first read: each board's slot holds its handshake sample
            latest: vec![Sample::default(); n],
            link: Arc::new(MultiLink { name, links }),
        })
    }

    pub fn boards(&self) -> &[SerialPlant] {
        &self.boards
    }

    /// The plant channels of board `i` (a range into the plant's channels).
    pub fn board_channels(&self, i: usize) -> std::ops::Range<usize> {
        self.offsets[i]..self.offsets[i] + self.boards[i].channels()
    }
}

impl Plant for MultiSerialPlant {
    fn channels(&self) -> usize {
        self.channels
    }

    /// No reference force sensor on real hardware.
    fn axes(&self) -> usize {
        0
    }

    /// Host-clocked boards may each wait for a late answer, but against one deadline: the
    /// waits of all boards together are at most one board's bound (a quarter period).
    fn read(&mut self, out: &mut Sample) {
        let wait_ns = self.boards.iter().map(|b| b.answer_wait_ns()).min();
        let deadline_ns = crate::runtime::sched::now_ns() + wait_ns.unwrap_or(0);
        for (i, board) in self.boards.iter_mut().enumerate() {
            let mut s = Sample::default();
            board.read_until(&mut s, deadline_ns);
            self.pending[i] |= s.fresh;
            self.latest[i] = s;
        }
        let fresh = self.pending.iter().all(|&p| p);
        if fresh {
            self.pending.iter_mut().for_each(|p| *p = false);
        }
        let mut merged = Sample {
            fresh,
            ..Sample::default()
        };
        let mut oldest_ns: Option<u64> = None;
        for (i, s) in self.latest.iter().enumerate() {
            let range = self.offsets[i]..self.offsets[i] + self.boards[i].channels();
            let k = range.len();
            merged.pressure_kpa[range.clone()].copy_from_slice(&s.pressure_kpa[..k]);
            merged.volume_ml[range.clone()].copy_from_slice(&s.volume_ml[..k]);
            merged.flow_ml_s[range].copy_from_slice(&s.flow_ml_s[..k]);
            merged.device_flags |= s.device_flags;
            if let Some(t) = s.host_time_ns {
                oldest_ns = Some(oldest_ns.map_or(t, |o| o.min(t)));
            }
        }
        // Every board's sample has a host time (a SerialPlant maps each one); the oldest is
        // what the loop judges, and its seconds are the merged sample's clock.
        merged.host_time_ns = oldest_ns;
        merged.time_s = oldest_ns.map_or(0.0, |t| t as f64 * 1e-9);
        *out = merged;
    }

    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
        for (i, board) in self.boards.iter_mut().enumerate() {
            let start = self.offsets[i];
            let end = (start + board.channels()).min(flow_cmd_ml_s.len());
            board.write(&flow_cmd_ml_s[start.min(end)..end], period_s);
        }
    }

    fn safe_stop(&mut self) {
        self.boards.iter_mut().for_each(|b| b.safe_stop());
    }

    /// The sums of the boards' frame counters and the worst board's round trip.
    fn link_stats(&self) -> Option<LinkStats> {
        let mut total = LinkStats::default();
        let (mut median, mut p99) = (f64::NAN, f64::NAN);
        for s in self.boards.iter().filter_map(|b| b.link_stats()) {
            total.frames_ok += s.frames_ok;
            total.frames_bad += s.frames_bad;
            median = median.max(s.rtt_median_us); // f64::max ignores a NaN side
            p99 = p99.max(s.rtt_p99_us);
        }
        total.rtt_median_us = median;
        total.rtt_p99_us = p99;
        Some(total)
    }

    fn link_fault(&self) -> Option<Fault> {
        self.boards.iter().find_map(|b| b.link_fault())
    }

    fn link_timeout_periods(&self) -> Option<u32> {
        self.boards
            .iter()
            .filter_map(|b| b.link_timeout_periods())
            .min()
    }

    fn link(&self) -> Option<Arc<dyn LinkControl>> {
        Some(self.link.clone())
    }

    /// Each board's HELLO limits against the config, the config's n against all the boards'
    /// channels together.
    fn check_config(&self, cfg: &ControllerConfig) -> Result<(), ConfigError> {
        if cfg.n() != self.channels {
            return Err(ConfigError::new(
                "k_v",
                format!(
                    "is {n} x {n} (n = {n} actuators) but the boards have {} channels in all \
                     ({})",
                    self.channels,
                    self.link.name,
                    n = cfg.n()
                ),
            ));
        }
        for b in &self.boards {
            let hello = sfa_proto::HelloReply {
                channels: self.channels as u8,
                ..*b.hello()
            };
            super::check_config_against_device(cfg, &hello, b.port_name())?;
            super::check_link_timeout(
                b.link_timeout_periods,
                cfg.law.rate_hz,
                "the loop's rate_hz",
            )?;
        }
        Ok(())
    }
}

/// Each board's channels are bound to its serial number at open (every board's reconnect
/// requires its own serial), so two boards whose ports swapped on a re-plug are refused, each
/// naming both serials, rather than remapped: the channel order is the robot's plumbing, and a
/// silent remap would hide a re-plug nobody checked. That needs the serials to differ: two
/// boards with the same serial (the same board opened twice, or emulators left at the default)
/// are refused at open. Version-2 boards have none and cannot be told apart.
fn check_distinct_serials(boards: &[SerialPlant]) -> Result<(), ConfigError> {
    for (i, a) in boards.iter().enumerate() {
        for b in &boards[..i] {
            if let (Some(sa), Some(sb)) = (a.serial_number(), b.serial_number()) {
                if sa == sb {
                    return Err(ConfigError::new(
                        "ports",
                        format!(
                            "{} and {} answered with the same serial number {}: the same \
                             board twice, or two boards a swap could not be told apart on",
                            b.port_name(),
                            a.port_name(),
                            super::serial_hex(&sa)
                        ),
                    ));
                }
            }
        }
    }
    Ok(())
}

/// Every board's link at once, for other threads.
pub struct MultiLink {
    name: String,
    links: Vec<Arc<dyn LinkControl>>,
}

impl LinkControl for MultiLink {
    fn port_name(&self) -> &str {
        &self.name
    }

    /// Every board's e-stop (atomic stores and unparks: never blocks).
    fn estop(&self) {
        self.links.iter().for_each(|l| l.estop());
    }

    fn estopped(&self) -> bool {
        self.links.iter().any(|l| l.estopped())
    }

    /// The sum of the boards' counts: each only grows, so the sum moves iff any board's does.
    fn estop_generation(&self) -> u64 {
        self.links.iter().map(|l| l.estop_generation()).sum()
    }

    /// Release every board, then check the sum: an `estop()` on any board since `generation`
    /// e-stops them all again (each board's own release already kept its own).
    fn release_estop(&self, generation: u64) -> bool {
        let generations: Vec<u64> = self.links.iter().map(|l| l.estop_generation()).collect();
        let mut all = true;
        for (l, g) in self.links.iter().zip(generations) {
            all &= l.release_estop(g);
        }
        if !all || self.estop_generation() != generation {
            self.estop();
            return false;
        }
        true
    }

    /// Reconnect every board, in order; the first failure is returned (it names its port) and
    /// its fault stays latched, so the loop's fault stays too.
    fn reconnect(&self) -> Result<(), CoreError> {
        let mut first_err = None;
        for l in &self.links {
            if let Err(e) = l.reconnect() {
                first_err.get_or_insert(e);
            }
        }
        first_err.map_or(Ok(()), Err)
    }

    /// The first untrusted board's reason (each names its port).
    fn volumes_untrusted(&self) -> Option<String> {
        self.links.iter().find_map(|l| l.volumes_untrusted())
    }

    /// ZERO every board in order; the first failure is returned (that board stays untrusted,
    /// and so does the plant).
    fn zero_volumes(&self) -> Result<(), CoreError> {
        let mut first_err = None;
        for l in &self.links {
            if let Err(e) = l.zero_volumes() {
                first_err.get_or_insert(e);
            }
        }
        first_err.map_or(Ok(()), Err)
    }

    fn set_io_priority(&self, priority: i32) -> Result<(), String> {
        let errors = self
            .links
            .iter()
            .filter_map(|l| l.set_io_priority(priority).err())
            .collect::<Vec<_>>();
        if errors.is_empty() {
            Ok(())
        } else {
            Err(errors.join("; "))
        }
    }
}
