//! `cargo bench -p hislam-splat --bench cores`: do the machine's cores run in parallel at full
//! speed? The same work on 1 and on 2 threads at once, for four kinds of loop: a dependent f32
//! chain (latency-bound), independent SIMD multiply-adds (throughput-bound, like the splat tile
//! loops), a random gather from 16 MB (memory latency) and a 64 MB copy (bandwidth). On two real
//! cores every row's 2-thread time equals its 1-thread time; vCPUs that share a physical core
//! (SMT) show it in the throughput row while the dependent chain stays at full speed. Run on an
//! idle machine.
use std::hint::black_box;
use std::time::Instant;

#[inline(never)]
fn chain(n: u64) -> f32 {
    let mut a = 1.0f32;
    for _ in 0..n {
        a = black_box(a * 0.999_999 + 1e-7);
    }
    a
}

#[inline(never)]
fn throughput(n: u64) -> f32 {
    let mut a = [1.0f32; 64];
    for _ in 0..n {
        for v in a.iter_mut() {
            *v = *v * 0.999_999 + 1e-7;
        }
        black_box(&mut a);
    }
    a.iter().sum()
}

#[inline(never)]
fn gather(v: &[u32], n: usize) -> u64 {
    let mut idx: [usize; 16] = std::array::from_fn(|k| k * 7919);
    let mut s = 0u64;
    for _ in 0..n {
        for i in idx.iter_mut() {
            let x = v[*i];
            s += x as u64;
            *i = x as usize % v.len();
        }
    }
    s
}

fn run<F: Fn() + Sync>(threads: usize, name: &str, f: F) -> f64 {
    let c = Instant::now();
    std::thread::scope(|s| {
        for _ in 0..threads {
            s.spawn(&f);
        }
    });
    let t = c.elapsed().as_secs_f64();
    println!("{name:24} threads {threads}: {:7.3} s", t);
    t
}

fn main() {
    let n = 1usize << 22;
    let mut v: Vec<u32> = (0..n as u32).collect();
    let mut x = 12_345u64;
    for i in (1..n).rev() {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        v.swap(i, (x as usize) % (i + 1));
    }
    let src = vec![1u8; 64 << 20];
    for _ in 0..2 {
        for t in [1, 2] {
            run(t, "dependent chain", || {
                black_box(chain(200_000_000));
            });
            run(t, "independent SIMD", || {
                black_box(throughput(8_000_000));
            });
            run(t, "random gather 16 MB", || {
                black_box(gather(&v, 1_000_000));
            });
            run(t, "copy 64 MB x6", || {
                let mut w = vec![0u8; 64 << 20];
                for _ in 0..6 {
                    w.copy_from_slice(&src);
                    black_box(&mut w);
                }
            });
        }
    }
}
