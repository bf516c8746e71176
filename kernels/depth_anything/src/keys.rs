//! Key layouts of Depth Anything V2 checkpoints.
//!
//! The model reads the ORIGINAL repository's layout (`pretrained.*`, `depth_head.*`, as in
//! `depth_anything_v2_vits.pth`). [`hf_to_original`] renames a Hugging Face transformers
//! `DepthAnythingForDepthEstimation` state dict (transformers 5: `backbone.*`, `neck.*`,
//! `head.*`, separate `q_proj`/`k_proj`/`v_proj`) into it; the table is in
//! tools/depth_anything_reference.py, which uses the same mapping to write the test fixtures.

use std::collections::HashMap;

use candle_core::Tensor;

use crate::{Error, Result};

/// Whether `tensors` look like a transformers state dict (keys under `backbone.`).
pub fn is_hf_layout(tensors: &HashMap<String, Tensor>) -> bool {
    tensors.keys().any(|k| k.starts_with("backbone."))
}

/// The original name of a transformers key, `None` for the q/k/v projections (merged apart).
fn rename(k: &str) -> Option<String> {
    let k = k.strip_prefix("model.").unwrap_or(k);
    if let Some(rest) = k.strip_prefix("backbone.embeddings.") {
        return Some(match rest {
            "position_embeddings" => "pretrained.pos_embed".into(),
            _ => match rest.strip_prefix("patch_embeddings.projection.") {
                Some(p) => format!("pretrained.patch_embed.proj.{p}"),
                None => format!("pretrained.{rest}"),
            },
        });
    }
    if let Some(rest) = k.strip_prefix("backbone.layernorm.") {
        return Some(format!("pretrained.norm.{rest}"));
    }
    if let Some(rest) = k.strip_prefix("backbone.encoder.layer.") {
        let (n, rest) = rest.split_once('.')?;
        let rest = match rest {
            r if r.starts_with("attention.q_proj")
                || r.starts_with("attention.k_proj")
                || r.starts_with("attention.v_proj") =>
            {
                return None;
            }
            r => r
                .replace("attention.o_proj", "attn.proj")
                .replace("layer_scale1.lambda1", "ls1.gamma")
                .replace("layer_scale2.lambda1", "ls2.gamma"),
        };
        return Some(format!("pretrained.blocks.{n}.{rest}"));
    }
    if let Some(rest) = k.strip_prefix("neck.reassemble_stage.layers.") {
        let (i, rest) = rest.split_once('.')?;
        return Some(match rest.split_once('.') {
            Some(("projection", p)) => format!("depth_head.projects.{i}.{p}"),
            Some(("resize", p)) => format!("depth_head.resize_layers.{i}.{p}"),
            _ => k.to_string(),
        });
    }
    if let Some(rest) = k.strip_prefix("neck.convs.") {
        let (i, p) = rest.split_once('.')?;
        let i: usize = i.parse().ok()?;
        return Some(format!("depth_head.scratch.layer{}_rn.{p}", i + 1));
    }
    if let Some(rest) = k.strip_prefix("neck.fusion_stage.layers.") {
        let (i, rest) = rest.split_once('.')?;
        let i: usize = i.parse().ok()?;
        let r = 4usize.checked_sub(i)?;
        let rest = rest
            .replace("projection.", "out_conv.")
            .replace("residual_layer1.convolution", "resConfUnit1.conv")
            .replace("residual_layer2.convolution", "resConfUnit2.conv");
        return Some(format!("depth_head.scratch.refinenet{r}.{rest}"));
    }
    if let Some(rest) = k.strip_prefix("head.") {
        let (c, p) = rest.split_once('.')?;
        let to = match c {
            "conv1" => "output_conv1",
            "conv2" => "output_conv2.0",
            "conv3" => "output_conv2.2",
            _ => return Some(k.to_string()),
        };
        return Some(format!("depth_head.scratch.{to}.{p}"));
    }
    Some(k.to_string())
}

/// Renames a transformers state dict into the original layout (q/k/v concatenated, in that
/// order, into `attn.qkv`). Keys it does not know are kept (and ignored by the model).
pub fn hf_to_original(tensors: HashMap<String, Tensor>) -> Result<HashMap<String, Tensor>> {
    let mut out = HashMap::with_capacity(tensors.len());
    // layer -> (weight or bias) -> [q, k, v]
    let mut qkv: HashMap<(String, String), [Option<Tensor>; 3]> = HashMap::new();
    for (k, v) in tensors {
        match rename(&k) {
            Some(n) => {
                out.insert(n, v);
            }
            None => {
                let rest = k.strip_prefix("model.").unwrap_or(&k);
                let rest = rest.strip_prefix("backbone.encoder.layer.").unwrap_or(rest);
                let (n, tail) = rest.split_once(".attention.").unwrap_or((rest, ""));
                let (proj, part) = tail.split_once('.').unwrap_or((tail, ""));
                let slot = match proj {
                    "q_proj" => 0,
                    "k_proj" => 1,
                    _ => 2,
                };
                qkv.entry((n.to_string(), part.to_string())).or_default()[slot] = Some(v);
            }
        }
    }
    for ((n, part), [q, k, v]) in qkv {
        let (Some(q), Some(k), Some(v)) = (q, k, v) else {
            return Err(Error::MissingKeys {
                count: 1,
                expected: 3,
                examples: format!("one of backbone.encoder.layer.{n}.attention.[qkv]_proj.{part}"),
            });
        };
        out.insert(
            format!("pretrained.blocks.{n}.attn.qkv.{part}"),
            Tensor::cat(&[&q, &k, &v], 0)?,
        );
    }
    Ok(out)
}
