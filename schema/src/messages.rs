//! Message types of the keyspace. Field order is the wire order: never reorder, only add a new
//! version.

use serde::{Deserialize, Serialize};

use crate::codec::Message;

/// One MS5837 reading as delivered by the edge: the raw ADC words (so nothing is lost), the
/// datasheet-compensated values, and the pressure debiased against the still-water baseline.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct SensorReading {
    /// Raw 24-bit pressure conversion D1.
    pub d1: u32,
    /// Raw 24-bit temperature conversion D2.
    pub d2: u32,
    /// Compensated temperature, 0.01 °C.
    pub temp_centi_c: i32,
    /// Compensated absolute pressure, Pa (the MS5837-02BA's 0.01 mbar unit).
    pub pressure_pa: i32,
    /// `pressure_pa` minus this sensor's still-water baseline, Pa (0 where `fault` is set).
    pub debiased_pa: f32,
    /// Why this reading cannot be trusted: bit flags of [`fault`], 0 for a good reading. A
    /// consumer never uses a faulty reading's pressure.
    pub fault: u8,
}

/// The bits of [`SensorReading::fault`].
pub mod fault {
    /// The firmware flagged the sensor as not answering.
    pub const NO_ANSWER: u8 = 1;
    /// A raw conversion no working MS5837 returns: 0 or all ones (a dead or disconnected sensor).
    pub const RAW_RANGE: u8 = 2;
    /// Compensated pressure or temperature outside the sensor's operating range.
    pub const IMPLAUSIBLE: u8 = 4;
    /// No still-water baseline for this sensor (it was faulty throughout the baseline).
    pub const NO_BASELINE: u8 = 8;
    const KNOWN: u8 = NO_ANSWER | RAW_RANGE | IMPLAUSIBLE | NO_BASELINE;

    /// The flags in words.
    pub fn describe(bits: u8) -> String {
        let mut v = Vec::new();
        if bits & NO_ANSWER != 0 {
            v.push("no answer");
        }
        if bits & RAW_RANGE != 0 {
            v.push("raw value out of range");
        }
        if bits & IMPLAUSIBLE != 0 {
            v.push("implausible pressure or temperature");
        }
        if bits & NO_BASELINE != 0 {
            v.push("no baseline");
        }
        if bits & !KNOWN != 0 {
            v.push("unknown flag");
        }
        v.join(", ")
    }
}

/// The largest debiased pressure a working sensor can report, Pa: the MS5837-02BA's operating
/// span (300–1200 mbar). Anything beyond is a fault, whatever the producer said.
pub const MAX_DEBIASED_PA: f32 = 90_000.0;

impl SensorReading {
    /// A reading a consumer may use: no fault flag and a finite debiased pressure within what the
    /// sensor can measure. The estimator's windows and the trainer's datasets take only samples
    /// whose every reading is good.
    pub fn is_good(&self) -> bool {
        self.fault == 0 && self.debiased_pa.is_finite() && self.debiased_pa.abs() <= MAX_DEBIASED_PA
    }
}

/// One sample of the artificial lateral line: every sensor at one instant.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct PressureSample {
    /// Edge sequence number: +1 per frame, jumping by the number of frames lost, so a consumer
    /// detects loss as a jump.
    pub seq: u64,
    /// Incremented at every discontinuity of the device stream (board reset, reconnect): samples
    /// of different epochs must not be joined into one window.
    pub epoch: u32,
    /// Device time (`micros()` unwrapped), µs since the board booted.
    pub device_time_us: u64,
    /// Device time mapped onto the host clock (drift-corrected), ns since the Unix epoch.
    pub host_time_ns: u64,
    /// Sensors in ALL order: −45°, 0°, +45°.
    pub sensors: Vec<SensorReading>,
    /// Whether the still-water baseline was complete when this sample was debiased.
    pub baseline_ready: bool,
}

impl Message for PressureSample {
    const NAME: &'static str = "PressureSample";
    /// v2: `SensorReading::fault`.
    const VERSION: u32 = 2;
}

