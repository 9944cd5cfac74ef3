//! `--plots DIR`: one PNG per (frame, expert) — the expert's camera image scaled up, its
//! representation in orange (box, grasp point and approach, trace, depth trace with nearer
//! points drawn larger, keypoints, the language direction as an arrow) and the achieved
//! trajectory τ of each arm in cyan (its first point larger), with a title and the
//! adherence.

use std::path::Path;

use glam::Vec2;
use midmoe_plot::{Canvas, PlotError};
use models::geometry::PinholeCamera;
use models::metrics::ArmTraces;
use models::representation::{Direction, Representation};
use nalgebra::Point3;

use super::error::EvalError;

pub(crate) const REPRESENTATION_COLOUR: [u8; 3] = [255, 140, 0];
pub(crate) const TAU_COLOUR: [u8; 3] = [0, 220, 255];
const TEXT_COLOUR: [u8; 3] = [255, 255, 255];
const BAND_COLOUR: [u8; 3] = [20, 20, 20];

/// One plot to draw.
pub(crate) struct PlotRequest<'a> {
    pub path: &'a Path,
    /// The camera frame, `height × width × 3` RGB.
    pub rgb: &'a [u8],
    pub height: usize,
    pub width: usize,
    /// In normalised image coordinates.
    pub rep: &'a Representation,
    pub traces: &'a ArmTraces,
    pub adherence: Option<f32>,
    pub title: &'a str,
}

/// The integer scale that makes a frame at least ~480 pixels wide (at most 8×).
pub(crate) fn scale_for(width: usize) -> u32 {
    (480usize.div_ceil(width.max(1))).clamp(1, 8) as u32
}

pub(crate) fn plot_expert(req: &PlotRequest<'_>) -> Result<(), EvalError> {
    draw(req).map_err(|e| EvalError::Output {
        what: "plot",
        path: req.path.to_path_buf(),
        why: e.to_string(),
    })
}

fn draw(req: &PlotRequest<'_>) -> Result<(), PlotError> {
    let scale = scale_for(req.width);
    let mut c = Canvas::from_rgb(req.width as u32, req.height as u32, req.rgb, scale)?;
    let (w, h) = (c.width() as f32, c.height() as f32);
    let thick = (scale as f32 * 0.75).max(1.5);
    draw_representation(&mut c, req.rep, &req.traces.camera, thick);
    for tau in req.traces.projected() {
        let pts: Vec<(f32, f32)> = tau.iter().map(|p| to_canvas(p.uv, w, h)).collect();
        c.polyline(&pts, TAU_COLOUR, thick);
        for (i, &(x, y)) in pts.iter().enumerate() {
            c.disc(
                x,
                y,
                if i == 0 { 2.5 * thick } else { 1.5 * thick },
                TAU_COLOUR,
            );
        }
    }
    let text_scale = if w >= 400.0 { 2 } else { 1 };
    let band = 7.0 * text_scale as f32 + 6.0;
    c.rect(0.0, 0.0, w, band, BAND_COLOUR, true);
    c.text(3.0, 3.0, req.title, TEXT_COLOUR, text_scale);
    c.rect(0.0, h - band, w, h, BAND_COLOUR, true);
    let legend = match req.adherence {
        Some(a) => format!("adherence {a:.4}"),
        None => "adherence -".to_owned(),
    };
    c.text(
        3.0,
        h - band + 3.0,
        "expert",
        REPRESENTATION_COLOUR,
        text_scale,
    );
    let x_tau = 3.0 + Canvas::text_width("expert ", text_scale) as f32;
    c.text(x_tau, h - band + 3.0, "tau", TAU_COLOUR, text_scale);
    let x_adh = x_tau + Canvas::text_width("tau  ", text_scale) as f32;
    c.text(x_adh, h - band + 3.0, &legend, TEXT_COLOUR, text_scale);
    c.save_png(req.path)
}

/// A normalised point in a `w × h` canvas's pixels.
pub(crate) fn to_canvas(p: Vec2, w: f32, h: f32) -> (f32, f32) {
    (p.x * w, p.y * h)
}

