//! Depth Anything V2 (Yang et al. 2024: a DINOv2 ViT encoder and a DPT head) on candle, CPU:
//! the monocular prior of HI-SLAM2 (spec §4).
//!
//! Pure numerics: the caller hands in the weights as named tensors (read from a file by
//! whoever owns I/O, e.g. the `prior.depth_anything_v2` actor) in the key layout of the
//! original repository (`pretrained.*`, `depth_head.*`: github.com/DepthAnything/Depth-Anything-V2,
//! `depth_anything_v2_vits.pth`); [`hf_to_original`] renames a Hugging Face transformers
//! `DepthAnythingForDepthEstimation` state dict into that layout.
//!
//! The forward pass is written here on candle-core/candle-nn rather than taken from
//! candle-transformers' `depth_anything_v2`, which differs from the original in ways that change
//! the output: square inputs only, nearest instead of bilinear (align-corners) upsampling in the
//! head, nearest instead of bicubic position-embedding interpolation, LayerNorm eps 1e-5 instead of
//! 1e-6, tanh-approximated GELU, and a classifier head tensor the checkpoints do not have.
//!
//! Conventions:
//! - Images are RGB, 8 bits, row-major, interleaved; pixel `(x, y)` is column `x`, row `y`, with
//!   pixel centres at integer coordinates.
//! - The output ([`Disparity`]) is the network's **relative inverse depth** (affine-invariant
//!   disparity: `d = s / z + t` for unknown `s > 0`, `t`; larger is nearer; no unit), `>= 0`,
//!   at the network's input resolution (each side a multiple of 14, see [`input_size_for`]),
//!   covering the whole image.

use std::collections::{BTreeMap, HashMap};

pub use candle_core;
use candle_core::{D, DType, Device, IndexOp, Module, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, ConvTranspose2d, ConvTranspose2dConfig, LayerNorm, Linear};

pub mod keys;
pub mod random;
pub use keys::hf_to_original;

/// ViT patch size of every Depth Anything V2 encoder (pixels).
pub const PATCH: usize = 14;
/// ImageNet mean of the R, G, B channels (values in `[0, 1]`).
pub const MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// ImageNet standard deviation of the R, G, B channels.
pub const STD: [f32; 3] = [0.229, 0.224, 0.225];
/// Channels of the head's last hidden convolution (fixed in the original: `head_features_2`).
const HEAD_HIDDEN: usize = 32;

/// Errors of this crate.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A tensor the configuration needs is not among the given ones.
    #[error("missing weight tensors ({count} of {expected}), e.g. {examples}")]
    MissingKeys {
        count: usize,
        expected: usize,
        examples: String,
    },
    /// A tensor has another shape than the configuration needs.
    #[error("weight `{key}` {detail}")]
    Shape {
        key: String,
        /// The shapes found and needed, and which encoder the file seems to be for.
        detail: String,
    },
    /// A configuration that cannot work.
    #[error("invalid configuration: {0}")]
    Config(String),
    /// An image that cannot be processed.
    #[error("invalid image: {0}")]
    Image(String),
    /// An error inside candle.
    #[error("candle: {0}")]
    Candle(#[from] candle_core::Error),
}

type Result<T> = std::result::Result<T, Error>;

/// The encoders of the released checkpoints.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Encoder {
    /// ViT-S/14 (24.8 M parameters), `depth_anything_v2_vits.pth`.
    Vits,
    /// ViT-B/14 (97.5 M), `depth_anything_v2_vitb.pth`.
    Vitb,
    /// ViT-L/14 (335 M), `depth_anything_v2_vitl.pth`.
    Vitl,
}

impl Encoder {
    /// `"vits"`, `"vitb"`, `"vitl"`.
    pub fn parse(s: &str) -> Option<Encoder> {
        match s {
            "vits" => Some(Encoder::Vits),
            "vitb" => Some(Encoder::Vitb),
            "vitl" => Some(Encoder::Vitl),
            _ => None,
        }
    }