/// One laser range sample of the carriage.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct RangeSample {
    pub seq: u64,
    pub epoch: u32,
    pub device_time_us: u64,
    pub host_time_ns: u64,
    /// Raw 10-bit ADC value of the HG-C1400 analog output.
    pub adc: u16,
    /// `200 + 400·adc/1024`, mm.
    pub range_mm: f32,
    /// Lateral position of the leader relative to the ALL axis, mm (`range_mm − centre`).
    pub x_mm: f32,
}

impl Message for RangeSample {
    const NAME: &'static str = "RangeSample";
    const VERSION: u32 = 1;
}

/// Who produced a trial.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub enum TrialSource {
    /// The simulated testbed, with the seed that reproduces it byte for byte.
    Testbed { seed: u64 },
    /// The sliding guide's control PC in a real tank.
    Guide,
    /// An operator's command.
    Operator,
    /// A recording made elsewhere and imported (`wakeline-storage import`): the file's name.
    /// Its clock is the file's (or the nominal 50 Hz where it has no time column).
    Recording { file: String },
}

/// The configuration of one trial (the paper's grid: y ∈ {250, 300} mm, 400–800 mm/min).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct TrialConfig {
    /// Longitudinal distance from the propeller to the ALL cylinder axis, mm.
    pub y_mm: f32,
    /// Lateral speed of the carriage, mm/min.
    pub speed_mm_min: f32,
    /// Number of round trips.
    pub repetitions: u32,
    /// Lateral travel limit, mm: passes run from −x_limit to +x_limit and back.
    pub x_limit_mm: f32,
    pub source: TrialSource,
}

/// Direction of a pass along the x axis.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub enum Direction {
    /// Towards +x.
    P,
    /// Towards −x.
    N,
}

impl Direction {
    pub fn index(self) -> usize {
        match self {
            Direction::P => 0,
            Direction::N => 1,
        }
    }
}

/// What happened in a trial.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub enum TrialEventKind {
    /// The trial begins with still water (the debiasing period).
    Start,
    /// The propeller is commanded on: the still-water baseline ends here.
    PropellerOn,
    /// A constant-direction pass begins (index counts passes from 0).
    PassStart { index: u32, direction: Direction },
    /// That pass has reached its end and the carriage dwells.
    PassEnd { index: u32 },
    /// The trial is over (normally, or aborted with a reason).
    Stop { completed: bool, reason: String },
}

/// A trial event with its trial's configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct TrialEvent {
    /// Trial id, unique per robot (the edge derives it from its boot time and a counter).
    pub trial_id: String,
    pub kind: TrialEventKind,
    pub device_time_us: u64,
    pub host_time_ns: u64,
    pub config: TrialConfig,
}

impl Message for TrialEvent {
    const NAME: &'static str = "TrialEvent";
    const VERSION: u32 = 1;
}

/// One estimate of the leader's lateral state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct StateEstimate {
    /// x̂ normalised to [−1, 1] over the label range.
    pub x_norm: f32,
    /// x̂ in mm.
    pub x_mm: f32,
    /// Probability of each speed class (order of the model's label specification).
    pub speed_probs: Vec<f32>,
    /// Probability of direction P then N.
    pub direction_probs: Vec<f32>,
}

/// The running estimate over the leader's current pass: speed and direction are constant within
/// a pass, so they are estimated from the whole x̂ track since the pass began (the wake returned
/// to the cylinder after a turnaround), not from one window.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct PassEstimate {
    /// Passes the estimator has seen for this robot (1 = the first); 0 before the first.
    pub index: u32,
    /// Seconds since the pass began.
    pub since_start_s: f32,
    /// Seconds of x̂ track the speed rests on (0: no speed yet, the probabilities are uniform).
    pub span_s: f32,
    /// Speed from the track, mm/min (0 before the first fit).
    pub speed_mm_min: f32,
    /// Probability of each speed class (order of the label specification).
    pub speed_probs: Vec<f32>,
    /// Probability of direction P then N.
    pub direction_probs: Vec<f32>,
    /// x̂ with the pass's context, mm: the pass's line at the edges of the range, where the
    /// window's x̂ fails, and the range's edge on the side the leader left while no wake is on
    /// the cylinder; elsewhere the window's x̂.
    pub x_mm: f32,
}

