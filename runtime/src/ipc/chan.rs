//! One side of a request/reply pair of iceoryx2 publish-subscribe services on `[u8]` slices.

use std::fmt::Debug;
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use hislam_msgs::{MIN_SHARED, Payload, SharedBytes};

use iceoryx2::port::{BackpressureAction, BackpressureInfo};
use iceoryx2::prelude::*;
use iceoryx2::sample::Sample;
use serde::Serialize;

use super::IpcError;
use super::arena::{Arena, RefEncoder, decode_refs};
use super::wire::{self, FLAG_BLOB_REFS, MAGIC, VERSION, WireHeader};

/// The iceoryx2 service flavour: inter-process, ports usable from any thread.
pub(crate) type Svc = ipc_threadsafe::Service;
type Pub = iceoryx2::port::publisher::Publisher<Svc, [u8], WireHeader>;
type Sub = iceoryx2::port::subscriber::Subscriber<Svc, [u8], WireHeader>;
type Factory =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<Svc, [u8], WireHeader>;
type EventFactory = iceoryx2::service::port_factory::event::PortFactory<Svc>;
type Notifier = iceoryx2::port::notifier::Notifier<Svc>;
type Listener = iceoryx2::port::listener::Listener<Svc>;
/// A received sample (its payload lives in shared memory until dropped).
pub(crate) type InSample = Sample<Svc, [u8], WireHeader>;

/// Slots in a receiver's queue. The protocol has at most one request in flight per channel, so
/// request queues never fill; a reply queue fills when an actor emits more than this many
/// messages in one call faster than the proxy reads them, and then the sender blocks (never drops).
pub(crate) const QUEUE: usize = 8;
/// Samples a subscriber may hold at once (`subscriber_max_borrowed_samples` of every service).
/// Received payloads borrow their large buffers from the sample ([`Duplex::decode`]), so a
/// sample stays borrowed while any message decoded from it is alive; one slot is kept for the
/// sample being received, and once `MAX_BORROWED - 1` are held, further payloads are copied.
pub(crate) const MAX_BORROWED: usize = 8;
/// Longest a send waits on a full queue before failing.
const SEND_GIVE_UP: Duration = Duration::from_secs(10);
/// First slice size of a publisher's data segment; it grows by powers of two on demand.
const INITIAL_SLICE: usize = 4096;

/// Creates an iceoryx2 node for this process with iceoryx2's own signal handling disabled (the
/// `hislam` binary keeps its normal Ctrl-C behaviour).
///
/// iceoryx2's own log output is limited to errors unless `IOX2_LOG_LEVEL` says otherwise (it
/// otherwise warns on every start that no iceoryx2 config file exists, which is normal here).
pub(crate) fn node() -> Result<Node<Svc>, IpcError> {
    static QUIET: std::sync::Once = std::sync::Once::new();
    QUIET.call_once(|| set_log_level_from_env_or(LogLevel::Error));
    NodeBuilder::new()
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<Svc>()
        .map_err(|e| IpcError::iceoryx("create node", e))
}

fn service_name(name: &str) -> Result<ServiceName, IpcError> {
    ServiceName::new(name).map_err(|e| IpcError::iceoryx(&format!("service name `{name}`"), e))
}

/// Creates (`create = true`, the proxy side) or opens a service.
fn service(node: &Node<Svc>, name: &str, create: bool) -> Result<Factory, IpcError> {
    let sn = service_name(name)?;
    let b = node
        .service_builder(&sn)
        .publish_subscribe::<[u8]>()
        .user_header::<WireHeader>();
    if create {
        b.enable_safe_overflow(false)
            .history_size(0)
            .subscriber_max_buffer_size(QUEUE)
            .subscriber_max_borrowed_samples(MAX_BORROWED)
            .max_publishers(1)
            .max_subscribers(1)
            .create()
            .map_err(|e| IpcError::iceoryx(&format!("create service `{name}`"), e))
    } else {
        b.open()
            .map_err(|e| IpcError::iceoryx(&format!("open service `{name}`"), e))
    }
}

