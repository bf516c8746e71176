//! Inputs made by `hislam bench tracking --all`:
//! - variants of TUM fr1/rpy that stress what transfers to other cameras (frame rate, grey input,
//!   low light, exposure changes), as TUM-layout folders ([`make_variants`]);
//! - TUM-style copies of KITTI, Replica (and other non-TUM) folders for DSO, whose `dso.sh` reads
//!   TUM and EuRoC layouts only ([`tum_for_dso`]).
//!
//! Both are written under a cache folder, in a subfolder keyed by [`VERSION`] and a fingerprint
//! of the source, so a second bench run reuses them (and `dso.sh`, which caches its prepared
//! images by path, never sees a changed folder under an old path). The pixel work is
//! deterministic: integer luma, lookup tables computed once per frame, the `image` crate's
//! encoders.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, anyhow, bail};
use hislam_actors::source::{self, Layout, OpenOptions};
use image::codecs::jpeg::JpegEncoder;

/// Content version of everything made here: bump it when a formula or a layout changes.
pub const VERSION: u32 = 1;

/// JPEG quality of the colour variants (the quality of the source frames).
pub const JPEG_QUALITY: u8 = 95;

/// `dark`: I' = 255 * DARK_SCALE * (I / 255)^DARK_GAMMA, per channel.
pub const DARK_SCALE: f64 = 0.5;
pub const DARK_GAMMA: f64 = 2.2;

/// `exposure`: gain(t) = (1 + A sin(2 pi t / P)) times each step factor whose time has come.
pub const EXPOSURE_AMPLITUDE: f64 = 0.4;
pub const EXPOSURE_PERIOD_S: f64 = 8.0;
/// (time since the first frame in seconds, factor): x0.6 at 8 s, then x1.5 at 16 s.
pub const EXPOSURE_STEPS: [(f64, f64); 2] = [(8.0, 0.6), (16.0, 1.5)];

/// Image sides of the TUM-style copies for DSO are multiples of this (DSO builds its pyramid by
/// halving while both sides are even: 1226x370 would give 2 levels, 1216x368 gives 5).
pub const DSO_SIDE_MULTIPLE: u32 = 16;

/// A made variant of a TUM-layout sequence.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// Every third frame (10 Hz from 30 Hz); the images are symlinks to the source's.
    Hz10,
    /// Luma `Y = (299 R + 587 G + 114 B + 500) / 1000` (integer BT.601), grey PNG.
    Grey,
    /// Darker with a gamma: `I' = 255 * 0.5 * (I / 255)^2.2` per channel, JPEG q95.
    Dark,
    /// Simulated auto-exposure change: `I' = clamp(I * gain(t), 0, 255)`, JPEG q95.
    Exposure,
    /// A **constructed** loop: the even frames played forward, then the odd frames played
    /// backward (no frame appears twice), restamped at the even frames' 15 Hz spacing, with the
    /// ground truth re-indexed to the new stamps; images symlinked. The camera returns to its
    /// start, so loop closure has something to close (issue 14).
    Loop,
}

/// The variants in the order the bench runs them.
pub const VARIANTS: [Variant; 5] = [
    Variant::Hz10,
    Variant::Grey,
    Variant::Dark,
    Variant::Exposure,
    Variant::Loop,
];

impl Variant {
    pub fn suffix(self) -> &'static str {
        match self {
            Variant::Hz10 => "10hz",
            Variant::Grey => "grey",
            Variant::Dark => "dark",
            Variant::Exposure => "exposure",
            Variant::Loop => "loop",
        }
    }

    /// The variant's sequence name, e.g. `tum_fr1_rpy_grey`.
    pub fn name(self, base: &str) -> String {
        format!("{base}_{}", self.suffix())
    }

    /// What was done to the frames (written into the variant's `rgb.txt` header).
    pub fn describe(self) -> String {
        match self {
            Variant::Hz10 => "every third frame (frames 0, 3, 6, ...; 10 Hz from 30 Hz), images symlinked".into(),
            Variant::Grey => "grey: Y = (299 R + 587 G + 114 B + 500) / 1000 (integer BT.601 luma), 8-bit grey PNG".into(),
            Variant::Dark => format!(
                "dark: I' = round(255 * {DARK_SCALE} * (I / 255)^{DARK_GAMMA}) per channel, JPEG q{JPEG_QUALITY}"
            ),
            Variant::Exposure => format!(
                "exposure: I' = clamp(round(I * gain(t)), 0, 255) per channel, gain(t) = (1 + {EXPOSURE_AMPLITUDE} sin(2 pi t / {EXPOSURE_PERIOD_S} s)) x m(t), m = 1, then x {} from t = {} s, then x {} more from t = {} s (t: seconds since the first frame), JPEG q{JPEG_QUALITY}",
                EXPOSURE_STEPS[0].1, EXPOSURE_STEPS[0].0, EXPOSURE_STEPS[1].1, EXPOSURE_STEPS[1].0
            ),
            Variant::Loop => "constructed loop: frames 0, 2, 4, ... forward, then the odd frames backward (..., 5, 3, 1); no frame twice; restamped every 1/15 s from the first stamp; groundtruth.txt re-indexed (the pose nearest each original stamp, at the new stamp); images symlinked".into(),
        }
    }
}

