//! One control tick (two ALOHA arms: take states, publish the joint state, take a chunk,
//! play back with ACT ensembling, safety per arm, publish commands) with the bus threads
//! replaced by in-line echoes through the same triple buffers — the CPU cost behind the
//! run report's `control_tick_cpu_us`. `cargo bench --bench control_loop`.

use criterion::{Criterion, criterion_group, criterion_main};
use runtime::chunk::{Blend, ChunkPlayer, PlayerConfig};
use runtime::safety::{ArmSafety, SafetyConfig, aloha_limits};
use runtime::sync::triple_buffer::triple_buffer;
use runtime::system::control::{ArmPort, ControlLoop};
use runtime::system::messages::{ArmCommandMsg, ArmStateMsg, ChunkMsg, JointStateMsg, ReadStatus};

const PERIOD_NS: u64 = 20_000_000;

fn bench(c: &mut Criterion) {
    let arm = firmware_bridge::arm::ArmDescription::aloha_follower();
    let limits = aloha_limits(&arm, 5f32.to_radians(), 0.1).unwrap();
    let n = limits.len();
    let dim = 2 * n;
    let chunk_len = 10;
    let mut buses = Vec::new();
    let mut ports = Vec::new();
    for a in 0..2 {
        let mut st = ArmStateMsg::new(n);
        st.status = ReadStatus::Ok;
        for (p, l) in st.positions.iter_mut().zip(&limits) {
            *p = 0.5 * (l.min + l.max);
        }
        let (cmd_tx, cmd_rx) = triple_buffer(&ArmCommandMsg::new(n));
        let (state_tx, state_rx) = triple_buffer(&st);
        let safety = ArmSafety::new(&limits, SafetyConfig::default()).unwrap();
        ports.push(ArmPort::new(
            format!("arm{a}"),
            a * n,
            n,
            state_rx,
            cmd_tx,
            None,
            safety,
        ));
        buses.push((cmd_rx, state_tx, st));
    }
    let (mut chunk_tx, chunk_rx) = triple_buffer(&ChunkMsg::new(chunk_len * dim));
    let (joint_tx, _joint_rx) = triple_buffer(&JointStateMsg::new());
    let player = ChunkPlayer::new(PlayerConfig {
        dim,
        chunk_len,
        step_ns: PERIOD_NS,
        blend: Blend::Ensemble { m: 0.01 },
        max_chunks: chunk_len,
    })
    .unwrap();
    let mut ctl = ControlLoop::new(
        ports,
        chunk_rx,
        joint_tx,
        player,
        dim,
        3 * PERIOD_NS,
        1 << 16,
    );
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
