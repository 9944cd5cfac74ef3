//! Kernel families: per family a `.wgsl` file in `kernels/src/wgsl/` and here its `WGSL`
//! source, params structs (the uniform at binding 1) and dispatch functions.

pub mod attention;
pub mod conv;
pub mod data;
pub mod ddim;
pub mod image;
pub mod linear;
pub mod norm;
pub mod pool;

/// Most workgroups in one dispatch dimension (WebGPU's default limit).
pub const MAX_GROUPS_PER_DIM: u32 = 65535;

/// Workgroup counts covering `n` invocations of a 1-D kernel with `wg` lanes: `[x, y, 1]`,
/// `y > 1` only past [`MAX_GROUPS_PER_DIM`] (kernels flatten `gid.x + gid.y · nwg.x · wg`
/// and bounds-check the excess).
pub fn groups_1d(n: u32, wg: u32) -> [u32; 3] {
    let groups = n.div_ceil(wg).max(1);
    if groups <= MAX_GROUPS_PER_DIM {
        [groups, 1, 1]
    } else {
        [MAX_GROUPS_PER_DIM, groups.div_ceil(MAX_GROUPS_PER_DIM), 1]
    }
}

/// Test layout: sentinel words, each part at its returned offset (sentinels between), then
/// `out` output words and more sentinels after them. Returns (mem, part offsets, y_off).
#[cfg(test)]
pub(crate) fn layout_mem(parts: &[&[f32]], out: usize) -> (Vec<u32>, Vec<u32>, u32) {
    const SENTINEL: u32 = 0x7FC0_BEEF;
    let mut mem = vec![SENTINEL; 5];
    let mut offs = Vec::new();
    for p in parts {
        offs.push(mem.len() as u32);
        mem.extend(super::f32_words(p));
        mem.extend([SENTINEL; 3]);
    }
    let y_off = mem.len() as u32;
    mem.extend(std::iter::repeat_n(SENTINEL, out + 9));
    (mem, offs, y_off)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn groups_cover_every_index_and_stay_under_the_limit() {
        for (n, wg) in [
            (1, 64),
            (64, 64),
            (65, 64),
            (65535 * 64 + 1, 64),
            (u32::MAX, 256),
        ] {
            let [x, y, z] = groups_1d(n, wg);
            assert!(x <= MAX_GROUPS_PER_DIM && y <= MAX_GROUPS_PER_DIM && z == 1);
            assert!(u64::from(x) * u64::from(y) * u64::from(wg) >= u64::from(n));
        }
    }
}
