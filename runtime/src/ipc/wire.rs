//! The wire protocol between a proxy actor and the process that hosts the real actor.
//!
//! Specified for implementers in other languages in `docs/wire-protocol.md`; keep the two in step.
//! Every sample is an iceoryx2 publish-subscribe sample of type `[u8]` with a [`WireHeader`] user
//! header; the payload bytes depend on the header's `kind`.

use std::mem::MaybeUninit;

use iceoryx2::prelude::ZeroCopySend;
use serde::{Deserialize, Serialize};

/// `"HSLM"` read as a little-endian u32.
pub const MAGIC: u32 = u32::from_le_bytes(*b"HSLM");
/// Protocol version; a peer refuses samples of another version.
pub const VERSION: u16 = 1;
/// iceoryx2 type name of [`WireHeader`]; peers in other languages must declare the same name,
/// size (48 bytes) and alignment (8 bytes), or iceoryx2 refuses to connect them.
pub const HEADER_TYPE_NAME: &str = "HislamWireHeader";

/// The user header of every sample (48 bytes, `repr(C)`, native byte order, which is little-endian
/// on every platform hislam supports). Field offsets are listed in `docs/wire-protocol.md`.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("HislamWireHeader")]
#[repr(C)]
pub struct WireHeader {
    /// [`MAGIC`].
    pub magic: u32,
    /// [`VERSION`].
    pub version: u16,
    /// One of the `kind` constants ([`REQ_START`] ...).
    pub kind: u16,
    /// Call number chosen by the requester, increasing from 1 per actor (or per control channel);
    /// every reply to a request echoes it.
    pub call: u64,
    /// Step: input port index. Emit: output port index. Done after Poll: 1 = more, 0 = exhausted.
    pub port: u32,
    /// Done: [`DONE_HOOKS`] | [`DONE_AWAITING_FEEDBACK`] bits (a peer that sets none of them is
    /// never sent Flush and never awaits feedback). Otherwise 0.
    pub flags: u32,
    /// Step and Emit: the message's frame index.
    pub frame: u64,
    /// Step and Emit: the message's time of validity in nanoseconds.
    pub stamp_ns: i64,
    /// Step: the input message's sequence number. Otherwise 0.
    pub seq: u64,
}

impl WireHeader {
    /// A header of `kind` for call `call`, other fields zero.
    pub fn new(kind: u16, call: u64) -> WireHeader {
        WireHeader {
            magic: MAGIC,
            version: VERSION,
            kind,
            call,
            ..WireHeader::default()
        }
    }
}

// Requests (proxy -> host), on an actor's request service. Payload in brackets.
/// `start` (empty).
pub const REQ_START: u16 = 1;
/// `poll` (empty).
pub const REQ_POLL: u16 = 2;
/// `step` (postcard `Payload`; port, frame, stamp_ns, seq in the header).
pub const REQ_STEP: u16 = 3;
/// `stop` (empty).
pub const REQ_STOP: u16 = 4;
/// `snapshot` (empty).
pub const REQ_SNAPSHOT: u16 = 5;
/// `restore` (raw state bytes).
pub const REQ_RESTORE: u16 = 6;
/// `flush`: end of the actor's non-feedback input (empty). Only sent to a host whose Done replies
/// carry [`DONE_HOOKS`].
pub const REQ_FLUSH: u16 = 7;

/// Done `flags` bit: the host understands [`REQ_FLUSH`] and reports [`DONE_AWAITING_FEEDBACK`].
pub const DONE_HOOKS: u32 = 1;
/// Done `flags` bit: after this call the actor awaits a message on a feedback input.
pub const DONE_AWAITING_FEEDBACK: u32 = 2;
/// Step and Emit `flags` bit: the payload is in the reference encoding (its blobs are
/// `Inline(bytes)` or `Ref` to the blob arena; `docs/wire-protocol.md`, "Blob arena"). Only sent
/// to a peer that maps the arena.
pub const FLAG_BLOB_REFS: u32 = 4;
/// Ready `flags` bit: the host mapped the blob arena passed to it (`HISLAM_ARENA_FD`), so Step
/// samples to it may carry arena references.
pub const READY_ARENA: u32 = 1;

// Replies (host -> proxy), on the actor's reply service.
/// One emitted message (postcard `Payload`; port, frame, stamp_ns in the header).
pub const REP_EMIT: u16 = 16;
/// One warning (UTF-8 text).
pub const REP_WARN: u16 = 17;
/// The call completed (empty; after Snapshot: the raw state bytes; after Poll: `port` = more).
pub const REP_DONE: u16 = 18;
/// The call failed (UTF-8 error message). Ends the call like Done.
pub const REP_ERROR: u16 = 19;

