//! `decode`: turns source frames as stored (JPEG/PNG bytes) into RGB images.
//!
//! Input `frames: EncodedFrame`, output `frames: Frame` (8-bit RGB; grey or 16-bit images are
//! converted). The camera is passed through. Every frame of a run must have the size of the first
//! one and of its camera; a corrupt image or a size change is an error naming the file.
//! No params.

use std::path::Path;
use std::sync::Arc;

use hislam_msgs::{Blob, Frame, ImageRgb8, Message, MsgType, Payload};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use image::ImageDecoder;
use serde::{Deserialize, Serialize};

/// Parameters of `decode` (none).
#[derive(Clone, Debug, Default, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct DecodeParams {}

const INPUTS: &[PortSpec] = &[PortSpec::required("frames", MsgType::EncodedFrame)];
const OUTPUTS: &[PortSpec] = &[PortSpec::required("frames", MsgType::Frame)];

/// The `decode` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "decode",
    doc: "Decodes JPEG/PNG frames to 8-bit RGB; all frames must have the first frame's size",
    inputs: INPUTS,
    outputs: OUTPUTS,
    params_schema: || schemars::schema_for!(DecodeParams),
    build: |table, ctx| Ok(Box::new(Decode::from_params(table, ctx)?)),
};

/// The `decode` actor.
#[derive(Debug, Default, Serialize, Deserialize)]
pub struct Decode {
    /// Size and origin of the first frame.
    first: Option<(u32, u32, String)>,
}

impl Decode {
    pub fn from_params(table: &toml::Table, _ctx: &BuildCtx) -> Result<Decode, ParamError> {
        let _: DecodeParams = parse_params(table)?;
        Ok(Decode::default())
    }
}

/// Largest decoded image accepted (bytes of RGB8; 512 MiB, the `image` crate's default
/// allocation limit): about 13000x13000 pixels.
pub const MAX_DECODED_BYTES: u64 = 512 << 20;

/// Decodes one encoded image to RGB8; errors name `origin`.
pub fn decode_rgb8(format: &str, data: &[u8], origin: &str) -> Result<ImageRgb8, ActorError> {
    let path = Path::new(origin);
    let fmt = match format {
        "jpeg" => image::ImageFormat::Jpeg,
        "png" => image::ImageFormat::Png,
        other => {
            return Err(ActorError::data(
                path,
                None,
                format!("unsupported image format `{other}` (expected jpeg or png)"),
            ));
        }
    };
    let bad = |e: image::ImageError| {
        ActorError::data(path, None, format!("cannot decode {format} image: {e}"))
    };
    let decoder = image::ImageReader::with_format(std::io::Cursor::new(data), fmt)
        .into_decoder()
        .map_err(bad)?;
    let (width, height) = decoder.dimensions();
    // A damaged header can declare any size up to 65535x65535 (JPEG) or more (PNG); refuse it
    // before allocating (the allocation alone could abort the process).
    let declared = u64::from(width) * u64::from(height) * 3;
    if declared > MAX_DECODED_BYTES {
        return Err(ActorError::data(
            path,
            None,
            format!(
                "cannot decode {format} image: its header declares {width}x{height} pixels \
                 ({declared} bytes of RGB, more than the {MAX_DECODED_BYTES} accepted): corrupt?"
            ),
        ));
    }
    if decoder.color_type() == image::ColorType::Rgb8
        && let Ok(len) = usize::try_from(decoder.total_bytes())
    {
        // Decode straight into the buffer the frame keeps (a shared-memory arena slot when
        // actors run in other processes, so the pixels then cross without a copy).
        let data = Blob::try_build(len, |buf| decoder.read_image(buf)).map_err(bad)?;
        return Ok(ImageRgb8 {
            width,
            height,
            data,
        });
    }
    let rgb = image::DynamicImage::from_decoder(decoder)
        .map_err(bad)?
        .into_rgb8();
    let (width, height) = rgb.dimensions();
    Ok(ImageRgb8 {
        width,
        height,
        data: rgb.into_raw().into(),
    })
}

