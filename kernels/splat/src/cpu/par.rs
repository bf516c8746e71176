//! Schedule-independent work splitting for the CPU kernels.
//!
//! The caller chooses the number of worker threads ([`Par`]); the kernels cut their work into
//! items that own disjoint output (a tile row of the image, a chunk of Gaussians) and merge the
//! per-item results in item order. No item reads another's output and every sum runs in a fixed
//! order inside one item, so the results are bit-identical for any thread count and any schedule.

use std::sync::Mutex;

/// Runs concurrent workers for the kernels. Kernels never create threads themselves (the
/// project's split: threads belong to the runtime and the binaries); a caller that wants the
/// CPU kernels on several cores passes an implementation, e.g. one over `std::thread::scope`.
pub trait Spawn: Sync {
    /// Calls `job(w)` for every `w` in `0..workers`, concurrently, and returns when all calls
    /// have returned (re-raising a worker's panic). The results must not depend on the schedule;
    /// the kernels only use this to hand out items from a queue.
    fn run(&self, workers: usize, job: &(dyn Fn(usize) + Sync));
}

/// How the CPU kernels split their work: `threads` workers through `spawn`, or the calling
/// thread alone (`threads <= 1` or no spawner).
#[derive(Clone, Copy)]
pub struct Par {
    pub threads: usize,
    pub spawn: Option<&'static dyn Spawn>,
}

impl std::fmt::Debug for Par {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Par({} threads)", self.workers())
    }
}

impl Par {
    /// One thread (the calling one).
    pub const SERIAL: Par = Par {
        threads: 1,
        spawn: None,
    };

    /// `threads` workers run by `spawn`.
    pub fn new(threads: usize, spawn: &'static dyn Spawn) -> Self {
        Self {
            threads: threads.max(1),
            spawn: Some(spawn),
        }
    }

    /// The number of workers this split really uses.
    pub fn workers(&self) -> usize {
        if self.spawn.is_some() {
            self.threads.max(1)
        } else {
            1
        }
    }
}

impl PartialEq for Par {
    /// Equal when they use the same number of workers (the results never differ anyway).
    fn eq(&self, other: &Par) -> bool {
        self.workers() == other.workers()
    }
}

impl Default for Par {
    fn default() -> Self {
        Self::SERIAL
    }
}

/// `items.map(f)`, in item order, with the items handed out to up to `par.threads` workers of
/// `par.spawn` as they become free.
pub(crate) fn map<I, R, F>(par: Par, items: Vec<I>, f: F) -> Vec<R>
where
    I: Send,
    R: Send,
    F: Fn(I) -> R + Sync,
{
    let n = items.len();
    let threads = par.workers().min(n);
    let Some(spawn) = par.spawn.filter(|_| threads > 1) else {
        return items.into_iter().map(f).collect();
    };
    let queue = Mutex::new(items.into_iter().enumerate());
    let next = || queue.lock().map_or(None, |mut q| q.next());
    let results: Mutex<Vec<(usize, R)>> = Mutex::new(Vec::with_capacity(n));
    spawn.run(threads, &|_worker| {
        while let Some((k, item)) = next() {
            let r = f(item);
            if let Ok(mut done) = results.lock() {
                done.push((k, r));
            }
        }
    });
    let mut parts = [results.into_inner().unwrap_or_else(|e| e.into_inner())];
    let mut out: Vec<Option<R>> = (0..n).map(|_| None).collect();
    for (k, r) in parts.iter_mut().flat_map(|p| p.drain(..)) {
        out[k] = Some(r);
    }
    // Every item was taken exactly once (the queue is drained before the workers return).
    out.into_iter().flatten().collect()
}
