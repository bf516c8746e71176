//! Depth Anything V2 against the PyTorch/transformers reference (tools/depth_anything_reference.py):
//! a reduced architecture with seeded random weights, a 28x20 random image at input size 70.
//!
//! Metric: `max_i |rust_i - torch_i| / max_i |torch_i| <= 1e-4` (max-norm relative error) on the
//! preprocessed input and on the output.

use std::collections::HashMap;
use std::path::PathBuf;

use hislam_depth_anything::candle_core::{Device, Tensor};
use hislam_depth_anything::{Config, DepthAnythingV2, Error, preprocess};

fn fixture(name: &str) -> HashMap<String, Tensor> {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name);
    hislam_depth_anything::candle_core::safetensors::load(&p, &Device::Cpu).unwrap()
}

/// The reduced configuration of the fixture (EMBED_DIM, DEPTH, ... in the script).
fn reduced() -> Config {
    Config {
        name: "reduced test config".into(),
        embed_dim: 24,
        depth: 4,
        num_heads: 2,
        pos_grid: 4,
        layer_ids: [0, 1, 2, 3],
        features: 8,
        out_channels: [4, 8, 16, 16],
    }
}

fn rel_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    let scale = b.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    let diff = a
        .iter()
        .zip(b)
        .fold(0.0f32, |m, (x, y)| m.max((x - y).abs()));
    diff / scale
}

fn vec(t: &Tensor) -> Vec<f32> {
    t.flatten_all().unwrap().to_vec1::<f32>().unwrap()
}

#[test]
fn matches_pytorch_reference() {
    let r = fixture("reference.safetensors");
    let model = DepthAnythingV2::new(&reduced(), &fixture("weights.safetensors")).unwrap();
    let image: Vec<u8> = r["image"].flatten_all().unwrap().to_vec1::<u8>().unwrap();
    let (h, w) = (r["image"].dims()[0], r["image"].dims()[1]);
    assert_eq!((w, h), (28, 20));

    let inp = preprocess(&image, w, h, 70).unwrap();
    assert_eq!((inp.width, inp.height), (98, 70));
    let e_in = rel_err(&inp.data, &vec(&r["input"]));
    println!("input: max-norm relative error {e_in:.3e}");
    assert!(e_in <= 1e-4, "preprocessing: {e_in}");

    // The network on the reference's own input, then end to end from the image.
    let out = model.forward(&r["input"]).unwrap();
    assert_eq!(out.dims(), &[1, 70, 98]);
    let want = vec(&r["output"]);
    let e_net = rel_err(&vec(&out), &want);
    let d = model.infer(&image, w, h, 70).unwrap();
    assert_eq!((d.width, d.height), (98, 70));
    let e_all = rel_err(&d.data, &want);
    println!("output: network {e_net:.3e}, image to output {e_all:.3e}");
    assert!(e_net <= 1e-4, "network: {e_net}");
    assert!(e_all <= 1e-4, "end to end: {e_all}");

    // Bit-identical when run again (replay compares outputs).
    let again = model.infer(&image, w, h, 70).unwrap();
    assert!(
        d.data
            .iter()
            .zip(&again.data)
            .all(|(a, b)| a.to_bits() == b.to_bits())
    );
}

#[test]
fn weight_errors_name_the_problem() {
    let mut t = fixture("weights.safetensors");
    // Wrong encoder: the fixture's ViT is 24 wide, ViT-S needs 384.
    let e = DepthAnythingV2::new(&Config::of(hislam_depth_anything::Encoder::Vits), &t)
        .err()
        .unwrap();
    assert!(matches!(e, Error::Shape { .. }), "{e}");
    assert!(e.to_string().contains("encoder `vits`"), "{e}");
    // Missing keys.
    t.remove("depth_head.scratch.output_conv1.weight");
    t.remove("pretrained.blocks.3.attn.qkv.bias");
    let e = DepthAnythingV2::new(&reduced(), &t).err().unwrap();
    let msg = e.to_string();
    assert!(matches!(e, Error::MissingKeys { count: 2, .. }), "{msg}");
    assert!(msg.contains("pretrained.blocks.3.attn.qkv.bias"), "{msg}");
    // Not a checkpoint at all.
    let e = DepthAnythingV2::new(&reduced(), &HashMap::new())
        .err()
        .unwrap();
    assert!(matches!(e, Error::MissingKeys { .. }), "{e}");
}

/// The transformers layout: the fixture's tensors under transformers' names (tests/fixtures/
/// hf_keys.json, written by the script from the model's state dict), q/k/v split from `qkv`,
/// renamed back by `hf_to_original`: the same output.
#[test]
fn transformers_layout_maps_to_the_original() {
    let orig = fixture("weights.safetensors");
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/hf_keys.json");
    let keys: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap();
    let c = 24;
    let mut hf = HashMap::new();
    for (k, shape) in &keys {
        let shape: Vec<usize> = serde_json::from_value(shape.clone()).unwrap();
        // Find the original tensor: q/k/v rows of qkv, else the renamed key (by trying).
        let t = if let Some((pre, rest)) = k.split_once(".attention.") {
            let (proj, part) = rest.split_once('.').unwrap();
            let n = pre.rsplit('.').next().unwrap();
            let qkv = &orig[&format!("pretrained.blocks.{n}.attn.qkv.{part}")];
            let slot = ["q_proj", "k_proj", "v_proj", "o_proj"]
                .iter()
                .position(|p| *p == proj);
            match slot {
                Some(3) => orig[&format!("pretrained.blocks.{n}.attn.proj.{part}")].clone(),
                Some(s) => qkv.narrow(0, s * c, c).unwrap(),
                None => panic!("{k}"),
            }
        } else {
            let single = HashMap::from([(
                k.clone(),
                Tensor::zeros(
                    1,
                    hislam_depth_anything::candle_core::DType::F32,
                    &Device::Cpu,
                )
                .unwrap(),
            )]);
            let renamed = hislam_depth_anything::hf_to_original(single).unwrap();
            let name = renamed.keys().next().unwrap().clone();
            match orig.get(&name) {
                Some(t) => t.clone(),
                // mask_token and refinenet4's unused resConfUnit1 are not in the fixture.
                None => Tensor::zeros(
                    shape.clone(),
                    hislam_depth_anything::candle_core::DType::F32,
                    &Device::Cpu,
                )
                .unwrap(),
            }
        };
        assert_eq!(t.dims(), shape.as_slice(), "{k}");
        hf.insert(k.clone(), t);
    }
    let mapped = hislam_depth_anything::hf_to_original(hf).unwrap();
    for k in reduced().weight_shapes().keys() {
        assert!(mapped.contains_key(k), "{k} not produced by the mapping");
    }
    let a = DepthAnythingV2::new(&reduced(), &mapped).unwrap();
    let b = DepthAnythingV2::new(&reduced(), &orig).unwrap();
    let x = fixture("reference.safetensors")["input"].clone();
    assert_eq!(vec(&a.forward(&x).unwrap()), vec(&b.forward(&x).unwrap()));
}