impl Actor for Decode {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let Payload::EncodedFrame(ef) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("expected EncodedFrame, got {}", msg.payload.msg_type()),
            ));
        };
        let image = decode_rgb8(&ef.format, &ef.data, &ef.origin)?;
        let path = Path::new(&ef.origin);
        match &self.first {
            None => self.first = Some((image.width, image.height, ef.origin.clone())),
            Some((w, h, origin)) => {
                if (image.width, image.height) != (*w, *h) {
                    return Err(ActorError::data(
                        path,
                        None,
                        format!(
                            "image is {}x{} but the first frame ({origin}) is {w}x{h}",
                            image.width, image.height
                        ),
                    ));
                }
            }
        }
        if (image.width, image.height) != (ef.camera.width, ef.camera.height) {
            return Err(ActorError::data(
                path,
                None,
                format!(
                    "image is {}x{} but its camera is {}x{}",
                    image.width, image.height, ef.camera.width, ef.camera.height
                ),
            ));
        }
        let frame = Frame {
            image,
            camera: ef.camera.clone(),
        };
        ctx.emit("frames", &msg.meta, Payload::Frame(Arc::new(frame)))
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        serde_json::to_vec(self).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        *self = serde_json::from_slice(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use hislam_msgs::{Camera, EncodedFrame, Payload};
    use hislam_runtime::{BuildCtx, Emitted};

    use super::FACTORY;
    use crate::testutil::{Harness, build, data_dir};

    fn decoder() -> Harness {
        Harness::new(FACTORY, build(&FACTORY, "", &BuildCtx::default()).unwrap())
    }

    fn cam(w: u32, h: u32) -> Camera {
        Camera {
            width: w,
            height: h,
            fx: 10.0,
            fy: 10.0,
            cx: 1.0,
            cy: 1.0,
            distortion: vec![],
        }
    }

    fn encoded(format: &str, data: Vec<u8>, w: u32, h: u32, origin: &str, frame: u64) -> Emitted {
        Emitted {
            port: 0,
            frame,
            stamp_ns: frame as i64 * 10,
            payload: Payload::EncodedFrame(Arc::new(EncodedFrame {
                format: format.into(),
                data: data.into(),
                camera: cam(w, h),
                origin: origin.into(),
            })),
        }
    }

    fn png_rgb(w: u32, h: u32, seed: u8) -> (Vec<u8>, Vec<u8>) {
        let raw: Vec<u8> = (0..w * h * 3)
            .map(|i| (i as u8).wrapping_mul(31).wrapping_add(seed))
            .collect();
        let img = image::RgbImage::from_raw(w, h, raw.clone()).unwrap();
        let mut bytes = Vec::new();
        img.write_to(
            &mut std::io::Cursor::new(&mut bytes),
            image::ImageFormat::Png,
        )
        .unwrap();
        (bytes, raw)
    }

    #[test]
    fn png_is_lossless_and_meta_kept() {
        let (bytes, raw) = png_rgb(5, 4, 3);
        let mut d = decoder();
        let out = d
            .step("frames", &encoded("png", bytes, 5, 4, "a.png", 7))
            .unwrap();
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].frame, out[0].stamp_ns), (7, 70));
        let Payload::Frame(f) = &out[0].payload else {
            panic!()
        };
        assert_eq!((f.image.width, f.image.height), (5, 4));
        assert_eq!(f.image.data, raw);
        assert_eq!(f.camera, cam(5, 4));
    }

    #[test]
    fn real_jpeg_decodes() {
        let root = data_dir("tum_fr1_rpy");
        let name = "rgb/1305031229.528748.jpg";
        let bytes = std::fs::read(root.join(name)).unwrap();
        let mut d = decoder();
        let out = d
            .step("frames", &encoded("jpeg", bytes, 640, 480, name, 0))
            .unwrap();
        let Payload::Frame(f) = &out[0].payload else {
            panic!()
        };
        assert_eq!(f.image.data.len(), 640 * 480 * 3);
        let mean =
            f.image.data.iter().map(|&v| f64::from(v)).sum::<f64>() / f.image.data.len() as f64;
        assert!((20.0..235.0).contains(&mean), "mean {mean}");
    }

    #[test]
    fn bad_corrupt_jpeg() {
        let root = data_dir("tum_fr1_rpy");
        let name = "rgb/1305031229.528748.jpg";
        let mut bytes = std::fs::read(root.join(name)).unwrap();
        // Destroy the start-of-image marker and the headers.
        for b in bytes.iter_mut().take(200) {
            *b = 0x5a;
        }
        let e = decoder()
            .step("frames", &encoded("jpeg", bytes, 640, 480, name, 0))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with(&format!("{name}: cannot decode jpeg image: ")),
            "{e}"
        );
    }

    /// A JPEG whose frame header declares 60000x60000 pixels (10.8 GB of RGB): an error naming
    /// the file, never an allocation of the declared size (which would abort the process).
    #[test]
    fn bad_huge_declared_size() {
        let root = data_dir("tum_fr1_rpy");
        let name = "rgb/1305031229.528748.jpg";
        let mut bytes = std::fs::read(root.join(name)).unwrap();
        let sof = bytes
            .windows(2)
            .position(|m| m == [0xff, 0xc0] || m == [0xff, 0xc2])
            .expect("a start-of-frame marker");
        // Marker, length (2), precision (1), height (2), width (2).
        bytes[sof + 5..sof + 9].copy_from_slice(&[0xea, 0x60, 0xea, 0x60]);
        let e = decoder()
            .step("frames", &encoded("jpeg", bytes, 640, 480, name, 0))
            .unwrap_err()
            .to_string();
        assert!(e.starts_with(&format!("{name}: ")), "{e}");
        assert!(e.contains("60000x60000"), "{e}");
    }

    #[test]
    fn bad_truncated_png() {
        let (bytes, _) = png_rgb(16, 16, 1);
        let cut = bytes[..bytes.len() / 2].to_vec();
        let e = decoder()
            .step("frames", &encoded("png", cut, 16, 16, "images/0001.png", 0))
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("images/0001.png: cannot decode png image: "),
            "{e}"
        );
    }

    #[test]
    fn bad_frames_of_different_sizes() {
        let mut d = decoder();
        let (a, _) = png_rgb(4, 3, 0);
        let (b, _) = png_rgb(5, 3, 0);
        d.step("frames", &encoded("png", a, 4, 3, "a.png", 0))
            .unwrap();
        let e = d
            .step("frames", &encoded("png", b.clone(), 4, 3, "b.png", 1))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "b.png: image is 5x3 but the first frame (a.png) is 4x3");
        // A fresh decoder refuses an image that disagrees with its own camera.
        let e = decoder()
            .step("frames", &encoded("png", b, 4, 3, "b.png", 0))
            .unwrap_err()
            .to_string();
        assert_eq!(e, "b.png: image is 5x3 but its camera is 4x3");
        let e = decoder()
            .step("frames", &encoded("gif", vec![1, 2], 4, 3, "c.gif", 0))
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "c.gif: unsupported image format `gif` (expected jpeg or png)"
        );
    }

    #[test]
    fn snapshot_keeps_first_size() {
        let mut d = decoder();
        let (a, _) = png_rgb(4, 3, 0);
        let (b, _) = png_rgb(5, 3, 0);
        d.step("frames", &encoded("png", a, 4, 3, "a.png", 0))
            .unwrap();
        let snap = d.actor.snapshot().unwrap();
        let mut d2 = decoder();
        d2.actor.restore(&snap).unwrap();
        assert!(
            d2.step("frames", &encoded("png", b, 5, 3, "b.png", 1))
                .is_err()
        );
    }
}

