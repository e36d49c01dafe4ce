//! Reuse of the large per-call buffers across calls: a fresh multi-megabyte allocation
//! costs a page fault per 4 KiB on first touch, which at these image sizes is a sizeable
//! share of the whole estimate.

use std::sync::Mutex;

/// A set of spare `f32` buffers. Buffers come back with unspecified (finite) contents:
/// users write every element they read.
#[derive(Debug, Default)]
pub(super) struct Pool {
    spare: Mutex<Vec<Vec<f32>>>,
}

/// At most this many bytes of spare buffers are kept (one `accurate` estimate at KITTI
/// size uses about 70 MiB).
const KEEP_BYTES: usize = 128 << 20;

impl Pool {
    /// A buffer of exactly `len` elements, reusing the smallest spare one that fits.
    pub fn take(&self, len: usize) -> Vec<f32> {
        let reused = {
            let mut spare = self.spare.lock().unwrap_or_else(|e| e.into_inner());
            let best = spare
                .iter()
                .enumerate()
                .filter(|(_, b)| b.capacity() >= len)
                .min_by_key(|(_, b)| b.capacity())
                .map(|(i, _)| i);
            best.map(|i| spare.swap_remove(i))
        };
        let mut buf = reused.unwrap_or_default();
        buf.resize(len, 0.0);
        buf
    }

    /// Returns a buffer for reuse (dropped when the pool is full).
    pub fn give(&self, buf: Vec<f32>) {
        let mut spare = self.spare.lock().unwrap_or_else(|e| e.into_inner());
        let held: usize = spare.iter().map(|b| b.capacity() * size_of::<f32>()).sum();
        if held + buf.capacity() * size_of::<f32>() <= KEEP_BYTES {
            spare.push(buf);
        }
    }
}

impl Clone for Pool {
    /// A clone starts with no spare buffers.
    fn clone(&self) -> Pool {
        Pool::default()
    }
}