/// Notifiers allowed on a wake-up event (one is used; one spare for a tap).
const MAX_NOTIFIERS: usize = 2;

/// Creates (proxy side) or opens the event service `name`.
fn event_service(node: &Node<Svc>, name: &str, create: bool) -> Result<EventFactory, IpcError> {
    let sn = service_name(name)?;
    let b = node.service_builder(&sn).event();
    if create {
        b.max_notifiers(MAX_NOTIFIERS)
            .max_listeners(1)
            .create()
            .map_err(|e| IpcError::iceoryx(&format!("create event `{name}`"), e))
    } else {
        b.open()
            .map_err(|e| IpcError::iceoryx(&format!("open event `{name}`"), e))
    }
}

/// The listening end of a wake-up event: a receiver blocks on it instead of polling.
pub(crate) struct Wake {
    _service: EventFactory,
    listener: Listener,
}

impl Wake {
    fn new(node: &Node<Svc>, name: &str, create: bool) -> Result<Wake, IpcError> {
        let service = event_service(node, name, create)?;
        let listener = service
            .listener_builder()
            .create()
            .map_err(|e| IpcError::iceoryx(&format!("listener on `{name}`"), e))?;
        Ok(Wake {
            _service: service,
            listener,
        })
    }

    /// Blocks until a notification arrives or `timeout` passes; drains pending notifications.
    fn wait(&self, timeout: Duration) -> Result<(), IpcError> {
        self.listener
            .timed_wait(|_| {}, timeout)
            .map(|_| ())
            .map_err(|e| IpcError::iceoryx("wait for wake-up", e))
    }
}

/// Sends on one service and receives on another.
pub(crate) struct Duplex {
    /// Service handles, kept so the services live as long as the ports.
    _services: [Factory; 2],
    publisher: Pub,
    subscriber: Sub,
    /// Wakes the receiver of `out` after each send.
    _wake_service: EventFactory,
    notifier: Notifier,
    /// Where this side waits for samples on `inp`.
    pub(crate) wake: Wake,
    /// The outgoing service's name, for error messages.
    pub(crate) out_name: String,
    /// Received samples currently kept alive by decoded payloads ([`HeldSample`]).
    held: Arc<AtomicUsize>,
    /// The run's blob arena, when this process maps one: received references resolve in it.
    arena: Option<Arc<Arena>>,
    /// Payloads sent on `out` carry their large blobs as arena references (the peer maps the
    /// same arena; see [`Duplex::send_payload`]).
    send_refs: AtomicBool,
}

/// A received sample kept alive because a decoded payload borrows its bytes. Dropping the last
/// payload that borrows from it releases the sample to its publisher.
struct HeldSample {
    /// Only kept alive (never touched again); the mutex makes the holder `Sync`.
    _sample: Mutex<InSample>,
    /// Address and length of the sample's payload, read once at receipt (the payload's memory
    /// does not move while the sample lives).
    addr: usize,
    len: usize,
    /// The owning [`Duplex`]'s count of held samples.
    held: Arc<AtomicUsize>,
}

impl Debug for HeldSample {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "HeldSample({} bytes)", self.len)
    }
}

impl SharedBytes for HeldSample {
    fn bytes(&self) -> &[u8] {
        // SAFETY: `addr..addr + len` is the payload of `_sample`, read-only shared memory that
        // stays mapped and unchanged while the sample is alive (a publisher never writes a
        // sample after sending it; iceoryx2 reuses the chunk only after the sample is dropped),
        // and the sample lives as long as `self`.
        unsafe { std::slice::from_raw_parts(self.addr as *const u8, self.len) }
    }
}

impl Drop for HeldSample {
    fn drop(&mut self) {
        self.held.fetch_sub(1, Ordering::AcqRel);
    }
}