// Control (per hosting process).
/// Host -> proxy, once, on the control reply service, when the host is ready (empty).
pub const CTL_READY: u16 = 32;
/// Proxy -> host: build an actor (postcard [`BuildSpec`]). Answered with Done or Error.
pub const CTL_BUILD: u16 = 33;
/// Proxy -> host: drop all actors and exit (empty). Answered with Done.
pub const CTL_SHUTDOWN: u16 = 34;

/// What the hosting process needs to build an actor (postcard-encoded in a [`CTL_BUILD`] request).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct BuildSpec {
    /// The actor's id in the graph; its services are named after it.
    pub actor_id: String,
    /// The actor type name.
    pub type_name: String,
    /// The params table, as TOML text.
    pub params_toml: String,
    /// The run seed.
    pub seed: u64,
    /// `BuildCtx::graph_dir`, as a UTF-8 path.
    pub graph_dir: String,
    /// `BuildCtx::input`.
    pub input: Option<String>,
    /// `BuildCtx::out_dir`.
    pub out_dir: Option<String>,
    /// `BuildCtx::replay`.
    pub replay: bool,
}

/// The service names of one run (see `docs/wire-protocol.md`, "Service names").
#[derive(Clone, Debug)]
pub struct Names {
    /// `hislam/<pid>-<counter>/<process>`.
    pub base: String,
}

impl Names {
    /// Names of process `process` in the run with unique prefix `prefix`.
    pub fn new(prefix: &str, process: &str) -> Names {
        Names {
            base: format!("{prefix}/{process}"),
        }
    }
    /// Control requests (proxy -> host).
    pub fn control_req(&self) -> String {
        format!("{}/control/req", self.base)
    }
    /// Control replies (host -> proxy).
    pub fn control_rep(&self) -> String {
        format!("{}/control/rep", self.base)
    }
    /// Requests to actor `id`.
    pub fn actor_req(&self, id: &str) -> String {
        format!("{}/actor/{id}/req", self.base)
    }
    /// Replies of actor `id`.
    pub fn actor_rep(&self, id: &str) -> String {
        format!("{}/actor/{id}/rep", self.base)
    }
}

/// A postcard flavor that only counts bytes (first pass, to size the loan exactly).
pub(crate) struct Counter(pub usize);

impl postcard::ser_flavors::Flavor for Counter {
    type Output = usize;
    fn try_push(&mut self, _data: u8) -> postcard::Result<()> {
        self.0 += 1;
        Ok(())
    }
    fn try_extend(&mut self, data: &[u8]) -> postcard::Result<()> {
        self.0 += data.len();
        Ok(())
    }
    fn finalize(self) -> postcard::Result<usize> {
        Ok(self.0)
    }
}

/// A postcard flavor writing straight into uninitialised (shared) memory.
pub(crate) struct UninitSlice<'a> {
    buf: &'a mut [MaybeUninit<u8>],
    pos: usize,
}

impl<'a> UninitSlice<'a> {
    pub(crate) fn new(buf: &'a mut [MaybeUninit<u8>]) -> UninitSlice<'a> {
        UninitSlice { buf, pos: 0 }
    }
}

impl postcard::ser_flavors::Flavor for UninitSlice<'_> {
    type Output = usize;
    fn try_push(&mut self, data: u8) -> postcard::Result<()> {
        let slot = self
            .buf
            .get_mut(self.pos)
            .ok_or(postcard::Error::SerializeBufferFull)?;
        slot.write(data);
        self.pos += 1;
        Ok(())
    }
    fn try_extend(&mut self, data: &[u8]) -> postcard::Result<()> {
        let end = self.pos + data.len();
        let dst = self
            .buf
            .get_mut(self.pos..end)
            .ok_or(postcard::Error::SerializeBufferFull)?;
        dst.write_copy_of_slice(data);
        self.pos = end;
        Ok(())
    }
    fn finalize(self) -> postcard::Result<usize> {
        Ok(self.pos)
    }
}

/// The postcard size of `value`.
pub(crate) fn encoded_len<T: Serialize + ?Sized>(value: &T) -> postcard::Result<usize> {
    postcard::serialize_with_flavor(value, Counter(0))
}

