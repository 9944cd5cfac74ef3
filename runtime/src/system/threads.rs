//! Starting and joining the threads of one run. Every thread is started through one
//! [`Spawner`], whose failure path sets both stop flags: a thread that cannot start ends the
//! run, and every thread already started sees the flags (the scope joins them), so a
//! failed start never hangs.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::thread::{self, Scope, ScopedJoinHandle};

use midmoe_alloc_count as alloc_count;

use super::SystemError;
use super::bus::{BusSchedule, BusStats, run_bus};
use super::control::{ArmPort, ControlLoop, ControlTiming, run_control};
use super::messages::ArmCommandMsg;
use super::policy_thread::PolicyStats;
use super::record::TickRecorder;
use super::wire::Wiring;
use super::workers::ExpertStats;
use crate::clock::Clock;
use crate::jitter::bare_sleep_loop;
use crate::latency::LatencyRecorder;
use crate::rt::{RtOutcome, apply_to_current_thread};
use crate::sync::triple_buffer::triple_buffer;

/// The experts' nice value: below the policy thread's share of a busy CPU (nice 5 ≈ a third
/// of nice 0's weight), since the policy's latency decides whether chunks keep up and a
/// stale expert is masked anyway.
pub(crate) const EXPERT_NICE: i32 = 5;

/// How long after start-up the control loop's first tick comes: late enough for every
/// thread to have started. The bus threads run their own tickers from it.
pub const EPOCH_DELAY_NS: u64 = 50_000_000;

/// How far after each control tick a bus thread looks for its command.
pub const BUS_OFFSET_NS: u64 = 100_000;

/// What every thread handed back, and the run's clock marks.
pub(super) struct Joined {
    pub start_ns: u64,
    pub end_ns: u64,
    pub control: ControlLoop,
    pub timing: ControlTiming,
    pub rt: RtOutcome,
    pub policy: PolicyStats,
    pub experts: Vec<ExpertStats>,
    pub bare_loop: LatencyRecorder,
    pub buses: Vec<BusStats>,
    /// Allocations from the end of warm-up to the end of the control loop.
    pub allocations_after_start: Option<u64>,
}

/// Starts named scoped threads; a failure stops everything already started.
struct Spawner<'scope, 'env> {
    scope: &'scope Scope<'scope, 'env>,
    stop: &'env AtomicBool,
    bus_stop: &'env AtomicBool,
    /// Test hook: the spawn of the thread with this name fails.
    fail: Option<&'env str>,
}

impl<'scope, 'env> Spawner<'scope, 'env> {
    fn spawn<T: Send + 'scope>(
        &self,
        name: &str,
        f: impl FnOnce() -> T + Send + 'scope,
    ) -> Result<ScopedJoinHandle<'scope, T>, SystemError> {
        let started = if self.fail == Some(name) {
            Err(std::io::Error::other("injected spawn failure"))
        } else {
            thread::Builder::new()
                .name(name.to_owned())
                .spawn_scoped(self.scope, f)
        };
        started.map_err(|source| {
            self.stop.store(true, Ordering::Release);
            self.bus_stop.store(true, Ordering::Release);
            SystemError::Spawn {
                thread: name.to_owned(),
                source,
            }
        })
    }
}

fn join<T>(h: ScopedJoinHandle<'_, T>, what: &'static str) -> Result<T, SystemError> {
    h.join().map_err(|_| SystemError::ThreadPanicked(what))
}

