//! Schedule-independent work splitting for the CPU kernels.
//!
//! The caller chooses the number of worker threads ([`Par`]); the kernels cut their work into
//! items that own disjoint output (a tile row of the image, a chunk of Gaussians) and merge the
//! per-item results in item order. No item reads another's output and every sum runs in a fixed
//! order inside one item, so the results are bit-identical for any thread count and any schedule.

use std::sync::Mutex;

/// Worker threads for the CPU kernels (`threads <= 1`: run on the calling thread).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Par {
    pub threads: usize,
}

impl Par {
    /// One thread (the calling one).
    pub const SERIAL: Par = Par { threads: 1 };

    /// `n` worker threads.
    pub fn new(threads: usize) -> Self {
        Self {
            threads: threads.max(1),
        }
    }

    /// As many threads as the OS reports available cores (1 if unknown).
    pub fn available() -> Self {
        Self::new(std::thread::available_parallelism().map_or(1, |n| n.get()))
    }
}

impl Default for Par {
    fn default() -> Self {
        Self::available()
    }
}

/// `items.map(f)`, in item order, with the items handed out to up to `par.threads` scoped
/// threads as they become free.
pub(crate) fn map<I, R, F>(par: Par, items: Vec<I>, f: F) -> Vec<R>
where
    I: Send,
    R: Send,
    F: Fn(I) -> R + Sync,
{
    let n = items.len();
    let threads = par.threads.min(n);
    if threads <= 1 {
        return items.into_iter().map(f).collect();
    }
    let queue = Mutex::new(items.into_iter().enumerate());
    let next = || queue.lock().map_or(None, |mut q| q.next());
    let mut parts: Vec<Vec<(usize, R)>> = std::thread::scope(|s| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(|| {
                    let mut done = Vec::new();
                    while let Some((k, item)) = next() {
                        done.push((k, f(item)));
                    }
                    done
                })
            })
            .collect();
        workers
            .into_iter()
            .map(|w| w.join().unwrap_or_else(|e| std::panic::resume_unwind(e)))
            .collect()
    });
    let mut out: Vec<Option<R>> = (0..n).map(|_| None).collect();
    for (k, r) in parts.iter_mut().flat_map(|p| p.drain(..)) {
        out[k] = Some(r);
    }
    // Every item was taken exactly once (the queue is drained before the workers return).
    out.into_iter().flatten().collect()
}
