//! Helpers for driving actors by hand in unit tests.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

use hislam_msgs::{Message, Meta};
use hislam_runtime::{Actor, ActorError, ActorFactory, BuildCtx, Ctx, Emitted};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A temporary directory removed on drop.
pub struct TempDir(pub PathBuf);

impl TempDir {
    pub fn new(tag: &str) -> TempDir {
        static N: AtomicU64 = AtomicU64::new(0);
        let p = std::env::temp_dir().join(format!(
            "hislam-test-{tag}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap();
        TempDir(p)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// The shared data directory (`HISLAM_DATA` or `<workspace>/../shared/data`); panics with a clear
/// message when missing (tests must not pass silently without data).
pub fn data_dir(sub: &str) -> PathBuf {
    let base = std::env::var_os("HISLAM_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../shared/data"));
    let p = base.join(sub);
    assert!(
        p.is_dir(),
        "test data {} is missing: set HISLAM_DATA or check out the repo beside shared/",
        p.display()
    );
    p
}

/// Builds an actor from a TOML params string.
pub fn build(f: &ActorFactory, params: &str, ctx: &BuildCtx) -> Result<Box<dyn Actor>, String> {
    let t: toml::Table = params.parse().map_err(|e| format!("{e}"))?;
    (f.build)(&t, ctx).map_err(|e| e.to_string())
}

/// Drives one actor: runs a call with a fresh Ctx and returns what it emitted.
pub struct Harness {
    pub factory: ActorFactory,
    pub actor: Box<dyn Actor>,
    rng: ChaCha8Rng,
    pub warnings: Vec<String>,
    seq: u64,
}

impl Harness {
    pub fn new(factory: ActorFactory, actor: Box<dyn Actor>) -> Harness {
        Harness {
            factory,
            actor,
            rng: ChaCha8Rng::seed_from_u64(7),
            warnings: Vec::new(),
            seq: 0,
        }
    }

    fn call<R>(
        &mut self,
        f: impl FnOnce(&mut dyn Actor, &mut Ctx) -> Result<R, ActorError>,
    ) -> Result<(R, Vec<Emitted>), ActorError> {
        let mut emitted = Vec::new();
        let outputs = self.factory.outputs;
        let mut ctx = Ctx::new(
            "test",
            outputs,
            &mut emitted,
            &mut self.rng,
            &mut self.warnings,
        );
        let r = f(self.actor.as_mut(), &mut ctx)?;
        Ok((r, emitted))
    }

    pub fn start(&mut self) -> Result<Vec<Emitted>, ActorError> {
        self.call(|a, c| a.start(c)).map(|(_, e)| e)
    }

    /// Polls a source until it is exhausted (or `limit` polls).
    pub fn drain(&mut self, limit: usize) -> Result<Vec<Emitted>, ActorError> {
        let mut all = Vec::new();
        for _ in 0..limit {
            let (more, e) = self.call(|a, c| a.poll(c))?;
            all.extend(e);
            if !more {
                break;
            }
        }
        Ok(all)
    }

    pub fn step(&mut self, port: &str, e: &Emitted) -> Result<Vec<Emitted>, ActorError> {
        let msg = Message {
            meta: Meta {
                seq: self.seq,
                frame: e.frame,
                stamp_ns: e.stamp_ns,
            },
            payload: e.payload.clone(),
        };
        self.seq += 1;
        self.call(|a, c| a.step(port, &msg, c)).map(|(_, e)| e)
    }

    pub fn stop(&mut self) -> Result<Vec<Emitted>, ActorError> {
        self.call(|a, c| a.stop(c)).map(|(_, e)| e)
    }
}

/// The error of a build that must fail.
pub fn build_err(f: &ActorFactory, params: &str, ctx: &BuildCtx) -> String {
    match build(f, params, ctx) {
        Ok(_) => panic!("{} built with params {params:?}", f.type_name),
        Err(e) => e,
    }
}