impl Duplex {
    /// Opens (or, with `create`, creates) `out` for sending and `inp` for receiving, and the event
    /// services of the same names: after each send, the event `out` is notified; this side
    /// waits on the event `inp`. `alive` is consulted while a send is blocked on a full queue:
    /// when it returns false, the send fails.
    pub(crate) fn new(
        node: &Node<Svc>,
        out: &str,
        inp: &str,
        create: bool,
        alive: impl Fn() -> bool + Send + 'static,
    ) -> Result<Duplex, IpcError> {
        let wake_service = event_service(node, out, create)?;
        let wake = Wake::new(node, inp, create)?;
        let notifier = wake_service
            .notifier_builder()
            .create()
            .map_err(|e| IpcError::iceoryx(&format!("notifier on `{out}`"), e))?;
        let out_service = service(node, out, create)?;
        let in_service = service(node, inp, create)?;
        let publisher = out_service
            .publisher_builder()
            .initial_max_slice_len(INITIAL_SLICE)
            .allocation_strategy(AllocationStrategy::PowerOfTwo)
            .backpressure_strategy(BackpressureStrategy::RetryUntilDelivered)
            .set_backpressure_handler(move |info: &BackpressureInfo| {
                // Check the peer every ~1000 retries; give up once it is gone, or when it has
                // not taken a sample for SEND_GIVE_UP (a peer that reads its queue never
                // blocks a sender that long; this only fires when the peer is stuck).
                if info.retries % 1024 == 1023 && (!alive() || info.elapsed_time > SEND_GIVE_UP) {
                    BackpressureAction::DiscardDataAndFail
                } else {
                    BackpressureAction::Retry
                }
            })
            .create()
            .map_err(|e| IpcError::iceoryx(&format!("publisher on `{out}`"), e))?;
        let subscriber = in_service
            .subscriber_builder()
            .buffer_size(QUEUE)
            .create()
            .map_err(|e| IpcError::iceoryx(&format!("subscriber on `{inp}`"), e))?;
        Ok(Duplex {
            _services: [out_service, in_service],
            publisher,
            subscriber,
            _wake_service: wake_service,
            notifier,
            wake,
            out_name: out.to_string(),
            held: Arc::new(AtomicUsize::new(0)),
            arena: None,
            send_refs: AtomicBool::new(false),
        })
    }

    /// Resolves received arena references in `arena` (and allows sending them, see
    /// [`Duplex::set_send_refs`]).
    pub(crate) fn with_arena(mut self, arena: Option<Arc<Arena>>) -> Duplex {
        self.arena = arena;
        self
    }

    /// Sends large blobs of payloads as arena references from now on (only when the peer maps
    /// this side's arena: it said so in Ready, or it is the runner that created it).
    pub(crate) fn set_send_refs(&self, on: bool) {
        self.send_refs
            .store(on && self.arena.is_some(), Ordering::Relaxed);
    }

    /// Sends a Step or Emit sample carrying `payload`: in the reference encoding (header flag
    /// [`FLAG_BLOB_REFS`]) when [`Duplex::set_send_refs`] is on, so that blobs already in the
    /// arena travel as 24-byte references and other large blobs are copied into it once;
    /// otherwise the plain postcard encoding. Returns the number of receivers reached.
    pub(crate) fn send_payload(
        &self,
        mut header: WireHeader,
        payload: &Payload,
    ) -> Result<usize, IpcError> {
        let arena = match &self.arena {
            Some(a) if self.send_refs.load(Ordering::Relaxed) => a,
            _ => return self.send_ser(header, payload),
        };
        header.flags |= FLAG_BLOB_REFS;
        let enc = Rc::new(RefEncoder::new(Arc::clone(arena)));
        self.send_encoded(header, payload, Some(&enc))
    }