#[cfg(test)]
mod simd_tests {
    use zune_core::bytestream::ZCursor;
    use zune_core::colorspace::ColorSpace;
    use zune_core::options::DecoderOptions;
    use zune_jpeg::JpegDecoder;

    use crate::testutil::data_dir;

    /// Replay must give the same bytes on every machine: the JPEG decoder's SIMD paths (chosen at
    /// run time from the CPU's features) must agree with its scalar path, and `decode` must give
    /// exactly what the decoder gives.
    #[test]
    fn jpeg_decode_is_independent_of_cpu_features() {
        // TUM (4:4:4) and Replica (chroma-subsampled renders: exercises the SIMD upsampler too).
        for (dir, name, w, h) in [
            ("tum_fr1_rpy", "rgb/1305031229.528748.jpg", 640, 480),
            ("replica_room0_20", "results/frame000000.jpg", 1200, 680),
        ] {
            let bytes = std::fs::read(data_dir(dir).join(name)).unwrap();
            let decode = |simd: bool| {
                let opts = DecoderOptions::default()
                    .set_use_unsafe(simd)
                    .jpeg_set_out_colorspace(ColorSpace::RGB);
                JpegDecoder::new_with_options(ZCursor::new(&bytes[..]), opts)
                    .decode()
                    .unwrap()
            };
            let simd = decode(true);
            let scalar = decode(false);
            assert_eq!(simd.len(), w * h * 3);
            let differ = simd.iter().zip(&scalar).filter(|(a, b)| a != b).count();
            assert_eq!(
                differ, 0,
                "{name}: {differ} bytes differ between SIMD and scalar decoding"
            );
            let ours = super::decode_rgb8("jpeg", &bytes, name).unwrap();
            assert_eq!(ours.data, simd, "{name}");
        }
    }

