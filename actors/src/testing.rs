//! Small actors for runtime tests (graphs, executors, recording, replay). They carry `Scalar`
//! messages and keep their state in plain fields, so snapshots are tiny.

use hislam_msgs::{Message, MsgType, Payload};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, Registry, parse_params,
};
use rand::Rng;
use serde::{Deserialize, Serialize};

/// Registers the `test.*` actor types.
pub fn register(r: &mut Registry) {
    r.register(COUNTER);
    r.register(SCALE);
    r.register(SUM);
    r.register(NOISE);
    r.register(FAIL_AT);
    r.register(PAD);
    r.register(ASK);
}

fn scalar(port: &str, msg: &Message) -> Result<f64, ActorError> {
    match &msg.payload {
        Payload::Scalar(x) => Ok(*x),
        other => Err(ActorError::input(
            port,
            format!("expected Scalar, got {}", other.msg_type()),
        )),
    }
}

fn snap<T: Serialize>(t: &T) -> Result<Vec<u8>, ActorError> {
    serde_json::to_vec(t).map_err(|e| ActorError::Snapshot(e.to_string()))
}

fn unsnap<T: for<'de> Deserialize<'de>>(b: &[u8]) -> Result<T, ActorError> {
    serde_json::from_slice(b).map_err(|e| ActorError::Snapshot(e.to_string()))
}

// ---------------------------------------------------------------------------------------------

/// Params of `test.counter`.
#[derive(Clone, Debug, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CounterParams {
    /// Number of messages to emit.
    pub count: u64,
    /// Time between messages in nanoseconds (stamp of message k = k * period_ns).
    #[serde(default = "default_period")]
    pub period_ns: i64,
    /// Value of message k = start + k.
    #[serde(default)]
    pub start: f64,
}

fn default_period() -> i64 {
    1_000_000
}

/// `test.counter`: a source emitting `count` scalars `start + k` on `out`, frame k.
#[derive(Serialize, Deserialize)]
pub struct Counter {
    p: CounterParams,
    next: u64,
}

const OUT_SCALAR: &[PortSpec] = &[PortSpec::required("out", MsgType::Scalar)];
const IN_SCALAR: &[PortSpec] = &[PortSpec::required("in", MsgType::Scalar)];

impl Actor for Counter {
    fn poll(&mut self, ctx: &mut Ctx) -> Result<bool, ActorError> {
        if self.next >= self.p.count {
            return Ok(false);
        }
        let k = self.next;
        ctx.emit_at(
            "out",
            k,
            k as i64 * self.p.period_ns,
            Payload::Scalar(self.p.start + k as f64),
        )?;
        self.next += 1;
        Ok(self.next < self.p.count)
    }
    fn step(&mut self, port: &str, _msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        Err(ActorError::input(port, "a source has no inputs"))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        snap(self)
    }
    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        *self = unsnap(state)?;
        Ok(())
    }
}

/// `test.counter` factory.
pub const COUNTER: ActorFactory = ActorFactory {
    type_name: "test.counter",
    doc: "Test source: emits `count` Scalars start+k on `out` (frame k, stamp k*period_ns)",
    inputs: &[],
    outputs: OUT_SCALAR,
    params_schema: || schemars::schema_for!(CounterParams),
    build: |t: &toml::Table, _b: &BuildCtx| -> Result<Box<dyn Actor>, ParamError> {
        let p: CounterParams = parse_params(t)?;
        Ok(Box::new(Counter { p, next: 0 }))
    },
};

// ---------------------------------------------------------------------------------------------

/// Params of `test.scale`.
#[derive(Clone, Debug, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct ScaleParams {
    /// Output = input * factor.
    pub factor: f64,
}

/// Environment variable read when a `test.scale` actor is **built**: `SEQ` makes it add 1000
/// to its output number `SEQ` (a deliberately changed actor, for replay-verification tests).
pub const SCALE_BUG_ENV: &str = "HISLAM_TEST_SCALE_BUG";

/// `test.scale`: multiplies each input scalar by `factor`.
#[derive(Serialize, Deserialize)]
pub struct Scale {
    factor: f64,
    done: u64,
    /// The deliberate change stands for code, not state: not part of the snapshot.
    #[serde(skip)]
    bug_at: Option<u64>,
}

