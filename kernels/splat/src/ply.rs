//! PLY export/import in the INRIA 3DGS layout (binary little endian), byte encoding only: the
//! caller opens and closes files.
//!
//! Vertex properties, all `float`: `x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1
//! scale_2 rot_0 rot_1 rot_2 rot_3`, optionally followed by `uint anchor` (the anchor keyframe id;
//! viewers ignore unknown properties). `f_dc = (rgb - 0.5) / 0.28209479` (SH degree 0), `opacity` is
//! the logit, `scale_*` the natural log, `rot_*` the quaternion wxyz (as INRIA stores it), normals 0.

use std::io::Write;

use crate::error::{Result, SplatError};
use crate::types::Gaussians;

/// SH degree-0 basis constant.
pub const SH_C0: f32 = 0.282_094_8;

const FLOAT_PROPS: [&str; 17] = [
    "x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity", "scale_0", "scale_1",
    "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
];

fn io_err(e: std::io::Error) -> SplatError {
    SplatError::Ply(format!("write failed: {e}"))
}

/// Writes `g` as a binary little-endian PLY to `w`. With `with_anchor`, adds `uint anchor`.
pub fn write_ply<W: Write>(g: &Gaussians, w: &mut W, with_anchor: bool) -> Result<()> {
    let n = g.len();
    for (what, len) in [
        ("rotations", g.rotations.len()),
        ("log_scales", g.log_scales.len()),
        ("opacity_logits", g.opacity_logits.len()),
        ("colors", g.colors.len()),
    ] {
        crate::error::check_len(what, n, len)?;
    }
    if with_anchor {
        crate::error::check_len("anchors", n, g.anchors.len())?;
    }
    let mut header = format!("ply\nformat binary_little_endian 1.0\nelement vertex {n}\n");
    for p in FLOAT_PROPS {
        header.push_str(&format!("property float {p}\n"));
    }
    if with_anchor {
        header.push_str("property uint anchor\n");
    }
    header.push_str("end_header\n");
    w.write_all(header.as_bytes()).map_err(io_err)?;
    let mut rec = Vec::with_capacity(18 * 4);
    for i in 0..n {
        rec.clear();
        let c = g.colors[i];
        let vals = [
            g.means[i][0],
            g.means[i][1],
            g.means[i][2],
            0.0,
            0.0,
            0.0,
            (c[0] - 0.5) / SH_C0,
            (c[1] - 0.5) / SH_C0,
            (c[2] - 0.5) / SH_C0,
            g.opacity_logits[i],
            g.log_scales[i][0],
            g.log_scales[i][1],
            g.log_scales[i][2],
            g.rotations[i][0],
            g.rotations[i][1],
            g.rotations[i][2],
            g.rotations[i][3],
        ];
        for v in vals {
            rec.extend_from_slice(&v.to_le_bytes());
        }
        if with_anchor {
            rec.extend_from_slice(&g.anchors[i].to_le_bytes());
        }
        w.write_all(&rec).map_err(io_err)?;
    }
    Ok(())
}

/// Encodes `g` into PLY bytes (see [`write_ply`]).
pub fn encode_ply(g: &Gaussians, with_anchor: bool) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    write_ply(g, &mut out, with_anchor)?;
    Ok(out)
}

