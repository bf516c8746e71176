//! A `std::thread::scope` spawner for the CPU kernels in tests and benches (the kernel crate
//! itself never creates threads).
use hislam_splat::cpu::par::{Par, Spawn};

pub struct ScopedThreads;

impl Spawn for ScopedThreads {
    fn run(&self, workers: usize, job: &(dyn Fn(usize) + Sync)) {
        std::thread::scope(|s| {
            let handles: Vec<_> = (0..workers).map(|w| s.spawn(move || job(w))).collect();
            for h in handles {
                if let Err(e) = h.join() {
                    std::panic::resume_unwind(e);
                }
            }
        });
    }
}

pub static THREADS: ScopedThreads = ScopedThreads;

/// `n` workers on scoped threads.
pub fn par(n: usize) -> Par {
    Par::new(n, &THREADS)
}

/// One worker per available core.
pub fn par_available() -> Par {
    par(std::thread::available_parallelism().map_or(1, |n| n.get()))
}