/// The `exposure` variant's gain at `t` seconds after the first frame.
pub fn exposure_gain(t: f64) -> f64 {
    let mut g =
        1.0 + EXPOSURE_AMPLITUDE * (2.0 * std::f64::consts::PI * t / EXPOSURE_PERIOD_S).sin();
    for (at, f) in EXPOSURE_STEPS {
        if t >= at {
            g *= f;
        }
    }
    g
}

/// Lookup table of `v -> clamp(round(v * gain), 0, 255)`.
pub fn gain_lut(gain: f64) -> [u8; 256] {
    let mut lut = [0u8; 256];
    for (v, o) in lut.iter_mut().enumerate() {
        *o = (v as f64 * gain).round().clamp(0.0, 255.0) as u8;
    }
    lut
}

/// Lookup table of the `dark` variant.
pub fn dark_lut() -> [u8; 256] {
    let mut lut = [0u8; 256];
    for (v, o) in lut.iter_mut().enumerate() {
        let x = 255.0 * DARK_SCALE * (v as f64 / 255.0).powf(DARK_GAMMA);
        *o = x.round().clamp(0.0, 255.0) as u8;
    }
    lut
}

/// Integer BT.601 luma.
pub fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((299 * r as u32 + 587 * g as u32 + 114 * b as u32 + 500) / 1000) as u8
}

/// A made folder: where it is and whether an earlier run had made it already.
#[derive(Clone, Debug)]
pub struct Made {
    pub name: String,
    pub path: PathBuf,
    pub reused: bool,
    /// One line on what was made (crop, formula).
    pub note: String,
}

/// 64-bit FNV-1a, for cache keys.
fn fnv64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// Adds a file's contents (or its absence) to a fingerprint.
fn add_file(key: &mut Vec<u8>, p: &Path) {
    key.extend_from_slice(p.display().to_string().as_bytes());
    match std::fs::read(p) {
        Ok(b) => key.extend_from_slice(&b),
        Err(_) => key.extend_from_slice(b"<missing>"),
    }
}

/// Builds `cache/key/name` with `build` (into a temporary sibling, renamed when complete) unless
/// a complete one is there.
fn cached(
    cache: &Path,
    key: &str,
    name: &str,
    build: impl FnOnce(&Path) -> anyhow::Result<String>,
) -> anyhow::Result<Made> {
    let parent = cache.join(key);
    let dir = parent.join(name);
    let done = dir.join(".done");
    if let Ok(note) = std::fs::read_to_string(&done) {
        return Ok(Made {
            name: name.to_string(),
            path: dir,
            reused: true,
            note: note.trim().to_string(),
        });
    }
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("{}: cannot create", tmp.display()))?;
    let note = match build(&tmp) {
        Ok(n) => n,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&tmp);
            return Err(e);
        }
    };
    std::fs::write(tmp.join(".done"), format!("{note}\n"))
        .with_context(|| format!("{}: cannot write .done", tmp.display()))?;
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::rename(&tmp, &dir)
        .with_context(|| format!("cannot rename {} to {}", tmp.display(), dir.display()))?;
    Ok(Made {
        name: name.to_string(),
        path: dir,
        reused: false,
        note,
    })
}

/// Runs `f` on every item, the items split into one contiguous chunk per core.
fn par_each<T: Sync>(
    items: &[T],
    f: impl Fn(&T) -> anyhow::Result<()> + Sync,
) -> anyhow::Result<()> {
    if items.is_empty() {
        return Ok(());
    }
    let n = std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(items.len());
    let chunk = items.len().div_ceil(n);
    std::thread::scope(|s| {
        let f = &f;
        let handles: Vec<_> = items
            .chunks(chunk)
            .map(|c| s.spawn(move || c.iter().try_for_each(f)))
            .collect();
        for h in handles {
            h.join()
                .map_err(|_| anyhow!("an image worker thread panicked"))??;
        }
        Ok(())
    })
}