/// Encodes `value` into `buf`, which must be exactly [`encoded_len`] long; returns bytes written.
pub(crate) fn encode_into<T: Serialize + ?Sized>(
    value: &T,
    buf: &mut [MaybeUninit<u8>],
) -> postcard::Result<usize> {
    postcard::serialize_with_flavor(value, UninitSlice::new(buf))
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_msgs::Payload;

    #[test]
    fn header_layout_is_as_documented() {
        assert_eq!(std::mem::size_of::<WireHeader>(), 48);
        assert_eq!(std::mem::align_of::<WireHeader>(), 8);
        assert_eq!(std::mem::offset_of!(WireHeader, magic), 0);
        assert_eq!(std::mem::offset_of!(WireHeader, version), 4);
        assert_eq!(std::mem::offset_of!(WireHeader, kind), 6);
        assert_eq!(std::mem::offset_of!(WireHeader, call), 8);
        assert_eq!(std::mem::offset_of!(WireHeader, port), 16);
        assert_eq!(std::mem::offset_of!(WireHeader, flags), 20);
        assert_eq!(std::mem::offset_of!(WireHeader, frame), 24);
        assert_eq!(std::mem::offset_of!(WireHeader, stamp_ns), 32);
        assert_eq!(std::mem::offset_of!(WireHeader, seq), 40);
        assert_eq!(MAGIC.to_le_bytes(), *b"HSLM");
    }

    #[test]
    fn uninit_encoding_matches_postcard() {
        let p = Payload::Bytes((0..=255u8).collect());
        let n = encoded_len(&p).unwrap();
        let mut buf = vec![MaybeUninit::<u8>::uninit(); n];
        assert_eq!(encode_into(&p, &mut buf).unwrap(), n);
        // SAFETY: encode_into wrote all n bytes (checked by its return value above).
        let bytes: Vec<u8> = buf.iter().map(|b| unsafe { b.assume_init() }).collect();
        assert_eq!(bytes, p.encode().unwrap());
        let mut short = vec![MaybeUninit::<u8>::uninit(); n - 1];
        assert!(encode_into(&p, &mut short).is_err());
    }

    /// Golden bytes of each payload variant, as documented in docs/wire-protocol.md.
    #[test]
    fn documented_payload_encodings() {
        assert_eq!(
            Payload::Scalar(1.5).encode().unwrap(),
            [5, 0, 0, 0, 0, 0, 0, 0xf8, 0x3f]
        );
        assert_eq!(Payload::Bytes(vec![7, 8]).encode().unwrap(), [6, 2, 7, 8]);
        let pose = hislam_msgs::PoseStamped {
            stamp_s: 0.0,
            pose: hislam_msgs::Pose::IDENTITY,
        };
        let b = Payload::Pose(pose).encode().unwrap();
        assert_eq!(b[0], 3);
        assert_eq!(b.len(), 1 + 8 * 8);
        let b = Payload::GtPose(pose).encode().unwrap();
        assert_eq!(b[0], 2);
        let d = Payload::Depth(std::sync::Arc::new(hislam_msgs::ImageF32 {
            width: 200,
            height: 1,
            data: vec![1.0].into(),
        }));
        // tag 4, width 200 as varint [0xc8, 0x01], height 1, len 1, f32 LE.
        assert_eq!(d.encode().unwrap(), [4, 0xc8, 0x01, 1, 1, 0, 0, 0x80, 0x3f]);
        let camera = hislam_msgs::Camera {
            width: 640,
            height: 480,
            fx: 1.0,
            fy: 1.0,
            cx: 1.0,
            cy: 1.0,
            distortion: vec![0.5],
        };
        let f = Payload::Frame(std::sync::Arc::new(hislam_msgs::Frame {
            image: hislam_msgs::ImageRgb8 {
                width: 640,
                height: 480,
                data: vec![9; 640 * 480 * 3].into(),
            },
            camera: camera.clone(),
        }))
        .encode()
        .unwrap();
        assert_eq!(f[..8], [0, 0x80, 0x05, 0xe0, 0x03, 0x80, 0xa0, 0x38]);
        // Camera after the pixels: 640, 480 as varints, 4 f64, then 1 distortion value.
        let cam = &f[8 + 921_600..];
        assert_eq!(cam[..4], [0x80, 0x05, 0xe0, 0x03]);
        assert_eq!(cam.len(), 4 + 4 * 8 + 1 + 8);
        let e = Payload::EncodedFrame(std::sync::Arc::new(hislam_msgs::EncodedFrame {
            format: "png".into(),
            data: vec![1, 2].into(),
            camera,
            origin: "a".into(),
        }))
        .encode()
        .unwrap();
        assert_eq!(e[..8], [1, 3, b'p', b'n', b'g', 2, 1, 2]);
        assert_eq!(e[e.len() - 2..], [1, b'a']);
    }
}