    /// The name used by the original repository.
    pub fn name(self) -> &'static str {
        match self {
            Encoder::Vits => "vits",
            Encoder::Vitb => "vitb",
            Encoder::Vitl => "vitl",
        }
    }

    /// The encoder whose ViT width is `dim` (384, 768, 1024).
    pub fn from_embed_dim(dim: usize) -> Option<Encoder> {
        match dim {
            384 => Some(Encoder::Vits),
            768 => Some(Encoder::Vitb),
            1024 => Some(Encoder::Vitl),
            _ => None,
        }
    }
}

/// The architecture (what the weights' shapes follow). The released models are
/// [`Config::of`]; tests use reduced ones.
#[derive(Clone, Debug, PartialEq)]
pub struct Config {
    /// A name for messages (`"vits"`, ...).
    pub name: String,
    /// ViT width.
    pub embed_dim: usize,
    /// ViT blocks.
    pub depth: usize,
    /// Attention heads (divides `embed_dim`).
    pub num_heads: usize,
    /// Side of the square grid of the stored position embeddings (37 = 518 / 14).
    pub pos_grid: usize,
    /// The four blocks (0-based) whose outputs feed the head.
    pub layer_ids: [usize; 4],
    /// DPT head width (`features`).
    pub features: usize,
    /// DPT head channels of the four reassembled maps (`out_channels`).
    pub out_channels: [usize; 4],
}

impl Config {
    /// The configuration of a released checkpoint (`DepthAnythingV2(**model_configs[encoder])`).
    pub fn of(encoder: Encoder) -> Config {
        let (embed_dim, depth, num_heads, layer_ids, features, out_channels) = match encoder {
            Encoder::Vits => (384, 12, 6, [2, 5, 8, 11], 64, [48, 96, 192, 384]),
            Encoder::Vitb => (768, 12, 12, [2, 5, 8, 11], 128, [96, 192, 384, 768]),
            Encoder::Vitl => (1024, 24, 16, [4, 11, 17, 23], 256, [256, 512, 1024, 1024]),
        };
        Config {
            name: encoder.name().into(),
            embed_dim,
            depth,
            num_heads,
            pos_grid: 518 / PATCH,
            layer_ids,
            features,
            out_channels,
        }
    }

    fn check(&self) -> Result<()> {
        if self.embed_dim == 0
            || self.num_heads == 0
            || !self.embed_dim.is_multiple_of(self.num_heads)
        {
            return Err(Error::Config(format!(
                "embed_dim {} is not a multiple of num_heads {}",
                self.embed_dim, self.num_heads
            )));
        }
        if self.layer_ids.iter().any(|&l| l >= self.depth) {
            return Err(Error::Config(format!(
                "layer_ids {:?} beyond depth {}",
                self.layer_ids, self.depth
            )));
        }
        if self.features < 2 || self.pos_grid == 0 {
            return Err(Error::Config(
                "features >= 2 and pos_grid >= 1 needed".into(),
            ));
        }
        Ok(())
    }

