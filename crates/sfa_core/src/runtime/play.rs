//! Trajectories handed to the loop: `LoopHandle::play` and the loop's side of it.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use super::stats::LoopShared;
use super::{lock, telemetry, Command};
use crate::control::trajectory::{Playback, Trajectory};
use crate::control::{ControlStep, Mode};
use crate::error::CoreError;

/// Trajectories that may wait in the play ring at once.
pub(super) const PLAY_QUEUE: usize = 4;
/// Room in the trash ring: every box that can be out at once (queued, playing, returned).
pub(super) const TRASH_QUEUE: usize = 2 * PLAY_QUEUE + 2;

/// The handle's ends.
struct PlayPorts {
    play: rtrb::Producer<(u64, Box<Trajectory>)>,
    next_id: u64,
    trash: rtrb::Consumer<Box<Trajectory>>,
}

/// The handle's part: its ends of the rings, and the loop's counters of what it took.
pub(super) struct PlayQueue {
    ports: Mutex<PlayPorts>,
    shared: Arc<LoopShared>,
}

/// The loop's ends and what it is playing.
pub(super) struct Player {
    pub(super) play: rtrb::Consumer<(u64, Box<Trajectory>)>,
    pub(super) trash: rtrb::Producer<Box<Trajectory>>,
    pub(super) playing: Option<Playback>,
}

/// The two rings, both ends.
///
/// ```text
///  play(traj) ── Box<Trajectory> ─► play ring (SPSC) ─┐
///             ── Command::Play ───► command queue ─────┴─► at the tick boundary: start playing
///  next play() frees ◄── trash ring (SPSC) ◄── a finished or replaced trajectory
/// ```
///
/// Invariants:
/// - the loop never allocates or frees a trajectory: the handle boxes it with an id, the loop takes
///   the box at the `Command::Play { id }` that follows it in the command queue (so a play is
///   ordered with the setpoints around it), and gives it back through the trash ring, which the
///   handle empties at every `play` and at `stop`; the trash ring holds more boxes than can be out
///   at once, so the loop never has to drop one;
/// - any other mode command, a fault, or a new play ends the one being played; the loop keeps
///   the last demand it played (force mode) when a trajectory ends by itself.
pub(super) fn ports(shared: Arc<LoopShared>) -> (PlayQueue, Player) {
    let (play_tx, play_rx) = rtrb::RingBuffer::new(PLAY_QUEUE);
    let (trash_tx, trash_rx) = rtrb::RingBuffer::new(TRASH_QUEUE);
    (
        PlayQueue {
            ports: Mutex::new(PlayPorts {
                play: play_tx,
                next_id: 0,
                trash: trash_rx,
            }),
            shared,
        },
        Player {
            play: play_rx,
            trash: trash_tx,
            playing: None,
        },
    )
}

impl Player {
    /// `Command::Play { id }` at a tick boundary: take the box queued with it and start it at
    /// `slot`. Boxes of older ids (whose command never made it into the queue) go to the trash.
    pub(super) fn start(&mut self, id: u64, slot: u64, shared: &LoopShared) {
        self.take(id, slot, shared);
        // After `playing` is set: a reader that sees the id taken then sees it playing.
        shared.play_seen.fetch_max(id + 1, Ordering::AcqRel);
    }

    fn take(&mut self, id: u64, slot: u64, shared: &LoopShared) {
        while let Ok(peek) = self.play.peek() {
            if peek.0 > id {
                return; // not this command's
            }
            let (queued_id, trajectory) = self.play.pop().expect("peeked");
            if queued_id == id {
                self.end(shared);
                self.playing = Some(Playback::new(trajectory, slot));
                shared.playing.store(true, Ordering::Release);
                return;
            }
            self.discard(trajectory);
        }
    }

    fn discard(&mut self, trajectory: Box<Trajectory>) {
        // Never full (TRASH_QUEUE); if it were, leaking beats freeing inside a tick.
        if let Err(rtrb::PushError::Full(b)) = self.trash.push(trajectory) {
            std::mem::forget(b);
        }
    }

    /// End what is playing (another mode was asked for, a fault latched, or it finished).
    pub(super) fn end(&mut self, shared: &LoopShared) {
        if let Some(done) = self.playing.take() {
            self.discard(done.trajectory);
        }
        shared.playing.store(false, Ordering::Release);
    }

    /// Before the step at grid slot `slot`: the demand of this tick, set as the force
    /// setpoint. Returns the KNOT flag's bits for this tick's record.
    pub(super) fn tick(&mut self, slot: u64, step: &mut ControlStep, shared: &LoopShared) -> u32 {
        let Some(playback) = self.playing.as_mut() else {
            return 0;
        };
        if step.fault().is_some() {
            self.end(shared);
            return 0;
        }
        let now = playback.advance(slot);
        step.set_mode(Mode::Force {
            force_n: now.force_n,
        });
        if now.finished {
            self.end(shared); // the last value holds, in force mode
        }
        if now.knot {
            telemetry::flags::KNOT
        } else {
            0
        }
    }
}

impl PlayQueue {
    /// Box `trajectory` into the play ring and queue its `Command::Play` through `send` (the
    /// handle's command queue), under this part's lock, so plays reach the queue in id order.
    /// Frees the trajectories the loop gave back first.
    pub(super) fn play(
        &self,
        trajectory: Trajectory,
        send: impl FnOnce(Command) -> Result<(), CoreError>,
    ) -> Result<(), CoreError> {
        let mut ports = lock(&self.ports);
        while let Ok(done) = ports.trash.pop() {
            drop(done); // freed here, outside the loop thread
        }
        let id = ports.next_id;
        ports.next_id += 1;
        ports
            .play
            .push((id, Box::new(trajectory)))
            .map_err(|_| CoreError::CommandQueueFull {
                capacity: PLAY_QUEUE,
            })?;
        // If the command does not make it into the queue, the loop discards this box when a
        // later Play (a higher id) comes; meanwhile it does not count as playing.
        let sent = send(Command::Play { id });
        if sent.is_err() {
            self.shared.play_seen.fetch_max(id + 1, Ordering::AcqRel);
        }
        sent
    }

    /// A trajectory is being played, or was handed over and will start at the next tick.
    pub(super) fn is_playing(&self) -> bool {
        let handed = lock(&self.ports).next_id;
        // Read `playing` after `play_seen`: the loop sets it before it publishes the id.
        let seen = self.shared.play_seen.load(Ordering::Acquire);
        handed > seen || self.shared.playing.load(Ordering::Acquire)
    }

    /// Free the trajectories the loop gave back (after it stopped).
    pub(super) fn empty_trash(&self) {
        let mut ports = lock(&self.ports);
        while ports.trash.pop().is_ok() {}
    }
}
