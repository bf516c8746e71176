//! hislam actors. Each module adapts one step of the method (or a source or sink) to messages.
//! Actors hold algorithm state; numerics live in the `kernels/` crates.

use hislam_runtime::Registry;

// Sources, decoding, preprocessing and sinks (dataset input and trajectory output).
pub mod decode;
pub mod preprocess;
pub mod sinks;
pub mod source;
pub mod testing;
#[cfg(test)]
pub(crate) mod testutil;
// Tracking front end: motion filter, frontend (factor graph + BA), trajectory filler.
pub mod tracking;

/// A registry holding every actor type of this crate.
pub fn registry() -> Registry {
    let mut r = Registry::new();
    register(&mut r);
    r
}

/// Registers every actor type of this crate.
pub fn register(registry: &mut Registry) {
    // Sources, decoding, preprocessing and sinks.
    registry.register(source::FACTORY);
    registry.register(decode::FACTORY);
    registry.register(preprocess::FACTORY);
    registry.register(sinks::TRAJECTORY_TUM);
    testing::register(registry);
    // Tracking front end.
    tracking::register(registry);
}