    /// Every tensor the model reads, with its shape, in the original key layout.
    pub fn weight_shapes(&self) -> BTreeMap<String, Vec<usize>> {
        let mut m = BTreeMap::new();
        let mut add = |k: String, s: &[usize]| {
            m.insert(k, s.to_vec());
        };
        let (c, f) = (self.embed_dim, self.features);
        add("pretrained.cls_token".into(), &[1, 1, c]);
        let n = self.pos_grid * self.pos_grid + 1;
        add("pretrained.pos_embed".into(), &[1, n, c]);
        add(
            "pretrained.patch_embed.proj.weight".into(),
            &[c, 3, PATCH, PATCH],
        );
        add("pretrained.patch_embed.proj.bias".into(), &[c]);
        for b in 0..self.depth {
            let p = format!("pretrained.blocks.{b}");
            for (name, shape) in [
                ("norm1.weight", vec![c]),
                ("norm1.bias", vec![c]),
                ("attn.qkv.weight", vec![3 * c, c]),
                ("attn.qkv.bias", vec![3 * c]),
                ("attn.proj.weight", vec![c, c]),
                ("attn.proj.bias", vec![c]),
                ("ls1.gamma", vec![c]),
                ("norm2.weight", vec![c]),
                ("norm2.bias", vec![c]),
                ("mlp.fc1.weight", vec![4 * c, c]),
                ("mlp.fc1.bias", vec![4 * c]),
                ("mlp.fc2.weight", vec![c, 4 * c]),
                ("mlp.fc2.bias", vec![c]),
                ("ls2.gamma", vec![c]),
            ] {
                add(format!("{p}.{name}"), &shape);
            }
        }
        add("pretrained.norm.weight".into(), &[c]);
        add("pretrained.norm.bias".into(), &[c]);
        let oc = self.out_channels;
        for (i, &o) in oc.iter().enumerate() {
            add(format!("depth_head.projects.{i}.weight"), &[o, c, 1, 1]);
            add(format!("depth_head.projects.{i}.bias"), &[o]);
            add(
                format!("depth_head.scratch.layer{}_rn.weight", i + 1),
                &[f, o, 3, 3],
            );
        }
        add(
            "depth_head.resize_layers.0.weight".into(),
            &[oc[0], oc[0], 4, 4],
        );
        add("depth_head.resize_layers.0.bias".into(), &[oc[0]]);
        add(
            "depth_head.resize_layers.1.weight".into(),
            &[oc[1], oc[1], 2, 2],
        );
        add("depth_head.resize_layers.1.bias".into(), &[oc[1]]);
        add(
            "depth_head.resize_layers.3.weight".into(),
            &[oc[3], oc[3], 3, 3],
        );
        add("depth_head.resize_layers.3.bias".into(), &[oc[3]]);
        for r in 1..=4 {
            let p = format!("depth_head.scratch.refinenet{r}");
            // refinenet4 has a resConfUnit1 in the checkpoints that the forward pass never uses.
            let units: &[usize] = if r == 4 { &[2] } else { &[1, 2] };
            for u in units {
                for conv in [1, 2] {
                    add(
                        format!("{p}.resConfUnit{u}.conv{conv}.weight"),
                        &[f, f, 3, 3],
                    );
                    add(format!("{p}.resConfUnit{u}.conv{conv}.bias"), &[f]);
                }
            }
            add(format!("{p}.out_conv.weight"), &[f, f, 1, 1]);
            add(format!("{p}.out_conv.bias"), &[f]);
        }
        let s = "depth_head.scratch";
        add(format!("{s}.output_conv1.weight"), &[f / 2, f, 3, 3]);
        add(format!("{s}.output_conv1.bias"), &[f / 2]);
        add(
            format!("{s}.output_conv2.0.weight"),
            &[HEAD_HIDDEN, f / 2, 3, 3],
        );
        add(format!("{s}.output_conv2.0.bias"), &[HEAD_HIDDEN]);
        add(
            format!("{s}.output_conv2.2.weight"),
            &[1, HEAD_HIDDEN, 1, 1],
        );
        add(format!("{s}.output_conv2.2.bias"), &[1]);
        m
    }
}

/// A preprocessed network input.
#[derive(Clone, Debug, PartialEq)]
pub struct Input {
    /// Width and height in pixels (multiples of [`PATCH`]).
    pub width: usize,
    pub height: usize,
    /// Planar R, G, B (`3 * height * width`), each `(v / 255 - MEAN[c]) / STD[c]`.
    pub data: Vec<f32>,
}

/// The network's relative inverse depth (affine-invariant disparity, no unit, `>= 0`, larger is
/// nearer) at its input resolution, row-major, covering the whole input image.
#[derive(Clone, Debug, PartialEq)]
pub struct Disparity {
    pub width: usize,
    pub height: usize,
    pub data: Vec<f32>,
}

/// The network input size for an image of `width` x `height` pixels at `input_size` (518 in
/// the original): the original's `Resize(keep_aspect_ratio, ensure_multiple_of=14,
/// resize_method="lower_bound")`: one scale `max(input_size / h, input_size / w)` for both
/// sides, each side then rounded (half to even, as `np.round`) to a multiple of 14, or rounded
/// up to one when rounding would go below `input_size`. Returns `(width, height)`.
pub fn input_size_for(width: usize, height: usize, input_size: usize) -> (usize, usize) {
    let s = (input_size as f64 / height as f64).max(input_size as f64 / width as f64);
    let side = |x: f64| {
        let q = x / PATCH as f64;
        let y = q.round_ties_even() as usize * PATCH;
        if y < input_size {
            q.ceil() as usize * PATCH
        } else {
            y
        }
    };
    (side(s * width as f64), side(s * height as f64))
}

