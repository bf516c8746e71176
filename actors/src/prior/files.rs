//! `prior.files`: depth priors computed offline (Depth Anything V2, Omnidata, Metric3D, ... run in
//! Python over the video) and read from a folder, one file per frame.
//!
//! Input `requests: PriorRequest`, output `replies: PriorReply` (one per request, in order).
//! The file of a keyframe is `dir/NAME.EXT` with `NAME` from the `name` template (`{frame}` is the
//! frame index the run gives it, the 0-based index after `start`/`stride`; `{frame:06}` zero-pads
//! it) and `EXT` from `format`:
//! - `"npy"`: a float32 or float64 2D array `[height, width]` (C or Fortran order);
//! - `"png"`: a 16-bit grey PNG, value / `png_scale` (e.g. 5000 for TUM-style millimetres x 5).
//!
//! `kind` says what the values are (`metric_depth`, `relative_depth`, `relative_inverse_depth`);
//! values `<= 0` or non-finite mean unknown. The map may have any resolution covering the image
//! the tracker sees (after preprocessing; the frontend resamples it). A missing or unreadable file
//! gives a warning naming the file and an empty reply: the keyframe proceeds without a prior.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use hislam_msgs::{F32s, ImageF32, Message, MsgType, Payload, PriorKind, PriorReply};
use hislam_runtime::{Actor, ActorError, BuildCtx, Ctx, ParamError, PortSpec, parse_params};
use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{no_prior, parse_kind};

/// Params of `prior.files`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct FilesParams {
    /// The folder (relative paths: to the working directory).
    pub dir: PathBuf,
    /// `"npy"` or `"png"`.
    pub format: String,
    /// `metric_depth`, `relative_depth` or `relative_inverse_depth`.
    pub kind: String,
    /// File name without extension: `{frame}` or `{frame:0N}` (N digits, zero-padded).
    pub name: String,
    /// With `format = "png"`: stored units per unit of `kind` (depth = value / png_scale).
    pub png_scale: f64,
}

impl Default for FilesParams {
    fn default() -> Self {
        FilesParams {
            dir: PathBuf::new(),
            format: "npy".into(),
            kind: "relative_depth".into(),
            name: "{frame:06}".into(),
            png_scale: 1000.0,
        }
    }
}

/// Inputs and outputs of `prior.files`.
pub const INPUTS: &[PortSpec] = &[PortSpec::required("requests", MsgType::PriorRequest)];
pub const OUTPUTS: &[PortSpec] = &[PortSpec::required("replies", MsgType::PriorReply)];

/// The `prior.files` actor (stateless between requests).
pub struct PriorFiles {
    p: FilesParams,
    kind: PriorKind,
}

/// `template` with `{frame}` / `{frame:0N}` replaced by `frame`; `None` if it has neither.
pub fn file_name(template: &str, frame: u64) -> Option<String> {
    let start = template.find("{frame")?;
    let end = start + template[start..].find('}')?;
    let spec = &template[start + "{frame".len()..end];
    let num = match spec {
        "" => frame.to_string(),
        s => {
            let digits = s.strip_prefix(":0")?;
            let n: usize = digits.parse().ok()?;
            format!("{frame:0n$}")
        }
    };
    Some(format!(
        "{}{num}{}",
        &template[..start],
        &template[end + 1..]
    ))
}

