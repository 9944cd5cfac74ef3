//! One control tick (two ALOHA arms: take states, publish the joint state, take a chunk,
//! play back with ACT ensembling, safety per arm, publish commands) with the bus threads
//! replaced by in-line echoes through the same triple buffers — the CPU cost behind the
//! run report's `control_tick_cpu_us`. `cargo bench --bench control_loop`.

use criterion::{Criterion, criterion_group, criterion_main};
use runtime::chunk::Blend;
use runtime::system::loop_fixture::{TwoArmLoop, two_arm_loop};

const PERIOD_NS: u64 = 20_000_000;

fn bench(c: &mut Criterion) {
    let TwoArmLoop {
        mut ctl,
        mut buses,
        chunks: mut chunk_tx,
        joints: _joint_rx,
        limits,
        n,
        ..
    } = two_arm_loop(PERIOD_NS, Blend::Ensemble { m: 0.01 }, 1 << 16);
    let mut tick = 0u64;
    c.bench_function("control tick, 2 arms, ensemble over 10 chunks", |b| {
        b.iter(|| {
            let now = 1_000_000_000 + tick * PERIOD_NS;
            if tick.is_multiple_of(5) {
                let m = chunk_tx.input();
                m.seq = tick / 5 + 1;
                m.obs_time_ns = now;
                for (i, v) in m.actions.iter_mut().enumerate() {
                    let l = &limits[i % n];
                    *v = 0.5 * (l.min + l.max)
                        + 0.1 * (l.max - l.min) * ((tick + i as u64) as f32 * 0.01).sin();
                }
                chunk_tx.publish();
            }
            ctl.tick(now);
            for (cmd_rx, state_tx, st) in &mut buses {
                if cmd_rx.update() {
                    st.cmd_seq = cmd_rx.output().seq;
                }
                st.seq += 1;
                st.time_ns = now;
                *state_tx.input() = *st;
                state_tx.publish();
            }
            tick += 1;
        })
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
