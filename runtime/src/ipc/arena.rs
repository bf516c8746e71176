//! The blob arena: one shared-memory file per runner, mapped by the runner and every actor host
//! it starts, holding large byte buffers (frame pixels, compressed images) that messages refer
//! to instead of carrying them. Passing a blob on across processes is then a 24-byte reference
//! in the iceoryx2 sample, not a copy: an actor host that forwards the frame it was given, or the
//! runner handing a received frame to another host, copies no pixel.
//!
//! Layout (`docs/wire-protocol.md`, "Blob arena"): a 4096-byte header page, then 13 size classes
//! (4 KiB, 8 KiB, ..., 16 MiB) of 32 slots each. The header page holds, per slot, a reference
//! count and a generation (two `u32` atomics). A slot is free when its count is 0; allocating one
//! moves the count from 0 to 1 and increments the generation. Every holder of a slot (a blob in
//! some process, or a reference travelling in a sample) owns one count; the sender of a reference
//! adds one count for it before sending, and the receiver takes that count over. The file is
//! sparse: only pages of slots that were ever used take memory, and the lowest free slot is
//! always taken first.
//!
//! If a process dies while it holds counts, those slots stay taken until the run ends (the arena
//! dies with the last process that maps it); allocation then falls back to copying, so nothing
//! breaks. A malformed or stale reference (slot out of range, generation mismatch, range outside
//! the slot, count 0) is refused with an error, never dereferenced.

use std::any::Any;
use std::cell::{Cell, RefCell};
use std::fmt;
use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicU32, Ordering};

use hislam_msgs::{
    BLOB_REF_LEN, Blob, BlobAlloc, BlobRef, BlobRefDecoder, BlobRefEncoder, MIN_SHARED, SharedBytes,
};

use super::IpcError;

/// Environment variable through which a runner passes the arena's file descriptor (inherited,
/// decimal) to the actor hosts it starts. Hosts that do not know it simply ignore it.
pub(crate) const ARENA_ENV: &str = "HISLAM_ARENA_FD";

/// `"HSLMAREN"` read as a little-endian u64.
const MAGIC: u64 = u64::from_le_bytes(*b"HSLMAREN");
const LAYOUT_VERSION: u32 = 1;
/// The smallest slot is `1 << MIN_SHIFT` bytes.
const MIN_SHIFT: u32 = 12;
/// Size classes: `1 << (MIN_SHIFT + c)` bytes for `c` in `0..CLASSES` (4 KiB .. 16 MiB).
const CLASSES: u32 = 13;
/// Slots per size class.
const SLOTS: u32 = 32;
/// Bytes before the first slot (header fields, then the slot states).
const HEADER: usize = 4096;
/// Offset of the slot states (`[refs: u32, gen: u32]` per slot) in the header page.
const STATES: usize = 64;

/// The largest blob a slot can hold.
pub(crate) const MAX_BLOB: usize = 1 << (MIN_SHIFT + CLASSES - 1);

const fn class_size(c: u32) -> usize {
    1 << (MIN_SHIFT + c)
}

/// Total file size: the header page plus every slot of every class.
const fn arena_size() -> usize {
    // Sum over classes of SLOTS * 2^(MIN_SHIFT + c) = SLOTS * (2^(MIN_SHIFT + CLASSES) - 2^MIN_SHIFT).
    HEADER + SLOTS as usize * (class_size(CLASSES) - class_size(0))
}

/// Header fields at the start of the file (native byte order = little-endian).
#[repr(C)]
struct Header {
    magic: u64,
    version: u32,
    classes: u32,
    slots: u32,
    min_shift: u32,
    size: u64,
}

/// A mapping of the arena file.
pub(crate) struct Arena {
    base: *mut u8,
    size: usize,
    fd: OwnedFd,
}

// SAFETY: the mapping is shared memory that every process accesses either through the atomics
// of the slot states or, for slot contents, under the counting protocol of the module docs
// (written only by the single holder of a freshly allocated slot, read-only while shared).
unsafe impl Send for Arena {}
// SAFETY: as above.
unsafe impl Sync for Arena {}

impl fmt::Debug for Arena {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Arena(fd {}, {} bytes)", self.fd.as_raw_fd(), self.size)
    }
}

