//! `prior.depth_anything_v2` in graphs (issue 13 item 4, docs/priors.md): `graphs/mono_prior.toml`
//! is the tracking graph plus the prior; a build without the cargo feature `depth-anything` says
//! which feature a graph naming the actor needs; with it (`cargo test -p hislam --features
//! depth-anything --test depth_anything`), the graph runs end to end with RANDOM ViT-S weights
//! (plumbing only: a random network predicts nothing, so its trajectory means nothing).

use std::path::{Path, PathBuf};
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_hislam");

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn hislam(dir: &Path, args: &[&str]) -> (bool, String) {
    let o = Command::new(BIN)
        .current_dir(dir)
        .args(args)
        .output()
        .expect("hislam runs");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(!text.contains("panicked"), "{args:?}: {text}");
    (o.status.success(), text)
}

fn actors(s: &str) -> Vec<String> {
    s.split("[[actor]]")
        .skip(1)
        .map(|b| {
            b.lines()
                .filter(|l| {
                    l.starts_with("id =") || l.starts_with("type =") || l.starts_with("params =")
                })
                .collect::<Vec<_>>()
                .join("\n")
        })
        .collect()
}

#[test]
fn mono_prior_graph_is_the_tracking_graph_plus_the_prior() {
    let track = std::fs::read_to_string(root().join("graphs/tracking.toml")).unwrap();
    let mono = std::fs::read_to_string(root().join("graphs/mono_prior.toml")).unwrap();
    let with_prior = track.replacen(
        "global_prune = 0.02 }",
        "global_prune = 0.02, prior = \"actor\" }",
        1,
    );
    assert_ne!(
        with_prior, track,
        "the tracking graph's frontend params changed"
    );
    let m = actors(&mono);
    for a in actors(&with_prior) {
        assert!(
            m.contains(&a),
            "graphs/tracking.toml actor not in graphs/mono_prior.toml:\n{a}"
        );
    }
    assert_eq!(m.len(), actors(&track).len() + 1);
    assert!(mono.contains("type = \"prior.depth_anything_v2\""));
}

#[cfg(not(feature = "depth-anything"))]
#[test]
fn without_the_feature_the_graph_names_the_feature() {
    let (ok, text) = hislam(&root(), &["check", "graphs/mono_prior.toml"]);
    assert!(!ok, "{text}");
    assert!(
        text.contains("actor type `prior.depth_anything_v2` is not in this build")
            && text.contains("cargo feature `depth-anything`"),
        "{text}"
    );
}

