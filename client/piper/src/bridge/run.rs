//! The loop: enabling, episodes, reconnection and the control cycle.

use std::collections::VecDeque;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use fibvla_proto::v1 as pb;

use super::config::BridgeConfig;
use super::report::{ArmReport, BridgeReport, Counters, EndReason};
use super::BridgeError;
use crate::bus::CanBus;
use crate::camera::{grab_image, CameraSource};
use crate::clock::Clock;
use crate::group::ArmGroup;
use crate::guard::ArmGuard;
use crate::policy_link::PolicyLink;
use crate::safety::WatchdogState;
use fibvla_client::action_queue::{ActionQueue, Merge};
use fibvla_client::policy::ClientError;
use fibvla_client::stats::Percentiles;

/// Whether the loop may wait for the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// Never wait: a late chunk is joined at the current step (the action
    /// queue picks the right index) and silence is the watchdog's business.
    /// The only mode for a real arm.
    RealTime,
    /// Wait for every due chunk before executing its step. Only meaningful on
    /// a simulated clock, where the simulated arm does not move while the
    /// loop waits: deterministic end-to-end tests and evaluations.
    Lockstep,
}

/// Send times kept to measure chunk latency (steps; older ones are dropped).
const LATENCY_WINDOW: usize = 256;
/// Longest wait between two reconnection attempts.
const MAX_BACKOFF: Duration = Duration::from_secs(2);

/// The policy bridge over `arms` (held in an [`ArmGuard`]), its cameras and
/// a policy link; see the module docs for what a run does.
pub struct Bridge<B: CanBus, C: Clock + Clone, L: PolicyLink> {
    cfg: BridgeConfig,
    control_period: Duration,
    arms: ArmGuard<B, C>,
    clock: C,
    cameras: Vec<Box<dyn CameraSource>>,
    link: L,
    pacing: Pacing,
    stop: Arc<AtomicBool>,
    queue: ActionQueue,
    /// `(start, horizon)` of the chunks in `queue`, kept the same way, to
    /// know which chunk (and so which observation) an action comes from.
    spans: Vec<(u64, u64)>,
    /// Clock time at which the current episode's step 0 began.
    t0: Duration,
    /// The step being executed.
    step: u64,
    /// The step at which the server sends its next chunk (0: none received yet).
    next_due: u64,
    sent_at: VecDeque<(u64, Instant)>,
    latencies_ms: Vec<f64>,
    first_chunk_ms: Option<f64>,
    end: Option<EndReason>,
    duration: Duration,
    n: Counters,
}

fn ms(v: u64) -> Duration {
    Duration::from_millis(v)
}

/// Observation steps that have begun `elapsed` after step 0.
fn steps_elapsed(elapsed: Duration, hz: f64) -> u64 {
    // The epsilon keeps exact multiples (simulated time) from rounding down.
    (elapsed.as_secs_f64() * hz + 1e-9).floor() as u64
}

impl<B: CanBus, C: Clock + Clone, L: PolicyLink> Bridge<B, C, L> {
    /// The bridge for `cfg`, driving `arms` (whose count sets the state
    /// width) at `control_hz`. `stop` ends the run cleanly when raised
    /// (signal handlers set it).
    pub fn with_config(
        cfg: &BridgeConfig,
        control_hz: f64,
        arms: ArmGroup<B, C>,
        cameras: Vec<Box<dyn CameraSource>>,
        link: L,
        pacing: Pacing,
        stop: Arc<AtomicBool>,
    ) -> Result<Self, BridgeError> {
        cfg.validate(control_hz).map_err(BridgeError::Config)?;
        let clock = match arms.arms().first() {
            Some(a) => a.clock().clone(),
            None => return Err(BridgeError::Config("no arm".into())),
        };
        if cameras.is_empty() {
            return Err(BridgeError::Config(
                "the bridge needs at least one [[camera]]".into(),
            ));
        }
        Ok(Self {
            cfg: cfg.clone(),
            control_period: Duration::from_secs_f64(1.0 / control_hz),
            queue: ActionQueue::with_merge(
                arms.state_dim(),
                if cfg.rtc { Merge::Rtc } else { Merge::Index },
            ),
            arms: ArmGuard::new(arms, ms(cfg.stop_settle_ms)),
            spans: Vec::new(),
            t0: Duration::ZERO,
            clock,
            cameras,
            link,
            pacing,
            stop,
            step: 0,
            next_due: 0,
            sent_at: VecDeque::new(),
            latencies_ms: Vec::new(),
            first_chunk_ms: None,
            end: None,
            duration: Duration::ZERO,
            n: Counters::default(),
        })
    }

