//! Capture cost of the observation sources at ALOHA's 480×640, next to the floor: copying
//! one frame (memcpy of 921,600 bytes), which every capture does at least once.
//!
//! - synthetic: one camera, and the four ALOHA cameras in turn;
//! - replay (`--features hdf5`): `Episode::read_frame` from a temporary 480×640 episode,
//!   contiguous and gzip-chunked (one frame a chunk, as ALOHA's h5py writes do not compress
//!   by default but exported data sets often do).
//!
//! Measured on the shared 2-core dev VM (criterion medians of two runs, noisy: other jobs
//! compile alongside): memcpy floor 53–54 µs; synthetic 78–93 µs a camera, 0.42–0.55 ms
//! for the four; replay read_frame 114 µs contiguous (231 µs before reading straight into
//! the caller's buffer), 5.1–5.6 ms gzip-chunked (four gzip cameras would not keep up with
//! 50 Hz here).
//!
//! Run: `cargo bench -p runtime --bench observe --features hdf5`.

use std::hint::black_box;
use std::time::Duration;

use criterion::{Criterion, criterion_group, criterion_main};
use runtime::observe::{ALOHA_HEIGHT, ALOHA_WIDTH, Camera, aloha_synthetic_cameras};

const FRAME: usize = ALOHA_HEIGHT * ALOHA_WIDTH * 3;
const PERIOD_NS: u64 = 20_000_000;

fn synthetic(c: &mut Criterion) {
    let mut group = c.benchmark_group("observe_480x640");
    group.measurement_time(Duration::from_secs(3));
    let src = vec![7u8; FRAME];
    let mut out = vec![0u8; FRAME];
    group.bench_function("floor_memcpy_frame", |b| {
        b.iter(|| out.copy_from_slice(black_box(&src)))
    });
    let mut cams = aloha_synthetic_cameras(ALOHA_HEIGHT, ALOHA_WIDTH, 1);
    let mut now = 0u64;
    group.bench_function("synthetic_capture_1_camera", |b| {
        b.iter(|| {
            now += PERIOD_NS;
            cams[0].capture(now, &mut out).unwrap()
        })
    });
    group.bench_function("synthetic_capture_4_cameras", |b| {
        b.iter(|| {
            now += PERIOD_NS;
            for cam in cams.iter_mut() {
                cam.capture(now, &mut out).unwrap();
            }
        })
    });
    #[cfg(feature = "hdf5")]
    replay(&mut group, &mut out);
    group.finish();
}

#[cfg(feature = "hdf5")]
fn replay(
    group: &mut criterion::BenchmarkGroup<'_, criterion::measurement::WallTime>,
    out: &mut [u8],
) {
    use runtime::observe::Episode;
    const T: usize = 8;
    let dir = std::env::temp_dir().join(format!("midmoe-observe-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (label, gzip) in [("contiguous", false), ("gzip_chunked", true)] {
        let path = dir.join(format!("{label}.hdf5"));
        write_episode(&path, T, gzip, &midmoe_rig::Rig::aloha_sim().camera_names());
        let ep = Episode::open(&path).unwrap();
        let mut t = 0;
        group.bench_function(format!("replay_read_frame_{label}"), |b| {
            b.iter(|| {
                t = (t + 1) % T;
                ep.read_frame(0, t, out).unwrap()
            })
        });
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// An episode in the ALOHA layout with varied (not constant) pixels, so gzip has work to do.
#[cfg(feature = "hdf5")]
fn write_episode(path: &std::path::Path, t: usize, gzip: bool, cameras: &[&str]) {
    let file = hdf5::File::create(path).unwrap();
    let (h, w) = (ALOHA_HEIGHT, ALOHA_WIDTH);
    let pixels: Vec<u8> = (0..t * h * w * 3)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8 / 4 + (i % 191) as u8)
        .collect();
    let images = ndarray::Array4::from_shape_vec((t, h, w, 3), pixels).unwrap();
    for cam in cameras {
        let builder = file.new_dataset_builder();
        let builder = if gzip {
            builder.chunk((1, h, w, 3)).deflate(4)
        } else {
            builder
        };
        builder
            .with_data(&images)
            .create(format!("observations/images/{cam}").as_str())
            .unwrap();
    }
    let joints = ndarray::Array2::<f64>::zeros((t, 14));
    for name in ["observations/qpos", "action"] {
        file.new_dataset_builder()
            .with_data(&joints)
            .create(name)
            .unwrap();
    }
}

criterion_group!(benches, synthetic);
criterion_main!(benches);
