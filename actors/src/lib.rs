//! hislam actors. Each module adapts one step of the method (or a source or sink) to messages.
//! Actors hold algorithm state; numerics live in the `kernels/` crates.

use hislam_runtime::Registry;

// Sources, decoding, preprocessing and sinks (dataset input and trajectory output).
pub mod decode;
pub mod keyframe_sink;
// Gaussian map: update, optimiser, deformation, PLY and render sinks.
pub mod map;
pub mod points_sink;
pub mod preprocess;
pub mod prior;
pub mod sinks;
pub mod source;
pub mod testing;
#[cfg(test)]
pub(crate) mod testutil;
// Tracking front end: motion filter, frontend (factor graph + BA), trajectory filler.
pub mod tracking;
// Viewer geometry (keyframe point clouds) for the recorder's Foxglove mirrors and viewer sinks.
pub mod view;
// The rerun viewer sink (cargo feature `rerun`).
#[cfg(feature = "rerun")]
pub mod rerun_sink;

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
    registry.register(hislam_runtime::replay::MCAP_SOURCE);
    registry.register(decode::FACTORY);
    registry.register(preprocess::FACTORY);
    registry.register(sinks::TRAJECTORY_TUM);
    registry.register(keyframe_sink::FACTORY);
    #[cfg(feature = "rerun")]
    registry.register(rerun_sink::FACTORY);
    registry.register(points_sink::FACTORY);
    testing::register(registry);
    // Tracking front end.
    tracking::register(registry);
    // Gaussian map.
    map::register(registry);
    prior::register(registry);
}

#[cfg(test)]
mod registry_tests {
    /// Golden: the types, ports and params of the dataset actors (what graphs are checked against).
    #[test]
    fn dataset_actor_types_and_ports() {
        let r = super::registry();
        let ports = |name: &str| {
            let f = r
                .get(name)
                .unwrap_or_else(|| panic!("{name} not registered"));
            let fmt = |ps: &[hislam_runtime::PortSpec]| {
                ps.iter()
                    .map(|p| format!("{}:{}{}", p.name, p.msg, if p.required { "" } else { "?" }))
                    .collect::<Vec<_>>()
                    .join(",")
            };
            let schema = serde_json::to_value((f.params_schema)()).unwrap();
            let mut params: Vec<String> = schema["properties"]
                .as_object()
                .map(|o| o.keys().cloned().collect())
                .unwrap_or_default();
            params.sort();
            format!(
                "{} -> {} [{}]",
                fmt(f.inputs),
                fmt(f.outputs),
                params.join(" ")
            )
        };
        assert_eq!(
            ports("source.dataset"),
            " -> frames:EncodedFrame,gt:GtPose?,depth:Depth? \
             [calib depth depth_optional fps max_frames path poses start stride]"
        );
        assert_eq!(ports("decode"), "frames:EncodedFrame -> frames:Frame []");
        assert_eq!(
            ports("preprocess"),
            "frames:Frame,depth:Depth? -> frames:Frame,depth:Depth? \
             [crop crop_invalid height target_pixels undistort width]"
        );
        assert_eq!(
            ports("sink.trajectory_tum"),
            "poses:Pose,gt:GtPose? ->  [gt_path path]"
        );
    }
}