    /// The decoder writes straight into a registered blob allocator (a shared-memory arena in a
    /// multi-process run), whose buffers start with garbage: every byte must be written, and the
    /// pixels must equal the plain `image` decode, for RGB JPEGs (direct path) and for grey or
    /// 16-bit PNGs (converted path).
    #[test]
    fn decode_into_registered_buffers_equals_plain_decode() {
        use hislam_msgs::Blob;
        use std::sync::Arc;
        #[derive(Debug)]
        struct Buf(Vec<u8>);
        impl hislam_msgs::SharedBytes for Buf {
            fn bytes(&self) -> &[u8] {
                &self.0
            }
        }
        struct Garbage;
        impl hislam_msgs::BlobAlloc for Garbage {
            fn alloc_with(&self, len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Option<Blob> {
                let mut v = vec![0xa5; len];
                fill(&mut v);
                Blob::shared(Arc::new(Buf(v)), 0, len)
            }
        }
        let root = data_dir("tum_fr1_rpy");
        let names = ["rgb/1305031229.528748.jpg", "rgb/1305031232.825767.jpg"];
        let plain = |b: &[u8], f| {
            image::load_from_memory_with_format(b, f)
                .unwrap()
                .into_rgb8()
        };
        let alloc: Arc<dyn hislam_msgs::BlobAlloc> = Arc::new(Garbage);
        hislam_msgs::set_blob_alloc(Some(Arc::downgrade(&alloc)));
        for name in names {
            let bytes = std::fs::read(root.join(name)).unwrap();
            let ours = super::decode_rgb8("jpeg", &bytes, name).unwrap();
            assert!(ours.data.is_shared(), "{name}: decoded into the allocator");
            assert_eq!(
                ours.data,
                plain(&bytes, image::ImageFormat::Jpeg).into_raw(),
                "{name}"
            );
        }
        let mut grey = Vec::new();
        let g = image::GrayImage::from_fn(40, 30, |x, y| image::Luma([(x * 5 + y * 3) as u8]));
        g.write_to(
            &mut std::io::Cursor::new(&mut grey),
            image::ImageFormat::Png,
        )
        .unwrap();
        let ours = super::decode_rgb8("png", &grey, "g.png").unwrap();
        assert_eq!(ours.data, plain(&grey, image::ImageFormat::Png).into_raw());
        assert_eq!((ours.width, ours.height), (40, 30));
        drop(alloc);
        hislam_msgs::set_blob_alloc(None);
        let heap = super::decode_rgb8("png", &grey, "g.png").unwrap();
        assert_eq!(heap.data, ours.data);
    }
}
