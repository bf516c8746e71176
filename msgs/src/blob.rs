//! [`Blob`]: the byte buffer of large payloads (image pixels, compressed frames), either owned or
//! borrowed from a shared-memory sample that stays alive as long as the blob.
//!
//! A blob serialises exactly like a `#[serde(with = "serde_bytes")] Vec<u8>` (postcard: varint
//! length, then the bytes), so recordings and the wire format do not depend on where its bytes
//! live. Decoding with [`crate::Payload::decode_shared`] makes every blob of at least
//! [`MIN_SHARED`] bytes a view into the source buffer instead of a fresh `Vec<u8>`: no copy.

use std::any::Any;
use std::cell::RefCell;
use std::fmt;
use std::ops::Deref;
use std::rc::Rc;
use std::sync::{Arc, RwLock, Weak};

use serde::de::{self, SeqAccess, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// Bytes that live somewhere else (typically a received shared-memory sample) and stay valid and
/// unchanged while this value is alive. The transport implements it; message types only see the
/// bytes, so `hislam-msgs` does not depend on any transport.
pub trait SharedBytes: Send + Sync + fmt::Debug {
    /// The bytes; the same slice (address and length) on every call.
    fn bytes(&self) -> &[u8];

    /// The concrete owner, for a transport that recognises its own buffers (e.g. a slot of its
    /// shared-memory arena that it can pass on by reference instead of copying). Default: none.
    fn as_any(&self) -> Option<&dyn Any> {
        None
    }
}

/// Blobs shorter than this are copied even when decoded with a shared source (a copy of a few
/// KiB is cheaper than keeping a shared-memory sample alive).
pub const MIN_SHARED: usize = 4096;

/// A byte buffer: owned (`Vec<u8>`) or a range of a [`SharedBytes`] kept alive by the blob.
///
/// Dereferences to `&[u8]`; compares by content. Use [`Blob::make_mut`] to modify it (a shared
/// blob is copied first).
#[derive(Clone, Default)]
pub struct Blob {
    /// The bytes when `shared` is `None`.
    owned: Vec<u8>,
    /// Where the bytes live when they were not copied: owner, start, length.
    shared: Option<(Arc<dyn SharedBytes>, usize, usize)>,
}

impl Blob {
    /// An empty owned blob.
    pub const fn new() -> Blob {
        Blob {
            owned: Vec::new(),
            shared: None,
        }
    }

    /// The bytes `start..start + len` of `owner`, without copying. `None` when the range is
    /// outside `owner`'s bytes.
    pub fn shared(owner: Arc<dyn SharedBytes>, start: usize, len: usize) -> Option<Blob> {
        let end = start.checked_add(len)?;
        if end > owner.bytes().len() {
            return None;
        }
        Some(Blob {
            owned: Vec::new(),
            shared: Some((owner, start, len)),
        })
    }

    /// True when the bytes live in a [`SharedBytes`] (were not copied on decode).
    pub fn is_shared(&self) -> bool {
        self.shared.is_some()
    }

    /// Where a shared blob's bytes live: owner, start and length within `owner.bytes()`.
    pub fn shared_parts(&self) -> Option<(&Arc<dyn SharedBytes>, usize, usize)> {
        self.shared.as_ref().map(|(o, s, l)| (o, *s, *l))
    }

    /// The bytes.
    pub fn as_slice(&self) -> &[u8] {
        match &self.shared {
            None => &self.owned,
            Some((owner, start, len)) => &owner.bytes()[*start..*start + *len],
        }
    }

    /// The bytes as an owned, mutable `Vec` (copies a shared blob once, then owns it).
    pub fn make_mut(&mut self) -> &mut Vec<u8> {
        if self.shared.is_some() {
            self.owned = self.as_slice().to_vec();
            self.shared = None;
        }
        &mut self.owned
    }

    /// The bytes as a `Vec` (no copy when owned).
    pub fn into_vec(self) -> Vec<u8> {
        match self.shared {
            None => self.owned,
            Some((owner, start, len)) => owner.bytes()[start..start + len].to_vec(),
        }
    }
}

/// A process-wide source of blob buffers that other processes can read without a copy: the
/// runtime registers its shared-memory blob arena here while it runs actors in other processes
/// ([`set_blob_alloc`]). [`Blob::try_build`] writes into such a buffer when one is free.
pub trait BlobAlloc: Send + Sync {
    /// A blob of `len` bytes whose contents `fill` writes (all of them), or `None` when there
    /// is no room (the caller then uses the heap).
    fn alloc_with(&self, len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Option<Blob>;
}

static ALLOC: RwLock<Option<Weak<dyn BlobAlloc>>> = RwLock::new(None);

/// Registers (or, with `None`, removes) this process's [`BlobAlloc`]. Held weakly: once the
/// allocator is dropped, [`Blob::try_build`] uses the heap again.
pub fn set_blob_alloc(alloc: Option<Weak<dyn BlobAlloc>>) {
    match ALLOC.write() {
        Ok(mut a) => *a = alloc,
        Err(poisoned) => *poisoned.into_inner() = alloc,
    }
}

impl Blob {
    /// A blob of `len` bytes written by `fill`, which must write every byte (the buffer may hold
    /// old contents). The bytes go into the registered [`BlobAlloc`] when there is one with
    /// room (so that a transport can pass them to another process without copying), else into
    /// a zeroed `Vec`. The value is the same either way; an error of `fill` is returned as is.
    pub fn try_build<E>(
        len: usize,
        fill: impl FnOnce(&mut [u8]) -> Result<(), E>,
    ) -> Result<Blob, E> {
        let alloc = match ALLOC.read() {
            Ok(a) => a.as_ref().and_then(Weak::upgrade),
            Err(_) => None,
        };
        let mut fill = Some(fill);
        if let Some(alloc) = alloc {
            let mut result: Result<(), E> = Ok(());
            let mut f = |buf: &mut [u8]| {
                if let Some(fill) = fill.take() {
                    result = fill(buf);
                }
            };
            if let Some(blob) = alloc.alloc_with(len, &mut f) {
                return result.map(|()| blob);
            }
        }
        let mut v = vec![0u8; len];
        if let Some(fill) = fill.take() {
            fill(&mut v)?;
        }
        Ok(Blob::from(v))
    }
}

impl Deref for Blob {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        self.as_slice()
    }
}

impl AsRef<[u8]> for Blob {
    fn as_ref(&self) -> &[u8] {
        self.as_slice()
    }
}

impl From<Vec<u8>> for Blob {
    fn from(v: Vec<u8>) -> Blob {
        Blob {
            owned: v,
            shared: None,
        }
    }
}

impl From<&[u8]> for Blob {
    fn from(v: &[u8]) -> Blob {
        Blob::from(v.to_vec())
    }
}

impl fmt::Debug for Blob {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Same output as the `Vec<u8>` this type replaced, whatever the storage.
        fmt::Debug::fmt(self.as_slice(), f)
    }
}

