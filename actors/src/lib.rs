//! hislam actors. Each module adapts one step of the method (or a source or sink) to messages.
//! Actors hold algorithm state; numerics live in the `kernels/` crates.

use hislam_runtime::Registry;

pub mod tracking;

/// A registry holding every actor type of this crate.
pub fn registry() -> Registry {
    let mut r = Registry::new();
    register(&mut r);
    r
}

/// Registers every actor type of this crate.
pub fn register(registry: &mut Registry) {
    tracking::register(registry);
}
