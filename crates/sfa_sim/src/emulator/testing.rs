//! Test rigs shared by this crate's tests and the serial-link tests (`tests/serial_link.rs`):
//! a linear test plant with a probe, a raw protocol host, polling waits. Not used by the product.

use std::io;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serialport::SerialPort;
use sfa_core::environment::{SimCommand, SimRobot};
use sfa_core::plant::{Plant, Sample, MAX_CHANNELS};
use sfa_proto::{Frame, FrameDecoder, Message, SampleFrame, MAX_WIRE_LEN};

use super::*;
use serialport::TTYPort;

/// Pty tests take this lock so their real-time bounds are not skewed by each other.
pub static PTY_LOCK: Mutex<()> = Mutex::new(());

pub fn pty_lock() -> std::sync::MutexGuard<'static, ()> {
    PTY_LOCK.lock().unwrap_or_else(|e| e.into_inner())
}

/// Stiffness of the test plant (kPa/ml), close to the paper's K_V diagonal.
pub const K_KPA_PER_ML: f64 = 44.0;
/// Volume the test plant starts at (ml).
pub const V0_ML: f64 = 1.0;

/// What the test plant was last told and where it is, readable from the test thread.
#[derive(Debug, Default)]
pub struct Probe {
    flow_bits: [AtomicU64; MAX_CHANNELS],
    volume_bits: [AtomicU64; MAX_CHANNELS],
    pub writes: AtomicU64,
}

impl Probe {
    pub fn flow_ml_s(&self, i: usize) -> f64 {
        f64::from_bits(self.flow_bits[i].load(Ordering::Acquire))
    }
    pub fn volume_ml(&self, i: usize) -> f64 {
        f64::from_bits(self.volume_bits[i].load(Ordering::Acquire))
    }
}

/// pressure = 44 kPa/ml * volume; pumps integrate flow exactly.
pub struct TestPlant {
    channels: usize,
    volume_ml: [f64; MAX_CHANNELS],
    probe: Arc<Probe>,
}

pub fn test_plant(channels: usize) -> (Box<dyn SimRobot>, Arc<Probe>) {
    let probe = Arc::new(Probe::default());
    for i in 0..MAX_CHANNELS {
        probe.volume_bits[i].store(V0_ML.to_bits(), Ordering::Release);
    }
    let plant = TestPlant {
        channels,
        volume_ml: [V0_ML; MAX_CHANNELS],
        probe: Arc::clone(&probe),
    };
    (Box::new(plant), probe)
}

/// The test plant has no environment: it takes no change.
impl SimRobot for TestPlant {
    fn sim_command(&mut self, _command: &SimCommand) -> bool {
        false
    }
}

impl Plant for TestPlant {
    fn channels(&self) -> usize {
        self.channels
    }
    fn axes(&self) -> usize {
        0
    }
    fn read(&mut self, out: &mut Sample) {
        for i in 0..self.channels {
            out.volume_ml[i] = self.volume_ml[i];
            out.pressure_kpa[i] = K_KPA_PER_ML * self.volume_ml[i];
        }
        out.fresh = true;
    }
    fn write(&mut self, flow_cmd_ml_s: &[f64], period_s: f64) {
        for (i, &q) in flow_cmd_ml_s.iter().enumerate().take(self.channels) {
            self.volume_ml[i] += q * period_s;
            self.probe.flow_bits[i].store(q.to_bits(), Ordering::Release);
            self.probe.volume_bits[i].store(self.volume_ml[i].to_bits(), Ordering::Release);
        }
        self.probe.writes.fetch_add(1, Ordering::Release);
    }
}

/// Poll `cond` every millisecond until it holds (returns the time it took) or `limit`
/// passes (None).
pub fn wait_until(limit: Duration, mut cond: impl FnMut() -> bool) -> Option<Duration> {
    let t0 = Instant::now();
    loop {
        if cond() {
            return Some(t0.elapsed());
        }
        if t0.elapsed() > limit {
            return None;
        }
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// A fresh pseudo-terminal pair (panics if the system has none: the tests need one).
pub fn pty() -> Pty {
    Pty::open().expect("pseudo-terminal pair")
}

/// Serve `plant` on `port` on its own thread (panics on an invalid configuration).
pub fn start_emulator(
    plant: Box<dyn SimRobot>,
    options: EmulatorOptions,
    port: TTYPort,
) -> RunningEmulator {
    let emulator = Emulator::new(plant, options).expect("valid emulator");
    RunningEmulator::spawn(emulator, Box::new(port), None).expect("spawn emulator")
}

/// Stop a test emulator, check that serving ended without an error, and give it back.
pub fn stop_emulator(emu: &mut RunningEmulator) -> Emulator {
    let (emulator, served) = emu.stop().expect("the emulator was serving");
    served.expect("serve");
    emulator
}

/// A host written directly against the protocol module, as a third-party client would be.
pub struct RawHost {
    pub port: Box<dyn SerialPort>,
    decoder: FrameDecoder,
    seq: u8,
}

impl RawHost {
    pub fn open(path: &str) -> Self {
        let port = serialport::new(path, 115_200)
            .timeout(Duration::from_millis(2))
            .open()
            .expect("open pty slave");
        Self {
            port,
            decoder: FrameDecoder::new(),
            seq: 0,
        }
    }

    /// Send a message; returns its sequence number.
    pub fn send(&mut self, message: Message) -> u8 {
        let seq = self.seq;
        self.seq = self.seq.wrapping_add(1);
        let mut buf = [0u8; MAX_WIRE_LEN];
        let n = sfa_proto::encode(&Frame::new(seq, message), &mut buf).expect("encode");
        self.port.write_all(&buf[..n]).expect("write");
        seq
    }

    pub fn send_raw(&mut self, bytes: &[u8]) {
        self.port.write_all(bytes).expect("write");
    }

    /// Read frames until `pred` accepts one or `limit` passes.
    pub fn recv_until(
        &mut self,
        limit: Duration,
        mut pred: impl FnMut(&Frame) -> bool,
    ) -> Option<Frame> {
        let t0 = Instant::now();
        let mut buf = [0u8; 256];
        while t0.elapsed() < limit {
            let n = match self.port.read(&mut buf) {
                Ok(n) => n,
                Err(e) if e.kind() == io::ErrorKind::TimedOut => 0,
                Err(e) => panic!("read: {e}"),
            };
            for &b in &buf[..n] {
                if let Some(Ok(frame)) = self.decoder.push(b) {
                    if pred(&frame) {
                        return Some(frame);
                    }
                }
            }
        }
        None
    }

    /// Every frame that arrives within `limit`, with its arrival time.
    pub fn recv_all(&mut self, limit: Duration) -> Vec<(Instant, Frame)> {
        let mut frames = Vec::new();
        self.recv_until(limit, |f| {
            frames.push((Instant::now(), *f));
            false
        });
        frames
    }

    pub fn recv_sample(&mut self, limit: Duration) -> Option<SampleFrame> {
        match self
            .recv_until(limit, |f| matches!(f.message, Message::Sample(_)))?
            .message
        {
            Message::Sample(s) => Some(s),
            _ => None,
        }
    }
}
