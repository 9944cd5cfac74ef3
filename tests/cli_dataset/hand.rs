//! The seed's formulas written out by hand for tests/cli_dataset.rs: decoding the
//! experts' raw heads (the layouts of models/src/representation.rs), adherence (policy.md
//! "Metrics") and the self-consistency weight. Deliberately shares no code with the
//! command.

// cam_high of rig/aloha-bench.toml (the oracle's rig).
pub const FX: f32 = 296.3753;
pub const CX: f32 = 320.0;
pub const CY: f32 = 240.0;
pub const WIDTH: f32 = 640.0;
pub const HEIGHT: f32 = 480.0;

/// One expert's decoded head in normalised units, by the raw layouts of
/// models/src/representation.rs written out again.
pub enum Head {
    Bbox {
        corners: [[f32; 2]; 4],
    },
    Grasp {
        point: Option<[f32; 2]>,
        q: [f32; 4],
    },
    Trace {
        points: Vec<[f32; 2]>,
    },
    Depth {
        points: Vec<[f32; 2]>,
        depth: Vec<f32>,
    },
    None,
}

pub fn sig(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

pub fn hand_decode(kind: &str, r: &[f32]) -> Head {
    match kind {
        "bbox2d" => {
            let (x0, y0, x1, y1) = (sig(r[0]), sig(r[1]), sig(r[2]), sig(r[3]));
            Head::Bbox {
                corners: [[x0, y0], [x0, y1], [x1, y0], [x1, y1]],
            }
        }
        "grasp" => {
            // centroid + offset, camera-frame metres, projected with cam_high's pinhole.
            let p = [r[0] + r[3], r[1] + r[4], r[2] + r[5]];
            // Both the centroid and the grasp point must be in front of the camera.
            let point = (r[2] > 0.0 && p[2] > 0.0).then(|| {
                [
                    (FX * p[0] / p[2] + CX) / WIDTH,
                    (FX * p[1] / p[2] + CY) / HEIGHT,
                ]
            });
            let n = (r[6] * r[6] + r[7] * r[7] + r[8] * r[8] + r[9] * r[9]).sqrt();
            Head::Grasp {
                point,
                q: [r[6] / n, r[7] / n, r[8] / n, r[9] / n],
            }
        }
        "trace2d" => Head::Trace {
            points: (0..10)
                .map(|i| [sig(r[2 * i]), sig(r[2 * i + 1])])
                .collect(),
        },
        "trace_depth" => Head::Depth {
            points: (0..10)
                .map(|i| [sig(r[3 * i]), sig(r[3 * i + 1])])
                .collect(),
            depth: (0..10).map(|i| r[3 * i + 2]).collect(),
        },
        _ => Head::None,
    }
}

pub fn dist(a: [f32; 2], b: &[f32]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The seed's adherence against one arm's τ (`tau`: [10, 3] u, v, d; `rot`: [10, 6]
/// u, v, qw, qx, qy, qz). λ_d = 1 (models::metrics::SEED_LAMBDA_DEPTH, checked below).
pub fn hand_adherence(head: &Head, tau: &[f32], rot: &[f32]) -> Option<f32> {
    let pts = || tau.chunks_exact(3);
    match head {
        Head::Bbox { corners } => Some(
            pts()
                .flat_map(|p| corners.iter().map(move |c| dist(*c, p)))
                .fold(f32::INFINITY, f32::min),
        ),
        Head::Grasp { point, q } => {
            let point = (*point)?;
            Some(
                pts()
                    .zip(rot.chunks_exact(6))
                    .map(|(p, r)| {
                        let dot = (q[0] * r[2] + q[1] * r[3] + q[2] * r[4] + q[3] * r[5]).abs();
                        let angle = f64::from(dot).min(1.0).acos() as f32;
                        dist(point, p) + 0.1 * angle
                    })
                    .fold(f32::INFINITY, f32::min),
            )
        }
        Head::Trace { points } => Some(
            points
                .iter()
                .zip(pts())
                .map(|(e, p)| dist(*e, p))
                .sum::<f32>()
                / 10.0,
        ),
        Head::Depth { points, depth } => Some(
            points
                .iter()
                .zip(depth)
                .zip(pts())
                .map(|((e, d), p)| dist(*e, p) + 1.0 * (d - p[2]).abs())
                .sum::<f32>()
                / 10.0,
        ),
        Head::None => None,
    }
}

/// λ_E by kind name.
pub type LambdaFn = Box<dyn Fn(&str) -> f32>;

pub fn lambda_paper(kind: &str) -> f32 {
    match kind {
        "bbox2d" => 4.0,
        "grasp" => 1.0,
        "trace2d" | "trace_depth" => 2.0,
        _ => 1.0,
    }
}

pub fn hand_weight(kinds: &[String], row: &[f32], lambda: &dyn Fn(&str) -> f32) -> f32 {
    let terms: Vec<f64> = kinds
        .iter()
        .zip(row)
        .filter(|(_, a)| a.is_finite())
        .map(|(k, a)| f64::from(lambda(k)) * f64::from(*a))
        .collect();
    (-terms.iter().sum::<f64>() / terms.len() as f64).exp() as f32
}