fn os_err(what: &str) -> IpcError {
    IpcError::Arena(format!("{what}: {}", std::io::Error::last_os_error()))
}

impl Arena {
    /// Creates a new, empty arena in an anonymous memory file (`memfd_create`, close-on-exec:
    /// [`IceoryxHost`](super::IceoryxHost) hands it to each host it starts explicitly).
    pub(crate) fn create() -> Result<Arena, IpcError> {
        // SAFETY: a valid NUL-terminated name and flags; the result is checked.
        let raw = unsafe { libc::memfd_create(c"hislam-arena".as_ptr(), libc::MFD_CLOEXEC) };
        if raw < 0 {
            return Err(os_err("memfd_create"));
        }
        // SAFETY: `raw` is a fresh descriptor owned by nobody else.
        let fd = unsafe { OwnedFd::from_raw_fd(raw) };
        let size = arena_size();
        // SAFETY: plain syscall on our descriptor.
        if unsafe { libc::ftruncate(fd.as_raw_fd(), size as libc::off_t) } != 0 {
            return Err(os_err("ftruncate of the arena"));
        }
        let arena = Arena::map(fd, size)?;
        // A fresh memory file reads as zeros: every slot is free, generation 0.
        // SAFETY: the header page is mapped and nobody else has the descriptor yet.
        unsafe {
            std::ptr::write(
                arena.base.cast::<Header>(),
                Header {
                    magic: MAGIC,
                    version: LAYOUT_VERSION,
                    classes: CLASSES,
                    slots: SLOTS,
                    min_shift: MIN_SHIFT,
                    size: size as u64,
                },
            );
        }
        Ok(arena)
    }

    /// Maps the arena whose descriptor `fd` this process inherited, after checking its size and
    /// header. Takes ownership of `fd`.
    ///
    /// # Safety
    /// `fd` must be an open descriptor that nothing else in this process owns.
    pub(crate) unsafe fn open_fd(fd: RawFd) -> Result<Arena, IpcError> {
        // SAFETY: the caller guarantees that `fd` is open and ours.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        // SAFETY: fstat into a zeroed struct on our descriptor.
        let mut st: libc::stat = unsafe { std::mem::zeroed() };
        // SAFETY: as above.
        if unsafe { libc::fstat(fd.as_raw_fd(), &mut st) } != 0 {
            return Err(os_err("fstat of the arena"));
        }
        let size = arena_size();
        if st.st_size as u64 != size as u64 {
            return Err(IpcError::Arena(format!(
                "arena file has {} bytes, this layout needs {size}",
                st.st_size
            )));
        }
        let arena = Arena::map(fd, size)?;
        // SAFETY: the header page is mapped; the fields are plain integers.
        let h = unsafe { std::ptr::read(arena.base.cast::<Header>()) };
        if h.magic != MAGIC
            || h.version != LAYOUT_VERSION
            || h.classes != CLASSES
            || h.slots != SLOTS
            || h.min_shift != MIN_SHIFT
            || h.size != size as u64
        {
            return Err(IpcError::Arena(format!(
                "arena header magic {:#x} version {} classes {} slots {} shift {} size {} \
                 (want {MAGIC:#x} {LAYOUT_VERSION} {CLASSES} {SLOTS} {MIN_SHIFT} {size})",
                h.magic, h.version, h.classes, h.slots, h.min_shift, h.size
            )));
        }
        Ok(arena)
    }