impl Actor for Scale {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let mut y = scalar(port, msg)? * self.factor;
        if self.bug_at == Some(self.done) {
            y += 1000.0;
        }
        self.done += 1;
        ctx.emit("out", &msg.meta, Payload::Scalar(y))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        snap(self)
    }
    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        let bug_at = self.bug_at;
        *self = unsnap(state)?;
        self.bug_at = bug_at;
        Ok(())
    }
}

/// `test.scale` factory.
pub const SCALE: ActorFactory = ActorFactory {
    type_name: "test.scale",
    doc: "Test actor: out = in * factor",
    inputs: IN_SCALAR,
    outputs: OUT_SCALAR,
    params_schema: || schemars::schema_for!(ScaleParams),
    build: |t: &toml::Table, _b: &BuildCtx| -> Result<Box<dyn Actor>, ParamError> {
        let p: ScaleParams = parse_params(t)?;
        let bug_at = std::env::var(SCALE_BUG_ENV)
            .ok()
            .and_then(|v| v.trim().parse().ok());
        Ok(Box::new(Scale {
            factor: p.factor,
            done: 0,
            bug_at,
        }))
    },
};

// ---------------------------------------------------------------------------------------------

/// Params of `test.sum` (none).
#[derive(Clone, Debug, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NoParams {}

/// `test.sum`: fan-in of `a` (required) and `b` (optional). An input `x` on `a` adds `x` to the
/// total and emits the total on `out`; one on `b` sets total = total/2 - x and emits nothing
/// (so a feedback loop through `b` ends). Outputs depend on the order it consumed its inputs. At stop it emits the final total on `total`.
#[derive(Serialize, Deserialize, Default)]
pub struct Sum {
    total: f64,
    last: Option<hislam_msgs::Meta>,
}

impl Actor for Sum {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let x = scalar(port, msg)?;
        self.total = if port == "b" {
            self.total * 0.5 - x
        } else {
            self.total + x
        };
        self.last = Some(msg.meta);
        if port == "b" {
            return Ok(());
        }
        ctx.emit("out", &msg.meta, Payload::Scalar(self.total))
    }
    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        let meta = self.last.unwrap_or_default();
        ctx.emit("total", &meta, Payload::Scalar(self.total))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        snap(self)
    }
    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        *self = unsnap(state)?;
        Ok(())
    }
}

/// `test.sum` factory.
pub const SUM: ActorFactory = ActorFactory {
    type_name: "test.sum",
    doc: "Test fan-in: total += x on `a` (emitted on `out`), total = total/2 - x on `b` (not emitted); final total on `total` at stop",
    inputs: &[
        PortSpec::required("a", MsgType::Scalar),
        PortSpec::optional("b", MsgType::Scalar),
    ],
    outputs: &[
        PortSpec::required("out", MsgType::Scalar),
        PortSpec::optional("total", MsgType::Scalar),
    ],
    params_schema: || schemars::schema_for!(NoParams),
    build: |t: &toml::Table, _b: &BuildCtx| -> Result<Box<dyn Actor>, ParamError> {
        let _: NoParams = parse_params(t)?;
        Ok(Box::new(Sum::default()))
    },
};

// ---------------------------------------------------------------------------------------------

/// Params of `test.noise`.
#[derive(Clone, Debug, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct NoiseParams {
    /// Half-width of the uniform noise added to each input.
    #[serde(default = "one")]
    pub amplitude: f64,
}

fn one() -> f64 {
    1.0
}

/// `test.noise`: adds uniform noise from the actor's seeded generator (shows that replay
/// reproduces randomness).
pub struct Noise {
    amplitude: f64,
}

impl Actor for Noise {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let x = scalar(port, msg)?;
        let a = self.amplitude;
        let n: f64 = ctx.rng().random_range(-a..=a);
        ctx.emit("out", &msg.meta, Payload::Scalar(x + n))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Err(ActorError::Snapshot(
            "test.noise does not snapshot its generator".into(),
        ))
    }
    fn restore(&mut self, _state: &[u8]) -> Result<(), ActorError> {
        Err(ActorError::Snapshot(
            "test.noise does not snapshot its generator".into(),
        ))
    }
}

