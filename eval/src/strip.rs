//! A failed episode as a person can look at it: a PNG strip of the experts' camera, one
//! panel per kept frame set (scaled up), each with the experts' latest representations
//! drawn in orange and its time under it.

use std::path::Path;

use midmoe_plot::{Canvas, PlotError};
use models::geometry::PinholeCamera;
use models::representation::Representation;

use super::error::EvalError;
use super::plots::draw_representation;

/// One panel of a strip.
pub(crate) struct StripPanel {
    /// The frame, `height × width × 3` RGB.
    pub rgb: Vec<u8>,
    pub height: usize,
    pub width: usize,
    /// The camera the frame is from (projects the 3D parts of representations).
    pub camera: PinholeCamera,
    /// In normalised image coordinates.
    pub reps: Vec<Representation>,
    pub caption: String,
}

/// Panels are scaled up this much.
const SCALE: u32 = 2;
/// Gap between panels and the bands' height, px.
const GAP: u32 = 4;
const BAND: u32 = 13;
const BACKGROUND: [u8; 3] = [20, 20, 20];
const TEXT: [u8; 3] = [255, 255, 255];

/// Draws `panels` side by side under `title` into `path`.
pub(crate) fn draw_strip(path: &Path, panels: &[StripPanel], title: &str) -> Result<(), EvalError> {
    draw(path, panels, title).map_err(|e| EvalError::Output {
        what: "failure strip",
        path: path.to_path_buf(),
        why: e.to_string(),
    })
}

fn draw(path: &Path, panels: &[StripPanel], title: &str) -> Result<(), PlotError> {
    let drawn = panels
        .iter()
        .map(|p| {
            let mut c = Canvas::from_rgb(p.width as u32, p.height as u32, &p.rgb, SCALE)?;
            for rep in &p.reps {
                draw_representation(&mut c, rep, &p.camera, SCALE as f32 * 0.75);
            }
            Ok((c, p.caption.as_str()))
        })
        .collect::<Result<Vec<_>, PlotError>>()?;
    let panel_h = drawn.iter().map(|(c, _)| c.height()).max().unwrap_or(0);
    let width = drawn
        .iter()
        .map(|(c, _)| c.width() + GAP)
        .sum::<u32>()
        .max(Canvas::text_width(title, 1) + 2 * GAP)
        + GAP;
    let mut strip = Canvas::new(width, BAND + panel_h + BAND, BACKGROUND);
    strip.text(GAP as f32, 3.0, title, TEXT, 1);
    let mut x = GAP;
    for (c, caption) in &drawn {
        strip.paste(c, x, BAND);
        strip.text(x as f32, (BAND + panel_h + 3) as f32, caption, TEXT, 1);
        x += c.width() + GAP;
    }
    strip.save_png(path)
}
