//! Typed mid-level representations decoded from an expert's raw head tensor, exactly per
//! ARCHITECTURE.md's table (and `decode_head` in python/midmoe_ref/model.py).
//!
//! Raw layouts (`raw[i]`, f32, items interleaved):
//!
//! | kind | len | layout |
//! |---|---|---|
//! | `bbox2d` | 4 | u_min, v_min, u_max, v_max (sigmoid) |
//! | `bbox3d` | 7 | cx, cy, cz (m), sx, sy, sz (softplus, m), yaw (rad) |
//! | `grasp` | 10 | centroid xyz (m), approach offset xyz (m), quaternion w, x, y, z (normalised) |
//! | `keypoints` | 16 | 8 × (u, v) (sigmoid) |
//! | `trace2d` | 20 | 10 × (u, v) (sigmoid) |
//! | `trace_pose` | 60 | 10 × (u, v (sigmoid), qw, qx, qy, qz (normalised)) |
//! | `trace_depth` | 30 | 10 × (u, v (sigmoid), depth m) |
//! | `language` | 4 | logits of left, right, up, down |
//!
//! Image points are returned in **pixels** of the camera image the caller names
//! (x = u·width, y = v·height; PyTorch's normalised coordinates are `width = height = 1`).
//! Every type is fixed-size and `Copy`. Quaternions follow `F.normalize` (divide by
//! max(‖q‖, 1e-12)) and are stored as [`glam::Quat`] (x, y, z, w fields).

use glam::{Quat, Vec2, Vec3};

use crate::config::{KEYPOINTS, RepresentationKind, TRACE_POINTS};

/// Why a head tensor could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RepresentationError {
    /// A head tensor has the wrong number of values.
    #[error("{kind} head: {got} values, expected {want}")]
    Length {
        /// The head's kind.
        kind: &'static str,
        /// Its length.
        got: usize,
        /// The length its kind needs.
        want: usize,
    },
    /// A head tensor holds a NaN or infinity.
    #[error("{kind} head: non-finite value at {index}")]
    NonFinite {
        /// The head's kind.
        kind: &'static str,
        /// The index of the first non-finite value.
        index: usize,
    },
}

/// An axis-aligned 2-D box in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundingBox2D {
    /// Top-left corner (u_min·width, v_min·height).
    pub min: Vec2,
    /// Bottom-right corner (u_max·width, v_max·height).
    pub max: Vec2,
}

/// A 3-D box: center and size in metres, yaw in radians.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoundingBox3D {
    /// Center x, y, z, m.
    pub center: Vec3,
    /// Edge lengths x, y, z (softplus, so positive), m.
    pub size: Vec3,
    /// Rotation about z, rad.
    pub yaw: f32,
}

/// A grasp: centroid and approach offset in metres, gripper orientation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspPlan {
    /// Grasp point x, y, z, m.
    pub centroid: Vec3,
    /// Approach offset from the centroid x, y, z, m.
    pub offset: Vec3,
    /// Gripper orientation (normalised).
    pub rotation: Quat,
}

/// Keypoints in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Keypoints {
    /// (x, y) pixels, in head order.
    pub points: [Vec2; KEYPOINTS],
}

/// A 2-D trajectory trace in pixels (one point every 10 timesteps).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectoryTrace2D {
    /// (x, y) pixels, in time order.
    pub points: [Vec2; TRACE_POINTS],
}

/// A trace with the end effector's orientation at each point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TracePoseAware {
    /// (x, y) pixels, in time order.
    pub points: [Vec2; TRACE_POINTS],
    /// Orientation at each point (normalised).
    pub rotations: [Quat; TRACE_POINTS],
}

/// A trace with the depth (metres) of each point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TraceDepthAware {
    /// (x, y) pixels, in time order.
    pub points: [Vec2; TRACE_POINTS],
    /// Depth of each point, m.
    pub depth: [f32; TRACE_POINTS],
}

/// A language direction.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Left; the head's logit 0.
    Left,
    /// Right; logit 1.
    Right,
    /// Up; logit 2.
    Up,
    /// Down; logit 3.
    Down,
}

impl Direction {
    /// In the head's logit order.
    pub const ALL: [Self; 4] = [Self::Left, Self::Right, Self::Up, Self::Down];
}

