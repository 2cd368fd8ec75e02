//! Data-parallel loops for the CPU kernels, on candle's own thread pool.
//!
//! Why not rayon: candle runs its element-wise ops (and, in this workspace's patched
//! candle-core, its matmuls) on a pool of workers that spin between operations. Work
//! handed to a second pool lands on cores those workers are spinning on, and on two
//! cores a step took 1.4x as long. One pool keeps one thread per core busy.

use std::sync::Mutex;

use candle_core::utils::barrier_pool;

/// Elements per parallel task: below this, thread hand-off costs more than it saves.
pub const GRAIN: usize = 16 * 1024;

/// Chunk `i` of `data` cut into pieces of `size` (the last may be shorter; empty past the end).
pub fn chunk(data: &[f32], size: usize, i: usize) -> &[f32] {
    let start = (i * size).min(data.len());
    &data[start..(start + size).min(data.len())]
}

/// Number of pieces of `size` that cover `len` elements.
fn pieces(len: usize, size: usize) -> usize {
    len.div_ceil(size.max(1))
}

/// Disjoint mutable chunks of several outputs, handed out by index.
struct Outputs<const N: usize> {
    ptrs: [*mut f32; N],
    lens: [usize; N],
    sizes: [usize; N],
}

// SAFETY: `Outputs` only hands out chunk `i` of each output to the one task with index
// `i` (see `for_each_chunk`), so no two threads see overlapping memory.
unsafe impl<const N: usize> Sync for Outputs<N> {}

impl<const N: usize> Outputs<N> {
    /// # Safety
    /// Each `i` must be claimed by one caller at a time, for the lifetime of the slices.
    // Handing out `&mut` from `&self` is the point: the pool's tasks share `self`.
    #[allow(clippy::mut_from_ref)]
    unsafe fn claim(&self, i: usize) -> [&mut [f32]; N] {
        std::array::from_fn(|j| {
            let start = (i * self.sizes[j]).min(self.lens[j]);
            let end = (start + self.sizes[j]).min(self.lens[j]);
            // SAFETY: [start, end) lies inside output j, and chunk i of it is claimed once.
            unsafe { std::slice::from_raw_parts_mut(self.ptrs[j].add(start), end - start) }
        })
    }
}

/// Calls `f(i, [chunk i of outs[0], chunk i of outs[1], ..])` for every chunk index,
/// in parallel, where `outs[j]` is cut into pieces of `sizes[j]`. The number of tasks is
/// the number of pieces of `outs[0]`; the other outputs must have at least as many (an
/// output with fewer gets empty chunks past its end).
pub fn for_each_chunk<const N: usize>(
    outs: [&mut [f32]; N],
    sizes: [usize; N],
    f: impl Fn(usize, [&mut [f32]; N]) + Sync,
) {
    let Some(first) = outs.first() else {
        return;
    };
    let n = pieces(first.len(), sizes[0]);
    let lens = std::array::from_fn(|j| outs[j].len());
    let outputs = Outputs {
        ptrs: outs.map(|o| o.as_mut_ptr()),
        lens,
        sizes: sizes.map(|s| s.max(1)),
    };
    // SAFETY: `for_each_index` visits every index in 0..n exactly once.
    for_each_index(n, |i| f(i, unsafe { outputs.claim(i) }));
}

/// Like [`for_each_chunk`] with one output, collecting each task's result in index order.
pub fn map_chunks<R: Send>(
    out: &mut [f32],
    size: usize,
    f: impl Fn(usize, &mut [f32]) -> R + Sync,
) -> Vec<R> {
    let results = Mutex::new(Vec::new());
    for_each_chunk([out], [size], |i, [o]| {
        let r = f(i, o);
        if let Ok(mut all) = results.lock() {
            all.push((i, r));
        }
    });
    let mut all = results.into_inner().unwrap_or_else(|e| e.into_inner());
    all.sort_by_key(|(i, _)| *i);
    all.into_iter().map(|(_, r)| r).collect()
}

/// `out` holds `groups` groups of `rows` rows of `width`: calls `f(group, first row,
/// block)` for every block of up to `block` consecutive rows within a group, in parallel
/// (so that one large group still spreads over the cores).
pub fn for_each_row_block(
    out: &mut [f32],
    (groups, rows, width): (usize, usize, usize),
    block: usize,
    f: impl Fn(usize, usize, &mut [f32]) + Sync,
) {
    assert!(
        out.len() >= groups * rows * width,
        "for_each_row_block: output too small"
    );
    let block = block.max(1);
    let per_group = rows.div_ceil(block);
    let outputs = Outputs {
        ptrs: [out.as_mut_ptr()],
        lens: [out.len()],
        sizes: [1],
    };
    let outputs = &outputs; // the closure must capture the Sync wrapper, not its pointer
    for_each_index(groups * per_group, |u| {
        let (g, r0) = (u / per_group, (u % per_group) * block);
        let start = (g * rows + r0) * width;
        let len = block.min(rows - r0) * width;
        // SAFETY: blocks of different indices cover disjoint rows inside `out` (checked
        // above), and each index is visited once.
        let o = unsafe { std::slice::from_raw_parts_mut(outputs.ptrs[0].add(start), len) };
        f(g, r0, o)
    });
}

/// Calls `f(i)` for every `i` in `0..n`, in parallel.
pub fn for_each_index(n: usize, f: impl Fn(usize) + Sync) {
    if n <= 1 {
        (0..n).for_each(f);
    } else {
        barrier_pool().execute_chunked(n, |range| range.for_each(&f));
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_chunk_of_every_output_is_visited_once() {
        for len in [0usize, 1, 5, 64, 1000, 40_001] {
            let mut a = vec![0f32; len];
            let mut b = vec![0f32; len.div_ceil(7) * 3];
            for_each_chunk([&mut a, &mut b], [7, 3], |i, [a, b]| {
                a.iter_mut().for_each(|v| *v += 1.0 + i as f32);
                b.iter_mut().for_each(|v| *v += 1.0);
            });
            for (k, v) in a.iter().enumerate() {
                assert_eq!(*v, 1.0 + (k / 7) as f32, "len {len}, element {k}");
            }
            assert!(b.iter().all(|&v| v == 1.0), "len {len}");
        }
    }

    #[test]
    fn map_chunks_keeps_index_order() {
        let mut out = vec![0f32; 100_003];
        let sums = map_chunks(&mut out, 1000, |i, o| {
            o.fill(i as f32);
            (i, o.len())
        });
        assert_eq!(sums.len(), 101);
        for (k, (i, n)) in sums.iter().enumerate() {
            assert_eq!(*i, k);
            assert_eq!(*n, if k == 100 { 3 } else { 1000 });
        }
        assert_eq!(out[100_002], 100.0);
        let hits = std::sync::atomic::AtomicUsize::new(0);
        for_each_index(37, |_| {
            hits.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        });
        assert_eq!(hits.into_inner(), 37);
    }
}