fn save_jpeg(img: &image::RgbImage, p: &Path) -> anyhow::Result<()> {
    let f = std::fs::File::create(p).with_context(|| format!("{}: cannot create", p.display()))?;
    let mut w = std::io::BufWriter::new(f);
    JpegEncoder::new_with_quality(&mut w, JPEG_QUALITY)
        .encode_image(img)
        .with_context(|| format!("{}: cannot encode", p.display()))?;
    std::io::Write::flush(&mut w).with_context(|| format!("{}: cannot write", p.display()))?;
    Ok(())
}

fn open_image(p: &Path) -> anyhow::Result<image::DynamicImage> {
    image::open(p).with_context(|| format!("{}: cannot decode", p.display()))
}

/// `rgb.txt` of a TUM-layout folder: (time stamp as written, relative image path) per frame.
fn read_rgb_txt(dir: &Path) -> anyhow::Result<Vec<(String, String)>> {
    let p = dir.join("rgb.txt");
    let text =
        std::fs::read_to_string(&p).with_context(|| format!("{}: cannot read", p.display()))?;
    let mut v = Vec::new();
    for (n, l) in text.lines().enumerate() {
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let mut t = l.split_whitespace();
        match (t.next(), t.next()) {
            (Some(ts), Some(path)) => v.push((ts.to_string(), path.to_string())),
            _ => bail!("{}:{}: expected `timestamp filename`", p.display(), n + 1),
        }
    }
    if v.is_empty() {
        bail!("{}: lists no frames", p.display());
    }
    Ok(v)
}

/// One frame of a variant to write.
struct Job {
    src: PathBuf,
    dst: PathBuf,
    /// Seconds since the sequence's first frame.
    t: f64,
}

/// Writes `variant` of the TUM-layout sequence `src` into `out` (which exists and is empty):
/// `rgb.txt` (filtered for 10 Hz; a header says what was done), `rgb/` images, `calib.txt` and
/// `groundtruth.txt` copied. Returns the note for the cache.
fn write_variant(src: &Path, v: Variant, out: &Path) -> anyhow::Result<String> {
    if v == Variant::Loop {
        return write_loop(src, out);
    }
    let frames = read_rgb_txt(src)?;
    let stamp = |s: &str, i: usize| {
        s.parse::<f64>()
            .map_err(|_| anyhow!("{}: frame {i}: bad time stamp `{s}`", src.display()))
    };
    let t0 = stamp(&frames[0].0, 0)?;
    std::fs::create_dir_all(out.join("rgb"))?;
    for f in ["calib.txt", "groundtruth.txt"] {
        let p = src.join(f);
        if p.is_file() {
            std::fs::copy(&p, out.join(f))
                .with_context(|| format!("{}: cannot copy", p.display()))?;
        } else if f == "calib.txt" {
            bail!("{}: not found", p.display());
        }
    }
    let mut list = format!(
        "# made by `hislam bench tracking` from {} (content version {VERSION})\n# {}\n# timestamp filename\n",
        src.display(),
        v.describe()
    );
    let mut jobs = Vec::new();
    for (i, (ts, rel)) in frames.iter().enumerate() {
        if v == Variant::Hz10 && i % 3 != 0 {
            continue;
        }
        let srcp = src.join(rel);
        let stem = Path::new(rel)
            .file_stem()
            .and_then(|s| s.to_str())
            .ok_or_else(|| anyhow!("{}: frame {i}: no file name in `{rel}`", src.display()))?;
        let ext = match v {
            Variant::Hz10 | Variant::Loop => Path::new(rel)
                .extension()
                .and_then(|e| e.to_str())
                .unwrap_or("png"),
            Variant::Grey => "png",
            Variant::Dark | Variant::Exposure => "jpg",
        };
        let dst_rel = format!("rgb/{stem}.{ext}");
        writeln!(list, "{ts} {dst_rel}")?;
        jobs.push(Job {
            src: srcp,
            dst: out.join(&dst_rel),
            t: stamp(ts, i)? - t0,
        });
    }
    std::fs::write(out.join("rgb.txt"), &list)?;
    let dark = dark_lut();
    par_each(&jobs, |j| match v {
        Variant::Hz10 | Variant::Loop => {
            let target = j
                .src
                .canonicalize()
                .with_context(|| format!("{}: not found", j.src.display()))?;
            std::os::unix::fs::symlink(&target, &j.dst)
                .with_context(|| format!("{}: cannot link", j.dst.display()))
        }
        Variant::Grey => {
            let rgb = open_image(&j.src)?.into_rgb8();
            let (w, h) = rgb.dimensions();
            let px: Vec<u8> = rgb.pixels().map(|p| luma(p[0], p[1], p[2])).collect();
            let grey = image::GrayImage::from_raw(w, h, px)
                .ok_or_else(|| anyhow!("{}: bad image size", j.src.display()))?;
            grey.save_with_format(&j.dst, image::ImageFormat::Png)
                .with_context(|| format!("{}: cannot write", j.dst.display()))
        }
        Variant::Dark | Variant::Exposure => {
            let mut rgb = open_image(&j.src)?.into_rgb8();
            let lut = if v == Variant::Dark {
                dark
            } else {
                gain_lut(exposure_gain(j.t))
            };
            for b in rgb.iter_mut() {
                *b = lut[*b as usize];
            }
            save_jpeg(&rgb, &j.dst)
        }
    })?;
    Ok(format!("{} frames; {}", jobs.len(), v.describe()))
}