    /// The arms being driven.
    pub fn arms(&self) -> &ArmGroup<B, C> {
        &self.arms
    }

    /// Gives the link back (to close its transport).
    pub fn into_link(self) -> L {
        self.link
    }

    /// What the run has done so far (complete once `run` returned).
    pub fn report(&self) -> BridgeReport {
        let n = self.n;
        BridgeReport {
            end: self.end,
            steps: n.prior_steps + n.steps,
            episodes: n.episodes,
            reconnects: n.reconnects,
            reconnect_ticks: n.reconnect_ticks,
            stale_ticks: n.stale_ticks,
            observations_sent: n.observations_sent,
            observations_dropped: n.observations_dropped,
            steps_skipped: n.steps_skipped,
            chunks_received: n.chunks_received,
            chunks_rejected: n.chunks_rejected,
            chunks_late: n.chunks_late,
            ticks: n.ticks,
            action_ticks: n.action_ticks,
            hold_ticks: n.hold_ticks,
            overruns: n.overruns,
            first_chunk_ms: self.first_chunk_ms,
            latency_ms: Percentiles::of(&self.latencies_ms),
            duration_s: self.duration.as_secs_f64(),
            arms: self
                .arms
                .arms()
                .iter()
                .map(|a| ArmReport::new(a.name(), a.stats(), a.safety_stats()))
                .collect(),
        }
    }

    /// Enables, runs until finished, stopped, silenced or failed, and then
    /// always stops motion and disables the arms. A stop while enabling
    /// disables whatever was enabled and ends `Stopped` without any motion.
    pub fn run(&mut self) -> Result<EndReason, BridgeError> {
        let started = self.clock.now();
        let stop = self.stop.clone();
        // A failed or stopped enable has already disabled the arms it had
        // enabled; a stop that came as the enable completed gets no motion either.
        let enabled = self.arms.enable_until(&|| stop.load(Ordering::Relaxed))?;
        if !enabled || self.stopped() {
            if enabled {
                self.arms.shutdown(Duration::ZERO)?;
            }
            self.duration = self.clock.now().saturating_sub(started);
            self.end = Some(EndReason::Stopped);
            tracing::info!("stopped while enabling; arms disabled");
            return Ok(EndReason::Stopped);
        }
        let result = self.drive();
        let shut = self.arms.shutdown(ms(self.cfg.stop_settle_ms));
        self.duration = self.clock.now().saturating_sub(started);
        match (result, shut) {
            (Ok(end), Ok(())) => {
                self.end = Some(end);
                tracing::info!(?end, "bridge stopped; arms disabled");
                Ok(end)
            }
            (Ok(_), Err(e)) => Err(e.into()),
            (Err(e), Ok(())) => Err(e),
            (Err(e), Err(s)) => {
                tracing::error!(error = %s, "disabling after a failure failed too");
                Err(e)
            }
        }
    }

