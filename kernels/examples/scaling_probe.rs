use kernels::cpu::Activation;
use kernels::cpu::conv::{Conv2dShape, conv2d};
use kernels::cpu::parallel;
use std::hint::black_box;
use std::time::Instant;

fn work(n: usize) -> f32 {
    let mut acc = [1.0f32; 16];
    for i in 0..n {
        for a in acc.iter_mut() {
            *a = a.mul_add(1.000001, (i & 7) as f32 * 1e-9);
        }
    }
    acc.iter().sum()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn main() {
    let n = 200_000;
    let one = median(
        (0..50)
            .map(|_| {
                let t = Instant::now();
                black_box(work(2 * n));
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    let two = median(
        (0..50)
            .map(|_| {
                let t = Instant::now();
                parallel::join(
                    || {
                        black_box(work(n));
                    },
                    || {
                        black_box(work(n));
                    },
                );
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    println!(
        "pure compute: 1 thread {one:.3} ms, join {two:.3} ms, x{:.2}",
        one / two
    );
    let s = Conv2dShape {
        in_c: 64,
        in_h: 30,
        in_w: 40,
        out_c: 64,
        kh: 3,
        kw: 3,
        stride: 1,
        pad: 1,
    };
    let x: Vec<f32> = (0..s.input_len()).map(|i| (i % 7) as f32 * 0.1).collect();
    let w: Vec<f32> = (0..s.weight_len()).map(|i| (i % 5) as f32 * 0.01).collect();
    let mut y = vec![0.0; s.output_len()];
    let mut sc = vec![0.0; s.scratch_len()];
    let t = median(
        (0..200)
            .map(|_| {
                let t = Instant::now();
                conv2d(&s, &x, &w, None, None, Activation::Relu, &mut y, &mut sc);
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    );
    println!(
        "layer1 direct conv: {t:.3} ms (MIDMOE_THREADS={:?})",
        std::env::var("MIDMOE_THREADS").ok()
    );
}