/// The order of the constructed loop: even indices forward, then odd indices backward.
pub fn loop_order(n: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..n).step_by(2).collect();
    let mut odd: Vec<usize> = (1..n).step_by(2).collect();
    odd.reverse();
    v.extend(odd);
    v
}

/// Writes the constructed loop of `src` into `out` ([`Variant::Loop`]).
fn write_loop(src: &Path, out: &Path) -> anyhow::Result<String> {
    let frames = read_rgb_txt(src)?;
    let stamp = |s: &str, i: usize| {
        s.parse::<f64>()
            .map_err(|_| anyhow!("{}: frame {i}: bad time stamp `{s}`", src.display()))
    };
    let t0 = stamp(&frames[0].0, 0)?;
    let calib = src.join("calib.txt");
    std::fs::copy(&calib, out.join("calib.txt"))
        .with_context(|| format!("{}: cannot copy", calib.display()))?;
    // Ground truth: (stamp, rest of the line), sorted by stamp.
    let gt_path = src.join("groundtruth.txt");
    let gt_text = std::fs::read_to_string(&gt_path)
        .with_context(|| format!("{}: cannot read", gt_path.display()))?;
    let mut gt: Vec<(f64, String)> = Vec::new();
    for l in gt_text.lines() {
        let l = l.trim();
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let (ts, rest) = l.split_once(char::is_whitespace).unwrap_or((l, ""));
        if let Ok(t) = ts.parse::<f64>() {
            gt.push((t, rest.trim().to_string()));
        }
    }
    if gt.is_empty() {
        bail!("{}: no poses", gt_path.display());
    }
    gt.sort_by(|a, b| a.0.total_cmp(&b.0));
    std::fs::create_dir_all(out.join("rgb"))?;
    let v = Variant::Loop;
    let mut list = format!(
        "# made by `hislam bench tracking` from {} (content version {VERSION})\n# {}\n# timestamp filename\n",
        src.display(),
        v.describe()
    );
    let mut gt_out = format!(
        "# constructed loop from {} (see rgb.txt); timestamp tx ty tz qx qy qz qw\n",
        src.display()
    );
    let mut jobs = Vec::new();
    for (k, &i) in loop_order(frames.len()).iter().enumerate() {
        let (ts, rel) = &frames[i];
        let t = stamp(ts, i)?;
        let new_t = t0 + k as f64 * (2.0 / 30.0);
        let name = Path::new(rel)
            .file_name()
            .and_then(|s| s.to_str())
            .ok_or_else(|| anyhow!("{}: frame {i}: no file name in `{rel}`", src.display()))?;
        let dst_rel = format!("rgb/{k:05}_{name}");
        writeln!(list, "{new_t:.6} {dst_rel}")?;
        let g = gt.partition_point(|g| g.0 < t);
        let near = [g.saturating_sub(1), g.min(gt.len() - 1)]
            .into_iter()
            .min_by(|&a, &b| (gt[a].0 - t).abs().total_cmp(&(gt[b].0 - t).abs()))
            .unwrap_or(0);
        if (gt[near].0 - t).abs() < 0.02 {
            writeln!(gt_out, "{new_t:.6} {}", gt[near].1)?;
        }
        jobs.push(Job {
            src: src.join(rel),
            dst: out.join(&dst_rel),
            t: new_t - t0,
        });
    }
    std::fs::write(out.join("rgb.txt"), &list)?;
    std::fs::write(out.join("groundtruth.txt"), &gt_out)?;
    par_each(&jobs, |j| {
        let target = j
            .src
            .canonicalize()
            .with_context(|| format!("{}: not found", j.src.display()))?;
        std::os::unix::fs::symlink(&target, &j.dst)
            .with_context(|| format!("{}: cannot link", j.dst.display()))
    })?;
    Ok(format!("{} frames; {}", jobs.len(), v.describe()))
}

