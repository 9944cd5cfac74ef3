//! Wake-up jitter of the bare sleep loop, with and without the real-time setup.
//!
//! `cargo run -p runtime --release --example rt_jitter -- [RATE_HZ] [TICKS] [FIFO_PRIO] [CPU]`
//! (defaults 1000 Hz, 5000 ticks, no FIFO, no pinning; FIFO also asks for mlockall).
//! Prints what the setup applied, its warning if any, and the lateness percentiles in µs.

use runtime::clock::MonotonicClock;
use runtime::jitter::bare_sleep_loop;
use runtime::latency::LatencyRecorder;
use runtime::rt::{RtRequest, apply_to_current_thread};

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize| args.get(i).filter(|a| a.as_str() != "-");
    let rate_hz: f64 = arg(0).and_then(|a| a.parse().ok()).unwrap_or(1000.0);
    let ticks: u64 = arg(1).and_then(|a| a.parse().ok()).unwrap_or(5000);
    let fifo_priority: Option<u8> = arg(2).and_then(|a| a.parse().ok());
    let cpu: Option<usize> = arg(3).and_then(|a| a.parse().ok());
    let req = RtRequest {
        fifo_priority,
        cpu,
        lock_memory: fifo_priority.is_some(),
    };
    let handle = std::thread::spawn(move || {
        let outcome = apply_to_current_thread(&req);
        let mut rec = LatencyRecorder::with_capacity(ticks as usize);
        bare_sleep_loop(
            &MonotonicClock,
            rate_hz,
            ticks,
            &std::sync::atomic::AtomicBool::new(false),
            &mut rec,
        );
        (outcome, rec.summary(1e-3))
    });
    let Ok((outcome, s)) = handle.join() else {
        eprintln!("the measuring thread panicked");
        std::process::exit(1);
    };
    println!("request {req:?}");
    println!("outcome {outcome:?}");
    if let Some(w) = outcome.warning() {
        eprintln!("{w}");
    }
    println!(
        "{rate_hz} Hz x {}: lateness p50 {:.1} µs, p99 {:.1} µs, p99.9 {:.1} µs, max {:.1} µs, mean {:.1} µs",
        s.count, s.p50, s.p99, s.p999, s.max, s.mean
    );
}