/// Runs the wired system until its last tick or `stop`; `fail_spawn` names a thread whose
/// start fails (tests).
pub(super) fn run_threads(
    w: Wiring,
    clock: &dyn Clock,
    stop: &AtomicBool,
    fail_spawn: Option<&str>,
) -> Result<Joined, SystemError> {
    let Wiring {
        cfg,
        dim,
        period_ns,
        ticks,
        capacity,
        record,
        camera,
        experts,
        policy,
        player,
        chunks,
        joints,
        arms,
        control_rt,
        bus_rt,
    } = w;
    // Progress the main thread watches to end the warm-up; the bus threads' own stop flag
    // is set only after the control loop has ended, so the arms are read to the last tick.
    let chunks_published = AtomicU64::new(0);
    let expert_runs: Vec<AtomicU64> = experts.iter().map(|_| AtomicU64::new(0)).collect();
    let bus_stop = AtomicBool::new(false);
    // mlockall faults in and locks the whole process (the weights: hundreds of MB). Done by
    // the control thread after the epoch, it cost the first 4–9 ticks (a 4–20 ms tick
    // late) and a failed read on a 2-core EPYC. Done now, before the clock starts, the
    // threads' own requests find it done (the control thread still reports its outcome).
    if control_rt.lock_memory {
        let _ = crate::rt::lock_memory_once();
    }
    // On a lockstep clock every thread takes a seat, reserved here before it starts, so
    // time cannot run ahead of a thread not yet started; the main thread's own seat holds
    // time still while it spawns the others (a real clock has no seats).
    let main_seat = clock.seat().sit();
    let start_ns = clock.now_ns();
    let epoch_ns = start_ns + EPOCH_DELAY_NS;
    thread::scope(|s| {
        let sp = Spawner {
            scope: s,
            stop,
            bus_stop: &bus_stop,
            fail: fail_spawn,
        };
        let mut ports = Vec::new();
        let mut bus_handles = Vec::new();
        let mut offset = 0;
        for (a, (arm, safety)) in arms.into_iter().enumerate() {
            let n = arm.bus.arm().joints().len();
            let (cmd_tx, cmd_rx) = triple_buffer(&ArmCommandMsg::new(n));
            let (state_tx, state_rx) = triple_buffer(&arm.initial);
            let (bus_rt, bus_stop) = (&bus_rt, &bus_stop);
            let schedule = BusSchedule {
                epoch_ns,
                period_ns,
                offset_ns: BUS_OFFSET_NS,
            };
            let (bus, initial) = (arm.bus, arm.initial);
            let seat = clock.seat();
            bus_handles.push(sp.spawn(&format!("bus-{a}"), move || {
                let _seat = seat.sit();
                alloc_count::count_this_thread();
                let _ = apply_to_current_thread(bus_rt);
                run_bus(
                    bus, clock, schedule, cmd_rx, state_tx, initial, bus_stop, capacity,
                )
            })?);
            ports.push(ArmPort::new(arm.name, offset, n, state_rx, cmd_tx, safety));
            offset += n;
        }
        let seat = clock.seat();
        let cam = sp.spawn("cameras", move || {
            let _seat = seat.sit();
            alloc_count::count_this_thread();
            camera.run(clock, stop, capacity)
        })?;
        let mut expert_handles = Vec::new();
        for (e, runs) in experts.into_iter().zip(&expert_runs) {
            let seat = clock.seat();
            expert_handles.push(sp.spawn("expert", move || {
                let _seat = seat.sit();
                alloc_count::count_this_thread();
                // Raising one's own nice is always permitted.
                let _ = crate::rt::set_this_thread_nice(EXPERT_NICE);
                e.run(clock, start_ns, stop, runs, capacity)
            })?);
        }
        let published = &chunks_published;
        let seat = clock.seat();
        let pol = sp.spawn("policy", move || {
            let _seat = seat.sit();
            alloc_count::count_this_thread();
            policy.run(clock, start_ns, stop, published, capacity)
        })?;
        // The peer: a bare absolute-deadline sleep loop with the same real-time settings,
        // half a period out of phase so the two never wake together.
        let control_rt = &control_rt;
        let rate_hz = cfg.rate_hz;
        let seat = clock.seat();
        let bare = sp.spawn("bare-loop", move || {
            let _seat = seat.sit();
            let _ = apply_to_current_thread(control_rt);
            clock.sleep_until(clock.now_ns() + period_ns / 2);
            let mut r = LatencyRecorder::with_capacity(capacity);
            bare_sleep_loop(clock, rate_hz, ticks, stop, &mut r);
            r
        })?;
        let seat = clock.seat();
        let control = sp.spawn("control", move || {
            let _seat = seat.sit();
            alloc_count::count_this_thread();
            let outcome = apply_to_current_thread(control_rt);
            if let Some(w) = outcome.warning() {
                eprintln!("warning: control thread: {w}");
            }
            let mut ctl = ControlLoop::new(
                ports,
                chunks,
                joints,
                player,
                dim,
                3 * period_ns + EPOCH_DELAY_NS,
                capacity,
            );
            if record {
                ctl = ctl.with_recorder(TickRecorder::new(dim, capacity));
            }
            let timing = run_control(&mut ctl, clock, epoch_ns, period_ns, ticks, stop, capacity);
            (ctl, timing, outcome)
        })?;

        // Warm-up ends with the first chunks and every expert's first run; allocations are
        // counted from there.
        let mut allocs_at_start = None;
        while !control.is_finished() {
            let warm = chunks_published.load(Ordering::Acquire) >= 2
                && expert_runs.iter().all(|r| r.load(Ordering::Acquire) >= 1);
            if allocs_at_start.is_none() && warm {
                allocs_at_start = alloc_count::allocations();
            }
            clock.sleep_until(clock.now_ns() + 10_000_000);
        }
        let allocs_at_end = alloc_count::allocations();
        // Joining blocks: a seat held meanwhile would stop the others' time.
        drop(main_seat);
        // The control loop has ended (or died): everything else stops now, whatever the
        // join says, so an early return below never leaves the scope waiting on a thread.
        stop.store(true, Ordering::Release);
        bus_stop.store(true, Ordering::Release);
        let (control, timing, rt) = join(control, "control")?;
        let mut policy = join(pol, "policy")?;
        let mut experts: Vec<ExpertStats> = expert_handles
            .into_iter()
            .map(|h| join(h, "expert"))
            .collect::<Result<_, _>>()?;
        // Experts run inline report beside threaded ones, in the same rows.
        experts.append(&mut policy.inline_experts);
        join(cam, "camera")?;
        let bare_loop = join(bare, "bare loop")?;
        let buses = bus_handles
            .into_iter()
            .map(|h| join(h, "bus"))
            .collect::<Result<_, _>>()?;
        Ok(Joined {
            start_ns,
            end_ns: clock.now_ns(),
            control,
            timing,
            rt,
            policy,
            experts,
            bare_loop,
            buses,
            allocations_after_start: allocs_at_start
                .zip(allocs_at_end)
                .map(|(a, b)| b.saturating_sub(a)),
        })
    })
}