impl PassEstimate {
    /// Nothing known yet: uniform over `speeds` and `directions` classes.
    pub fn unknown(speeds: usize, directions: usize) -> Self {
        Self {
            index: 0,
            since_start_s: 0.0,
            span_s: 0.0,
            speed_mm_min: 0.0,
            speed_probs: vec![1.0 / speeds.max(1) as f32; speeds],
            direction_probs: vec![1.0 / directions.max(1) as f32; directions],
            x_mm: 0.0,
        }
    }

    /// The speed class the pass says (the most probable; the first on a tie), or `None` before
    /// its track has a fit: its probabilities are uniform then, and their first class would be
    /// a guess.
    pub fn speed_class(&self) -> Option<usize> {
        (self.span_s > 0.0).then(|| argmax(&self.speed_probs))
    }
}

/// The index of the largest value (the first on a tie; a NaN never wins; 0 for none): the class
/// a vector of probabilities says.
pub fn argmax(v: &[f32]) -> usize {
    v.iter()
        .enumerate()
        .fold((0, f32::NEG_INFINITY), |best, (i, &p)| {
            if p > best.1 {
                (i, p)
            } else {
                best
            }
        })
        .0
}

/// What the estimator publishes for the robot that carries the ALL (describing its leader).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct Estimate {
    /// The robot that carries the ALL (the one in the key; a consumer refuses a mismatch).
    pub robot: String,
    /// Epoch of the window's samples: `(epoch, seq)` names the pressure and range samples the
    /// estimate was made at.
    pub epoch: u32,
    /// Sequence number of the last pressure sample in the window.
    pub seq: u64,
    /// Host time of that sample, ns since the Unix epoch.
    pub host_time_ns: u64,
    /// The fused estimate over time (what a controller should use).
    pub fused: StateEstimate,
    /// The single-window network output, kept beside it.
    pub single: StateEstimate,
    /// Speed and direction over the current pass (what a controller should use for them).
    pub pass: PassEstimate,
    /// Whether x̂ is worth trusting: a wake is on the cylinder and x̂ is inside the model's
    /// reliable range (outside it x̂ is unreliable, not wrong).
    pub x_reliable: bool,
    /// Speed classes of the label specification, mm/min.
    pub speed_classes_mm_min: Vec<f32>,
    pub model_id: String,
    /// Time from the window's last sample arriving to the estimate being ready, µs.
    pub latency_us: u32,
    /// The estimator node that made it (in a pool, the member that owns the robot).
    pub node: String,
}

impl Message for Estimate {
    const NAME: &'static str = "Estimate";
    /// v2: `pass`, `x_reliable`; v3: `robot`, `epoch`; v4: `pass.x_mm`; v5: `node`.
    const VERSION: u32 = 5;
}

/// A named counter of a service's status.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct Counter {
    pub name: String,
    pub value: u64,
}

/// Periodic health report of a service.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct ServiceStatus {
    pub service: String,
    /// Free-form node name (host or instance).
    pub node: String,
    pub uptime_ms: u64,
    pub host_time_ns: u64,
    /// Short state word, e.g. `streaming`, `reconnecting`.
    pub state: String,
    pub counters: Vec<Counter>,
}

impl Message for ServiceStatus {
    const NAME: &'static str = "ServiceStatus";
    const VERSION: u32 = 1;
}

impl ServiceStatus {
    pub fn counter(&self, name: &str) -> Option<u64> {
        self.counters
            .iter()
            .find(|c| c.name == name)
            .map(|c| c.value)
    }
}

/// What a model's outputs mean.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct LabelSpec {
    /// x is clipped to ±x_clip_mm and normalised to [−1, 1].
    pub x_clip_mm: f32,
    /// Speed classes, mm/min, in output order.
    pub speed_classes_mm_min: Vec<f32>,
    /// Direction classes in output order (P, N).
    pub direction_classes: Vec<String>,
}

