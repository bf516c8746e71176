//! Worker threads for actors that split one call's work across cores.
//!
//! The runtime is the only part of hislam that creates threads; an actor whose kernel can cut
//! its work into schedule-independent items (the CPU splatting kernels' `Par`, whose results are
//! bit-identical for any thread count) asks for workers here instead of spawning its own. The
//! workers live for one call: [`run`] returns when all of them have, so they never outlive the
//! actor call that asked for them and never see a message.

/// Calls `job(w)` for every `w` in `0..workers` on scoped threads (`workers <= 1`: on the
/// calling thread), and returns when every call has returned. A worker's panic is re-raised on
/// the calling thread, where the executor turns it into the actor's failure.
pub fn run(workers: usize, job: &(dyn Fn(usize) + Sync)) {
    if workers <= 1 {
        job(0);
        return;
    }
    std::thread::scope(|s| {
        let handles: Vec<_> = (1..workers).map(|w| s.spawn(move || job(w))).collect();
        // The calling thread is worker 0: one thread fewer to create per call.
        job(0);
        for h in handles {
            if let Err(e) = h.join() {
                std::panic::resume_unwind(e);
            }
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::{AtomicUsize, Ordering};

    #[test]
    fn every_worker_runs_once() {
        for n in [0, 1, 2, 5] {
            let seen: Vec<AtomicUsize> = (0..n.max(1)).map(|_| AtomicUsize::new(0)).collect();
            run(n, &|w| {
                seen[w].fetch_add(1, Ordering::Relaxed);
            });
            assert!(
                seen.iter().all(|c| c.load(Ordering::Relaxed) == 1),
                "{n} workers"
            );
        }
    }

    #[test]
    fn a_worker_panic_reaches_the_caller() {
        let r = std::panic::catch_unwind(|| {
            run(3, &|w| {
                if w == 2 {
                    panic!("worker 2 failed");
                }
            })
        });
        assert!(r.is_err());
    }
}