#[derive(Clone, Copy)]
enum Ty {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Ty {
    fn parse(s: &str) -> Option<Ty> {
        Some(match s {
            "char" | "int8" => Ty::I8,
            "uchar" | "uint8" => Ty::U8,
            "short" | "int16" => Ty::I16,
            "ushort" | "uint16" => Ty::U16,
            "int" | "int32" => Ty::I32,
            "uint" | "uint32" => Ty::U32,
            "float" | "float32" => Ty::F32,
            "double" | "float64" => Ty::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Ty::I8 | Ty::U8 => 1,
            Ty::I16 | Ty::U16 => 2,
            Ty::I32 | Ty::U32 | Ty::F32 => 4,
            Ty::F64 => 8,
        }
    }
    fn read(self, b: &[u8]) -> f64 {
        let a4 = |b: &[u8]| [b[0], b[1], b[2], b[3]];
        match self {
            Ty::I8 => b[0] as i8 as f64,
            Ty::U8 => b[0] as f64,
            Ty::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Ty::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Ty::I32 => i32::from_le_bytes(a4(b)) as f64,
            Ty::U32 => u32::from_le_bytes(a4(b)) as f64,
            Ty::F32 => f32::from_le_bytes(a4(b)) as f64,
            Ty::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }
}

/// Decodes a binary little-endian 3DGS PLY (any property order and numeric types; extra
/// properties ignored; `anchor` optional, default 0). Errors name the offending header line.
pub fn decode_ply(bytes: &[u8]) -> Result<Gaussians> {
    let end_tag = b"end_header\n";
    let end = bytes
        .windows(end_tag.len())
        .position(|w| w == end_tag)
        .ok_or_else(|| SplatError::Ply("no `end_header` line".into()))?;
    let header = std::str::from_utf8(&bytes[..end])
        .map_err(|_| SplatError::Ply("header is not UTF-8".into()))?;
    let body = &bytes[end + end_tag.len()..];
    let mut lines = header.lines().enumerate();
    match lines.next() {
        Some((_, l)) if l.trim() == "ply" => {}
        _ => {
            return Err(SplatError::Ply(
                "line 1: not a PLY file (missing `ply`)".into(),
            ));
        }
    }
    let mut n_vertex: Option<usize> = None;
    let mut in_vertex = false;
    let mut seen_format = false;
    let mut props: Vec<(String, Ty)> = Vec::new();
    for (ln, line) in lines {
        let t: Vec<&str> = line.split_whitespace().collect();
        let bad = |msg: &str| SplatError::Ply(format!("line {}: {msg}: `{line}`", ln + 1));
        match t.as_slice() {
            [] => {}
            ["comment", ..] | ["obj_info", ..] => {}
            ["format", f, _] => {
                if *f != "binary_little_endian" {
                    return Err(bad("only binary_little_endian is supported"));
                }
                seen_format = true;
            }
            ["element", name, count] => {
                if n_vertex.is_some() && !in_vertex {
                    return Err(bad("only one vertex element is supported"));
                }
                if *name == "vertex" {
                    n_vertex = Some(count.parse().map_err(|_| bad("bad vertex count"))?);
                    in_vertex = true;
                } else if n_vertex.is_none() {
                    return Err(bad("elements before `vertex` are not supported"));
                } else {
                    in_vertex = false;
                }
            }
            ["property", "list", ..] => {
                if in_vertex {
                    return Err(bad("list properties in vertex are not supported"));
                }
            }
            ["property", ty, name] => {
                if in_vertex {
                    let ty = Ty::parse(ty).ok_or_else(|| bad("unknown property type"))?;
                    props.push((name.to_string(), ty));
                }
            }
            _ => return Err(bad("unrecognised header line")),
        }
    }
    if !seen_format {
        return Err(SplatError::Ply("missing `format` line".into()));
    }
    let n = n_vertex.ok_or_else(|| SplatError::Ply("no `element vertex`".into()))?;
    let stride: usize = props.iter().map(|p| p.1.size()).sum();
    let need = n
        .checked_mul(stride)
        .ok_or_else(|| SplatError::Ply(format!("vertex count {n} too large")))?;
    if body.len() < need {
        return Err(SplatError::Ply(format!(
            "truncated: {n} vertices of {stride} bytes need {need} bytes, file has {}",
            body.len()
        )));
    }
    let find = |name: &str| -> Result<(usize, Ty)> {
        let mut off = 0;
        for (p, ty) in &props {
            if p == name {
                return Ok((off, *ty));
            }
            off += ty.size();
        }
        Err(SplatError::Ply(format!("missing vertex property `{name}`")))
    };
    let req =
        |names: &[&str]| -> Result<Vec<(usize, Ty)>> { names.iter().map(|n| find(n)).collect() };
    let pos = req(&["x", "y", "z"])?;
    let dc = req(&["f_dc_0", "f_dc_1", "f_dc_2"])?;
    let op = req(&["opacity"])?;
    let sc = req(&["scale_0", "scale_1", "scale_2"])?;
    let rot = req(&["rot_0", "rot_1", "rot_2", "rot_3"])?;
    let anchor = find("anchor").ok();
    let mut g = Gaussians::default();
    for i in 0..n {
        let rec = &body[i * stride..(i + 1) * stride];
        let rd = |(o, t): (usize, Ty)| t.read(&rec[o..o + t.size()]);
        g.means.push([0, 1, 2].map(|k| rd(pos[k]) as f32));
        g.colors
            .push([0, 1, 2].map(|k| rd(dc[k]) as f32 * SH_C0 + 0.5));
        g.opacity_logits.push(rd(op[0]) as f32);
        g.log_scales.push([0, 1, 2].map(|k| rd(sc[k]) as f32));
        g.rotations.push([0, 1, 2, 3].map(|k| rd(rot[k]) as f32));
        g.anchors
            .push(anchor.map_or(0, |a| rd(a).clamp(0.0, u32::MAX as f64) as u32));
    }
    Ok(g)
}
