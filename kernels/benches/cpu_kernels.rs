//! Every CPU kernel family at the shapes the `compact` model runs (d_model 256, 8 heads,
//! FFN 1024; ResNet-18 base 64 on 3×120×160 camera images, 4 cameras, 4 experts, chunk 10):
//!
//! - conv2d f32 (generic, and prepared where this CPU has a faster form) and int8 (packed,
//!   as the int8 experts and trunks run): layer1's 3×3 s1 64→64 on 30×40, layer2's first
//!   3×3 s2 64→128 on 30×40, its 1×1 s2 downsample and its 3×3 s1 128→128 on 15×20,
//!   layer3's 3×3 s1 256→256 on 8×10 and layer4's 512→512 on 4×5;
//! - linear (the sgemm): the encoder FFN over the 81 encoder tokens (1 proprio + 4 cameras
//!   × 20 positions), its down projection, the K/V projection of M (85 tokens = 81 + 4
//!   experts), a decoder projection over the 10-step chunk;
//! - layer norm and softmax over the encoder's rows, attention (encoder self 81×81,
//!   decoder cross 10×85, decoder self 10×10), GELU over the FFN's hidden layer;
//! - pooling (the stem's 3×3 s2 max pool on 64×60×80, the global average of layer4's
//!   512×4×5), resize + normalise (a 480×640 frame to 120×160), elementwise add / add-row,
//!   the feature-map transpose ([512, 20] → [20, 512]).
//!
//! The bench ids carry their shapes. `cargo bench -p kernels --bench cpu_kernels`
//! (`MIDMOE_THREADS=1` keeps the kernels on one thread).

use std::hint::black_box;
use std::time::Duration;

use criterion::{
    BenchmarkGroup, Criterion, criterion_group, criterion_main, measurement::WallTime,
};
use kernels::cpu::Activation;
use kernels::cpu::attention::attention;
use kernels::cpu::conv::Conv2dShape;
use kernels::cpu::conv::gemm::conv2d;
use kernels::cpu::conv::int8::{ActivationQuant, QuantizedWeights};
use kernels::cpu::conv::int8_packed::{PackedInt8Conv, conv2d_int8_packed};
use kernels::cpu::conv::prepared::PreparedConv;
use kernels::cpu::elementwise::{add, add_row, gelu};
use kernels::cpu::image::{ResizeShape, resize_normalize};
use kernels::cpu::layout::transpose;
use kernels::cpu::linear::linear;
use kernels::cpu::norm::{layer_norm, softmax_rows};
use kernels::cpu::pool::{global_avg_pool, max_pool2d};

const D: usize = 256;
const HEADS: usize = 8;
const FFN: usize = 1024;
/// Encoder tokens: proprio + 4 cameras × (4×5 feature positions).
const ENC: usize = 81;
/// M, the decoder's memory: the encoder tokens + 4 experts.
const MEM: usize = 85;
const CHUNK: usize = 10;