/// `rep` (normalised image coordinates; 3D parts projected by `camera`) in orange.
pub(crate) fn draw_representation(
    c: &mut Canvas,
    rep: &Representation,
    camera: &PinholeCamera,
    thick: f32,
) {
    let (w, h) = (c.width() as f32, c.height() as f32);
    let px = |p: Vec2| to_canvas(p, w, h);
    let col = REPRESENTATION_COLOUR;
    match rep {
        Representation::BoundingBox2D(b) => {
            let (x0, y0) = px(b.min.min(b.max));
            let (x1, y1) = px(b.min.max(b.max));
            for k in 0..(thick.round() as i32).max(1) {
                let k = k as f32;
                c.rect(x0 - k, y0 - k, x1 + k, y1 + k, col, false);
            }
        }
        Representation::Grasp(g) => {
            let project = |v: glam::Vec3| {
                camera
                    .project_camera(&Point3::new(f64::from(v.x), f64::from(v.y), f64::from(v.z)))
                    .ok()
                    .map(|p| px(p.uv))
            };
            let centroid = project(g.centroid);
            let grasp = project(g.centroid + g.offset);
            if let (Some(a), Some(b)) = (centroid, grasp) {
                c.line(a.0, a.1, b.0, b.1, col, thick);
            }
            if let Some((x, y)) = centroid {
                c.disc(x, y, 1.5 * thick, col);
            }
            match grasp {
                Some((x, y)) => c.disc(x, y, 3.0 * thick, col),
                None => c.text(4.0, h / 2.0, "grasp behind camera", col, 1),
            }
        }
        Representation::Keypoints(k) => {
            for p in &k.points {
                let (x, y) = px(*p);
                c.disc(x, y, 2.0 * thick, col);
            }
        }
        Representation::Trace2D(t) => trace(c, &t.points, None, thick),
        Representation::TracePose(t) => trace(c, &t.points, None, thick),
        Representation::TraceDepth(t) => trace(c, &t.points, Some(&t.depth), thick),
        Representation::BoundingBox3D(b) => {
            let centre = camera.project_camera(&Point3::new(
                f64::from(b.center.x),
                f64::from(b.center.y),
                f64::from(b.center.z),
            ));
            match centre {
                Ok(p) => {
                    let (x, y) = px(p.uv);
                    c.disc(x, y, 3.0 * thick, col);
                }
                Err(_) => c.text(4.0, h / 2.0, "bbox3d behind camera", col, 1),
            }
        }
        Representation::Language(l) => {
            let (cx, cy) = (w / 2.0, h / 2.0);
            let len = 0.25 * w.min(h);
            let (dx, dy) = match l.direction {
                Direction::Left => (-len, 0.0),
                Direction::Right => (len, 0.0),
                Direction::Up => (0.0, -len),
                Direction::Down => (0.0, len),
            };
            c.line(cx, cy, cx + dx, cy + dy, col, 2.0 * thick);
            c.disc(cx + dx, cy + dy, 3.0 * thick, col);
        }
    }
}

/// A trace: the polyline and its points; with depths, nearer points larger.
fn trace(c: &mut Canvas, points: &[Vec2], depth: Option<&[f32]>, thick: f32) {
    let (w, h) = (c.width() as f32, c.height() as f32);
    let pts: Vec<(f32, f32)> = points.iter().map(|p| to_canvas(*p, w, h)).collect();
    c.polyline(&pts, REPRESENTATION_COLOUR, thick);
    let (lo, hi) = depth.map_or((0.0, 0.0), |d| {
        d.iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            })
    });
    for (i, &(x, y)) in pts.iter().enumerate() {
        let r = match depth {
            Some(d) if hi > lo => {
                let near = 1.0 - (d[i] - lo) / (hi - lo);
                (1.0 + 2.5 * near) * thick
            }
            _ => 1.5 * thick,
        };
        c.disc(x, y, r, REPRESENTATION_COLOUR);
    }
}

#[cfg(test)]
mod tests {
    use super::scale_for;

    #[test]
    fn small_frames_are_scaled_up_large_ones_not() {
        assert_eq!(scale_for(64), 8);
        assert_eq!(scale_for(96), 5);
        assert_eq!(scale_for(640), 1);
        assert_eq!(scale_for(0), 8);
    }
}