/// Reads a float32/float64 2D `.npy` depth map.
pub fn read_npy(path: &Path) -> Result<ImageF32, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read: {e}"))?;
    let npy = npyz::NpyFile::new(&bytes[..]).map_err(|e| format!("not a .npy file: {e}"))?;
    let shape = npy.shape().to_vec();
    let order = npy.order();
    let (h, w) = match shape[..] {
        [h, w] => (h as usize, w as usize),
        [h, w, 1] | [1, h, w] => (h as usize, w as usize),
        _ => return Err(format!("shape {shape:?} is not [height, width]")),
    };
    let dtype = npy.dtype().descr();
    let vals: Vec<f32> = match dtype.trim_matches(|c| c == '\'' || c == '"') {
        "<f4" => npy.into_vec::<f32>().map_err(|e| e.to_string())?,
        "<f8" => npy
            .into_vec::<f64>()
            .map_err(|e| e.to_string())?
            .into_iter()
            .map(|v| v as f32)
            .collect(),
        d => {
            return Err(format!(
                "dtype {d} (need float32 or float64, little-endian)"
            ));
        }
    };
    if vals.len() != w * h {
        return Err(format!("{} values for shape {shape:?}", vals.len()));
    }
    let data = if order == npyz::Order::Fortran && shape.len() == 2 {
        let mut t = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                t[y * w + x] = vals[x * h + y];
            }
        }
        t
    } else {
        vals
    };
    Ok(ImageF32 {
        width: w as u32,
        height: h as u32,
        data: data.into(),
    })
}

impl PriorFiles {
    /// The factory's build function.
    pub fn build(table: &toml::Table, _b: &BuildCtx) -> Result<Box<dyn Actor>, ParamError> {
        let p: FilesParams = parse_params(table)?;
        if p.dir.as_os_str().is_empty() {
            return Err(ParamError::new(
                Some("dir"),
                "the folder of the prior files is required",
            ));
        }
        if !p.dir.is_dir() {
            return Err(ParamError::new(
                Some("dir"),
                format!("{} is not a folder", p.dir.display()),
            ));
        }
        if !["npy", "png"].contains(&p.format.as_str()) {
            return Err(ParamError::new(
                Some("format"),
                format!("unknown format `{}` (known: npy, png)", p.format),
            ));
        }
        let kind = parse_kind(&p.kind).ok_or_else(|| {
            ParamError::new(
                Some("kind"),
                format!(
                    "unknown kind `{}` (known: metric_depth, relative_depth, relative_inverse_depth)",
                    p.kind
                ),
            )
        })?;
        if file_name(&p.name, 0).is_none() {
            return Err(ParamError::new(
                Some("name"),
                "must contain `{frame}` or `{frame:0N}`",
            ));
        }
        if !(p.png_scale.is_finite() && p.png_scale > 0.0) {
            return Err(ParamError::new(Some("png_scale"), "must be > 0"));
        }
        Ok(Box::new(PriorFiles { p, kind }))
    }

    fn read(&self, path: &Path) -> Result<ImageF32, String> {
        if self.p.format == "npy" {
            read_npy(path)
        } else {
            let bytes = std::fs::read(path).map_err(|e| format!("cannot read: {e}"))?;
            crate::source::decode_depth(path, &bytes, self.p.png_scale).map_err(|e| e.to_string())
        }
    }
}

impl Actor for PriorFiles {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::PriorRequest(r) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("unexpected {} message", msg.payload.msg_type()),
            ));
        };
        let name = file_name(&self.p.name, r.frame).unwrap_or_default();
        let path = self.p.dir.join(format!("{name}.{}", self.p.format));
        let reply = match self.read(&path) {
            Ok(depth) => PriorReply {
                frame: r.frame,
                kind: self.kind,
                depth,
                normals: F32s::new(),
                confidence: F32s::new(),
            },
            Err(why) => {
                ctx.warn(format!(
                    "{}: keyframe frame {}: {}: {why}; it proceeds without a prior",
                    ctx.actor_id(),
                    r.frame,
                    path.display()
                ));
                no_prior(r.frame)
            }
        };
        ctx.emit("replies", &msg.meta, Payload::PriorReply(Arc::new(reply)))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(Vec::new())
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        hislam_runtime::restore_stateless("prior.files", state)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn file_name_templates() {
        assert_eq!(file_name("{frame:06}", 42).as_deref(), Some("000042"));
        assert_eq!(file_name("depth_{frame}", 7).as_deref(), Some("depth_7"));
        assert_eq!(file_name("f{frame:03}_d", 1234).as_deref(), Some("f1234_d"));
        assert_eq!(file_name("nothing", 1), None);
        assert_eq!(file_name("{frame:x}", 1), None);
    }
}