    fn map(fd: OwnedFd, size: usize) -> Result<Arena, IpcError> {
        // SAFETY: a shared read-write mapping of our descriptor's whole file; checked below.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                size,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(os_err("mmap of the arena"));
        }
        Ok(Arena {
            base: p.cast::<u8>(),
            size,
            fd,
        })
    }

    /// The descriptor, for handing the arena to a child process.
    pub(crate) fn fd(&self) -> RawFd {
        self.fd.as_raw_fd()
    }

    fn slots_total() -> u32 {
        CLASSES * SLOTS
    }

    /// Reference count and generation of slot `id` (< [`Arena::slots_total`]).
    fn state(&self, id: u32) -> (&AtomicU32, &AtomicU32) {
        debug_assert!(id < Arena::slots_total());
        let off = STATES + id as usize * 8;
        // SAFETY: `off + 8 <= HEADER` (13 * 32 * 8 + 64 = 3392), inside the mapping, 4-aligned
        // (the mapping is page-aligned); `AtomicU32` has the layout of `u32`, and every process
        // accesses these words only atomically.
        unsafe {
            (
                &*self.base.add(off).cast::<AtomicU32>(),
                &*self.base.add(off + 4).cast::<AtomicU32>(),
            )
        }
    }

    /// Byte offset and capacity of slot `id`.
    fn slot_range(id: u32) -> (usize, usize) {
        let (c, s) = (id / SLOTS, id % SLOTS);
        let cap = class_size(c);
        let class_start = HEADER + SLOTS as usize * (cap - class_size(0));
        (class_start + s as usize * cap, cap)
    }

    /// A free slot for `len` bytes (the smallest class that fits, its lowest free slot), or
    /// `None` when `len` exceeds [`MAX_BLOB`] or every slot of that class is taken.
    pub(crate) fn alloc(self: &Arc<Arena>, len: usize) -> Option<SlotMut> {
        if len > MAX_BLOB {
            return None;
        }
        let c = (0..CLASSES).find(|&c| class_size(c) >= len)?;
        for s in 0..SLOTS {
            let id = c * SLOTS + s;
            let (refs, gen_) = self.state(id);
            if refs
                .compare_exchange(0, 1, Ordering::Acquire, Ordering::Relaxed)
                .is_ok()
            {
                let generation = gen_.fetch_add(1, Ordering::AcqRel).wrapping_add(1);
                return Some(SlotMut {
                    slot: SlotRef {
                        arena: Arc::clone(self),
                        id,
                        generation,
                    },
                });
            }
        }
        None
    }

    /// Takes over the count that travelled with reference (`id`, `generation`).
    fn adopt(self: &Arc<Arena>, id: u32, generation: u32) -> Result<SlotRef, String> {
        if id >= Arena::slots_total() {
            return Err(format!("arena slot {id} does not exist"));
        }
        let (refs, gen_) = self.state(id);
        let now = gen_.load(Ordering::Acquire);
        if now != generation || refs.load(Ordering::Acquire) == 0 {
            return Err(format!(
                "stale arena reference: slot {id} generation {generation} (slot is at {now})"
            ));
        }
        Ok(SlotRef {
            arena: Arc::clone(self),
            id,
            generation,
        })
    }

    /// Slots currently taken (count > 0), over all classes.
    pub(crate) fn in_use(&self) -> usize {
        (0..Arena::slots_total())
            .filter(|&id| self.state(id).0.load(Ordering::Acquire) > 0)
            .count()
    }
}

/// The [`BlobAlloc`] of an arena: producers write large outputs straight into a slot
/// ([`Blob::try_build`]); blobs smaller than [`MIN_SHARED`] stay on the heap (a reference
/// would not pay).
pub(crate) struct ArenaAlloc(pub(crate) Arc<Arena>);

impl BlobAlloc for ArenaAlloc {
    fn alloc_with(&self, len: usize, fill: &mut dyn FnMut(&mut [u8])) -> Option<Blob> {
        if len < MIN_SHARED {
            return None;
        }
        let mut m = self.0.alloc(len)?;
        fill(&mut m.bytes_mut()[..len]);
        m.freeze(len)
    }
}

impl Drop for Arena {
    fn drop(&mut self) {
        // SAFETY: `base..base + size` is our mapping; every `SlotRef` holds an `Arc<Arena>`, so
        // no slice into it outlives this.
        unsafe {
            libc::munmap(self.base.cast::<libc::c_void>(), self.size);
        }
    }
}

/// One count on a slot: the slot's bytes, readable while this lives. Dropping it releases the
/// count (the slot is free again when every process has released its counts).
pub(crate) struct SlotRef {
    arena: Arc<Arena>,
    id: u32,
    generation: u32,
}

impl fmt::Debug for SlotRef {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "SlotRef(slot {} generation {})",
            self.id, self.generation
        )
    }
}