impl PartialEq for Blob {
    fn eq(&self, other: &Blob) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl Eq for Blob {}

impl PartialEq<Vec<u8>> for Blob {
    fn eq(&self, other: &Vec<u8>) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl PartialEq<[u8]> for Blob {
    fn eq(&self, other: &[u8]) -> bool {
        self.as_slice() == other
    }
}

impl Serialize for Blob {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match REF_ENCODER.with(|e| e.borrow().clone()) {
            None => s.serialize_bytes(self.as_slice()),
            Some(enc) => match enc.blob_ref(self, self.shared_parts().map(|(o, st, _)| (o, st))) {
                Some(r) => s.serialize_newtype_variant(REF_ENUM, 1, REF_VARIANTS[1], &r),
                None => s.serialize_newtype_variant(
                    REF_ENUM,
                    0,
                    REF_VARIANTS[0],
                    serde_bytes::Bytes::new(self.as_slice()),
                ),
            },
        }
    }
}

/// Length of a blob reference in the reference encoding (see [`with_ref_encoder`]).
pub const BLOB_REF_LEN: usize = 24;

/// A transport's reference to bytes it keeps elsewhere (e.g. a shared-memory arena slot); its
/// meaning is the transport's business.
pub type BlobRef = [u8; BLOB_REF_LEN];

/// Decides, per large buffer ([`Blob`], [`F32s`]), whether a message being encoded carries the
/// buffer's bytes or a reference.
pub trait BlobRefEncoder {
    /// A reference standing for `bytes` (the buffer's contents; for [`F32s`] the values'
    /// native-endian bytes), or `None` to write them inline. `shared` is where the bytes live
    /// when the buffer is a view (owner, byte offset of `bytes` in `owner.bytes()`). Called once
    /// per buffer in serialisation order for every serialisation pass run under the encoder.
    fn blob_ref(
        &self,
        bytes: &[u8],
        shared: Option<(&Arc<dyn SharedBytes>, usize)>,
    ) -> Option<BlobRef>;
}

/// Turns references written by a [`BlobRefEncoder`] back into blobs.
pub trait BlobRefDecoder {
    /// The blob a reference stands for, or an error text (bad or stale reference).
    fn adopt(&self, r: &BlobRef) -> Result<Blob, String>;
}

const REF_ENUM: &str = "Blob";
const REF_VARIANTS: &[&str] = &["Inline", "Ref"];

thread_local! {
    /// The reference encoder of the [`with_ref_encoder`] running on this thread, if any.
    static REF_ENCODER: RefCell<Option<Rc<dyn BlobRefEncoder>>> = const { RefCell::new(None) };
    /// The reference decoder of the [`with_ref_decoder`] running on this thread, if any.
    static REF_DECODER: RefCell<Option<Rc<dyn BlobRefDecoder>>> = const { RefCell::new(None) };
}

/// Runs `f` (a serialisation) in the **reference encoding**: every [`Blob`] is written as the
/// enum `Inline(bytes) | Ref([u8; 24])` (postcard: variant index 0 or 1, then the bytes with
/// their length, or the 24 reference bytes), as `enc` decides. Only for a transport whose peer
/// decodes with [`with_ref_decoder`]; recordings always use the plain encoding.
pub fn with_ref_encoder<T>(enc: Rc<dyn BlobRefEncoder>, f: impl FnOnce() -> T) -> T {
    struct Reset(Option<Rc<dyn BlobRefEncoder>>);
    impl Drop for Reset {
        fn drop(&mut self) {
            let prev = self.0.take();
            REF_ENCODER.with(|e| *e.borrow_mut() = prev);
        }
    }
    let _reset = Reset(REF_ENCODER.with(|e| e.borrow_mut().replace(enc)));
    f()
}

/// Runs `f` (a deserialisation) reading the reference encoding of [`with_ref_encoder`], with
/// `dec` resolving references.
pub fn with_ref_decoder<T>(dec: Rc<dyn BlobRefDecoder>, f: impl FnOnce() -> T) -> T {
    struct Reset(Option<Rc<dyn BlobRefDecoder>>);
    impl Drop for Reset {
        fn drop(&mut self) {
            let prev = self.0.take();
            REF_DECODER.with(|d| *d.borrow_mut() = prev);
        }
    }
    let _reset = Reset(REF_DECODER.with(|d| d.borrow_mut().replace(dec)));
    f()
}

thread_local! {
    /// The source buffer of the [`decode_with_source`] running on this thread, if any.
    static SOURCE: RefCell<Option<Arc<dyn SharedBytes>>> = const { RefCell::new(None) };
}

/// Runs `f` (a deserialisation from `source.bytes()`) with `source` registered, so that every
/// blob of at least [`MIN_SHARED`] bytes borrowed from inside it becomes a shared view.
pub(crate) fn decode_with_source<T>(source: &Arc<dyn SharedBytes>, f: impl FnOnce() -> T) -> T {
    struct Reset(Option<Arc<dyn SharedBytes>>);
    impl Drop for Reset {
        fn drop(&mut self) {
            let prev = self.0.take();
            SOURCE.with(|s| *s.borrow_mut() = prev);
        }
    }
    let prev = SOURCE.with(|s| s.borrow_mut().replace(Arc::clone(source)));
    let _reset = Reset(prev);
    f()
}

/// A shared view of `b` when it lies inside the registered source buffer and is large enough.
fn view_of(b: &[u8]) -> Option<Blob> {
    if b.len() < MIN_SHARED {
        return None;
    }
    SOURCE.with(|s| {
        let s = s.borrow();
        let owner = s.as_ref()?;
        let base = owner.bytes().as_ptr() as usize;
        let start = (b.as_ptr() as usize).checked_sub(base)?;
        Blob::shared(Arc::clone(owner), start, b.len())
    })
}

struct BlobVisitor;

impl<'de> Visitor<'de> for BlobVisitor {
    type Value = Blob;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a byte buffer")
    }
    fn visit_borrowed_bytes<E: de::Error>(self, b: &'de [u8]) -> Result<Blob, E> {
        Ok(view_of(b).unwrap_or_else(|| Blob::from(b)))
    }
    fn visit_bytes<E: de::Error>(self, b: &[u8]) -> Result<Blob, E> {
        Ok(Blob::from(b))
    }
    fn visit_byte_buf<E: de::Error>(self, b: Vec<u8>) -> Result<Blob, E> {
        Ok(Blob::from(b))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Blob, A::Error> {
        let mut v = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(1 << 20));
        while let Some(b) = seq.next_element::<u8>()? {
            v.push(b);
        }
        Ok(Blob::from(v))
    }
}