/// Makes (or finds in `cache`) the variants of the TUM-layout sequence `src` named
/// `{base}_{suffix}`, for the wanted ones only.
pub fn make_variants(
    src: &Path,
    base: &str,
    wanted: &[Variant],
    cache: &Path,
) -> anyhow::Result<Vec<Made>> {
    let canon = src
        .canonicalize()
        .with_context(|| format!("{}: not found", src.display()))?;
    let mut key = format!("variants v{VERSION} ").into_bytes();
    for f in ["rgb.txt", "calib.txt", "groundtruth.txt"] {
        add_file(&mut key, &canon.join(f));
    }
    let key = format!("{base}-{:016x}", fnv64(&key));
    wanted
        .iter()
        .map(|&v| {
            cached(cache, &key, &v.name(base), |out| {
                write_variant(&canon, v, out)
            })
        })
        .collect()
}

/// How a folder was turned into a TUM-style one for DSO.
#[derive(Clone, Debug, PartialEq)]
pub struct Crop {
    /// Source image size.
    pub from: (u32, u32),
    /// Top-left corner of the kept window and its size.
    pub x0: u32,
    pub y0: u32,
    pub size: (u32, u32),
}

/// The centred window whose sides are the largest multiples of [`DSO_SIDE_MULTIPLE`].
pub fn centre_crop(w: u32, h: u32) -> Crop {
    let m = DSO_SIDE_MULTIPLE;
    let (cw, ch) = (w - w % m, h - h % m);
    Crop {
        from: (w, h),
        x0: (w - cw) / 2,
        y0: (h - ch) / 2,
        size: (cw, ch),
    }
}

fn stamp_text(ns: i64) -> String {
    if ns >= 0 {
        format!("{}.{:09}", ns / 1_000_000_000, ns % 1_000_000_000)
    } else {
        format!("{:.9}", ns as f64 * 1e-9)
    }
}

/// Writes the TUM-style copy of `ds` into `out`; returns the note.
fn write_tum_copy(ds: &source::Dataset, out: &Path) -> anyhow::Result<String> {
    let crop = centre_crop(ds.width, ds.height);
    if crop.size.0 == 0 || crop.size.1 == 0 {
        bail!(
            "{}: images of {}x{} are too small for DSO",
            ds.root.display(),
            ds.width,
            ds.height
        );
    }
    let c = &ds.calib;
    let mut d = c.distortion.clone();
    d.resize(d.len().max(5), 0.0);
    let calib = format!(
        "{} {} {} {} {}\n",
        c.fx,
        c.fy,
        c.cx - crop.x0 as f64,
        c.cy - crop.y0 as f64,
        d.iter()
            .map(|k| k.to_string())
            .collect::<Vec<_>>()
            .join(" ")
    );
    let note = format!(
        "TUM-style copy of the {} folder {} for dso.sh: {} frames, images centre-cropped {}x{} -> {}x{} (window at x {} y {}), cx cy shifted by -{} -{}, grey PNG",
        ds.layout.name(),
        ds.root.display(),
        ds.frames.len(),
        crop.from.0,
        crop.from.1,
        crop.size.0,
        crop.size.1,
        crop.x0,
        crop.y0,
        crop.x0,
        crop.y0
    );
    std::fs::write(out.join("calib.txt"), calib)?;
    std::fs::create_dir_all(out.join("rgb"))?;
    let mut rgb = format!("# {note}\n# timestamp filename\n");
    let mut gt = String::from("# timestamp tx ty tz qx qy qz qw (camera-to-world)\n");
    let mut jobs = Vec::new();
    for (i, f) in ds.frames.iter().enumerate() {
        let s = stamp_text(f.stamp_ns);
        let rel = format!("rgb/{i:06}.png");
        writeln!(rgb, "{s} {rel}")?;
        if let Some(p) = &f.gt {
            writeln!(
                gt,
                "{s} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}",
                p.t[0], p.t[1], p.t[2], p.q[0], p.q[1], p.q[2], p.q[3]
            )?;
        }
        jobs.push((ds.root.join(&f.image), out.join(rel)));
    }
    std::fs::write(out.join("rgb.txt"), rgb)?;
    std::fs::write(out.join("groundtruth.txt"), gt)?;
    par_each(&jobs, |(src, dst)| {
        let img = open_image(src)?;
        if (img.width(), img.height()) != crop.from {
            bail!(
                "{}: {}x{}, the first frame is {}x{}",
                src.display(),
                img.width(),
                img.height(),
                crop.from.0,
                crop.from.1
            );
        }
        img.crop_imm(crop.x0, crop.y0, crop.size.0, crop.size.1)
            .into_luma8()
            .save_with_format(dst, image::ImageFormat::Png)
            .with_context(|| format!("{}: cannot write", dst.display()))
    })?;
    Ok(note)
}