/// The header of a model record: everything needed to check compatibility before loading weights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct ModelHeader {
    pub name: String,
    pub model_id: String,
    pub created_unix_ms: u64,
    /// Window length in samples.
    pub sl: u32,
    /// Input channels (sensors).
    pub channels: u32,
    /// Per-channel normalisation fit on the training split.
    pub norm_mean: Vec<f32>,
    pub norm_std: Vec<f32>,
    pub labels: LabelSpec,
    /// Architecture and training configuration, JSON.
    pub config_json: String,
}

/// A model record as published on `wakeline/models/<name>`: header plus weights, and the
/// trainer's ed25519 signature over its content digest (both byte strings empty: unsigned).
///
/// `header.model_id` is `<name>-<first 6 bytes of the digest in hex>`; the digest is SHA-256
/// over the record encoded with an empty `model_id`, signer and signature, so a loader
/// recomputes it and refuses a record whose id does not match what it carries.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct ModelRecord {
    pub header: ModelHeader,
    /// burn record bytes.
    pub weights: Vec<u8>,
    /// The signer's ed25519 public key (32 bytes), or empty.
    pub signer_key: Vec<u8>,
    /// The ed25519 signature (64 bytes) over `"wakeline model record v2\0"` and the digest, or
    /// empty.
    pub signature: Vec<u8>,
}

impl Message for ModelRecord {
    const NAME: &'static str = "ModelRecord";
    /// v2: `signer_key`, `signature`, and an id that is the content's SHA-256.
    const VERSION: u32 = 2;
}

/// The v1 layout of a model record (no signature; an FNV id over the weights, the JSON
/// configuration and the name), read only to migrate older files and publishers.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ModelRecordV1 {
    pub header: ModelHeader,
    pub weights: Vec<u8>,
}

impl Message for ModelRecordV1 {
    const NAME: &'static str = "ModelRecord";
    const VERSION: u32 = 1;
}

/// A model record at either version, and which it was.
#[derive(Debug, Clone, PartialEq)]
pub enum AnyModelRecord {
    V1(ModelRecordV1),
    V2(ModelRecord),
}

impl AnyModelRecord {
    /// Decodes a record, from its zenoh encoding when it has one (a file has none: the layouts
    /// cannot be mistaken for each other, v2 being v1 followed by two byte strings).
    pub fn decode(encoding: Option<&str>, bytes: &[u8]) -> Result<Self, crate::DecodeError> {
        use crate::codec::{check_encoding, decode};
        match encoding {
            Some(enc) => match check_encoding::<ModelRecord>(enc) {
                Ok(()) => decode(bytes).map(Self::V2),
                Err(crate::DecodeError::UnsupportedVersion { got, .. }) if got == "1" => {
                    decode(bytes).map(Self::V1)
                }
                Err(e) => Err(e),
            },
            None => match decode::<ModelRecord>(bytes) {
                Ok(r) => Ok(Self::V2(r)),
                Err(e2) => decode::<ModelRecordV1>(bytes).map(Self::V1).map_err(|_| e2),
            },
        }
    }

    pub fn header(&self) -> &ModelHeader {
        match self {
            Self::V1(r) => &r.header,
            Self::V2(r) => &r.header,
        }
    }
}

/// What a lateral command asks of a follower's actuator.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub enum LateralTarget {
    /// Move at this lateral velocity, mm/s (+x towards the guide's +x).
    Velocity { mm_s: f32 },
    /// Move to this lateral position of the robot's own frame, mm.
    Position { mm: f32 },
}

/// A lateral command for one robot, on `wakeline/<robot>/cmd/lateral`.
///
/// A command is valid from `host_time_ns` for `horizon_ms`: a robot ignores one that is older
/// than that when it arrives, and holds (stops its lateral motion) once the newest valid command
/// has expired, so a silent controller never leaves a robot running away.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct LateralCommand {
    /// The robot to move (the one in the key; a robot refuses a mismatch).
    pub robot: String,
    /// Who sends it (a formation's name), for the robot's log.
    pub source: String,
    /// Increases with every command of one source; a robot refuses one older than its last.
    pub seq: u64,
    /// When the command was made, ns since the Unix epoch.
    pub host_time_ns: u64,
    /// Host time of the newest sensor sample the command rests on (the estimate's sample), ns:
    /// the robot measures sample-to-actuator latency from it (0: none).
    pub based_on_ns: u64,
    /// How long it stays valid, ms (1..=5000).
    pub horizon_ms: u32,
    pub target: LateralTarget,
}