impl<'de> Deserialize<'de> for Blob {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Blob, D::Error> {
        match REF_DECODER.with(|r| r.borrow().clone()) {
            None => d.deserialize_bytes(BlobVisitor),
            Some(dec) => d.deserialize_enum(REF_ENUM, REF_VARIANTS, RefVisitor(dec)),
        }
    }
}

/// Plain bytes of an `Inline` variant (same handling as the plain encoding).
struct InlineSeed;

impl<'de> de::DeserializeSeed<'de> for InlineSeed {
    type Value = Blob;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Blob, D::Error> {
        d.deserialize_bytes(BlobVisitor)
    }
}

struct RefVisitor(Rc<dyn BlobRefDecoder>);

impl<'de> Visitor<'de> for RefVisitor {
    type Value = Blob;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("an inline or referenced byte buffer")
    }
    fn visit_enum<A: de::EnumAccess<'de>>(self, data: A) -> Result<Blob, A::Error> {
        use de::VariantAccess;
        let (idx, v): (u32, _) = data.variant()?;
        match idx {
            0 => v.newtype_variant_seed(InlineSeed),
            1 => {
                let r: BlobRef = v.newtype_variant()?;
                self.0.adopt(&r).map_err(de::Error::custom)
            }
            k => Err(de::Error::custom(format!("blob variant {k} (want 0 or 1)"))),
        }
    }
}