/// A TUM-style copy of the dataset folder `src` (KITTI, Replica, ...: any layout the source
/// actor reads) for `dso.sh`: `rgb.txt` (the source actor's time stamps), `groundtruth.txt` (its
/// ground-truth poses, camera-to-world), `calib.txt` (`fx fy cx cy k1 k2 p1 p2 k3`, cx cy shifted
/// for the crop) and grey PNGs cropped to the centred window with sides divisible by 16.
pub fn tum_for_dso(src: &Path, name: &str, cache: &Path) -> anyhow::Result<Made> {
    let canon = src
        .canonicalize()
        .with_context(|| format!("{}: not found", src.display()))?;
    let ds = source::open(&canon, &OpenOptions::default())
        .map_err(|e| anyhow!("{}: {e}", src.display()))?;
    if matches!(ds.layout, Layout::Tum | Layout::Euroc) {
        bail!(
            "{}: a {} folder, which dso.sh reads itself",
            src.display(),
            ds.layout.name()
        );
    }
    if ds.frames.iter().all(|f| f.gt.is_none()) {
        bail!("{}: no ground truth to evaluate DSO against", src.display());
    }
    // The fingerprint: the indexed dataset (paths, stamps, poses, calibration) and image sizes.
    let mut key = format!("tum-for-dso v{VERSION} {ds:?}").into_bytes();
    for f in &ds.frames {
        let len = std::fs::metadata(canon.join(&f.image)).map_or(0, |m| m.len());
        key.extend_from_slice(&len.to_le_bytes());
    }
    let key = format!("dso-{name}-{:016x}", fnv64(&key));
    cached(cache, &key, name, |out| write_tum_copy(&ds, out))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loop_order_visits_every_frame_once() {
        assert_eq!(loop_order(7), vec![0, 2, 4, 6, 5, 3, 1]);
        assert_eq!(loop_order(6), vec![0, 2, 4, 5, 3, 1]);
    }

    #[test]
    fn formulas() {
        assert_eq!(luma(255, 255, 255), 255);
        assert_eq!(luma(0, 0, 0), 0);
        assert_eq!(luma(255, 0, 0), 76);
        let d = dark_lut();
        assert_eq!((d[0], d[255]), (0, 128));
        assert_eq!(d[128], 28); // 127.5 * (128/255)^2.2 = 27.9
        assert!((exposure_gain(0.0) - 1.0).abs() < 1e-12);
        assert!((exposure_gain(2.0) - 1.4).abs() < 1e-12);
        assert!((exposure_gain(8.0) - 0.6).abs() < 1e-9);
        assert!((exposure_gain(18.0) - 1.4 * 0.9).abs() < 1e-9);
        assert_eq!(gain_lut(1.4)[200], 255);
        assert_eq!(gain_lut(0.6)[100], 60);
        let c = centre_crop(1226, 370);
        assert_eq!((c.x0, c.y0, c.size), (5, 1, (1216, 368)));
        let c = centre_crop(1200, 680);
        assert_eq!((c.x0, c.y0, c.size), (0, 4, (1200, 672)));
        assert_eq!(stamp_text(1_500_000_000), "1.500000000");
    }
}