impl SlotRef {
    fn ptr_cap(&self) -> (*mut u8, usize) {
        let (off, cap) = Arena::slot_range(self.id);
        // SAFETY: `off + cap <= size` by construction of the layout.
        (unsafe { self.arena.base.add(off) }, cap)
    }

    /// One more count for a reference about to travel in a message.
    fn transit(&self) -> Transit {
        self.arena.state(self.id).0.fetch_add(1, Ordering::Relaxed);
        Transit {
            slot: Some(SlotRef {
                arena: Arc::clone(&self.arena),
                id: self.id,
                generation: self.generation,
            }),
        }
    }
}

impl SharedBytes for SlotRef {
    fn bytes(&self) -> &[u8] {
        let (p, cap) = self.ptr_cap();
        // SAFETY: the slot lies inside the mapping, which lives as long as `self.arena`; its
        // contents do not change while any count is held (only the single holder of a freshly
        // allocated slot writes, through `SlotMut`, before sharing it).
        unsafe { std::slice::from_raw_parts(p, cap) }
    }
    fn as_any(&self) -> Option<&dyn Any> {
        Some(self)
    }
}

impl Drop for SlotRef {
    fn drop(&mut self) {
        self.arena.state(self.id).0.fetch_sub(1, Ordering::Release);
    }
}

/// A freshly allocated slot, writable because nobody else holds it yet.
pub(crate) struct SlotMut {
    slot: SlotRef,
}

impl SlotMut {
    /// The whole slot, writable (its old contents are whatever the last user left).
    pub(crate) fn bytes_mut(&mut self) -> &mut [u8] {
        let (p, cap) = self.slot.ptr_cap();
        // SAFETY: inside the mapping; this is the only count on the slot (taken from 0 by
        // `alloc`), so no other process or blob reads or writes it.
        unsafe { std::slice::from_raw_parts_mut(p, cap) }
    }

    /// The first `len` bytes as a blob (`None` if `len` exceeds the slot).
    pub(crate) fn freeze(self, len: usize) -> Option<Blob> {
        Blob::shared(Arc::new(self.slot), 0, len)
    }
}

/// A count travelling with a reference in a message being sent. Dropped without
/// [`Transit::commit`] (the send failed), it is released again.
struct Transit {
    slot: Option<SlotRef>,
}

impl Transit {
    /// The message went out: the receiver owns the count now.
    fn commit(mut self) {
        if let Some(s) = self.slot.take() {
            std::mem::forget(s);
        }
    }
}

/// Encodes reference `(id, generation)` to bytes `start..start + len` of a slot.
fn encode_ref(id: u32, generation: u32, start: usize, len: usize) -> BlobRef {
    let mut r = [0u8; BLOB_REF_LEN];
    r[0..4].copy_from_slice(&id.to_le_bytes());
    r[4..8].copy_from_slice(&generation.to_le_bytes());
    r[8..16].copy_from_slice(&(start as u64).to_le_bytes());
    r[16..24].copy_from_slice(&(len as u64).to_le_bytes());
    r
}

fn decode_ref(r: &BlobRef) -> (u32, u32, u64, u64) {
    let u32_at = |i: usize| u32::from_le_bytes([r[i], r[i + 1], r[i + 2], r[i + 3]]);
    let u64_at = |i: usize| {
        let mut b = [0u8; 8];
        b.copy_from_slice(&r[i..i + 8]);
        u64::from_le_bytes(b)
    };
    (u32_at(0), u32_at(4), u64_at(8), u64_at(16))
}

/// The [`BlobRefEncoder`] of one outgoing message: large buffers ([`Blob`] bytes,
/// [`hislam_msgs::F32s`] values) already in the arena travel as references (one more count
/// each); other buffers of at least [`MIN_SHARED`] bytes are copied into a free slot once and
/// travel as references; the rest (small, too large, or the arena
/// full) go inline. The first serialisation pass decides, later passes repeat its decisions.
pub(crate) struct RefEncoder {
    arena: Arc<Arena>,
    decided: RefCell<Vec<Option<BlobRef>>>,
    replay: Cell<Option<usize>>,
    transit: RefCell<Vec<Transit>>,
}