/// A buffer of `f32` values (depth maps, flow fields, per-edge targets and weights): an owned
/// `Vec<f32>`, or a 4-byte-aligned range of a [`SharedBytes`] (a shared-memory arena slot) kept
/// alive by the buffer, holding the values' native-endian (little-endian) bytes.
///
/// Serialises exactly like a `Vec<f32>` (postcard: varint count, then 4 bytes per value), so
/// recordings do not depend on where the values live; in the reference encoding
/// ([`with_ref_encoder`]) it is `Inline(values) | Ref(..)` like [`Blob`]. Dereferences to
/// `[f32]`; mutable access copies a shared buffer into an owned one first.
#[derive(Clone, Default)]
pub struct F32s {
    /// The values when `shared` is `None`.
    owned: Vec<f32>,
    /// Where the values live when they were not copied: owner, byte offset, number of values.
    shared: Option<(Arc<dyn SharedBytes>, usize, usize)>,
}

impl F32s {
    /// An empty owned buffer.
    pub const fn new() -> F32s {
        F32s {
            owned: Vec::new(),
            shared: None,
        }
    }

    /// True when the values live in a [`SharedBytes`].
    pub fn is_shared(&self) -> bool {
        self.shared.is_some()
    }

    /// The values.
    pub fn as_slice(&self) -> &[f32] {
        match &self.shared {
            None => &self.owned,
            Some((owner, start, n)) => {
                let b = &owner.bytes()[*start..*start + 4 * *n];
                // SAFETY: `from_bytes` checked that `b` is 4-aligned and 4n bytes long; every
                // bit pattern is a valid f32; the owner keeps the bytes alive and unchanged.
                unsafe { std::slice::from_raw_parts(b.as_ptr().cast::<f32>(), *n) }
            }
        }
    }

