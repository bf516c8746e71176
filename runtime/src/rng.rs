//! Per-actor random generators, derived from the run seed and the actor id.
//!
//! Every executor (in-process or in another OS process) must derive an actor's generator with
//! [`actor_rng`], so that an actor draws the same numbers wherever it runs.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// FNV-1a 64-bit hash of `bytes` (offset basis 0xcbf29ce484222325, prime 0x100000001b3). Stable
/// across platforms, Rust versions and runs, unlike `std`'s `DefaultHasher`.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

/// The generator of actor `actor_id` in a run with seed `seed`: ChaCha8 keyed with the 32 bytes
/// `seed (u64 LE) ‖ fnv1a64(actor_id) (u64 LE) ‖ 16 zero bytes`.
pub fn actor_rng(seed: u64, actor_id: &str) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&fnv1a64(actor_id.as_bytes()).to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn fnv_reference_values() {
        // Published FNV-1a 64 test vectors.
        assert_eq!(fnv1a64(b""), 0xcbf2_9ce4_8422_2325);
        assert_eq!(fnv1a64(b"a"), 0xaf63_dc4c_8601_ec8c);
        assert_eq!(fnv1a64(b"foobar"), 0x8594_4171_f739_67e8);
    }

    #[test]
    fn rng_depends_on_seed_and_id_only() {
        let a: u64 = actor_rng(7, "track").random();
        assert_eq!(a, actor_rng(7, "track").random::<u64>());
        assert_ne!(a, actor_rng(8, "track").random::<u64>());
        assert_ne!(a, actor_rng(7, "tracker").random::<u64>());
    }
}