/// `test.noise` factory.
pub const NOISE: ActorFactory = ActorFactory {
    type_name: "test.noise",
    doc: "Test actor: out = in + uniform(-amplitude, amplitude) from the actor's seeded generator",
    inputs: IN_SCALAR,
    outputs: OUT_SCALAR,
    params_schema: || schemars::schema_for!(NoiseParams),
    build: |t: &toml::Table, _b: &BuildCtx| -> Result<Box<dyn Actor>, ParamError> {
        let p: NoiseParams = parse_params(t)?;
        Ok(Box::new(Noise {
            amplitude: p.amplitude,
        }))
    },
};

// ---------------------------------------------------------------------------------------------

/// Params of `test.fail_at`.
#[derive(Clone, Debug, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct FailAtParams {
    /// Fail when consuming the input with this sequence number.
    pub seq: u64,
    /// `"error"` (return an error) or `"panic"`.
    #[serde(default = "default_mode")]
    pub mode: String,
}

fn default_mode() -> String {
    "error".into()
}

/// `test.fail_at`: passes scalars through and fails at input `seq`.
#[derive(Serialize, Deserialize)]
pub struct FailAt {
    p: FailAtParams,
}

impl Actor for FailAt {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let x = scalar(port, msg)?;
        if msg.meta.seq == self.p.seq {
            if self.p.mode == "panic" {
                panic!("test.fail_at: deliberate panic at seq {}", msg.meta.seq);
            }
            return Err(ActorError::failed(format!(
                "deliberate failure at seq {}",
                msg.meta.seq
            )));
        }
        ctx.emit("out", &msg.meta, Payload::Scalar(x))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        snap(self)
    }
    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        *self = unsnap(state)?;
        Ok(())
    }
}

/// `test.fail_at` factory.
pub const FAIL_AT: ActorFactory = ActorFactory {
    type_name: "test.fail_at",
    doc: "Test actor: passes Scalars through; fails (error or panic) at input seq `seq`",
    inputs: IN_SCALAR,
    outputs: OUT_SCALAR,
    params_schema: || schemars::schema_for!(FailAtParams),
    build: |t: &toml::Table, _b: &BuildCtx| -> Result<Box<dyn Actor>, ParamError> {
        let p: FailAtParams = parse_params(t)?;
        if p.mode != "error" && p.mode != "panic" {
            return Err(ParamError::new(
                Some("mode"),
                format!("expected \"error\" or \"panic\", found \"{}\"", p.mode),
            ));
        }
        Ok(Box::new(FailAt { p }))
    },
};

// ---------------------------------------------------------------------------------------------

/// Params of `test.pad`.
#[derive(Clone, Debug, Deserialize, Serialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PadParams {
    /// Payload size in bytes.
    pub bytes: usize,
}

/// `test.pad`: turns each scalar into a `bytes`-long Bytes payload (byte i = (x + i) mod 256),
/// for recorder and transport benchmarks.
pub struct Pad {
    bytes: usize,
}

impl Actor for Pad {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let x = scalar(port, msg)? as i64;
        let data: Vec<u8> = (0..self.bytes)
            .map(|i| (x.wrapping_add(i as i64) & 0xff) as u8)
            .collect();
        ctx.emit("out", &msg.meta, Payload::Bytes(data))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        Ok(Vec::new())
    }
    fn restore(&mut self, _state: &[u8]) -> Result<(), ActorError> {
        Ok(())
    }
}

/// `test.pad` factory.
pub const PAD: ActorFactory = ActorFactory {
    type_name: "test.pad",
    doc: "Test actor: each Scalar in becomes a `bytes`-long Bytes message out",
    inputs: IN_SCALAR,
    outputs: &[PortSpec::required("out", MsgType::Bytes)],
    params_schema: || schemars::schema_for!(PadParams),
    build: |t: &toml::Table, _b: &BuildCtx| -> Result<Box<dyn Actor>, ParamError> {
        let p: PadParams = parse_params(t)?;
        Ok(Box::new(Pad { bytes: p.bytes }))
    },
};