impl RefEncoder {
    pub(crate) fn new(arena: Arc<Arena>) -> RefEncoder {
        RefEncoder {
            arena,
            decided: RefCell::new(Vec::new()),
            replay: Cell::new(None),
            transit: RefCell::new(Vec::new()),
        }
    }

    /// Starts repeating the first pass's decisions (call before each further pass).
    pub(crate) fn rewind(&self) {
        self.replay.set(Some(0));
    }

    /// The message was sent: its receiver owns the counts.
    pub(crate) fn commit(&self) {
        for t in self.transit.borrow_mut().drain(..) {
            t.commit();
        }
    }

    /// How many blobs went as references.
    #[cfg(test)]
    pub(crate) fn refs(&self) -> usize {
        self.decided.borrow().iter().flatten().count()
    }

    fn decide(
        &self,
        bytes: &[u8],
        shared: Option<(&Arc<dyn SharedBytes>, usize)>,
    ) -> Option<BlobRef> {
        if bytes.len() < MIN_SHARED {
            return None;
        }
        if let Some((owner, start)) = shared
            && let Some(slot) = owner.as_any().and_then(|a| a.downcast_ref::<SlotRef>())
            && Arc::ptr_eq(&slot.arena, &self.arena)
        {
            self.transit.borrow_mut().push(slot.transit());
            return Some(encode_ref(slot.id, slot.generation, start, bytes.len()));
        }
        let mut m = self.arena.alloc(bytes.len())?;
        m.bytes_mut()[..bytes.len()].copy_from_slice(bytes);
        let r = encode_ref(m.slot.id, m.slot.generation, 0, bytes.len());
        // The allocation's own count becomes the message's.
        self.transit
            .borrow_mut()
            .push(Transit { slot: Some(m.slot) });
        Some(r)
    }
}

impl BlobRefEncoder for RefEncoder {
    fn blob_ref(
        &self,
        bytes: &[u8],
        shared: Option<(&Arc<dyn SharedBytes>, usize)>,
    ) -> Option<BlobRef> {
        match self.replay.get() {
            Some(i) => {
                self.replay.set(Some(i + 1));
                self.decided.borrow().get(i).copied().flatten()
            }
            None => {
                let d = self.decide(bytes, shared);
                self.decided.borrow_mut().push(d);
                d
            }
        }
    }
}

/// The [`BlobRefDecoder`] of received messages: takes over each reference's count. A refused
/// reference releases the count it carried.
pub(crate) struct RefDecoder {
    arena: Arc<Arena>,
    /// Why the last reference was refused (postcard keeps no text of custom errors).
    error: RefCell<Option<String>>,
}

impl BlobRefDecoder for RefDecoder {
    fn adopt(&self, r: &BlobRef) -> Result<Blob, String> {
        let res = self.resolve(r);
        if let Err(e) = &res {
            self.error.borrow_mut().get_or_insert_with(|| e.clone());
        }
        res
    }
}

impl RefDecoder {
    fn resolve(&self, r: &BlobRef) -> Result<Blob, String> {
        let (id, generation, start, len) = decode_ref(r);
        let slot = self.arena.adopt(id, generation)?;
        let (_, cap) = Arena::slot_range(id);
        if start.checked_add(len).is_none_or(|end| end > cap as u64) {
            // Dropping `slot` releases the count the reference carried.
            return Err(format!(
                "arena reference {start}+{len} exceeds slot {id} ({cap} bytes)"
            ));
        }
        Blob::shared(Arc::new(slot), start as usize, len as usize)
            .ok_or_else(|| format!("arena reference {start}+{len} outside slot {id}"))
    }
}