/// Bicubic interpolation taps of PyTorch's `upsample_bicubic2d` / OpenCV's `INTER_CUBIC` (`A =
/// -0.75`, half-pixel centres, edge pixels replicated, no antialiasing): output `i` samples input
/// coordinate `scale * (i + 0.5) - 0.5` from four inputs (index, weight).
fn bicubic_taps(inp: usize, out: usize, scale: f64) -> Vec<[(usize, f32); 4]> {
    const A: f64 = -0.75;
    let c1 = |x: f64| ((A + 2.0) * x - (A + 3.0)) * x * x + 1.0;
    let c2 = |x: f64| ((A * x - 5.0 * A) * x + 8.0 * A) * x - 4.0 * A;
    (0..out)
        .map(|i| {
            let real = scale * (i as f64 + 0.5) - 0.5;
            let x0 = real.floor();
            let t = real - x0;
            let w = [c2(t + 1.0), c1(t), c1(1.0 - t), c2(2.0 - t)];
            std::array::from_fn(|k| {
                let j = (x0 as i64 - 1 + k as i64).clamp(0, inp as i64 - 1) as usize;
                (j, w[k] as f32)
            })
        })
        .collect()
}

/// [`bicubic_taps`] as a weight matrix `[out, inp]` (row-major).
fn bicubic_matrix(inp: usize, out: usize, scale: f64) -> Vec<f32> {
    let mut m = vec![0.0f32; out * inp];
    for (i, taps) in bicubic_taps(inp, out, scale).iter().enumerate() {
        for (j, w) in taps {
            m[i * inp + j] += w;
        }
    }
    m
}

/// Bilinear interpolation weights `[out, inp]` with `align_corners = True` (PyTorch): output
/// `i` samples input coordinate `i (inp - 1) / (out - 1)`.
fn bilinear_ac_matrix(inp: usize, out: usize) -> Vec<f32> {
    let scale = if out > 1 {
        (inp as f64 - 1.0) / (out as f64 - 1.0)
    } else {
        0.0
    };
    let mut m = vec![0.0f32; out * inp];
    for i in 0..out {
        let real = scale * i as f64;
        let i0 = (real.floor() as usize).min(inp - 1);
        let i1 = (i0 + 1).min(inp - 1);
        let l = (real - i0 as f64) as f32;
        m[i * inp + i0] += 1.0 - l;
        m[i * inp + i1] += l;
    }
    m
}

/// Resamples `[.., H, W]` to `[.., oh, ow]` with separable weights (`rows` `[oh, H]`, `cols`
/// `[ow, W]`).
fn resample(x: &Tensor, rows: Vec<f32>, cols: Vec<f32>, oh: usize, ow: usize) -> Result<Tensor> {
    let (h, w) = (x.dim(D::Minus2)?, x.dim(D::Minus1)?);
    let dev = x.device();
    let r = Tensor::from_vec(rows, (oh, h), dev)?;
    let c = Tensor::from_vec(cols, (ow, w), dev)?.t()?;
    let y = x.broadcast_matmul(&c.contiguous()?)?;
    Ok(r.broadcast_matmul(&y)?)
}

/// `F.interpolate(x, size, mode="bilinear", align_corners=True)` of `[B, C, H, W]`.
fn bilinear_ac(x: &Tensor, oh: usize, ow: usize) -> Result<Tensor> {
    let (h, w) = (x.dim(2)?, x.dim(3)?);
    resample(
        x,
        bilinear_ac_matrix(h, oh),
        bilinear_ac_matrix(w, ow),
        oh,
        ow,
    )
}

