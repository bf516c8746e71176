//! `sink.keyframes`: writes the final keyframe set of a run (diagnostics and robustness tests).
//!
//! Input `keyframes: Keyframe` (the frontend's keyframe stream: estimates re-emitted as they
//! change, `status = Removed` withdraws one). At `stop` it writes `path` (default
//! `keyframes.txt`, relative to the run's output directory): a header comment with the number of
//! messages, of `Removed` messages and of non-finite inverse-depth values seen in *any* message,
//! then one line per keyframe still active at the end, in frame order:
//! `frame stamp_s tx ty tz qx qy qz qw min_d max_d mean_d` (pose `T_wc`, translation in the run's
//! scale; `d` the coarse inverse depth, over its finite values).
//!
//! Optional input `depth: Depth` (sensor depth aligned with the tracker's frames: `pre.depth`):
//! each frame's depth sampled at the coarse pixels `(8u, 8v)`. At `stop` the header then also
//! holds the final keyframes' depth accuracy (spec §12.5) against it, after one median scale
//! per run (`s = median(z* / z)`, so monocular runs are comparable; about 1 for a metric run):
//! `# depth abs_rel A abs_diff_m D delta_1.25 P scale S kf_abs_rel B pixels N keyframes K`,
//! where `kf_abs_rel` scales each keyframe by its own median instead (the depth maps' shape,
//! without the monocular scale drift between keyframes) and `kf_median_rel` is the median of
//! those relative errors (robust to the unconstrained pixels a monocular BA leaves at its
//! depth bounds).

use std::collections::BTreeMap;
use std::path::PathBuf;

use hislam_msgs::{KeyframeStatus, Message, MsgType, Payload, Pose};
use hislam_runtime::{
    Actor, ActorError, ActorFactory, BuildCtx, Ctx, ParamError, PortSpec, parse_params,
};
use serde::{Deserialize, Serialize};

use crate::sinks::{format_stamp, write_atomic};

/// Parameters of `sink.keyframes`.
#[derive(Clone, Debug, PartialEq, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct KeyframeSinkParams {
    /// Output file, relative to the run's output directory.
    #[serde(default = "default_path")]
    pub path: PathBuf,
}

fn default_path() -> PathBuf {
    PathBuf::from("keyframes.txt")
}

const INPUTS: &[PortSpec] = &[
    PortSpec::required("keyframes", MsgType::Keyframe),
    PortSpec::optional("depth", MsgType::Depth),
];

/// The `sink.keyframes` actor type.
pub const FACTORY: ActorFactory = ActorFactory {
    type_name: "sink.keyframes",
    doc: "Writes the final keyframes (pose, inverse-depth range) and counts of non-finite depths",
    inputs: INPUTS,
    outputs: &[],
    params_schema: || schemars::schema_for!(KeyframeSinkParams),
    build: |table, ctx| Ok(Box::new(KeyframeSink::from_params(table, ctx)?)),
};

#[derive(Debug, Default, Serialize, Deserialize)]
struct State {
    /// Frame index -> (stamp ns, pose `T_wc`, [min, max, mean] of the finite inverse depths).
    active: BTreeMap<u64, (i64, Pose, [f64; 3])>,
    /// Frame index -> the latest coarse inverse depth of an active keyframe.
    inv_depth: BTreeMap<u64, Vec<f32>>,
    /// Frame index -> sensor depth (m) at the coarse pixels `(8u, 8v)`, row-major.
    sensor: BTreeMap<u64, Vec<f32>>,
    messages: u64,
    removed: u64,
    nonfinite: u64,
}

/// The `sink.keyframes` actor.
#[derive(Debug)]
pub struct KeyframeSink {
    path: PathBuf,
    st: State,
}

impl KeyframeSink {
    pub fn from_params(table: &toml::Table, ctx: &BuildCtx) -> Result<KeyframeSink, ParamError> {
        let p: KeyframeSinkParams = parse_params(table)?;
        let path = ctx.output_path(&p.path);
        Ok(KeyframeSink {
            path,
            st: State::default(),
        })
    }
}