    /// Decodes the postcard `Payload` of a received sample. Large byte buffers (frame pixels,
    /// compressed images; see [`Payload::decode_shared`]) borrow the sample instead of being
    /// copied, and keep it alive; when [`MAX_BORROWED`]` - 1` samples are already held, or the
    /// payload is small, it is decoded by copying and the sample is released at once. Either
    /// way the value is the same. A sample flagged [`FLAG_BLOB_REFS`] is in the reference
    /// encoding: its arena references become blobs that hold their slots (no copy either).
    pub(crate) fn decode(&self, sample: InSample) -> Result<Payload, String> {
        if sample.user_header().flags & FLAG_BLOB_REFS != 0 {
            let Some(arena) = &self.arena else {
                return Err("payload refers to a blob arena this process does not map".into());
            };
            return decode_refs(arena, || self.decode_plain(sample));
        }
        self.decode_plain(sample).map_err(|e| e.to_string())
    }

    fn decode_plain(&self, sample: InSample) -> Result<Payload, hislam_msgs::CodecError> {
        let len = sample.payload().len();
        let held = self.held.load(Ordering::Acquire);
        if len < MIN_SHARED || held + 1 >= MAX_BORROWED {
            return Payload::decode(sample.payload());
        }
        let addr = sample.payload().as_ptr() as usize;
        self.held.fetch_add(1, Ordering::AcqRel);
        let source: Arc<dyn SharedBytes> = Arc::new(HeldSample {
            _sample: Mutex::new(sample),
            addr,
            len,
            held: Arc::clone(&self.held),
        });
        Payload::decode_shared(&source)
    }

    /// Sends a sample whose payload is the postcard encoding of `value`, written straight into
    /// the loaned shared memory. Returns the number of receivers reached.
    pub(crate) fn send_ser<T: Serialize + ?Sized>(
        &self,
        header: WireHeader,
        value: &T,
    ) -> Result<usize, IpcError> {
        self.send_encoded(header, value, None)
    }

    /// Sizes the encoding of `value` (a counting pass), loans exactly that much, encodes into it
    /// and sends. With `refs`, both passes run in the reference encoding (the second repeats the
    /// first's decisions), and once the sample has reached a receiver the references' counts are
    /// handed over (before the notification, which may fail); unsent, they are released.
    fn send_encoded<T: Serialize + ?Sized>(
        &self,
        header: WireHeader,
        value: &T,
        refs: Option<&Rc<RefEncoder>>,
    ) -> Result<usize, IpcError> {
        let pass = |f: &mut dyn FnMut() -> postcard::Result<usize>| match refs {
            Some(enc) => hislam_msgs::with_ref_encoder(enc.clone(), f),
            None => f(),
        };
        let n = pass(&mut || wire::encoded_len(value)).map_err(IpcError::Codec)?;
        if let Some(enc) = refs {
            enc.rewind();
        }
        let mut sample = self
            .publisher
            .loan_slice_uninit(n)
            .map_err(|e| IpcError::iceoryx(&format!("loan {n} bytes on `{}`", self.out_name), e))?;
        *sample.user_header_mut() = header;
        let written = pass(&mut || wire::encode_into(value, sample.payload_mut()))
            .map_err(IpcError::Codec)?;
        if written != n {
            return Err(IpcError::Protocol(format!(
                "postcard wrote {written} bytes, sized {n}"
            )));
        }
        // SAFETY: `encode_into` initialised all `n` bytes of the slice (checked just above).
        let sample = unsafe { sample.assume_init() };
        let reached = sample
            .send()
            .map_err(|e| IpcError::iceoryx(&format!("send on `{}`", self.out_name), e))?;
        if let Some(enc) = refs
            && reached > 0
        {
            enc.commit();
        }
        self.notify()?;
        Ok(reached)
    }

    fn notify(&self) -> Result<(), IpcError> {
        self.notifier
            .notify()
            .map(|_| ())
            .map_err(|e| IpcError::iceoryx(&format!("notify for `{}`", self.out_name), e))
    }

