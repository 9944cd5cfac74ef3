//! The run recorder (`runtime::system::record`) keeps the control loop allocation-free: a
//! recorded tick allocates nothing, and the record holds exactly the measured joints the
//! ticks saw. The expert and chunk recorders likewise.

use runtime::chunk::Blend;
use runtime::system::loop_fixture::{TwoArmLoop, two_arm_loop};
use runtime::system::messages::ArmCommandKind;
use runtime::system::record::{ChunkRecorder, ExpertRecorder, TickRecorder};

#[global_allocator]
static GLOBAL: midmoe_alloc_count::CountingAllocator = midmoe_alloc_count::CountingAllocator;

const PERIOD_NS: u64 = 20_000_000;
const TICKS: usize = 2_000;

#[test]
fn a_recorded_control_loop_allocates_nothing_and_records_what_it_read() {
    let TwoArmLoop {
        ctl,
        buses: mut fake_bus,
        chunks: mut chunk_tx,
        joints: mut joint_rx,
        limits,
        n,
        dim,
        ..
    } = two_arm_loop(PERIOD_NS, Blend::Ensemble { m: 0.01 }, TICKS);
    let mut ctl = ctl.with_recorder(TickRecorder::new(dim, TICKS));
    // What each tick should have recorded: the state the fake bus published before it.
    let mut expected = vec![0.0f32; TICKS * dim];
    let mut chunk_seq = 0;
    let allocations = midmoe_alloc_count::allocations_in(|| {
        for tick in 0..TICKS {
            let now = 1_000_000_000 + tick as u64 * PERIOD_NS;
            if tick % 5 == 0 {
                let c = chunk_tx.input();
                chunk_seq += 1;
                c.seq = chunk_seq;
                c.obs_time_ns = now;
                for (i, v) in c.actions.iter_mut().enumerate() {
                    let l = &limits[(i % dim) % n];
                    let phase = (tick as f32 * 0.01 + (i % dim) as f32).sin();
                    *v = 0.5 * (l.min + l.max) + 0.3 * (l.max - l.min) * phase;
                }
                chunk_tx.publish();
            }
            for (a, (_, _, st)) in fake_bus.iter().enumerate() {
                expected[tick * dim + a * n..tick * dim + (a + 1) * n]
                    .copy_from_slice(&st.positions[..n]);
            }
            ctl.tick(now);
            for (cmd_rx, state_tx, st) in fake_bus.iter_mut() {
                if cmd_rx.update() {
                    let cmd = *cmd_rx.output();
                    st.cmd_seq = cmd.seq;
                    if cmd.kind == ArmCommandKind::Write {
                        st.positions[..n].copy_from_slice(&cmd.goals[..n]);
                    }
                }
                st.seq += 1;
                st.time_ns = now;
                *state_tx.input() = *st;
                state_tx.publish();
            }
            joint_rx.update();
        }
    });
    assert_eq!(allocations, 0, "a recorded tick allocated");
    let rec = ctl.take_recorder().expect("the recorder comes back");
    assert_eq!(rec.len(), TICKS);
    assert_eq!(rec.dropped(), 0);
    // Tick 0 sees the bring-up state, stamped long before: stale, so not complete.
    assert!(!rec.complete(0));
    for k in 0..TICKS {
        assert_eq!(rec.complete(k), k > 0, "tick {k}");
        assert_eq!(rec.qpos(k), &expected[k * dim..(k + 1) * dim], "tick {k}");
        assert_eq!(rec.time_ns(k), Some(1_000_000_000 + k as u64 * PERIOD_NS));
    }
    // The arms moved: the record is not a constant.
    assert_ne!(rec.qpos(0), rec.qpos(TICKS - 1));
}

#[test]
fn recording_expert_outputs_allocates_nothing() {
    let mut rec = ExpertRecorder::new(20, 100);
    let head: Vec<f32> = (0..20).map(|i| i as f32).collect();
    let allocations = midmoe_alloc_count::allocations_in(|| {
        for i in 0..150u64 {
            rec.record(i * 10, i * 10 + 3, &head);
        }
    });
    assert_eq!(allocations, 0);
    assert_eq!((rec.len(), rec.dropped()), (100, 50));
    assert_eq!(rec.head(99), &head[..]);
    assert_eq!(rec.latest_at(995), Some(99));
}

#[test]
fn recording_chunks_allocates_nothing_and_keeps_each_chunks_masks() {
    let (len, experts, capacity) = (20 * 14, 3, 40);
    let mut rec = ChunkRecorder::new(len, experts, capacity);
    let actions: Vec<f32> = (0..len).map(|i| i as f32 * 0.5).collect();
    let allocations = midmoe_alloc_count::allocations_in(|| {
        for k in 0..capacity + 5 {
            let masked = [k == 0, false, k % 2 == 1];
            rec.record(k as u64 * 100, k as u64 * 100 + 90, &actions, &masked);
        }
    });
    assert_eq!(allocations, 0);
    assert_eq!((rec.actions.len(), rec.actions.dropped()), (capacity, 5));
    assert_eq!(rec.actions.head(0), &actions[..]);
    assert_eq!(rec.actions.obs_time_ns(3), Some(300));
    assert_eq!(rec.masked(0), &[true, false, false]);
    assert_eq!(rec.masked(1), &[false, false, true]);
    // Past the end, and a chunk of the wrong length is dropped with no masks kept.
    assert!(rec.masked(capacity).is_empty());
    let mut short = ChunkRecorder::new(len, experts, 2);
    short.record(0, 0, &actions[..10], &[false; 3]);
    assert_eq!((short.actions.len(), short.actions.dropped()), (0, 1));
    assert!(short.masked(0).is_empty());
}