    /// The values as an owned, mutable `Vec` (copies a shared buffer once, then owns it).
    pub fn make_mut(&mut self) -> &mut Vec<f32> {
        if self.shared.is_some() {
            self.owned = self.as_slice().to_vec();
            self.shared = None;
        }
        &mut self.owned
    }

    /// The values as a `Vec` (no copy when owned).
    pub fn into_vec(mut self) -> Vec<f32> {
        self.make_mut();
        self.owned
    }

    /// The native-endian bytes of the values.
    fn bytes(&self) -> &[u8] {
        let v = self.as_slice();
        // SAFETY: f32 has no padding; any initialised f32 memory is valid as bytes.
        unsafe { std::slice::from_raw_parts(v.as_ptr().cast::<u8>(), 4 * v.len()) }
    }

    /// Values from native-endian bytes: a view of `b` when it is shared, 4-byte aligned and a
    /// whole number of values, else a copy. `None` if the length is not a multiple of 4.
    pub fn from_bytes(b: Blob) -> Option<F32s> {
        if !b.len().is_multiple_of(4) {
            return None;
        }
        let n = b.len() / 4;
        if (b.as_ptr() as usize).is_multiple_of(std::mem::align_of::<f32>())
            && let Some((owner, start, _)) = b.shared_parts()
        {
            return Some(F32s {
                owned: Vec::new(),
                shared: Some((Arc::clone(owner), start, n)),
            });
        }
        Some(F32s::from(
            b.chunks_exact(4)
                .map(|c| f32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
                .collect::<Vec<f32>>(),
        ))
    }
}

impl Deref for F32s {
    type Target = [f32];
    fn deref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl std::ops::DerefMut for F32s {
    fn deref_mut(&mut self) -> &mut [f32] {
        self.make_mut().as_mut_slice()
    }
}

impl AsRef<[f32]> for F32s {
    fn as_ref(&self) -> &[f32] {
        self.as_slice()
    }
}

impl From<Vec<f32>> for F32s {
    fn from(v: Vec<f32>) -> F32s {
        F32s {
            owned: v,
            shared: None,
        }
    }
}

impl From<&[f32]> for F32s {
    fn from(v: &[f32]) -> F32s {
        F32s::from(v.to_vec())
    }
}

impl FromIterator<f32> for F32s {
    fn from_iter<I: IntoIterator<Item = f32>>(it: I) -> F32s {
        F32s::from(it.into_iter().collect::<Vec<f32>>())
    }
}

impl<'a> IntoIterator for &'a F32s {
    type Item = &'a f32;
    type IntoIter = std::slice::Iter<'a, f32>;
    fn into_iter(self) -> Self::IntoIter {
        self.as_slice().iter()
    }
}

impl fmt::Debug for F32s {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Debug::fmt(self.as_slice(), f)
    }
}

impl PartialEq for F32s {
    fn eq(&self, other: &F32s) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl PartialEq<Vec<f32>> for F32s {
    fn eq(&self, other: &Vec<f32>) -> bool {
        self.as_slice() == other.as_slice()
    }
}

impl PartialEq<[f32]> for F32s {
    fn eq(&self, other: &[f32]) -> bool {
        self.as_slice() == other
    }
}

impl Serialize for F32s {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match REF_ENCODER.with(|e| e.borrow().clone()) {
            None => s.collect_seq(self.as_slice()),
            Some(enc) => {
                let shared = self.shared.as_ref().map(|(o, st, _)| (o, *st));
                match enc.blob_ref(self.bytes(), shared) {
                    Some(r) => s.serialize_newtype_variant(REF_ENUM, 1, REF_VARIANTS[1], &r),
                    None => {
                        s.serialize_newtype_variant(REF_ENUM, 0, REF_VARIANTS[0], self.as_slice())
                    }
                }
            }
        }
    }
}

impl<'de> Deserialize<'de> for F32s {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<F32s, D::Error> {
        match REF_DECODER.with(|r| r.borrow().clone()) {
            None => Vec::<f32>::deserialize(d).map(F32s::from),
            Some(dec) => d.deserialize_enum(REF_ENUM, REF_VARIANTS, F32sRefVisitor(dec)),
        }
    }
}

struct F32sRefVisitor(Rc<dyn BlobRefDecoder>);

impl<'de> Visitor<'de> for F32sRefVisitor {
    type Value = F32s;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("inline or referenced f32 values")
    }
    fn visit_enum<A: de::EnumAccess<'de>>(self, data: A) -> Result<F32s, A::Error> {
        use de::VariantAccess;
        let (idx, v): (u32, _) = data.variant()?;
        match idx {
            0 => v.newtype_variant::<Vec<f32>>().map(F32s::from),
            1 => {
                let r: BlobRef = v.newtype_variant()?;
                let b = self.0.adopt(&r).map_err(de::Error::custom)?;
                let n = b.len();
                F32s::from_bytes(b)
                    .ok_or_else(|| de::Error::custom(format!("{n} bytes are not whole f32 values")))
            }
            k => Err(de::Error::custom(format!(
                "f32 buffer variant {k} (want 0 or 1)"
            ))),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Camera, EncodedFrame, Frame, ImageRgb8, Payload};

