//! One frame of a `[T, H, W, 3]` uint8 dataset read straight into a caller's buffer.
//!
//! hdf5-metno's safe API reads a selection only into an array it allocates; this goes one
//! level down (hdf5-sys `H5Sselect_hyperslab` + `H5Dread`) with dataspaces and the memory
//! type made once, so a read allocates nothing on the Rust side. libhdf5 may still allocate
//! internally (selection bookkeeping, chunk cache, gzip buffers), and every call takes the
//! crate's global HDF5 lock, as all HDF5 calls must: the library is not thread-safe.

use std::ptr;

use hdf5_sys::h5::hsize_t;
use hdf5_sys::h5d::H5Dread;
use hdf5_sys::h5p::H5P_DEFAULT;
use hdf5_sys::h5s::{H5S_seloper_t, H5Sselect_hyperslab};

/// Reads frames of one image dataset.
#[derive(Debug)]
pub(crate) struct FrameReader {
    dataset: hdf5::Dataset,
    /// The dataset's dataspace, re-selected to one frame on each read (under the lock).
    file_space: hdf5::Dataspace,
    /// `[H, W, 3]`: exactly one frame of the caller's buffer.
    mem_space: hdf5::Dataspace,
    mem_type: hdf5::Datatype,
    len: usize,
    frame_shape: [hsize_t; 3],
}

impl FrameReader {
    /// `dataset` must already be validated as uint8 `[len, height, width, 3]`.
    pub(crate) fn new(
        dataset: hdf5::Dataset,
        len: usize,
        height: usize,
        width: usize,
    ) -> hdf5::Result<Self> {
        Ok(Self {
            file_space: dataset.space()?,
            mem_space: hdf5::Dataspace::try_new([height, width, 3])?,
            mem_type: hdf5::Datatype::from_type::<u8>()?,
            dataset,
            len,
            frame_shape: [height as hsize_t, width as hsize_t, 3],
        })
    }

    /// Bytes one frame takes.
    pub(crate) fn frame_len(&self) -> usize {
        self.frame_shape.iter().product::<hsize_t>() as usize
    }

    /// Reads step `t` into `out`. The caller checks `t < len` and `out.len() == frame_len()`;
    /// they are checked again here because the FFI call below relies on them.
    pub(crate) fn read(&self, t: usize, out: &mut [u8]) -> hdf5::Result<()> {
        if t >= self.len || out.len() != self.frame_len() {
            return Err(hdf5::Error::Internal(format!(
                "frame {t} of {} into {} bytes (frame is {})",
                self.len,
                out.len(),
                self.frame_len()
            )));
        }
        let [h, w, c] = self.frame_shape;
        let start: [hsize_t; 4] = [t as hsize_t, 0, 0, 0];
        let count: [hsize_t; 4] = [1, h, w, c];
        let _guard = hdf5_sys::LOCK.lock();
        // SAFETY: `file_space` is a live dataspace of rank 4 (the dataset's); `start` and
        // `count` point to 4 elements each, and null stride/block mean 1. The selection lies
        // inside the extent: t < len = dims[0] and count[1..] = dims[1..] (validated at open).
        // The global HDF5 lock is held, so no other thread uses `file_space` meanwhile.
        let rc = unsafe {
            H5Sselect_hyperslab(
                self.file_space.id(),
                H5S_seloper_t::H5S_SELECT_SET,
                start.as_ptr(),
                ptr::null(),
                count.as_ptr(),
                ptr::null(),
            )
        };
        if rc < 0 {
            return Err(hdf5::Error::Internal(format!("selecting frame {t} failed")));
        }
        // SAFETY: the memory space is [H, W, 3] of u8 = `frame_len()` bytes = `out.len()`
        // (checked above), the same element count as the file selection, so H5Dread writes
        // exactly within `out`; the memory type is native u8 and the dataset's type is uint8
        // (validated at open). All ids are live handles owned by `self`; the lock is held.
        let rc = unsafe {
            H5Dread(
                self.dataset.id(),
                self.mem_type.id(),
                self.mem_space.id(),
                self.file_space.id(),
                H5P_DEFAULT,
                out.as_mut_ptr().cast(),
            )
        };
        if rc < 0 {
            return Err(hdf5::Error::Internal(format!("reading frame {t} failed")));
        }
        Ok(())
    }
}
