//! Camera frame preprocessing: uint8 HWC RGB → bilinear resize (PyTorch `F.interpolate`,
//! `align_corners=False`, no antialias) → /255 → per-channel normalise → f32 CHW.

/// Shape of one preprocessing call.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ResizeShape {
    /// Frame rows.
    pub src_h: usize,
    /// Frame columns.
    pub src_w: usize,
    /// Output rows.
    pub dst_h: usize,
    /// Output columns.
    pub dst_w: usize,
}

/// Source coordinate and weights of one destination index (align_corners = False).
fn source(dst: usize, dst_len: usize, src_len: usize) -> (usize, usize, f32) {
    let scale = src_len as f32 / dst_len as f32;
    let s = ((dst as f32 + 0.5) * scale - 0.5).max(0.0);
    let i0 = (s.floor() as usize).min(src_len - 1);
    let i1 = (i0 + 1).min(src_len - 1);
    (i0, i1, s - i0 as f32)
}

/// Preprocesses one frame: `src` is uint8 HWC RGB `[src_h, src_w, 3]`, `y` f32 CHW `[3, dst_h,
/// dst_w]`, each value `(v / 255 − mean[c]) / std[c]` after the bilinear resize. An empty source
/// leaves `y` untouched; missing source bytes read as 0 and output beyond `y.len()` is dropped (no
/// panic).
pub fn resize_normalize(s: &ResizeShape, src: &[u8], mean: [f32; 3], std: [f32; 3], y: &mut [f32]) {
    if s.src_h == 0 || s.src_w == 0 {
        return;
    }
    let px = |yy: usize, xx: usize, c: usize| -> f32 {
        src.get((yy * s.src_w + xx) * 3 + c).copied().unwrap_or(0) as f32 / 255.0
    };
    for oy in 0..s.dst_h {
        let (y0, y1, fy) = source(oy, s.dst_h, s.src_h);
        for ox in 0..s.dst_w {
            let (x0, x1, fx) = source(ox, s.dst_w, s.src_w);
            for c in 0..3 {
                let top = px(y0, x0, c) * (1.0 - fx) + px(y0, x1, c) * fx;
                let bottom = px(y1, x0, c) * (1.0 - fx) + px(y1, x1, c) * fx;
                let v = top * (1.0 - fy) + bottom * fy;
                if let Some(slot) = y.get_mut((c * s.dst_h + oy) * s.dst_w + ox) {
                    *slot = (v - mean[c]) / std[c];
                }
            }
        }
    }
}