impl Message for LateralCommand {
    const NAME: &'static str = "LateralCommand";
    const VERSION: u32 = 1;
}

/// One link of a formation: `follower` carries the ALL and follows `leader`, `y_mm` behind it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct FormationLink {
    pub follower: String,
    pub leader: String,
    /// Propeller (of the leader) to cylinder (of the follower), mm.
    pub y_mm: f32,
}

/// A formation: which robot follows which, on `wakeline/formation/<name>/spec`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct FormationSpec {
    pub name: String,
    /// The links; every follower appears once, and following them from any follower reaches
    /// the head (a robot that follows nobody) without a cycle.
    pub links: Vec<FormationLink>,
}

impl Message for FormationSpec {
    const NAME: &'static str = "FormationSpec";
    const VERSION: u32 = 1;
}

/// One link's health and estimate as the formation service sees it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct LinkState {
    pub follower: String,
    pub leader: String,
    /// The leader's lateral offset from the follower (leader − follower), mm: the controller's
    /// filtered x̂.
    pub offset_mm: f32,
    /// Its standard deviation, mm.
    pub offset_sigma_mm: f32,
    /// The leader's lateral velocity, mm/s, as the controller estimates it.
    pub leader_velocity_mm_s: f32,
    /// Time since the newest estimate arrived, ms (`u32::MAX`: none yet).
    pub estimate_age_ms: u32,
    /// Estimates received, and the gaps (a sequence jump, or longer than the stale limit
    /// without one) seen so far.
    pub estimates: u64,
    pub gaps: u64,
    /// Whether the follower's edge and an estimator hold their liveliness tokens.
    pub edge_alive: bool,
    pub estimator_alive: bool,
    /// No estimate within the stale limit: no command is sent and the follower holds.
    pub stale: bool,
    /// The velocity last commanded, mm/s (0 while stale).
    pub command_mm_s: f32,
    /// How the link follows.
    pub mode: FollowMode,
    /// The lag behind its sample the link dates each measurement of the leader by (the wake's
    /// transport and the network's window), ms, and whether the link learned it (else the
    /// formation's learned lag or the configured prior).
    pub lag_ms: f32,
    pub lag_learned: bool,
    /// The least (arrival at the formation service − the estimate's sample time) over the last
    /// 10 s, ms: the chain's least latency plus how far the edge host's clock is behind the
    /// formation host's (negative: a clock ahead). Infinite before the first estimate.
    pub clock_offset_ms: f32,
}

/// How a link follows (`docs/method.md`, Formations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
#[serde(rename_all = "snake_case")]
pub enum FollowMode {
    /// No fresh estimate: no command, the follower holds.
    Stale,
    /// On the follower's own estimates of its leader.
    Link,
    /// Leader-plus-predecessor: the leader's model and command, and the head's line.
    Column,
}

/// A robot's place in the column, chained from the links' estimates.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct RobotPlace {
    pub robot: String,
    /// Lateral offset of this robot from the head of its column, mm (the head: 0).
    pub offset_from_head_mm: f32,
    /// Its standard deviation, mm (the links' added in quadrature); infinite past a stale link.
    pub sigma_mm: f32,
}

/// The formation's state, on `wakeline/formation/<name>/state`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "jsonschema", derive(schemars::JsonSchema))]
pub struct FormationState {
    pub name: String,
    pub host_time_ns: u64,
    /// Whether the service closes the loop (false: it only watches).
    pub closed_loop: bool,
    pub links: Vec<LinkState>,
    pub robots: Vec<RobotPlace>,
}

impl Message for FormationState {
    const NAME: &'static str = "FormationState";
    /// v2: `LinkState::mode`, `lag_ms`, `lag_learned`, `clock_offset_ms`.
    const VERSION: u32 = 2;
}