// ---------------------------------------------------------------------------------------------

/// `test.ask`: a requester around a feedback cycle. Each input `x` on `a` is queued; while no
/// request is outstanding the oldest queued `x` is sent on `req` and the actor awaits the reply
/// on `reply` (a feedback edge); the reply `y` gives `x + y` on `out`. At the end of input one
/// last request (`-1`) is sent, its reply emitted on `out`, and `stop` emits the number of
/// replies on `count`. Its outputs do not depend on how `a` and `reply` interleave.
#[derive(Serialize, Deserialize, Default)]
pub struct Ask {
    queue: std::collections::VecDeque<(hislam_msgs::Meta, f64)>,
    outstanding: Option<(hislam_msgs::Meta, f64)>,
    ended: bool,
    final_sent: bool,
    replies: u64,
}

impl Ask {
    fn next(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.outstanding.is_some() {
            return Ok(());
        }
        let job = match self.queue.pop_front() {
            Some(j) => j,
            None if self.ended && !self.final_sent => {
                self.final_sent = true;
                (hislam_msgs::Meta::default(), -1.0)
            }
            None => return Ok(()),
        };
        ctx.emit("req", &job.0, Payload::Scalar(job.1))?;
        self.outstanding = Some(job);
        Ok(())
    }
}

impl Actor for Ask {
    fn step(&mut self, port: &str, msg: &Message, ctx: &mut Ctx) -> Result<(), ActorError> {
        let x = scalar(port, msg)?;
        if port == "reply" {
            let Some((meta, q)) = self.outstanding.take() else {
                return Err(ActorError::input(port, "a reply without a request"));
            };
            self.replies += 1;
            ctx.emit("out", &meta, Payload::Scalar(q + x))?;
        } else {
            self.queue.push_back((msg.meta, x));
        }
        self.next(ctx)
    }
    fn flush(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        self.ended = true;
        self.next(ctx)
    }
    fn awaiting_feedback(&self) -> bool {
        self.outstanding.is_some()
    }
    fn stop(&mut self, ctx: &mut Ctx) -> Result<(), ActorError> {
        if self.outstanding.is_some() || !self.queue.is_empty() {
            return Err(ActorError::failed("stopped with a request outstanding"));
        }
        ctx.emit_at("count", 0, 0, Payload::Scalar(self.replies as f64))
    }
    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        snap(self)
    }
    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        *self = unsnap(state)?;
        Ok(())
    }
}

/// `test.ask` factory.
pub const ASK: ActorFactory = ActorFactory {
    type_name: "test.ask",
    doc: "Test requester: sends each `a` input on `req`, awaits the feedback `reply`, emits x + y on `out`; a last request at end of input; reply count on `count` at stop",
    inputs: &[
        PortSpec::required("a", MsgType::Scalar),
        PortSpec::optional("reply", MsgType::Scalar),
    ],
    outputs: &[
        PortSpec::required("req", MsgType::Scalar),
        PortSpec::optional("out", MsgType::Scalar),
        PortSpec::optional("count", MsgType::Scalar),
    ],
    params_schema: || schemars::schema_for!(NoParams),
    build: |t: &toml::Table, _b: &BuildCtx| -> Result<Box<dyn Actor>, ParamError> {
        let _: NoParams = parse_params(t)?;
        Ok(Box::new(Ask::default()))
    },
};

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Snapshots written as JSON restore every f64 bit for bit (serde_json's default parser is
    /// off by one ulp for some 17-digit values: with it a resumed `test.sum` diverged in about 1
    /// of 20 runs; the workspace enables `float_roundtrip`).
    #[test]
    fn json_snapshots_restore_f64_exactly() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut bad = 0;
        for _ in 0..200_000 {
            let total: f64 = rng.random_range(-1e4..1e4) * rng.random::<f64>();
            let s = Sum { total, last: None };
            let back: Sum = unsnap(&snap(&s).unwrap()).unwrap();
            if back.total.to_bits() != total.to_bits() {
                bad += 1;
            }
        }
        assert_eq!(
            bad, 0,
            "{bad} of 200000 totals changed in a JSON snapshot round trip"
        );
    }
}
