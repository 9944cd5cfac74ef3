//! The control loop allocates nothing after start: 10 000 ticks on simulated time with a
//! fake bus and a fake policy feeding it through the same triple buffers the threads use,
//! under the counting allocator — with chunks arriving, starving, carrying NaN, and reads
//! failing along the way, so every branch of a tick runs. The commands are checked too.
//!
//! No test harness: one thread, and nothing but this loop runs while counting.

use midmoe_alloc_count::CountingAllocator;
use runtime::chunk::Blend;
use runtime::system::loop_fixture::{TwoArmLoop, two_arm_loop};
use runtime::system::messages::{ArmCommandKind, ReadStatus};

#[global_allocator]
static ALLOC: CountingAllocator = CountingAllocator;

const PERIOD_NS: u64 = 20_000_000;
const TICKS: u64 = 10_000;

fn main() {
    let TwoArmLoop {
        mut ctl,
        buses: mut fake_bus,
        chunks: mut chunk_tx,
        joints: mut joint_rx,
        limits,
        n,
        dim,
        ..
    } = two_arm_loop(PERIOD_NS, Blend::Ensemble { m: 0.01 }, TICKS as usize);

    let mut writes = 0u64;
    let mut holds = 0u64;
    let mut last_goal = vec![f32::NAN; dim];
    let mut chunk_seq = 0;
    let mut counted_from = None;
    for tick in 0..TICKS {
        if tick == 10 {
            midmoe_alloc_count::count_this_thread();
            counted_from = midmoe_alloc_count::allocations();
        }
        let now = 1_000_000_000 + tick * PERIOD_NS;
        // The fake policy: a new chunk every 5 ticks, none in ticks 3000..3030 (starving),
        // a NaN in ticks 5000..5050.
        if tick % 5 == 0 && !(3000..3030).contains(&tick) {
            let c = chunk_tx.input();
            chunk_seq += 1;
            c.seq = chunk_seq;
            c.obs_time_ns = now;
            for (i, v) in c.actions.iter_mut().enumerate() {
                let j = i % dim;
                let l = &limits[j % n];
                let phase = (tick as f32 * 0.01 + j as f32).sin();
                // Deliberately past the limits now and then: the safety layer clamps.
                *v = 0.5 * (l.min + l.max) + 0.6 * (l.max - l.min) * phase;
            }
            if (5000..5050).contains(&tick) {
                c.actions[3] = f32::NAN;
            }
            chunk_tx.publish();
        }
        ctl.tick(now);
        // The fake bus: echo the goals as the new positions; every 97th read fails.
        for (a, (cmd_rx, state_tx, st)) in fake_bus.iter_mut().enumerate() {
            if cmd_rx.update() {
                let cmd = *cmd_rx.output();
                st.cmd_seq = cmd.seq;
                match cmd.kind {
                    ArmCommandKind::Write => {
                        writes += 1;
                        for j in 0..n {
                            let g = cmd.goals[j];
                            let l = &limits[j];
                            assert!(
                                g >= l.min && g <= l.max,
                                "tick {tick}: goal {g} outside {l:?}"
                            );
                            let prev = last_goal[a * n + j];
                            if prev.is_finite() {
                                assert!(
                                    (g - prev).abs() <= l.max_step * 1.0001,
                                    "tick {tick}: step {prev} → {g}"
                                );
                            }
                            last_goal[a * n + j] = g;
                            st.positions[j] = g;
                        }
                    }
                    ArmCommandKind::Hold | ArmCommandKind::TorqueOff => holds += 1,
                }
            }
            st.seq += 1;
            st.time_ns = now;
            st.status = if tick % 97 == 0 {
                ReadStatus::Failed
            } else {
                ReadStatus::Ok
            };
            *state_tx.input() = *st;
            state_tx.publish();
        }
        joint_rx.update();
    }
    let allocs = midmoe_alloc_count::allocations().unwrap() - counted_from.unwrap();
    println!(
        "{TICKS} ticks: {writes} writes, {holds} holds, {} chunks, {} starved ticks, {allocs} allocations",
        ctl.stats.chunks, ctl.stats.starved
    );
    assert_eq!(allocs, 0, "the control loop allocated");
    assert!(writes > TICKS, "goals were written: {writes}");
    assert!(
        holds > 0,
        "the NaN chunks, the starvation and the failed reads made it hold"
    );
    assert!(ctl.stats.starved > 0, "ticks 3000..3030 starved");
    assert!(
        ctl.arms
            .iter()
            .all(|a| a.safety.interventions().total() > 0)
    );
    assert_eq!(joint_rx.output().len, dim);
    println!("control_no_alloc: ok");
}