    /// Sends a sample whose payload is `bytes` (one copy into shared memory).
    pub(crate) fn send_raw(&self, header: WireHeader, bytes: &[u8]) -> Result<usize, IpcError> {
        let mut sample = self.publisher.loan_slice_uninit(bytes.len()).map_err(|e| {
            IpcError::iceoryx(
                &format!("loan {} bytes on `{}`", bytes.len(), self.out_name),
                e,
            )
        })?;
        *sample.user_header_mut() = header;
        let sample = sample.write_from_slice(bytes);
        let n = sample
            .send()
            .map_err(|e| IpcError::iceoryx(&format!("send on `{}`", self.out_name), e))?;
        self.notify()?;
        Ok(n)
    }

    /// Takes the next received sample, if any, after checking magic and version.
    pub(crate) fn try_recv(&self) -> Result<Option<InSample>, IpcError> {
        let Some(s) = self
            .subscriber
            .receive()
            .map_err(|e| IpcError::iceoryx("receive", e))?
        else {
            return Ok(None);
        };
        let h = s.user_header();
        if h.magic != MAGIC || h.version != VERSION {
            return Err(IpcError::Protocol(format!(
                "sample with magic {:#x} version {} (want {MAGIC:#x} version {VERSION})",
                h.magic, h.version
            )));
        }
        Ok(Some(s))
    }
}

/// Waiting for samples: spins (yielding the core) for the first [`SPIN`], then blocks on the
/// wake-up event for at most [`TICK`] at a time, so callers can run slow checks (is the peer
/// alive? timed out?) at least once per tick. A peer that does not notify is still served, with
/// up to one tick of extra latency.
pub(crate) struct Backoff {
    since: Instant,
    spin: Duration,
}

/// How long [`Backoff`] spins before it blocks, by default (see [`super::set_spin`]).
pub(crate) const DEFAULT_SPIN: Duration = Duration::from_micros(20);
/// Environment variable that sets the spin time of a process, in microseconds (the runner passes
/// its own setting to the hosts it starts).
pub(crate) const SPIN_ENV: &str = "HISLAM_IPC_SPIN_US";
/// The spin time in microseconds, or `u64::MAX` until set or read from [`SPIN_ENV`].
static SPIN_US: AtomicU64 = AtomicU64::new(u64::MAX);

/// Sets this process's spin time (whole microseconds).
pub(crate) fn set_spin(spin: Duration) {
    SPIN_US.store(
        u64::try_from(spin.as_micros()).unwrap_or(u64::MAX - 1),
        Ordering::Relaxed,
    );
}

/// This process's spin time: as set, else from [`SPIN_ENV`], else [`DEFAULT_SPIN`].
pub(crate) fn spin() -> Duration {
    let us = SPIN_US.load(Ordering::Relaxed);
    if us != u64::MAX {
        return Duration::from_micros(us);
    }
    let d = std::env::var(SPIN_ENV)
        .ok()
        .and_then(|v| v.trim().parse::<u64>().ok())
        .map_or(DEFAULT_SPIN, Duration::from_micros);
    set_spin(d);
    d
}

/// Longest single block on a wake-up event.
pub(crate) const TICK: Duration = Duration::from_millis(1);

impl Backoff {
    pub(crate) fn new() -> Backoff {
        Backoff {
            since: Instant::now(),
            spin: spin(),
        }
    }
    /// Waits a little; returns true when past the spinning phase (a good time for slow checks).
    pub(crate) fn wait(&mut self, wake: &Wake) -> Result<bool, IpcError> {
        if self.since.elapsed() < self.spin {
            std::thread::yield_now();
            Ok(false)
        } else {
            wake.wait(TICK)?;
            Ok(true)
        }
    }
    pub(crate) fn reset(&mut self) {
        self.since = Instant::now();
    }
}

impl IpcError {
    pub(crate) fn iceoryx(what: &str, e: impl Debug) -> IpcError {
        IpcError::Iceoryx(format!("{what}: {e:?}"))
    }
}