/// Deterministic values in [-1, 1) (a splitmix sequence from `seed`).
fn values(n: usize, seed: u64) -> Vec<f32> {
    let mut z = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15);
    (0..n)
        .map(|_| {
            z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut x = z;
            x = (x ^ (x >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            x = (x ^ (x >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((x ^ (x >> 31)) >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        })
        .collect()
}

fn group<'a>(c: &'a mut Criterion, name: &str) -> BenchmarkGroup<'a, WallTime> {
    let mut g = c.benchmark_group(name);
    g.sample_size(30)
        .warm_up_time(Duration::from_millis(500))
        .measurement_time(Duration::from_secs(2));
    g
}

/// The compact ResNet-18's convolutions benched here: (id, shape).
fn convs() -> [(&'static str, Conv2dShape); 6] {
    let s = |in_c, hw: (usize, usize), out_c, k, stride, pad| Conv2dShape {
        in_c,
        in_h: hw.0,
        in_w: hw.1,
        out_c,
        kh: k,
        kw: k,
        stride,
        pad,
    };
    [
        ("layer1_3x3_s1_64to64_30x40", s(64, (30, 40), 64, 3, 1, 1)),
        ("layer2_3x3_s2_64to128_30x40", s(64, (30, 40), 128, 3, 2, 1)),
        (
            "layer2_3x3_s1_128to128_15x20",
            s(128, (15, 20), 128, 3, 1, 1),
        ),
        ("layer3_3x3_s1_256to256_8x10", s(256, (8, 10), 256, 3, 1, 1)),
        ("layer4_3x3_s1_512to512_4x5", s(512, (4, 5), 512, 3, 1, 1)),
        (
            "layer2_downsample_1x1_s2_64to128_30x40",
            s(64, (30, 40), 128, 1, 2, 0),
        ),
    ]
}

/// f32 (`conv2d`, and the prepared Winograd / output-channel-lane form where this CPU has
/// one, as the executor runs it) and int8 (packed) on the same inputs: the input is
/// post-ReLU (≥ 0), as every conv after the stem sees it.
fn conv(c: &mut Criterion) {
    let mut g = group(c, "conv2d");
    for (id, s) in convs() {
        let x: Vec<f32> = values(s.input_len(), 1).iter().map(|v| v.abs()).collect();
        let w = values(s.weight_len(), 2);
        let b = values(s.out_c, 3);
        let mut y = vec![0f32; s.output_len()];
        let mut scratch = vec![0f32; s.scratch_len()];
        g.bench_function(format!("f32_{id}"), |bch| {
            bch.iter(|| {
                conv2d(
                    &s,
                    &x,
                    &w,
                    Some(&b),
                    None,
                    Activation::Relu,
                    &mut y,
                    &mut scratch,
                );
                black_box(&y);
            })
        });
        if let Some(prepared) = PreparedConv::new(&s, &w) {
            let mut scratch = vec![0f32; prepared.scratch_len()];
            g.bench_function(format!("f32_prepared_{id}"), |bch| {
                bch.iter(|| {
                    prepared.run(&x, Some(&b), None, Activation::Relu, &mut y, &mut scratch);
                    black_box(&y);
                })
            });
        }
        let q = QuantizedWeights::quantize(&w, s.out_c, s.depth());
        let packed = PackedInt8Conv::new(&s, &q).expect("the compact shapes pack");
        let aq = ActivationQuant::from_range(0.0, 1.0);
        let mut bytes = vec![0u8; packed.scratch_len()];
        y.fill(0.0);
        let mut int8 = |y: &mut [f32]| {
            conv2d_int8_packed(
                &packed,
                &x,
                aq,
                Some(&b),
                None,
                Activation::Relu,
                y,
                &mut bytes,
            );
            black_box(&*y);
        };
        int8(&mut y);
        // A kernel that cannot run here writes nothing: that would time an empty call.
        assert!(
            y.iter().any(|v| *v != 0.0),
            "{id}: the int8 kernel wrote nothing"
        );
        g.bench_function(format!("int8_packed_{id}"), |bch| bch.iter(|| int8(&mut y)));
    }
    g.finish();
}

fn linears(c: &mut Criterion) {
    let mut g = group(c, "linear");
    for (id, rows, inp, out, act) in [
        (
            "encoder_ffn_up_gelu_81x256to1024",
            ENC,
            D,
            FFN,
            Activation::Gelu,
        ),
        (
            "encoder_ffn_down_81x1024to256",
            ENC,
            FFN,
            D,
            Activation::None,
        ),
        ("memory_kv_proj_85x256to256", MEM, D, D, Activation::None),
        ("decoder_proj_10x256to256", CHUNK, D, D, Activation::None),
    ] {
        let x = values(rows * inp, 4);
        let w = values(out * inp, 5);
        let b = values(out, 6);
        let mut y = vec![0f32; rows * out];
        g.bench_function(id, |bch| {
            bch.iter(|| {
                linear(rows, inp, out, &x, &w, Some(&b), act, &mut y);
                black_box(&y);
            })
        });
    }
    g.finish();
}

fn transformer_parts(c: &mut Criterion) {
    let mut g = group(c, "transformer");
    let x = values(ENC * D, 7);
    let (gamma, beta) = (values(D, 8), values(D, 9));
    let mut y = vec![0f32; ENC * D];
    g.bench_function("layer_norm_81x256", |b| {
        b.iter(|| {
            layer_norm(ENC, D, 1e-5, &x, &gamma, &beta, &mut y);
            black_box(&y);
        })
    });
    // One encoder self-attention's scores: 8 heads × 81 queries, 81 keys each.
    let scores = values(HEADS * ENC * ENC, 10);
    let mut s = scores.clone();
    g.bench_function("softmax_rows_648x81", |b| {
        b.iter(|| {
            s.copy_from_slice(&scores);
            softmax_rows(HEADS * ENC, ENC, &mut s);
            black_box(&s);
        })
    });
    for (id, lq, lk) in [
        ("attention_encoder_self_81x81_d256_h8", ENC, ENC),
        ("attention_decoder_cross_10x85_d256_h8", CHUNK, MEM),
        ("attention_decoder_self_10x10_d256_h8", CHUNK, CHUNK),
    ] {
        let q = values(lq * D, 11);
        let (k, v) = (values(lk * D, 12), values(lk * D, 13));
        let mut y = vec![0f32; lq * D];
        let mut scratch = vec![0f32; kernels::cpu::attention::scratch_len(lq, lk)];
        g.bench_function(id, |b| {
            b.iter(|| {
                attention(lq, lk, D, HEADS, &q, &k, &v, &mut y, &mut scratch);
                black_box(&y);
            })
        });
    }
    let hidden = values(ENC * FFN, 14);
    let mut out = vec![0f32; ENC * FFN];
    g.bench_function("gelu_scalar_81x1024", |b| {
        b.iter(|| {
            for (o, h) in out.iter_mut().zip(&hidden) {
                *o = gelu(*h);
            }
            black_box(&out);
        })
    });
    g.finish();
}

fn image_and_memory(c: &mut Criterion) {
    let mut g = group(c, "image_pool_elementwise");
    let frame: Vec<u8> = (0..480 * 640 * 3).map(|i| (i * 31 % 251) as u8).collect();
    let shape = ResizeShape {
        src_h: 480,
        src_w: 640,
        dst_h: 120,
        dst_w: 160,
    };
    let mut image = vec![0f32; 3 * 120 * 160];
    g.bench_function("resize_normalize_480x640_to_120x160", |b| {
        b.iter(|| {
            resize_normalize(
                &shape,
                &frame,
                [0.485, 0.456, 0.406],
                [0.229, 0.224, 0.225],
                &mut image,
            );
            black_box(&image);
        })
    });
    let stem = values(64 * 60 * 80, 15);
    let mut pooled = vec![0f32; 64 * 30 * 40];
    g.bench_function("max_pool_3x3_s2_64x60x80", |b| {
        b.iter(|| {
            max_pool2d(64, 60, 80, 3, 2, 1, &stem, &mut pooled);
            black_box(&pooled);
        })
    });
    let layer4 = values(512 * 20, 16);
    let mut avg = vec![0f32; 512];
    g.bench_function("global_avg_pool_512x4x5", |b| {
        b.iter(|| {
            global_avg_pool(512, 20, &layer4, &mut avg);
            black_box(&avg);
        })
    });
    let (a, bb) = (values(64 * 30 * 40, 17), values(64 * 30 * 40, 18));
    let mut sum = vec![0f32; a.len()];
    g.bench_function("add_64x30x40", |b| {
        b.iter(|| {
            add(&a, &bb, &mut sum);
            black_box(&sum);
        })
    });
    let (x, row) = (values(CHUNK * D, 19), values(D, 20));
    let mut y = vec![0f32; CHUNK * D];
    g.bench_function("add_row_10x256", |b| {
        b.iter(|| {
            add_row(D, &x, &row, &mut y);
            black_box(&y);
        })
    });
    let mut tokens = vec![0f32; 512 * 20];
    g.bench_function("transpose_512x20", |b| {
        b.iter(|| {
            transpose(512, 20, &layer4, &mut tokens);
            black_box(&tokens);
        })
    });
    g.finish();
}

criterion_group!(benches, conv, linears, transformer_parts, image_and_memory);
criterion_main!(benches);
