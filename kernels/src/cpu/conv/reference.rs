//! The naive convolution loop nest: the oracle every form is tested against, and
//! [`super::gemm::conv2d`]'s fallback on slices shorter than the shape.

use super::Conv2dShape;
use crate::cpu::Activation;

/// The naive loop nest (bounds-checked, single-threaded): the fast path's test oracle.
pub fn reference_conv2d(
    s: &Conv2dShape,
    x: &[f32],
    w: &[f32],
    b: Option<&[f32]>,
    residual: Option<&[f32]>,
    act: Activation,
    y: &mut [f32],
    _scratch: &mut [f32],
) {
    let (oh, ow) = (s.out_h(), s.out_w());
    for oc in 0..s.out_c {
        let bias = b.and_then(|b| b.get(oc)).copied().unwrap_or(0.0);
        for oy in 0..oh {
            for ox in 0..ow {
                let mut acc = bias;
                for ic in 0..s.in_c {
                    for ky in 0..s.kh {
                        let iy = (oy * s.stride + ky) as isize - s.pad as isize;
                        if iy < 0 || iy >= s.in_h as isize {
                            continue;
                        }
                        for kx in 0..s.kw {
                            let ix = (ox * s.stride + kx) as isize - s.pad as isize;
                            if ix < 0 || ix >= s.in_w as isize {
                                continue;
                            }
                            let xi = (ic * s.in_h + iy as usize) * s.in_w + ix as usize;
                            let wi = ((oc * s.in_c + ic) * s.kh + ky) * s.kw + kx;
                            acc += x.get(xi).copied().unwrap_or(0.0)
                                * w.get(wi).copied().unwrap_or(0.0);
                        }
                    }
                }
                let yi = (oc * oh + oy) * ow + ox;
                if let Some(r) = residual.and_then(|r| r.get(yi)) {
                    acc += r;
                }
                if let Some(slot) = y.get_mut(yi) {
                    *slot = act.apply(acc);
                }
            }
        }
    }
}