/// Resizes an 8-bit RGB image to the network input and normalises it, as the original's
/// `image2tensor`: values `/ 255`, bicubic resize (`cv2.INTER_CUBIC` on the float image: `A =
/// -0.75`, half-pixel centres, replicated edges) to [`input_size_for`], ImageNet mean/std.
pub fn preprocess(rgb: &[u8], width: usize, height: usize, input_size: usize) -> Result<Input> {
    if width == 0 || height == 0 || rgb.len() != 3 * width * height {
        return Err(Error::Image(format!(
            "{} bytes for a {width}x{height} RGB image",
            rgb.len()
        )));
    }
    if input_size < PATCH {
        return Err(Error::Config(format!("input_size {input_size} < {PATCH}")));
    }
    let (ow, oh) = input_size_for(width, height, input_size);
    let rows = bicubic_taps(height, oh, height as f64 / oh as f64);
    let cols = bicubic_taps(width, ow, width as f64 / ow as f64);
    let mut data = vec![0.0f32; 3 * oh * ow];
    // Separable: along rows first (per input row), then columns; f32 sums in tap order.
    let mut tmp = vec![0.0f32; height * ow];
    for c in 0..3 {
        for y in 0..height {
            let line = &rgb[3 * y * width..3 * (y + 1) * width];
            for (x, taps) in cols.iter().enumerate() {
                tmp[y * ow + x] = taps.iter().fold(0.0f32, |acc, (j, w)| {
                    acc + w * (line[3 * j + c] as f32 / 255.0)
                });
            }
        }
        for (y, taps) in rows.iter().enumerate() {
            for x in 0..ow {
                let v = taps
                    .iter()
                    .fold(0.0f32, |acc, (i, w)| acc + w * tmp[i * ow + x]);
                data[(c * oh + y) * ow + x] = (v - MEAN[c]) / STD[c];
            }
        }
    }
    Ok(Input {
        width: ow,
        height: oh,
        data,
    })
}

fn conv(w: Tensor, b: Option<Tensor>, padding: usize, stride: usize) -> Conv2d {
    Conv2d::new(
        w,
        b,
        Conv2dConfig {
            padding,
            stride,
            ..Default::default()
        },
    )
}

struct Block {
    norm1: LayerNorm,
    qkv: Linear,
    proj: Linear,
    ls1: Tensor,
    norm2: LayerNorm,
    fc1: Linear,
    fc2: Linear,
    ls2: Tensor,
    heads: usize,
}

impl Block {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let hd = c / self.heads;
        let y = self.norm1.forward(x)?;
        let qkv = self
            .qkv
            .forward(&y)?
            .reshape((b, n, 3, self.heads, hd))?
            .permute((2, 0, 3, 1, 4))?;
        let q = (qkv.i(0)?.contiguous()? * (1.0 / (hd as f64).sqrt()))?;
        let k = qkv.i(1)?.contiguous()?;
        let v = qkv.i(2)?.contiguous()?;
        let att = candle_nn::ops::softmax_last_dim(&q.matmul(&k.t()?.contiguous()?)?)?;
        let y = att.matmul(&v)?.transpose(1, 2)?.reshape((b, n, c))?;
        let y = self.proj.forward(&y)?;
        let x = (x + y.broadcast_mul(&self.ls1)?)?;
        let y = self.norm2.forward(&x)?;
        let y = self.fc2.forward(&self.fc1.forward(&y)?.gelu_erf()?)?;
        Ok((x + y.broadcast_mul(&self.ls2)?)?)
    }
}

struct Rcu {
    conv1: Conv2d,
    conv2: Conv2d,
}

impl Rcu {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let y = self.conv1.forward(&x.relu()?)?;
        let y = self.conv2.forward(&y.relu()?)?;
        Ok((y + x)?)
    }
}

struct Fusion {
    rcu1: Option<Rcu>,
    rcu2: Rcu,
    out_conv: Conv2d,
}

impl Fusion {
    /// `FeatureFusionBlock(x, skip, size)`; `size: None` doubles the resolution.
    fn forward(
        &self,
        x: &Tensor,
        skip: Option<&Tensor>,
        size: Option<(usize, usize)>,
    ) -> Result<Tensor> {
        let mut y = x.clone();
        if let (Some(rcu1), Some(s)) = (&self.rcu1, skip) {
            y = (y + rcu1.forward(s)?)?;
        }
        let y = self.rcu2.forward(&y)?;
        let (oh, ow) = size.unwrap_or((2 * y.dim(2)?, 2 * y.dim(3)?));
        let y = bilinear_ac(&y, oh, ow)?;
        Ok(self.out_conv.forward(&y)?)
    }
}

