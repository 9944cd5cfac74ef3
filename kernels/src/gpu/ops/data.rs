//! Data movement and elementwise kernels (`wgsl/data.wgsl`) for the plan ops
//! `Add` (`add`), `AddRow` (`add_row`), `Concat` (one `copy` per part, at the part's offset
//! in the output), `Slice` (`copy` from `x_off + start`) and `Transpose` (`transpose`).
//! Semantics equal `kernels::cpu::elementwise::{add, add_row}`, the Concat/Slice copies of
//! the CPU executor and `kernels::cpu::layout::transpose`. One invocation per output word.

use super::groups_1d;

/// The shader (entry points `ENTRY_*`).
pub const WGSL: &str = include_str!("../../wgsl/data.wgsl");
/// Lanes per workgroup (`WG` in the WGSL).
pub const WG: u32 = 256;

/// Entry point of [`AddParams`].
pub const ENTRY_ADD: &str = "add";
/// Entry point of [`AddRowParams`].
pub const ENTRY_ADD_ROW: &str = "add_row";
/// Entry point of [`CopyParams`].
pub const ENTRY_COPY: &str = "copy";
/// Entry point of [`TransposeParams`].
pub const ENTRY_TRANSPOSE: &str = "transpose";

/// y = a + b over `n` elements.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AddParams {
    /// Elements.
    pub n: u32,
    /// Word offset of `a`.
    pub a_off: u32,
    /// Word offset of `b`.
    pub b_off: u32,
    /// Word offset of `y` (may equal `a_off` or `b_off`).
    pub y_off: u32,
}

/// `y[r, j] = x[r, j] + row[j]`; `n` = rows · d.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct AddRowParams {
    /// Elements of `x` and `y`: rows · d.
    pub n: u32,
    /// Row length (elements of `row`).
    pub d: u32,
    /// Word offset of `x [rows, d]`.
    pub x_off: u32,
    /// Word offset of `row [d]`.
    pub row_off: u32,
    /// Word offset of `y [rows, d]`.
    pub y_off: u32,
    /// Pads the uniform to 16-byte multiples; zero.
    pub _pad: [u32; 3],
}

/// `y[i] = x[i]` for `n` words.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct CopyParams {
    /// Words to copy.
    pub n: u32,
    /// Word offset of the source.
    pub x_off: u32,
    /// Word offset of the destination.
    pub y_off: u32,
    /// Pads the uniform to 16 bytes; zero.
    pub _pad: u32,
}

/// y `[cols, rows]` = xᵀ, x `[rows, cols]`.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, bytemuck::Pod, bytemuck::Zeroable)]
pub struct TransposeParams {
    /// Rows of `x`.
    pub rows: u32,
    /// Columns of `x`.
    pub cols: u32,
    /// Word offset of `x [rows, cols]`.
    pub x_off: u32,
    /// Word offset of `y [cols, rows]`.
    pub y_off: u32,
}

