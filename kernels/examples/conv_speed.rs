//! GFLOP/s of `conv2d` on the ResNet-18 convolutions at 120×160 (the compact expert).
//! `cargo run --release -p kernels --example conv_speed` (`MIDMOE_ISA=avx2` caps the kernel).
//! `... --example conv_speed -- forms` also times, per shape, every other form that applies
//! on every ISA it runs on here (Winograd, the direct conv), and the output-channel-lane
//! forms (narrow, Winograd lanes) on the best ISA here, taking turns per round.

use std::time::Instant;

use kernels::cpu::Activation;
use kernels::cpu::conv::Conv2dShape;
use kernels::cpu::conv::gemm::{conv2d, conv2d_direct, direct_runs_on};
use kernels::cpu::conv::winograd::WinogradConv;
#[cfg(target_arch = "x86_64")]
use kernels::cpu::conv::{narrow::NarrowConv, winograd_lanes::WinogradLanes};
use kernels::cpu::sgemm::Isa;

/// Seconds per call of one round of `iters` calls.
fn best_of_1(iters: usize, f: &mut dyn FnMut()) -> f64 {
    let t = Instant::now();
    for _ in 0..iters {
        f();
    }
    t.elapsed().as_secs_f64() / iters as f64
}

/// Best of 5 rounds of `iters` calls, seconds per call.
fn best_of(iters: usize, mut f: impl FnMut()) -> f64 {
    let mut best = f64::MAX;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..iters {
            f();
        }
        best = best.min(t.elapsed().as_secs_f64() / iters as f64);
    }
    best
}