/// The language head: logits and the arg-max direction.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LanguageDirection {
    /// The direction with the largest logit.
    pub direction: Direction,
    /// Logits in [`Direction::ALL`] order.
    pub logits: [f32; 4],
}

impl LanguageDirection {
    /// Softmax of the logits.
    pub fn probabilities(&self) -> [f32; 4] {
        let m = self
            .logits
            .iter()
            .copied()
            .fold(f32::NEG_INFINITY, f32::max);
        let e = self.logits.map(|l| (l - m).exp());
        let sum: f32 = e.iter().sum();
        e.map(|v| v / sum)
    }
}

/// Any decoded representation.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Representation {
    /// From a `bbox2d` head.
    BoundingBox2D(BoundingBox2D),
    /// From a `bbox3d` head.
    BoundingBox3D(BoundingBox3D),
    /// From a `grasp` head.
    Grasp(GraspPlan),
    /// From a `keypoints` head.
    Keypoints(Keypoints),
    /// From a `trace2d` head.
    Trace2D(TrajectoryTrace2D),
    /// From a `trace_pose` head.
    TracePose(TracePoseAware),
    /// From a `trace_depth` head.
    TraceDepth(TraceDepthAware),
    /// From a `language` head.
    Language(LanguageDirection),
}

/// The logistic function 1 / (1 + e^−x), as the heads' decoding applies it.
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + (-x).exp())
}

/// PyTorch's `F.softplus` (beta 1, threshold 20).
pub fn softplus(x: f32) -> f32 {
    if x > 20.0 { x } else { x.exp().ln_1p() }
}

/// Quaternion from raw (w, x, y, z), normalised like `F.normalize`.
fn quat_wxyz(r: &[f32]) -> Quat {
    let norm = (r[0] * r[0] + r[1] * r[1] + r[2] * r[2] + r[3] * r[3])
        .sqrt()
        .max(1e-12);
    Quat::from_xyzw(r[1] / norm, r[2] / norm, r[3] / norm, r[0] / norm)
}

impl Representation {
    /// Decodes a raw head tensor; image points in pixels of a `width × height` image.
    pub fn decode(
        kind: RepresentationKind,
        raw: &[f32],
        width: f32,
        height: f32,
    ) -> Result<Self, RepresentationError> {
        let want = kind.out_dim();
        if raw.len() != want {
            return Err(RepresentationError::Length {
                kind: kind.name(),
                got: raw.len(),
                want,
            });
        }
        if let Some(index) = raw.iter().position(|v| !v.is_finite()) {
            return Err(RepresentationError::NonFinite {
                kind: kind.name(),
                index,
            });
        }
        let px = |u: f32, v: f32| Vec2::new(sigmoid(u) * width, sigmoid(v) * height);
        let v3 = |r: &[f32]| Vec3::new(r[0], r[1], r[2]);
        Ok(match kind {
            RepresentationKind::Bbox2d => Self::BoundingBox2D(BoundingBox2D {
                min: px(raw[0], raw[1]),
                max: px(raw[2], raw[3]),
            }),
            RepresentationKind::Bbox3d => Self::BoundingBox3D(BoundingBox3D {
                center: v3(&raw[0..3]),
                size: Vec3::new(softplus(raw[3]), softplus(raw[4]), softplus(raw[5])),
                yaw: raw[6],
            }),
            RepresentationKind::Grasp => Self::Grasp(GraspPlan {
                centroid: v3(&raw[0..3]),
                offset: v3(&raw[3..6]),
                rotation: quat_wxyz(&raw[6..10]),
            }),
            RepresentationKind::Keypoints => Self::Keypoints(Keypoints {
                points: std::array::from_fn(|i| px(raw[2 * i], raw[2 * i + 1])),
            }),
            RepresentationKind::Trace2d => Self::Trace2D(TrajectoryTrace2D {
                points: std::array::from_fn(|i| px(raw[2 * i], raw[2 * i + 1])),
            }),
            RepresentationKind::TracePose => Self::TracePose(TracePoseAware {
                points: std::array::from_fn(|i| px(raw[6 * i], raw[6 * i + 1])),
                rotations: std::array::from_fn(|i| quat_wxyz(&raw[6 * i + 2..6 * i + 6])),
            }),
            RepresentationKind::TraceDepth => Self::TraceDepth(TraceDepthAware {
                points: std::array::from_fn(|i| px(raw[3 * i], raw[3 * i + 1])),
                depth: std::array::from_fn(|i| raw[3 * i + 2]),
            }),
            RepresentationKind::Language => {
                let logits = [raw[0], raw[1], raw[2], raw[3]];
                let best = (0..4).fold(0, |b, i| if logits[i] > logits[b] { i } else { b });
                Self::Language(LanguageDirection {
                    direction: Direction::ALL[best],
                    logits,
                })
            }
        })
    }