/// Depth Anything V2 with its weights, ready to run on the CPU.
pub struct DepthAnythingV2 {
    cfg: Config,
    patch_embed: Conv2d,
    cls_token: Tensor,
    pos_embed: Tensor,
    blocks: Vec<Block>,
    norm: LayerNorm,
    projects: Vec<Conv2d>,
    resize0: ConvTranspose2d,
    resize1: ConvTranspose2d,
    resize3: Conv2d,
    layer_rn: Vec<Conv2d>,
    /// refinenet1..4.
    refine: Vec<Fusion>,
    output_conv1: Conv2d,
    output_conv2_0: Conv2d,
    output_conv2_2: Conv2d,
}

/// The encoder that the tensors seem to be for, for error messages.
fn encoder_hint(tensors: &HashMap<String, Tensor>) -> String {
    tensors
        .get("pretrained.cls_token")
        .and_then(|t| t.dims().last().copied())
        .and_then(Encoder::from_embed_dim)
        .map(|e| format!(" (the weights look like encoder `{}`)", e.name()))
        .unwrap_or_default()
}

impl DepthAnythingV2 {
    /// Builds the model from tensors in the original key layout (extra keys, e.g.
    /// `pretrained.mask_token`, are ignored). Tensors of any float dtype are converted to f32.
    pub fn new(cfg: &Config, tensors: &HashMap<String, Tensor>) -> Result<DepthAnythingV2> {
        cfg.check()?;
        let shapes = cfg.weight_shapes();
        // Shapes first: a file for another encoder says so rather than listing missing blocks.
        for (k, s) in &shapes {
            let Some(t) = tensors.get(k) else { continue };
            if t.dims() != s.as_slice() {
                return Err(Error::Shape {
                    key: k.clone(),
                    detail: format!(
                        "has shape {:?}, encoder `{}` needs {s:?}{}",
                        t.dims(),
                        cfg.name,
                        encoder_hint(tensors)
                    ),
                });
            }
        }
        let missing: Vec<&String> = shapes
            .keys()
            .filter(|k| !tensors.contains_key(*k))
            .collect();
        if !missing.is_empty() {
            let examples: Vec<&str> = missing.iter().take(3).map(|s| s.as_str()).collect();
            return Err(Error::MissingKeys {
                count: missing.len(),
                expected: shapes.len(),
                examples: examples.join(", "),
            });
        }
        let get = |k: &str| -> Result<Tensor> {
            let t = &tensors[k];
            Ok(t.to_dtype(DType::F32)?
                .to_device(&Device::Cpu)?
                .contiguous()?)
        };
        let conv_p = |p: &str, padding: usize, stride: usize| -> Result<Conv2d> {
            let b = if shapes.contains_key(&format!("{p}.bias")) {
                Some(get(&format!("{p}.bias"))?)
            } else {
                None
            };
            Ok(conv(get(&format!("{p}.weight"))?, b, padding, stride))
        };
        let lin = |p: &str| -> Result<Linear> {
            Ok(Linear::new(
                get(&format!("{p}.weight"))?,
                Some(get(&format!("{p}.bias"))?),
            ))
        };
        let ln = |p: &str| -> Result<LayerNorm> {
            Ok(LayerNorm::new(
                get(&format!("{p}.weight"))?,
                get(&format!("{p}.bias"))?,
                1e-6,
            ))
        };
        let blocks = (0..cfg.depth)
            .map(|b| {
                let p = format!("pretrained.blocks.{b}");
                Ok(Block {
                    norm1: ln(&format!("{p}.norm1"))?,
                    qkv: lin(&format!("{p}.attn.qkv"))?,
                    proj: lin(&format!("{p}.attn.proj"))?,
                    ls1: get(&format!("{p}.ls1.gamma"))?,
                    norm2: ln(&format!("{p}.norm2"))?,
                    fc1: lin(&format!("{p}.mlp.fc1"))?,
                    fc2: lin(&format!("{p}.mlp.fc2"))?,
                    ls2: get(&format!("{p}.ls2.gamma"))?,
                    heads: cfg.num_heads,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let rcu = |p: &str| -> Result<Rcu> {
            Ok(Rcu {
                conv1: conv_p(&format!("{p}.conv1"), 1, 1)?,
                conv2: conv_p(&format!("{p}.conv2"), 1, 1)?,
            })
        };
        let refine = (1..=4)
            .map(|r| {
                let p = format!("depth_head.scratch.refinenet{r}");
                Ok(Fusion {
                    rcu1: if r == 4 {
                        None
                    } else {
                        Some(rcu(&format!("{p}.resConfUnit1"))?)
                    },
                    rcu2: rcu(&format!("{p}.resConfUnit2"))?,
                    out_conv: conv_p(&format!("{p}.out_conv"), 0, 1)?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let convt = |p: &str, k: usize| -> Result<ConvTranspose2d> {
            Ok(ConvTranspose2d::new(
                get(&format!("{p}.weight"))?,
                Some(get(&format!("{p}.bias"))?),
                ConvTranspose2dConfig {
                    padding: 0,
                    output_padding: 0,
                    stride: k,
                    dilation: 1,
                },
            ))
        };
        Ok(DepthAnythingV2 {
            cfg: cfg.clone(),
            patch_embed: conv_p("pretrained.patch_embed.proj", 0, PATCH)?,
            cls_token: get("pretrained.cls_token")?,
            pos_embed: get("pretrained.pos_embed")?,
            blocks,
            norm: ln("pretrained.norm")?,
            projects: (0..4)
                .map(|i| conv_p(&format!("depth_head.projects.{i}"), 0, 1))
                .collect::<Result<Vec<_>>>()?,
            resize0: convt("depth_head.resize_layers.0", 4)?,
            resize1: convt("depth_head.resize_layers.1", 2)?,
            resize3: conv_p("depth_head.resize_layers.3", 1, 2)?,
            layer_rn: (1..=4)
                .map(|i| conv_p(&format!("depth_head.scratch.layer{i}_rn"), 1, 1))
                .collect::<Result<Vec<_>>>()?,
            refine,
            output_conv1: conv_p("depth_head.scratch.output_conv1", 1, 1)?,
            output_conv2_0: conv_p("depth_head.scratch.output_conv2.0", 1, 1)?,
            output_conv2_2: conv_p("depth_head.scratch.output_conv2.2", 0, 1)?,
        })
    }

    /// The architecture.
    pub fn config(&self) -> &Config {
        &self.cfg
    }

    /// DINOv2's `interpolate_pos_encoding`: the stored `pos_grid`² embeddings resampled to
    /// `ph x pw` patches by bicubic interpolation with scale factors `(p + 0.1) / pos_grid`
    /// (the original's `interpolate_offset`, no antialiasing).
    fn pos_embed_for(&self, ph: usize, pw: usize) -> Result<Tensor> {
        let m = self.cfg.pos_grid;
        if ph == m && pw == m {
            return Ok(self.pos_embed.clone());
        }
        let c = self.cfg.embed_dim;
        let cls = self.pos_embed.i((.., ..1, ..))?;
        let grid = self
            .pos_embed
            .i((.., 1.., ..))?
            .reshape((1, m, m, c))?
            .permute((0, 3, 1, 2))?
            .contiguous()?;
        let sy = (ph as f64 + 0.1) / m as f64;
        let sx = (pw as f64 + 0.1) / m as f64;
        // PyTorch maps output i to input (i + 0.5) / scale_factor - 0.5; the scale factors are
        // computed in f64 and used as given (not recomputed from the sizes).
        let rows = bicubic_matrix(m, ph, 1.0 / sy);
        let cols = bicubic_matrix(m, pw, 1.0 / sx);
        let g = resample(&grid, rows, cols, ph, pw)?;
        let g = g.permute((0, 2, 3, 1))?.reshape((1, ph * pw, c))?;
        Ok(Tensor::cat(&[&cls, &g], 1)?)
    }

    /// The forward pass on a normalised input `[1, 3, H, W]` (`H`, `W` multiples of 14):
    /// relative inverse depth `[1, H, W]`, `>= 0`.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (b, _, h, w) = x.dims4()?;
        if !h.is_multiple_of(PATCH) || !w.is_multiple_of(PATCH) || h == 0 || w == 0 {
            return Err(Error::Image(format!(
                "input {w}x{h} is not a multiple of {PATCH} on each side"
            )));
        }
        let (ph, pw) = (h / PATCH, w / PATCH);
        let c = self.cfg.embed_dim;
        let t = self
            .patch_embed
            .forward(x)?
            .flatten_from(2)?
            .transpose(1, 2)?;
        let cls = self.cls_token.broadcast_as((b, 1, c))?;
        let mut t = Tensor::cat(&[&cls, &t], 1)?;
        t = t.broadcast_add(&self.pos_embed_for(ph, pw)?)?;
        let mut feats = Vec::with_capacity(4);
        for (i, blk) in self.blocks.iter().enumerate() {
            t = blk.forward(&t)?;
            if self.cfg.layer_ids.contains(&i) {
                feats.push(self.norm.forward(&t)?);
            }
        }
        let mut out = Vec::with_capacity(4);
        for (i, f) in feats.iter().enumerate() {
            let f = f
                .i((.., 1.., ..))?
                .permute((0, 2, 1))?
                .reshape((b, c, ph, pw))?
                .contiguous()?;
            let f = self.projects[i].forward(&f)?;
            let f = match i {
                0 => self.resize0.forward(&f)?,
                1 => self.resize1.forward(&f)?,
                2 => f,
                _ => self.resize3.forward(&f)?,
            };
            out.push(self.layer_rn[i].forward(&f)?);
        }
        let size = |t: &Tensor| -> Result<(usize, usize)> { Ok((t.dim(2)?, t.dim(3)?)) };
        let p4 = self.refine[3].forward(&out[3], None, Some(size(&out[2])?))?;
        let p3 = self.refine[2].forward(&p4, Some(&out[2]), Some(size(&out[1])?))?;
        let p2 = self.refine[1].forward(&p3, Some(&out[1]), Some(size(&out[0])?))?;
        let p1 = self.refine[0].forward(&p2, Some(&out[0]), None)?;
        let y = self.output_conv1.forward(&p1)?;
        let y = bilinear_ac(&y, h, w)?;
        let y = self.output_conv2_0.forward(&y)?.relu()?;
        let y = self.output_conv2_2.forward(&y)?.relu()?;
        Ok(y.relu()?.squeeze(1)?)
    }

    /// Relative inverse depth of an 8-bit RGB image ([`preprocess`] then [`Self::forward`]), at
    /// the network's input resolution ([`input_size_for`]).
    pub fn infer(
        &self,
        rgb: &[u8],
        width: usize,
        height: usize,
        input_size: usize,
    ) -> Result<Disparity> {
        let inp = preprocess(rgb, width, height, input_size)?;
        let x = Tensor::from_vec(inp.data, (1, 3, inp.height, inp.width), &Device::Cpu)?;
        let y = self.forward(&x)?;
        let data = y.flatten_all()?.to_vec1::<f32>()?;
        Ok(Disparity {
            width: inp.width,
            height: inp.height,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn input_sizes_follow_the_lower_bound_rule() {
        // 640x480 at 518: scale 518/480, width 690.7 -> 686 (49 patches), height 518.
        assert_eq!(input_size_for(640, 480, 518), (686, 518));
        assert_eq!(input_size_for(320, 240, 518), (686, 518));
        assert_eq!(input_size_for(480, 640, 518), (518, 686));
        assert_eq!(input_size_for(518, 518, 518), (518, 518));
        // Rounding below the bound rounds up instead.
        assert_eq!(input_size_for(28, 20, 70), (98, 70));
        for (w, h) in [(1241, 376), (752, 480), (100, 99)] {
            let (ow, oh) = input_size_for(w, h, 518);
            assert!(ow % PATCH == 0 && oh % PATCH == 0 && ow.min(oh) >= 518);
        }
    }

    #[test]
    fn interpolation_weights_sum_to_one() {
        for (i, o) in [(4, 5), (4, 7), (20, 70), (37, 49), (5, 3)] {
            for m in [
                bicubic_matrix(i, o, i as f64 / o as f64),
                bilinear_ac_matrix(i, o),
            ] {
                for r in 0..o {
                    let s: f32 = m[r * i..(r + 1) * i].iter().sum();
                    assert!((s - 1.0).abs() < 1e-6, "{i}->{o} row {r}: {s}");
                }
            }
        }
        // align_corners keeps the end points.
        let m = bilinear_ac_matrix(4, 7);
        assert_eq!(m[0], 1.0);
        assert_eq!(m[6 * 4 + 3], 1.0);
    }
}