    #[derive(Debug)]
    struct Buf(Vec<u8>);
    impl SharedBytes for Buf {
        fn bytes(&self) -> &[u8] {
            &self.0
        }
    }

    #[derive(Serialize)]
    struct Old<'a> {
        #[serde(with = "serde_bytes")]
        data: &'a Vec<u8>,
    }

    #[derive(Serialize, Deserialize)]
    struct New {
        data: Blob,
    }

    fn camera() -> Camera {
        Camera {
            width: 64,
            height: 32,
            fx: 50.0,
            fy: 50.0,
            cx: 31.5,
            cy: 15.5,
            distortion: vec![0.1, 0.0, 0.0, 0.0],
        }
    }

    #[test]
    fn encodes_like_serde_bytes_vec() {
        for n in [0usize, 1, 127, 128, 5000, 70_000] {
            let v: Vec<u8> = (0..n).map(|i| (i * 7) as u8).collect();
            let old = postcard::to_stdvec(&Old { data: &v }).unwrap();
            let new = postcard::to_stdvec(&New {
                data: Blob::from(v.clone()),
            })
            .unwrap();
            assert_eq!(old, new, "length {n}");
            let back: New = postcard::from_bytes(&new).unwrap();
            assert_eq!(back.data, v);
            assert!(!back.data.is_shared());
        }
    }

    #[test]
    fn decode_shared_borrows_large_blobs_only() {
        let pixels: Vec<u8> = (0..64 * 32 * 3).map(|i| (i % 251) as u8).collect();
        let p = Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: 64,
                height: 32,
                data: pixels.clone().into(),
            },
            camera: camera(),
        }));
        let bytes = p.encode().unwrap();
        let src: Arc<dyn SharedBytes> = Arc::new(Buf(bytes.clone()));
        let q = Payload::decode_shared(&src).unwrap();
        assert_eq!(q, p);
        assert_eq!(q.encode().unwrap(), bytes);
        let Payload::Frame(f) = &q else {
            panic!("not a frame")
        };
        assert!(f.image.data.is_shared());
        let base = src.bytes().as_ptr() as usize;
        let at = f.image.data.as_ptr() as usize;
        assert!(at > base && at + pixels.len() <= base + bytes.len());
        assert_eq!(Arc::strong_count(&src), 2);
        drop(q);
        assert_eq!(Arc::strong_count(&src), 1);
        // The registration ends with the call: plain decoding afterwards copies.
        let Payload::Frame(f) = Payload::decode(src.bytes()).unwrap() else {
            panic!("not a frame")
        };
        assert!(!f.image.data.is_shared());

        // A small blob is copied even from a shared source.
        let e = Payload::EncodedFrame(Arc::new(EncodedFrame {
            format: "png".into(),
            data: vec![1, 2, 3].into(),
            camera: camera(),
            origin: "x.png".into(),
        }));
        let src: Arc<dyn SharedBytes> = Arc::new(Buf(e.encode().unwrap()));
        let Payload::EncodedFrame(d) = Payload::decode_shared(&src).unwrap() else {
            panic!("not an encoded frame")
        };
        assert!(!d.data.is_shared());
        assert_eq!(d.data, vec![1, 2, 3]);
        assert_eq!(Arc::strong_count(&src), 1);
        // Truncated input is an error, not a panic.
        let short: Arc<dyn SharedBytes> = Arc::new(Buf(bytes[..bytes.len() - 1].to_vec()));
        assert!(Payload::decode_shared(&short).is_err());
    }

    #[test]
    fn make_mut_copies_a_shared_blob_once() {
        let src: Arc<dyn SharedBytes> = Arc::new(Buf(vec![5; 10_000]));
        let mut b = Blob::shared(Arc::clone(&src), 100, 5000).unwrap();
        assert!(Blob::shared(Arc::clone(&src), 9_000, 1_001).is_none());
        assert_eq!(b.len(), 5000);
        b.make_mut()[0] = 6;
        assert!(!b.is_shared());
        assert_eq!(Arc::strong_count(&src), 1);
        assert_eq!(src.bytes()[100], 5);
        assert_eq!(b[0], 6);
        assert_eq!(format!("{:?}", Blob::from(vec![1, 2])), "[1, 2]");
    }

    /// A toy transport: blobs of at least 8 bytes go into a side table, the message carries
    /// their index.
    #[derive(Default)]
    struct Table(RefCell<Vec<Vec<u8>>>);
    impl BlobRefEncoder for Table {
        fn blob_ref(
            &self,
            bytes: &[u8],
            _: Option<(&Arc<dyn SharedBytes>, usize)>,
        ) -> Option<BlobRef> {
            if bytes.len() < 8 {
                return None;
            }
            let mut t = self.0.borrow_mut();
            t.push(bytes.to_vec());
            let mut r = [0u8; BLOB_REF_LEN];
            r[..8].copy_from_slice(&(t.len() as u64 - 1).to_le_bytes());
            Some(r)
        }
    }
    impl BlobRefDecoder for Table {
        fn adopt(&self, r: &BlobRef) -> Result<Blob, String> {
            let i = u64::from_le_bytes(r[..8].try_into().unwrap()) as usize;
            self.0
                .borrow()
                .get(i)
                .map(|v| Blob::from(v.clone()))
                .ok_or_else(|| format!("no blob {i}"))
        }
    }

    #[test]
    fn reference_encoding_round_trips_and_stays_scoped() {
        let big = Payload::EncodedFrame(Arc::new(EncodedFrame {
            format: "png".into(),
            data: (0..5000u32).map(|i| i as u8).collect::<Vec<u8>>().into(),
            camera: camera(),
            origin: "x.png".into(),
        }));
        let small = Payload::Bytes(vec![1, 2]);
        let table = Rc::new(Table::default());
        let wire = with_ref_encoder(table.clone(), || big.encode().unwrap());
        // Tag 1 (EncodedFrame), "png", then variant 1 and the 24 reference bytes.
        assert_eq!(wire[..6], [1, 3, b'p', b'n', b'g', 1]);
        assert_eq!(wire[6..14], 0u64.to_le_bytes());
        assert!(wire.len() < 200, "the pixels are not in the message");
        assert_eq!(table.0.borrow().len(), 1);
        let back = with_ref_decoder(table.clone(), || Payload::decode(&wire).unwrap());
        assert_eq!(back, big);
        // Outside the scope both sides use the plain encoding again.
        assert_eq!(Payload::decode(&big.encode().unwrap()).unwrap(), big);
        assert!(Payload::decode(&wire).is_err() || Payload::decode(&wire).unwrap() != big);
        // Bytes payloads are not blobs; a small Blob is inline (variant 0).
        let f = Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: 1,
                height: 1,
                data: vec![7, 8, 9].into(),
            },
            camera: camera(),
        }));
        let wire = with_ref_encoder(table.clone(), || f.encode().unwrap());
        assert_eq!(wire[..6], [0, 1, 1, 0, 3, 7]);
        assert_eq!(
            with_ref_decoder(table.clone(), || Payload::decode(&wire).unwrap()),
            f
        );
        let wire = with_ref_encoder(table.clone(), || small.encode().unwrap());
        assert_eq!(wire, small.encode().unwrap());
        // A bad reference or variant is a decode error, not a panic.
        let mut bad = with_ref_encoder(table.clone(), || big.encode().unwrap());
        bad[6] = 200;
        assert!(with_ref_decoder(table.clone(), || Payload::decode(&bad)).is_err());
        bad[5] = 7;
        assert!(with_ref_decoder(table, || Payload::decode(&bad)).is_err());
    }

    #[test]
    fn f32s_encode_like_vec_and_pass_by_reference() {
        #[derive(Serialize)]
        struct OldF {
            v: Vec<f32>,
        }
        #[derive(Serialize, Deserialize, PartialEq, Debug)]
        struct NewF {
            v: F32s,
        }
        for n in [0usize, 1, 3, 2000] {
            let v: Vec<f32> = (0..n).map(|i| i as f32 * 0.25 - 3.0).collect();
            let old = postcard::to_stdvec(&OldF { v: v.clone() }).unwrap();
            let new = postcard::to_stdvec(&NewF {
                v: v.clone().into(),
            })
            .unwrap();
            assert_eq!(old, new, "n = {n}");
            let back: NewF = postcard::from_bytes(&new).unwrap();
            assert_eq!(back.v, v);
        }
        let table = Rc::new(Table::default());
        let x = NewF {
            v: (0..3000).map(|i| i as f32).collect(),
        };
        let wire = with_ref_encoder(table.clone(), || postcard::to_stdvec(&x).unwrap());
        assert_eq!(wire.len(), 1 + BLOB_REF_LEN);
        assert_eq!(table.0.borrow()[0].len(), 12_000);
        let back: NewF = with_ref_decoder(table.clone(), || postcard::from_bytes(&wire).unwrap());
        assert_eq!(back, x);
        // A shared, aligned byte buffer is viewed, not copied; writing copies it first.
        let bytes: Vec<u8> = x.v.iter().flat_map(|f| f.to_ne_bytes()).collect();
        let src: Arc<dyn SharedBytes> = Arc::new(Buf(bytes));
        let blob = Blob::shared(Arc::clone(&src), 0, 12_000).unwrap();
        let aligned = (blob.as_ptr() as usize).is_multiple_of(4);
        let mut f = F32s::from_bytes(blob).unwrap();
        assert_eq!(f.is_shared(), aligned);
        assert_eq!(f, x.v);
        f[0] = 7.0;
        assert!(!f.is_shared());
        assert_eq!(src.bytes()[..4], 0f32.to_ne_bytes());
        assert!(F32s::from_bytes(Blob::from(vec![0u8; 6])).is_none());
        // Misaligned views are copied.
        let odd = Blob::shared(Arc::clone(&src), 1, 4000).unwrap();
        let g = F32s::from_bytes(odd).unwrap();
        assert!(!g.is_shared());
        assert_eq!(g.len(), 1000);
    }
}