#[cfg(feature = "depth-anything")]
#[test]
fn mono_prior_graph_runs_with_random_weights() {
    use hislam_depth_anything::random::random_weights;
    use hislam_depth_anything::{Config, Encoder};

    let data = std::env::var("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|_| root().join("../shared/data"))
        .join("replica_room0_20");
    assert!(data.is_dir(), "{} is missing", data.display());
    let d = std::env::temp_dir().join(format!("hislam-dav2-graph-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    let input = data.display().to_string();
    // A missing weights file is a param error naming it, before the run.
    std::fs::copy(root().join("graphs/mono_prior.toml"), d.join("g.toml")).unwrap();
    let (ok, text) = hislam(
        &d,
        &["run", "--graph", "g.toml", "--out", "o", "--quiet", &input],
    );
    assert!(
        !ok && text.contains("depth_anything_v2_vits.pth: no such file"),
        "{text}"
    );

    let cfg = Config::of(Encoder::Vits);
    let w = random_weights(&cfg, 0).unwrap();
    hislam_depth_anything::candle_core::safetensors::save(&w, d.join("random_vits.safetensors"))
        .unwrap();
    // Input size 140 (the smallest that keeps it quick; 518 is the original's) on the 20 frames.
    let graph = std::fs::read_to_string(root().join("graphs/mono_prior.toml"))
        .unwrap()
        .replace(
            "weights = \"../weights/depth_anything_v2_vits.pth\", encoder = \"vits\", input_size = 518",
            "weights = \"random_vits.safetensors\", encoder = \"vits\", input_size = 140",
        )
        .replace(
            "type = \"source.dataset\"\n",
            "type = \"source.dataset\"\nparams = { max_frames = 20 }\n",
        );
    assert!(graph.contains("random_vits.safetensors") && graph.contains("max_frames = 20"));
    std::fs::write(d.join("g.toml"), &graph).unwrap();
    let (ok, text) = hislam(
        &d,
        &[
            "run", "--graph", "g.toml", "--out", "out", "--quiet", &input,
        ],
    );
    assert!(ok, "{text}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("out/summary.json")).unwrap())
            .unwrap();
    let txt = s.to_string();
    let traj = std::fs::read_to_string(d.join("out/trajectory.tum")).unwrap();
    assert_eq!(
        traj.lines().filter(|l| !l.starts_with('#')).count(),
        20,
        "{txt}"
    );
    // Every keyframe got a usable prior (aligned by JDSA's 2x2 grid: relative inverse depth).
    assert!(
        txt.contains("depth priors (Grid2x2): ") && txt.contains("with a usable prior, 0 without"),
        "{txt}"
    );
    let _ = std::fs::remove_dir_all(&d);
}

/// The actor itself: params errors and replies (RANDOM weights).
#[cfg(feature = "depth-anything")]
mod actor {
    use std::path::{Path, PathBuf};
    use std::sync::Arc;

    use hislam_depth_anything::candle_core::{DType, Device, Tensor};
    use hislam_depth_anything::random::random_weights;
    use hislam_depth_anything::{Config, Encoder};
    use hislam_runtime::msgs::{
        Camera, ImageRgb8, Message, Meta, Payload, PriorKind, PriorRequest,
    };
    use hislam_runtime::{Actor, ActorFactory, BuildCtx, Ctx};

    const TYPE: &str = "prior.depth_anything_v2";

    fn factory() -> ActorFactory {
        *hislam_actors::registry().get(TYPE).unwrap()
    }

    fn build(dir: &Path, params: &str) -> Result<Box<dyn Actor>, String> {
        let t: toml::Table = params.parse().unwrap();
        let ctx = BuildCtx {
            graph_dir: dir.to_path_buf(),
            input: None,
            out_dir: None,
            replay: false,
        };
        (factory().build)(&t, &ctx).map_err(|e| e.to_string())
    }

    fn build_err(dir: &Path, params: &str) -> String {
        match build(dir, params) {
            Ok(_) => panic!("built with {params:?}"),
            Err(e) => e,
        }
    }

    fn scratch(tag: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("hislam-dav2-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn weight_problems_are_param_errors_naming_the_file() {
        let d = scratch("params");
        let e = build_err(&d, "");
        assert!(
            e.contains("param `weights`") && e.contains("required"),
            "{e}"
        );
        let e = build_err(&d, "weights = \"nope.pth\"");
        assert!(e.contains("nope.pth: no such file"), "{e}");
        std::fs::write(d.join("junk.safetensors"), b"not a tensor file").unwrap();
        let e = build_err(&d, "weights = \"junk.safetensors\"");
        assert!(
            e.contains("junk.safetensors: not a readable safetensors file"),
            "{e}"
        );
        std::fs::write(d.join("junk.pth"), b"not a pickle").unwrap();
        let e = build_err(&d, "weights = \"junk.pth\"");
        assert!(e.contains("junk.pth: not a readable PyTorch"), "{e}");
        // Complete for another architecture (the kernel's reduced fixture): shapes do not fit.
        let fx = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("kernels/depth_anything/tests/fixtures/weights.safetensors");
        let e = build_err(&d, &format!("weights = {:?}", fx.display().to_string()));
        assert!(
            e.contains("weights.safetensors: weight `") && e.contains("encoder `vits`"),
            "{e}"
        );
        // Incomplete: a ViT-S file missing a tensor.
        let mut w = random_weights(&Config::of(Encoder::Vits), 1).unwrap();
        w.remove("depth_head.scratch.output_conv1.bias");
        let p = d.join("incomplete.safetensors");
        hislam_depth_anything::candle_core::safetensors::save(&w, &p).unwrap();
        let e = build_err(&d, "weights = \"incomplete.safetensors\"");
        assert!(
            e.contains("incomplete.safetensors: missing weight tensors (1 of"),
            "{e}"
        );
        assert!(e.contains("output_conv1.bias"), "{e}");
        // The completed file named as ViT-B: the shapes say it is ViT-S.
        w.insert(
            "depth_head.scratch.output_conv1.bias".into(),
            Tensor::zeros(32, DType::F32, &Device::Cpu).unwrap(),
        );
        hislam_depth_anything::candle_core::safetensors::save(&w, &p).unwrap();
        let e = build_err(
            &d,
            "weights = \"incomplete.safetensors\"\nencoder = \"vitb\"",
        );
        assert!(e.contains("look like encoder `vits`"), "{e}");
        let e = build_err(
            &d,
            "weights = \"incomplete.safetensors\"\nencoder = \"vitg\"",
        );
        assert!(e.contains("unknown encoder `vitg`"), "{e}");
        let e = build_err(&d, "weights = \"incomplete.safetensors\"\ninput_size = 500");
        assert!(e.contains("param `input_size`"), "{e}");
        let _ = std::fs::remove_dir_all(&d);
    }

    /// ViT-S with RANDOM weights at a small input size: one reply per request, relative inverse
    /// depth at the network resolution, the same bits twice.
    #[test]
    fn replies_relative_inverse_depth() {
        let d = scratch("reply");
        let w = random_weights(&Config::of(Encoder::Vits), 0).unwrap();
        hislam_depth_anything::candle_core::safetensors::save(&w, d.join("w.safetensors")).unwrap();
        let mut actor = build(&d, "weights = \"w.safetensors\"\ninput_size = 42").unwrap();
        let f = factory();
        let mut rng = hislam_runtime::actor_rng(0, "prior");
        let (w, h) = (40u32, 30u32);
        let img: Vec<u8> = (0..3 * w * h).map(|i| (i * 7 % 256) as u8).collect();
        let mut outs = Vec::new();
        for frame in [3u64, 9] {
            let msg = Message {
                meta: Meta {
                    seq: frame,
                    frame,
                    stamp_ns: 0,
                },
                payload: Payload::PriorRequest(Arc::new(PriorRequest {
                    frame,
                    image: ImageRgb8 {
                        width: w,
                        height: h,
                        data: img.clone().into(),
                    },
                    camera: Camera {
                        width: w,
                        height: h,
                        fx: 30.0,
                        fy: 30.0,
                        cx: 19.5,
                        cy: 14.5,
                        distortion: vec![],
                    },
                })),
            };
            let (mut emitted, mut warnings) = (Vec::new(), Vec::new());
            let mut ctx = Ctx::new("prior", f.outputs, &mut emitted, &mut rng, &mut warnings);
            actor.step("requests", &msg, &mut ctx).unwrap();
            assert!(warnings.is_empty(), "{warnings:?}");
            assert_eq!(emitted.len(), 1);
            let Payload::PriorReply(r) = &emitted[0].payload else {
                panic!("not a reply")
            };
            assert_eq!(r.frame, frame);
            assert_eq!(r.kind, PriorKind::RelativeInverseDepth);
            // 40x30 at 42: scale 1.4, 56x42.
            assert_eq!((r.depth.width, r.depth.height), (56, 42));
            assert!(r.depth.data.iter().all(|v| v.is_finite() && *v >= 0.0));
            outs.push(r.depth.data.to_vec());
        }
        assert!(
            outs[0]
                .iter()
                .zip(&outs[1])
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        let _ = std::fs::remove_dir_all(&d);
    }
}