    /// The decoded values flattened in the raw layout's order (the reference's
    /// `decode_head` output; quaternions w, x, y, z), with points in pixels. `out` must
    /// hold `kind.out_dim()` values; returns how many were written.
    pub fn write_values(&self, out: &mut [f32]) -> usize {
        let mut n = 0;
        let mut push = |v: f32| {
            if let Some(slot) = out.get_mut(n) {
                *slot = v;
            }
            n += 1;
        };
        let wxyz = |q: &Quat| [q.w, q.x, q.y, q.z];
        match self {
            Self::BoundingBox2D(b) => {
                for v in [b.min.x, b.min.y, b.max.x, b.max.y] {
                    push(v);
                }
            }
            Self::BoundingBox3D(b) => {
                for v in b.center.to_array().into_iter().chain(b.size.to_array()) {
                    push(v);
                }
                push(b.yaw);
            }
            Self::Grasp(g) => {
                let vals = g.centroid.to_array().into_iter().chain(g.offset.to_array());
                for v in vals.chain(wxyz(&g.rotation)) {
                    push(v);
                }
            }
            Self::Keypoints(Keypoints { points: p }) => {
                for v in p.iter().flat_map(|p| p.to_array()) {
                    push(v);
                }
            }
            Self::Trace2D(TrajectoryTrace2D { points: p }) => {
                for v in p.iter().flat_map(|p| p.to_array()) {
                    push(v);
                }
            }
            Self::TracePose(t) => {
                for (p, q) in t.points.iter().zip(&t.rotations) {
                    push(p.x);
                    push(p.y);
                    for v in wxyz(q) {
                        push(v);
                    }
                }
            }
            Self::TraceDepth(t) => {
                for (p, d) in t.points.iter().zip(t.depth) {
                    push(p.x);
                    push(p.y);
                    push(d);
                }
            }
            Self::Language(l) => {
                for v in l.logits {
                    push(v);
                }
            }
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_kind_round_trips_its_layout() {
        for kind in RepresentationKind::ALL {
            let raw: Vec<f32> = (0..kind.out_dim())
                .map(|i| (i as f32 * 0.37).sin())
                .collect();
            let rep = Representation::decode(kind, &raw, 640.0, 480.0).unwrap();
            let mut out = vec![0.0; kind.out_dim()];
            assert_eq!(rep.write_values(&mut out), kind.out_dim(), "{kind:?}");
        }
    }

    #[test]
    fn pixels_and_quaternions() {
        let r = Representation::decode(RepresentationKind::Bbox2d, &[0.0; 4], 640.0, 480.0);
        let Ok(Representation::BoundingBox2D(b)) = r else {
            panic!("{r:?}")
        };
        assert_eq!(b.min, Vec2::new(320.0, 240.0));
        let mut raw = [0.0f32; 10];
        raw[6] = 2.0; // w
        let Ok(Representation::Grasp(g)) =
            Representation::decode(RepresentationKind::Grasp, &raw, 1.0, 1.0)
        else {
            panic!()
        };
        assert_eq!(g.rotation, Quat::IDENTITY);
        let Ok(Representation::Language(l)) = Representation::decode(
            RepresentationKind::Language,
            &[0.0, 0.0, 3.0, 1.0],
            1.0,
            1.0,
        ) else {
            panic!()
        };
        assert_eq!(l.direction, Direction::Up);
        assert!((l.probabilities().iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn bad_heads_are_errors() {
        assert!(matches!(
            Representation::decode(RepresentationKind::Trace2d, &[0.0; 3], 1.0, 1.0),
            Err(RepresentationError::Length { want: 20, .. })
        ));
        assert!(matches!(
            Representation::decode(
                RepresentationKind::Bbox2d,
                &[0.0, f32::NAN, 0.0, 0.0],
                1.0,
                1.0
            ),
            Err(RepresentationError::NonFinite { index: 1, .. })
        ));
    }
}