fn main() {
    let sh = |in_c, in_h, in_w, out_c, k, stride, pad| Conv2dShape {
        in_c,
        in_h,
        in_w,
        out_c,
        kh: k,
        kw: k,
        stride,
        pad,
    };
    // (shape, count in resnet18)
    let layers = [
        (sh(3, 120, 160, 64, 7, 2, 3), 1),
        (sh(64, 30, 40, 64, 3, 1, 1), 4),
        (sh(64, 30, 40, 128, 3, 2, 1), 1),
        (sh(128, 15, 20, 128, 3, 1, 1), 3),
        (sh(64, 30, 40, 128, 1, 2, 0), 1),
        (sh(128, 15, 20, 256, 3, 2, 1), 1),
        (sh(256, 8, 10, 256, 3, 1, 1), 3),
        (sh(128, 15, 20, 256, 1, 2, 0), 1),
        (sh(256, 8, 10, 512, 3, 2, 1), 1),
        (sh(512, 4, 5, 512, 3, 1, 1), 3),
        (sh(256, 8, 10, 512, 1, 2, 0), 1),
        // Not in resnet18: probes for M and n effects.
        (sh(64, 30, 40, 128, 3, 1, 1), 0),
        (sh(64, 15, 20, 64, 3, 1, 1), 0),
        (sh(128, 30, 40, 64, 3, 1, 1), 0),
        // The smallest convs the output-channel-lane forms apply to.
        (sh(64, 8, 10, 64, 3, 1, 1), 0),
        (sh(64, 4, 5, 64, 3, 1, 1), 0),
        (sh(64, 2, 2, 64, 1, 1, 0), 0),
    ];
    let threads = if kernels::cpu::conv::single_threaded() {
        1
    } else {
        2
    };
    println!(
        "isa {:?}, {threads} thread(s)",
        kernels::cpu::sgemm::Isa::detect()
    );
    let forms = std::env::args().any(|a| a == "forms");
    let mut total = 0.0;
    for (s, count) in layers {
        let x = vec![0.5f32; s.input_len()];
        let w = vec![0.01f32; s.weight_len()];
        let b = vec![0.1f32; s.out_c];
        let mut y = vec![0.0f32; s.output_len()];
        let mut scratch = vec![0.0f32; s.scratch_len()];
        let iters = (2e9 / (2.0 * s.macs() as f64)).max(5.0) as usize;
        let best = best_of(iters, || {
            conv2d(
                &s,
                &x,
                &w,
                Some(&b),
                None,
                Activation::Relu,
                &mut y,
                &mut scratch,
            )
        });
        total += best * count as f64;
        println!(
            "{:>3}x{:>3}x{:>3} -> {:>3} k{} s{}: {:7.1} us  {:6.1} GFLOP/s",
            s.in_c,
            s.in_h,
            s.in_w,
            s.out_c,
            s.kh,
            s.stride,
            best * 1e6,
            2.0 * s.macs() as f64 / best / 1e9
        );
        if !forms {
            continue;
        }
        // Every form on every ISA it runs on here, timed round-robin with conv2d (each round
        // one batch of each), best round: a shared machine's load hits them alike.
        let isas = [Isa::Avx512, Isa::Avx2, Isa::Portable];
        let wc = WinogradConv::new(&s, &w);
        #[cfg(target_arch = "x86_64")]
        let (nc, wl) = (NarrowConv::new(&s, &w), WinogradLanes::new(&s, &w));
        let mut variants: Vec<(String, Box<dyn FnMut() + '_>)> = Vec::new();
        let (x, w, b) = (&x, &w, &b);
        let mut y0 = vec![0.0f32; s.output_len()];
        let mut s0 = vec![0.0f32; s.scratch_len()];
        variants.push((
            "conv2d".into(),
            Box::new(move || conv2d(&s, x, w, Some(b), None, Activation::Relu, &mut y0, &mut s0)),
        ));
        if let Some(wc) = &wc {
            for isa in isas.into_iter().filter(|&i| WinogradConv::runs_on(i)) {
                let mut y = vec![0.0f32; s.output_len()];
                let mut ws = vec![0.0f32; wc.scratch_len()];
                variants.push((
                    format!("winograd {isa:?}"),
                    Box::new(move || {
                        wc.run_with(isa, x, Some(b), None, Activation::Relu, &mut y, &mut ws)
                    }),
                ));
            }
        }
        for isa in isas.into_iter().filter(|&i| direct_runs_on(i, &s)) {
            let mut y = vec![0.0f32; s.output_len()];
            let mut sc = vec![0.0f32; s.scratch_len()];
            variants.push((
                format!("direct {isa:?}"),
                Box::new(move || {
                    conv2d_direct(
                        isa,
                        &s,
                        x,
                        w,
                        Some(b),
                        None,
                        Activation::Relu,
                        &mut y,
                        &mut sc,
                    )
                }),
            ));
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(nc) = &nc {
            let mut y = vec![0.0f32; s.output_len()];
            let mut sc = vec![0.0f32; nc.scratch_len()];
            variants.push((
                format!("narrow {:?}", Isa::detect()),
                Box::new(move || nc.run(x, Some(b), None, Activation::Relu, &mut y, &mut sc)),
            ));
        }
        #[cfg(target_arch = "x86_64")]
        if let Some(wl) = &wl {
            let mut y = vec![0.0f32; s.output_len()];
            let mut sc = vec![0.0f32; wl.scratch_len()];
            variants.push((
                format!("winograd-lanes {:?}", Isa::detect()),
                Box::new(move || wl.run(x, Some(b), None, Activation::Relu, &mut y, &mut sc)),
            ));
        }
        if variants.len() < 2 {
            continue;
        }
        let mut best = vec![f64::MAX; variants.len()];
        for _ in 0..15 {
            for ((_, f), t) in variants.iter_mut().zip(&mut best) {
                *t = t.min(best_of_1(iters.div_ceil(3), f));
            }
        }
        for ((name, _), t) in variants.iter().zip(&best) {
            println!("    {name:>18}: {:7.1} us", t * 1e6);
        }
    }
    println!("resnet18 convs total: {:.2} ms", total * 1e3);
}