/// Workgroups of [`ENTRY_ADD`]: one invocation per element.
pub fn dispatch_add(p: &AddParams) -> [u32; 3] {
    groups_1d(p.n, WG)
}
/// Workgroups of [`ENTRY_ADD_ROW`]: one invocation per element.
pub fn dispatch_add_row(p: &AddRowParams) -> [u32; 3] {
    groups_1d(p.n, WG)
}
/// Workgroups of [`ENTRY_COPY`]: one invocation per word.
pub fn dispatch_copy(p: &CopyParams) -> [u32; 3] {
    groups_1d(p.n, WG)
}
/// Workgroups of [`ENTRY_TRANSPOSE`]: one invocation per element.
pub fn dispatch_transpose(p: &TransposeParams) -> [u32; 3] {
    groups_1d(p.rows.saturating_mul(p.cols), WG)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::cpu::{elementwise, layout};
    use crate::gpu::ops::layout_mem;
    use crate::gpu::testing::{self, random};
    use crate::gpu::{validate_wgsl, words_f32};

    #[test]
    fn wgsl_validates() {
        validate_wgsl("data.wgsl", WGSL).unwrap();
    }

    #[test]
    fn add_and_add_row_equal_the_cpu() {
        let Some(ctx) = testing::shared() else { return };
        let (rows, d) = (7usize, 37usize);
        let (a, b, row) = (random(rows * d, 1), random(rows * d, 2), random(d, 3));
        let n = rows * d;

        let (mut mem, offs, y_off) = layout_mem(&[&a, &b], n);
        let before = mem.clone();
        let p = AddParams {
            n: n as u32,
            a_off: offs[0],
            b_off: offs[1],
            y_off,
        };
        testing::run_once(
            ctx,
            WGSL,
            ENTRY_ADD,
            bytemuck::bytes_of(&p),
            &mut mem,
            dispatch_add(&p),
        )
        .unwrap();
        let mut want = vec![0.0; n];
        elementwise::add(&a, &b, &mut want);
        let y = y_off as usize;
        assert_eq!(words_f32(&mem[y..y + n]), want);
        assert_eq!(mem[..y], before[..y], "inputs untouched");
        assert_eq!(
            mem[y + n..],
            before[y + n..],
            "nothing written past the output"
        );

        let (mut mem, offs, y_off) = layout_mem(&[&a, &row], n);
        let p = AddRowParams {
            n: n as u32,
            d: d as u32,
            x_off: offs[0],
            row_off: offs[1],
            y_off,
            _pad: [0; 3],
        };
        testing::run_once(
            ctx,
            WGSL,
            ENTRY_ADD_ROW,
            bytemuck::bytes_of(&p),
            &mut mem,
            dispatch_add_row(&p),
        )
        .unwrap();
        elementwise::add_row(d, &a, &row, &mut want);
        let y = y_off as usize;
        assert_eq!(words_f32(&mem[y..y + n]), want);
    }

    /// Concat as copies at offsets, and Slice as a copy from `x_off + start`.
    #[test]
    fn copies_implement_concat_and_slice() {
        let Some(ctx) = testing::shared() else { return };
        let (p0, p1) = (random(29, 4), random(300, 5));
        let n = p0.len() + p1.len();
        let (mut mem, offs, y_off) = layout_mem(&[&p0, &p1], n);
        let mut at = y_off;
        for (part, &off) in [&p0, &p1].iter().zip(&offs) {
            let p = CopyParams {
                n: part.len() as u32,
                x_off: off,
                y_off: at,
                _pad: 0,
            };
            testing::run_once(
                ctx,
                WGSL,
                ENTRY_COPY,
                bytemuck::bytes_of(&p),
                &mut mem,
                dispatch_copy(&p),
            )
            .unwrap();
            at += part.len() as u32;
        }
        let y = y_off as usize;
        let want: Vec<f32> = p0.iter().chain(&p1).copied().collect();
        assert_eq!(words_f32(&mem[y..y + n]), want);

        let (start, len) = (17usize, 250usize);
        let (mut mem, offs, y_off) = layout_mem(&[&p1], len);
        let p = CopyParams {
            n: len as u32,
            x_off: offs[0] + start as u32,
            y_off,
            _pad: 0,
        };
        testing::run_once(
            ctx,
            WGSL,
            ENTRY_COPY,
            bytemuck::bytes_of(&p),
            &mut mem,
            dispatch_copy(&p),
        )
        .unwrap();
        let y = y_off as usize;
        assert_eq!(words_f32(&mem[y..y + len]), p1[start..start + len]);
    }

    #[test]
    fn transpose_equals_the_cpu() {
        let Some(ctx) = testing::shared() else { return };
        for (rows, cols) in [(1usize, 1usize), (13, 29), (64, 49)] {
            let x = random(rows * cols, rows as u32);
            let n = rows * cols;
            let (mut mem, offs, y_off) = layout_mem(&[&x], n);
            let p = TransposeParams {
                rows: rows as u32,
                cols: cols as u32,
                x_off: offs[0],
                y_off,
            };
            testing::run_once(
                ctx,
                WGSL,
                ENTRY_TRANSPOSE,
                bytemuck::bytes_of(&p),
                &mut mem,
                dispatch_transpose(&p),
            )
            .unwrap();
            let mut want = vec![0.0; n];
            layout::transpose(rows, cols, &x, &mut want);
            let y = y_off as usize;
            assert_eq!(words_f32(&mem[y..y + n]), want, "{rows}×{cols}");
        }
    }
}