    fn stopped(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    /// Episodes until one ends; a server failure in between is bridged by
    /// reconnecting (within `reconnect_window_ms`).
    fn drive(&mut self) -> Result<EndReason, BridgeError> {
        loop {
            let cause = match self.episode() {
                Err(BridgeError::Policy(e)) if self.cfg.reconnect_window_ms > 0 => e,
                other => return other,
            };
            tracing::warn!(error = %cause, "policy server lost: holding the pose, reconnecting");
            if let Some(end) = self.reconnect(cause)? {
                return Ok(end);
            }
        }
    }

    /// One session's run: observation 0, its chunk, then steps from 0.
    fn episode(&mut self) -> Result<EndReason, BridgeError> {
        self.n.prior_steps += self.n.steps;
        self.n.steps = 0;
        self.n.episodes += 1;
        self.step = 0;
        self.next_due = 0;
        self.queue.clear();
        self.spans.clear();
        self.sent_at.clear();
        let pose = self.arms.hold_here()?;
        self.observe(0)?;
        if !self.wait_first_chunk(&pose)? {
            return Ok(EndReason::Stopped);
        }
        // Observation 0 dates from here: the pose was held while waiting.
        let t0 = self.clock.now();
        self.t0 = t0;
        let mut next_obs = 1u64;
        let mut next_tick = t0;
        self.n.steps = 1;
        loop {
            if self.stopped() {
                return Ok(EndReason::Stopped);
            }
            let due = steps_elapsed(self.clock.now().saturating_sub(t0), self.cfg.observation_hz);
            if due >= next_obs {
                if self.cfg.max_steps.is_some_and(|m| due >= m) {
                    return Ok(EndReason::Finished);
                }
                self.n.steps_skipped += due - next_obs;
                next_obs = due + 1;
                self.step = due;
                self.n.steps = due + 1;
                self.observe(due)?;
                if self.pacing == Pacing::Lockstep && due >= self.next_due {
                    self.wait_chunk(due, ms(self.cfg.chunk_timeout_ms))?;
                }
            }
            self.drain()?;
            self.prune();
            match self.current_action() {
                Some((a, true)) => {
                    self.arms.command(&a)?;
                    self.n.action_ticks += 1;
                }
                Some((_, false)) => {
                    self.arms.request_hold();
                    self.n.stale_ticks += 1;
                }
                None => {}
            }
            let states = self.arms.tick()?;
            self.n.ticks += 1;
            if states.contains(&WatchdogState::Disable) {
                return Ok(EndReason::WatchdogDisabled);
            }
            if states.contains(&WatchdogState::Hold) {
                self.n.hold_ticks += 1;
            }
            self.check_feedback()?;
            self.sleep_to_next_tick(&mut next_tick);
        }
    }

    /// Holds the measured pose (fed: a deliberate hold) while the link
    /// re-opens a session, retrying with backoff. `Ok(None)`: a new session
    /// is ready; `Ok(Some(end))`: stopped meanwhile.
    fn reconnect(&mut self, cause: ClientError) -> Result<Option<EndReason>, BridgeError> {
        let window = ms(self.cfg.reconnect_window_ms);
        let mut backoff = ms(self.cfg.reconnect_backoff_ms);
        let pose = self.arms.hold_here()?;
        let start = self.clock.now();
        let mut next_try = Some(start);
        let mut attempts = 0u32;
        let mut next_tick = start;
        loop {
            if self.stopped() {
                return Ok(Some(EndReason::Stopped));
            }
            let now = self.clock.now();
            match next_try {
                Some(t) if now >= t => {
                    self.link.start_reconnect();
                    attempts += 1;
                    next_try = None;
                }
                Some(_) => {}
                None => match self.link.poll_reconnect() {
                    Some(Ok(session)) => {
                        self.n.reconnects += 1;
                        tracing::info!(%session, attempts, "policy server regained: new episode");
                        return Ok(None);
                    }
                    Some(Err(e)) => {
                        tracing::warn!(error = %e, attempts, "reconnection failed");
                        next_try = Some(now + backoff);
                        backoff = (backoff * 2).min(MAX_BACKOFF);
                    }
                    None => {}
                },
            }
            if now.saturating_sub(start) >= window {
                return Err(BridgeError::ReconnectFailed {
                    after: window,
                    attempts,
                    cause,
                });
            }
            self.arms.command(&pose)?;
            let states = self.arms.tick()?;
            self.n.ticks += 1;
            self.n.reconnect_ticks += 1;
            if states.contains(&WatchdogState::Disable) {
                return Ok(Some(EndReason::WatchdogDisabled));
            }
            self.check_feedback()?;
            self.sleep_to_next_tick(&mut next_tick);
        }
    }

    /// The queue's action for the current step, and whether it is fresh
    /// enough to execute (its chunk's observation is at most
    /// `max_chunk_age_ms` old). Observation `s` is dated by the schedule,
    /// `t0 + s / observation_hz`, which it never precedes.
    fn current_action(&self) -> Option<(Vec<f32>, bool)> {
        let a = self.queue.action_at(self.step)?.to_vec();
        let fresh = self
            .spans
            .iter()
            .rev()
            .find(|(s, h)| *s <= self.step && self.step < s + h)
            .is_some_and(|(s, _)| {
                let observed =
                    self.t0 + Duration::from_secs_f64(*s as f64 / self.cfg.observation_hz);
                self.clock.now().saturating_sub(observed) <= ms(self.cfg.max_chunk_age_ms)
            });
        Some((a, fresh))
    }

    /// Drops chunks no future step will use, in the queue and in `spans`.
    fn prune(&mut self) {
        let step = self.step;
        self.queue.prune(step);
        if let Some(newest) = self.spans.iter().rposition(|c| c.0 <= step) {
            self.spans.drain(..newest);
        }
        self.spans.retain(|c| step < c.0 + c.1);
    }

    /// Until the chunk for step 0 arrives, holds the pose the arms were
    /// enabled at (a deliberate, fed command: the watchdog must not disable
    /// while the server's first inference runs). `Ok(false)`: stopped.
    fn wait_first_chunk(&mut self, pose: &[f32]) -> Result<bool, BridgeError> {
        let timeout = ms(self.cfg.first_chunk_timeout_ms);
        let wall = Instant::now();
        match self.pacing {
            Pacing::Lockstep => self.wait_chunk(0, timeout)?,
            Pacing::RealTime => {
                let start = self.clock.now();
                let mut next_tick = start;
                loop {
                    if self.stopped() {
                        return Ok(false);
                    }
                    self.drain()?;
                    if self.next_due > 0 {
                        break;
                    }
                    if self.clock.now().saturating_sub(start) >= timeout {
                        return Err(BridgeError::FirstChunkTimeout(timeout));
                    }
                    self.arms.command(pose)?;
                    self.arms.tick()?;
                    self.n.ticks += 1;
                    self.check_feedback()?;
                    self.sleep_to_next_tick(&mut next_tick);
                }
            }
        }
        // The first episode's: later ones measure reconnections, not inference.
        self.first_chunk_ms
            .get_or_insert(wall.elapsed().as_secs_f64() * 1e3);
        Ok(true)
    }

    /// Lock-step: blocks (wall time; the simulated clock stands still) until
    /// the chunk for `step` has arrived.
    fn wait_chunk(&mut self, step: u64, timeout: Duration) -> Result<(), BridgeError> {
        let deadline = Instant::now() + timeout;
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Err(if step == 0 {
                    BridgeError::FirstChunkTimeout(timeout)
                } else {
                    BridgeError::ChunkTimeout {
                        step,
                        after: timeout,
                    }
                });
            }
            if let Some(c) = self.link.recv_timeout(left).map_err(BridgeError::Policy)? {
                let start = c.start_step;
                self.accept(c);
                if start >= step {
                    return Ok(());
                }
            }
        }
    }

    /// Takes every chunk that has arrived.
    fn drain(&mut self) -> Result<(), BridgeError> {
        while let Some(c) = self.link.try_recv().map_err(BridgeError::Policy)? {
            self.accept(c);
        }
        Ok(())
    }

    fn accept(&mut self, c: pb::ActionChunk) {
        // The schedule advances even for a refused chunk, so a lock-step run
        // does not wait for a chunk the server will never send.
        self.next_due = self.next_due.max(c.next_step.max(c.start_step + 1));
        let fresh = c.rtc.map_or(c.start_step, |r| r.first_fresh_step);
        if let Err(e) = self.queue.push_fresh_from(&c, fresh) {
            self.n.chunks_rejected += 1;
            tracing::warn!(error = %e, "chunk refused: none of its actions is executed");
            return;
        }
        let span = (c.start_step, u64::from(c.horizon));
        let pos = self.spans.partition_point(|s| s.0 <= span.0);
        self.spans.insert(pos, span);
        self.n.chunks_received += 1;
        if c.start_step < self.step {
            self.n.chunks_late += 1;
        }
        while let Some(&(s, t)) = self.sent_at.front() {
            if s > c.start_step {
                break;
            }
            self.sent_at.pop_front();
            if s == c.start_step {
                self.latencies_ms.push(t.elapsed().as_secs_f64() * 1e3);
            }
        }
    }

    /// Sends the observation of `step`: every arm's state and every camera.
    fn observe(&mut self, step: u64) -> Result<(), BridgeError> {
        let state = self.arms.state()?;
        let enc = self.cfg.image_encoding;
        let images = self
            .cameras
            .iter_mut()
            .map(|c| grab_image(c.as_mut(), step, enc))
            .collect::<Result<Vec<_>, _>>()?;
        let obs = pb::Observation {
            session_id: String::new(),
            step,
            images,
            state,
            prompt: None,
            rtc_delay: None,
            resent: false,
        };
        if self.link.send(obs).map_err(BridgeError::Policy)? {
            self.n.observations_sent += 1;
            self.sent_at.push_back((step, Instant::now()));
            if self.sent_at.len() > LATENCY_WINDOW {
                self.sent_at.pop_front();
            }
        } else {
            self.n.observations_dropped += 1;
            tracing::warn!(step, "transport busy: observation dropped");
        }
        Ok(())
    }

    fn check_feedback(&self) -> Result<(), BridgeError> {
        let limit = ms(self.cfg.max_feedback_age_ms);
        for a in self.arms.arms() {
            // Enabling needed feedback, so `None` cannot happen here.
            if let Some(age) = a.feedback_age().filter(|age| *age > limit) {
                return Err(BridgeError::StaleFeedback {
                    arm: a.name().to_string(),
                    age,
                });
            }
        }
        Ok(())
    }

    /// Waits for the next cycle; after an overrun of more than a period the
    /// schedule restarts from now instead of bursting to catch up.
    fn sleep_to_next_tick(&mut self, next_tick: &mut Duration) {
        *next_tick += self.control_period;
        let now = self.clock.now();
        if now > *next_tick + self.control_period {
            self.n.overruns += 1;
            *next_tick = now;
        }
        let wait = next_tick.saturating_sub(now);
        if !wait.is_zero() {
            self.clock.sleep(wait);
        }
    }
}