/// Runs `decode` (a deserialisation in the reference encoding) resolving references in `arena`;
/// an error names the refused reference when that was the cause.
pub(crate) fn decode_refs<T>(
    arena: &Arc<Arena>,
    decode: impl FnOnce() -> Result<T, hislam_msgs::CodecError>,
) -> Result<T, String> {
    let dec = Rc::new(RefDecoder {
        arena: Arc::clone(arena),
        error: RefCell::new(None),
    });
    let res = hislam_msgs::with_ref_decoder(dec.clone(), decode);
    res.map_err(|e| match dec.error.borrow_mut().take() {
        Some(why) => format!("{e}: {why}"),
        None => e.to_string(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use hislam_msgs::{Camera, Frame, ImageRgb8, Payload, with_ref_encoder};

    fn frame(px: Blob) -> Payload {
        Payload::Frame(Arc::new(Frame {
            image: ImageRgb8 {
                width: 640,
                height: 480,
                data: px,
            },
            camera: Camera {
                width: 640,
                height: 480,
                fx: 500.0,
                fy: 500.0,
                cx: 320.0,
                cy: 240.0,
                distortion: vec![],
            },
        }))
    }

    fn pixels(p: &Payload) -> &Blob {
        match p {
            Payload::Frame(f) => &f.image.data,
            _ => panic!("not a frame"),
        }
    }

    /// Encodes `p` in the reference encoding the way `Duplex` does (sizing pass, then writing).
    fn send(arena: &Arc<Arena>, p: &Payload) -> (Vec<u8>, usize) {
        let enc = Rc::new(RefEncoder::new(Arc::clone(arena)));
        let n = with_ref_encoder(enc.clone(), || super::super::wire::encoded_len(p)).unwrap();
        enc.rewind();
        let bytes = with_ref_encoder(enc.clone(), || p.encode()).unwrap();
        assert_eq!(bytes.len(), n);
        enc.commit();
        (bytes, enc.refs())
    }

    fn recv(arena: &Arc<Arena>, bytes: &[u8]) -> Result<Payload, String> {
        decode_refs(arena, || Payload::decode(bytes))
    }

    #[test]
    fn layout_fits_and_slots_do_not_overlap() {
        assert!(STATES + (CLASSES * SLOTS) as usize * 8 <= HEADER);
        assert_eq!(std::mem::size_of::<Header>(), 32);
        let mut end = HEADER;
        for id in 0..CLASSES * SLOTS {
            let (off, cap) = Arena::slot_range(id);
            assert_eq!(off, end, "slot {id}");
            assert_eq!(off % 4096, 0);
            end = off + cap;
        }
        assert_eq!(end, arena_size());
    }

    #[test]
    fn references_pass_blobs_without_copies_and_release_slots() {
        let arena = Arc::new(Arena::create().unwrap());
        let px: Vec<u8> = (0..921_600u32).map(|i| (i % 253) as u8).collect();
        let p = frame(px.clone().into());
        // A heap blob is copied into a slot once; the message is small.
        let (wire, refs) = send(&arena, &p);
        assert_eq!(refs, 1);
        assert!(wire.len() < 200);
        assert_eq!(arena.in_use(), 1);
        let q = recv(&arena, &wire).unwrap();
        assert_eq!(q, p);
        assert!(pixels(&q).is_shared());
        // Forwarding the received blob is a reference to the same slot: no copy.
        let (wire2, _) = send(&arena, &q);
        assert_eq!(arena.in_use(), 1);
        let r = recv(&arena, &wire2).unwrap();
        assert_eq!(pixels(&r).as_ptr(), pixels(&q).as_ptr());
        assert_eq!(r, p);
        drop((q, r));
        assert_eq!(arena.in_use(), 0, "every count released");
        // The freed slot is reused, with a new generation: the old reference is stale.
        let (_wire3, _) = send(&arena, &p);
        let err = recv(&arena, &wire).unwrap_err();
        assert!(err.contains("stale arena reference"), "{err}");
        // A second view of a mapping through the descriptor sees the same slots.
        // SAFETY: `dup` gives a descriptor nobody else owns.
        let other = Arc::new(unsafe { Arena::open_fd(libc::dup(arena.fd())) }.unwrap());
        let (wire4, _) = send(&arena, &p);
        let s = recv(&other, &wire4).unwrap();
        assert_eq!(s, p);
        assert_ne!(pixels(&s).as_ptr(), pixels(&p).as_ptr());
    }

    #[test]
    fn bad_references_are_refused_not_followed() {
        let arena = Arc::new(Arena::create().unwrap());
        let dec = RefDecoder {
            arena: Arc::clone(&arena),
            error: RefCell::new(None),
        };
        for (id, generation, start, len) in [
            (CLASSES * SLOTS, 1, 0, 10),
            (u32::MAX, 1, 0, 10),
            (0, 1, 0, 10), // count 0
        ] {
            let e = dec
                .adopt(&encode_ref(id, generation, start, len))
                .unwrap_err();
            assert!(e.contains("slot"), "{e}");
        }
        let m = arena.alloc(5000).unwrap();
        let (id, generation) = (m.slot.id, m.slot.generation);
        for (start, len) in [(0usize, 8193usize), (8000, 200), (usize::MAX, 2)] {
            m.slot.transit().commit(); // a count travelling with the reference
            let e = dec
                .adopt(&encode_ref(id, generation, start, len))
                .unwrap_err();
            assert!(e.contains("exceeds"), "{e}");
            // The refused reference's count is released, the allocation's is not.
            assert_eq!(arena.state(id).0.load(Ordering::Acquire), 1);
        }
        m.slot.transit().commit();
        drop(m);
        assert_eq!(arena.in_use(), 1, "the in-transit count is still held");
        let ok = dec.adopt(&encode_ref(id, generation, 0, 5000)).unwrap();
        drop(ok);
        assert_eq!(arena.in_use(), 0);
        // A wrong generation is stale even while the slot is taken.
        let m = arena.alloc(5000).unwrap();
        let e = dec.adopt(&encode_ref(id, generation, 0, 10)).unwrap_err();
        assert!(e.contains("stale"), "{e}");
        drop(m);
        // A descriptor that is not an arena is refused.
        let f = std::fs::File::open("/dev/null").unwrap();
        let fd = std::os::fd::IntoRawFd::into_raw_fd(f);
        // SAFETY: `fd` is ours (just released by the File).
        let e = unsafe { Arena::open_fd(fd) }.unwrap_err().to_string();
        assert!(e.contains("arena file has 0 bytes"), "{e}");
    }

    #[test]
    fn producers_write_into_slots_when_registered() {
        let arena = Arc::new(Arena::create().unwrap());
        let alloc: Arc<dyn BlobAlloc> = Arc::new(ArenaAlloc(Arc::clone(&arena)));
        hislam_msgs::set_blob_alloc(Some(Arc::downgrade(&alloc)));
        let b = Blob::try_build(921_600, |buf| {
            buf.fill(7);
            Ok::<(), String>(())
        })
        .unwrap();
        assert!(b.is_shared());
        assert_eq!(arena.in_use(), 1);
        assert!(b.iter().all(|&x| x == 7) && b.len() == 921_600);
        // Sending it is a reference to its slot, no copy.
        let (_, refs) = send(&arena, &frame(b.clone()));
        assert_eq!(refs, 1);
        assert_eq!(arena.in_use(), 1);
        // Small blobs and a failing fill.
        assert!(
            !Blob::try_build(10, |b| {
                b.fill(1);
                Ok::<(), ()>(())
            })
            .unwrap()
            .is_shared()
        );
        assert_eq!(Blob::try_build(8192, |_| Err("bad")), Err("bad"));
        // Once the allocator is gone, the heap is used.
        drop(alloc);
        let h = Blob::try_build(8192, |b| {
            b.fill(2);
            Ok::<(), ()>(())
        })
        .unwrap();
        assert!(!h.is_shared());
        hislam_msgs::set_blob_alloc(None);
    }

    #[test]
    fn full_classes_and_huge_blobs_fall_back_to_inline() {
        let arena = Arc::new(Arena::create().unwrap());
        let held: Vec<SlotMut> = (0..SLOTS).map(|_| arena.alloc(1 << 20).unwrap()).collect();
        assert!(arena.alloc(1 << 20).is_none());
        let p = frame(vec![3u8; 921_600].into());
        let (wire, refs) = send(&arena, &p);
        assert_eq!(refs, 0);
        assert!(wire.len() > 921_600);
        assert_eq!(recv(&arena, &wire).unwrap(), p);
        drop(held);
        assert_eq!(arena.in_use(), 0);
        assert!(arena.alloc(MAX_BLOB + 1).is_none());
        assert!(arena.alloc(MAX_BLOB).is_some());
    }
}
