//! Cost of the triple buffer's handoff: one publish + one read on one thread (the bare
//! protocol: two atomic swaps and a load), the same with a 512-float embedding filled in
//! place, and a reader's `read` while another thread publishes flat out (the shared byte's
//! cache line bouncing between cores).
//! Run: `cargo bench -p runtime --bench triple_buffer`.

use std::hint::black_box;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use criterion::{Criterion, criterion_group, criterion_main};
use runtime::sync::triple_buffer;

fn handoff(c: &mut Criterion) {
    let (mut w, mut r) = triple_buffer(&[0u64; 2]);
    let mut seq = 0u64;
    c.bench_function("triple_buffer/publish+read [u64; 2]", |b| {
        b.iter(|| {
            seq += 1;
            w.write([seq; 2]);
            black_box(r.read()[1])
        });
    });

    let (mut w, mut r) = triple_buffer(&vec![0.0f32; 512]);
    let mut k = 0.0f32;
    c.bench_function("triple_buffer/fill 512 f32+publish+read", |b| {
        b.iter(|| {
            k += 1.0;
            w.input().fill(black_box(k));
            w.publish();
            black_box(r.read()[511])
        });
    });

    let (mut w, mut r) = triple_buffer(&[0u64; 8]);
    let stop = Arc::new(AtomicBool::new(false));
    let writer_stop = Arc::clone(&stop);
    let writer = std::thread::spawn(move || {
        let mut seq = 0u64;
        while !writer_stop.load(Ordering::Relaxed) {
            seq += 1;
            w.write([seq; 8]);
        }
    });
    c.bench_function("triple_buffer/read while another thread publishes", |b| {
        b.iter(|| black_box(r.read()[7]));
    });
    stop.store(true, Ordering::Relaxed);
    let _ = writer.join();
}

criterion_group!(benches, handoff);
criterion_main!(benches);