impl KeyframeSink {
    /// The depth-accuracy header line (module docs), when sensor depth met final keyframes.
    fn depth_line(&self) -> Option<String> {
        let mut pairs: Vec<(f64, f64)> = Vec::new();
        let mut keyframes = 0;
        let (mut kf_rel, mut kf_n) = (0.0, 0usize);
        let mut kf_rels: Vec<f64> = Vec::new();
        for (f, d) in &self.st.inv_depth {
            let Some(z) = self.st.sensor.get(f).filter(|z| z.len() == d.len()) else {
                continue;
            };
            let kp: Vec<(f64, f64)> = d
                .iter()
                .zip(z)
                .filter(|(d, z)| d.is_finite() && **d > 0.0 && z.is_finite() && **z > 0.0)
                .map(|(d, z)| (1.0 / *d as f64, *z as f64))
                .collect();
            if kp.is_empty() {
                continue;
            }
            keyframes += 1;
            let mut r: Vec<f64> = kp.iter().map(|(e, g)| g / e).collect();
            r.sort_by(f64::total_cmp);
            let sk = r[r.len() / 2];
            kf_rels.extend(kp.iter().map(|(e, g)| (e * sk - g).abs() / g));
            kf_rel += kp.iter().map(|(e, g)| (e * sk - g).abs() / g).sum::<f64>();
            kf_n += kp.len();
            pairs.extend(kp);
        }
        if pairs.is_empty() {
            return None;
        }
        let mut ratios: Vec<f64> = pairs.iter().map(|(e, g)| g / e).collect();
        ratios.sort_by(f64::total_cmp);
        let s = ratios[ratios.len() / 2];
        kf_rels.sort_by(f64::total_cmp);
        let kf_median = kf_rels.get(kf_rels.len() / 2).copied().unwrap_or(f64::NAN);
        let n = pairs.len() as f64;
        let (mut rel, mut diff, mut delta) = (0.0, 0.0, 0usize);
        for (e, g) in &pairs {
            let e = e * s;
            rel += (e - g).abs() / g;
            diff += (e - g).abs();
            if (e / g).max(g / e) < 1.25 {
                delta += 1;
            }
        }
        Some(format!(
            "# depth abs_rel {:.6} abs_diff_m {:.6} delta_1.25 {:.6} scale {:.6} kf_abs_rel {:.6} kf_median_rel {:.6} pixels {} keyframes {keyframes}\n",
            rel / n,
            diff / n,
            delta as f64 / n,
            s,
            kf_rel / kf_n.max(1) as f64,
            kf_median,
            pairs.len()
        ))
    }
}

impl Actor for KeyframeSink {
    fn step(&mut self, port: &str, msg: &Message, _ctx: &mut Ctx) -> Result<(), ActorError> {
        if let ("depth", Payload::Depth(d)) = (port, &msg.payload) {
            let (w, h) = (d.width as usize, d.height as usize);
            if d.data.len() == w * h && w >= 8 && h >= 8 {
                let (cw, ch) = (w / 8, h / 8);
                let s: Vec<f32> = (0..cw * ch)
                    .map(|i| d.data[(i / cw) * 8 * w + (i % cw) * 8])
                    .collect();
                self.st.sensor.insert(msg.meta.frame, s);
            }
            return Ok(());
        }
        let Payload::Keyframe(k) = &msg.payload else {
            return Err(ActorError::input(
                port,
                format!("unexpected {} message", msg.payload.msg_type()),
            ));
        };
        self.st.messages += 1;
        let (mut lo, mut hi, mut sum, mut n) = (f64::INFINITY, f64::NEG_INFINITY, 0.0, 0usize);
        for &d in &k.inv_depth.data {
            if d.is_finite() {
                lo = lo.min(d as f64);
                hi = hi.max(d as f64);
                sum += d as f64;
                n += 1;
            } else {
                self.st.nonfinite += 1;
            }
        }
        match k.status {
            KeyframeStatus::Active => {
                let mean = if n > 0 { sum / n as f64 } else { f64::NAN };
                self.st
                    .active
                    .insert(msg.meta.frame, (msg.meta.stamp_ns, k.pose, [lo, hi, mean]));
                self.st
                    .inv_depth
                    .insert(msg.meta.frame, k.inv_depth.data.to_vec());
            }
            KeyframeStatus::Removed => {
                self.st.removed += 1;
                self.st.active.remove(&msg.meta.frame);
                self.st.inv_depth.remove(&msg.meta.frame);
            }
        }
        Ok(())
    }

    fn stop(&mut self, _ctx: &mut Ctx) -> Result<(), ActorError> {
        let mut s = format!(
            "# messages {} removed {} nonfinite_depths {}\n# frame stamp_s tx ty tz qx qy qz qw min_d max_d mean_d\n",
            self.st.messages, self.st.removed, self.st.nonfinite
        );
        if let Some(line) = self.depth_line() {
            s.push_str(&line);
        }
        for (f, (stamp, p, d)) in &self.st.active {
            s.push_str(&format!(
                "{f} {} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.6} {:.6} {:.6}\n",
                format_stamp(*stamp),
                p.t[0],
                p.t[1],
                p.t[2],
                p.q[0],
                p.q[1],
                p.q[2],
                p.q[3],
                d[0],
                d[1],
                d[2]
            ));
        }
        write_atomic(&self.path, &s)
    }

    fn snapshot(&self) -> Result<Vec<u8>, ActorError> {
        postcard::to_stdvec(&self.st).map_err(|e| ActorError::Snapshot(e.to_string()))
    }

    fn restore(&mut self, state: &[u8]) -> Result<(), ActorError> {
        self.st = postcard::from_bytes(state).map_err(|e| ActorError::Snapshot(e.to_string()))?;
        Ok(())
    }
}
