//! Arena planning: tensors with known sizes and lifetimes get offsets in one buffer, reusing
//! the memory of tensors that are dead ("greedy by size", as TFLite's memory planner): place
//! the largest tensors first, each at the lowest offset that does not overlap a tensor
//! alive at the same time.

/// A tensor to place: `len` elements, alive from the op that writes it (`first`) to the last
/// op that reads it (`last`), inclusive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Lifetime {
    /// Elements (not bytes).
    pub len: usize,
    /// Index of the op that writes the tensor.
    pub first: usize,
    /// Index of the last op that reads the tensor (inclusive).
    pub last: usize,
}

impl Lifetime {
    fn overlaps(&self, other: &Lifetime) -> bool {
        self.first <= other.last && other.first <= self.last
    }
}

/// Offsets for every lifetime (same order) and the arena length they need.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArenaLayout {
    /// Element offset of each lifetime in the arena, in input order, each a multiple of [`ALIGN`].
    pub offsets: Vec<usize>,
    /// Elements the arena needs: the end of the tensor that ends last.
    pub len: usize,
}

/// Elements tensors are aligned to (16 f32 = 64 bytes: a cache line, and the WGSL backend's
/// storage-buffer offset alignment).
pub const ALIGN: usize = 16;

/// Places `tensors` in one arena.
pub fn plan(tensors: &[Lifetime]) -> ArenaLayout {
    let mut order: Vec<usize> = (0..tensors.len()).collect();
    order.sort_by(|&a, &b| tensors[b].len.cmp(&tensors[a].len).then(a.cmp(&b)));
    let mut offsets = vec![0usize; tensors.len()];
    let mut placed: Vec<usize> = Vec::with_capacity(tensors.len());
    let mut len = 0;
    for &i in &order {
        let t = &tensors[i];
        let size = t.len.div_ceil(ALIGN) * ALIGN;
        // Intervals taken by live-overlapping tensors already placed, by offset.
        let mut taken: Vec<(usize, usize)> = placed
            .iter()
            .filter(|&&j| tensors[j].overlaps(t))
            .map(|&j| {
                (
                    offsets[j],
                    offsets[j] + tensors[j].len.div_ceil(ALIGN) * ALIGN,
                )
            })
            .collect();
        taken.sort_unstable();
        let mut offset = 0;
        for (start, end) in taken {
            if offset + size <= start {
                break;
            }
            offset = offset.max(end);
        }
        offsets[i] = offset;
        len = len.max(offset + size);
        placed.push(i);
    }
    ArenaLayout { offsets, len }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn dead_tensors_memory_is_reused() {
        // a → b → c: a is dead when c is written.
        let t = [
            Lifetime {
                len: 100,
                first: 0,
                last: 1,
            },
            Lifetime {
                len: 100,
                first: 1,
                last: 2,
            },
            Lifetime {
                len: 100,
                first: 2,
                last: 3,
            },
        ];
        let layout = plan(&t);
        assert_eq!(layout.offsets[0], layout.offsets[2]);
        assert_ne!(layout.offsets[0], layout.offsets[1]);
        assert_eq!(layout.len, 2 * 112);
    }

    proptest! {
        #[test]
        fn live_tensors_never_overlap(ts in prop::collection::vec((1usize..300, 0usize..20, 0usize..6), 1..40)) {
            let tensors: Vec<Lifetime> = ts.iter().map(|&(len, first, span)| Lifetime { len, first, last: first + span }).collect();
            let layout = plan(&tensors);
            for i in 0..tensors.len() {
                prop_assert!(layout.offsets[i].is_multiple_of(ALIGN));
                prop_assert!(layout.offsets[i] + tensors[i].len <= layout.len);
                for j in 0..i {
                    if tensors[i].overlaps(&tensors[j]) {
                        let (a, b) = (layout.offsets[i], layout.offsets[j]);
                        prop_assert!(a + tensors[i].len <= b || b + tensors[j].len <= a);
                    }
                }
            }
        }
    }
}
