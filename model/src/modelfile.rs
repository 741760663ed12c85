//! The model file: one `ModelRecord` (the same bytes as on `wakeline/models/<name>`) holding the
//! burn weights of the inference-mode module, the normalisation, the label specification, sl
//! and the training configuration. Loading checks that the pieces agree and says what does not.

use std::path::Path;

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device};
use serde::{Deserialize, Serialize};
use wakeline_schema::{codec, AnyModelRecord, LabelSpec, ModelHeader, ModelRecord, ModelRecordV1};
use wakeline_trust::{Refusal, Signer, TrustSet, MODEL_DOMAIN};

use crate::kernels::FusedNet;
use crate::metrics::Metrics;
use crate::model::{ModelConfig, Prediction, WakeNet};
use crate::norm::{Norm, WindowNorm};
use crate::recipe::TrainConfig;
use wakeline_estimate::input::InputStage;
use wakeline_estimate::pass::PassConfig;

/// The model shipped with the repository: trained on the simulated paper grid by the command in
/// `models/README.md` (fixed seeds), embedded so the live demo works out of the box.
pub const SHIPPED: &[u8] = include_bytes!("../../models/paper-grid.wlm");

#[derive(Debug, thiserror::Error)]
pub enum ModelFileError {
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("not a wakeline model: {0}")]
    Decode(#[from] codec::DecodeError),
    #[error("model header: {0}")]
    Header(String),
    #[error("model weights do not fit the architecture in the header: {0}")]
    Weights(String),
    #[error("incompatible model {model}: {reason}")]
    Incompatible { model: String, reason: String },
    #[error("model id {claimed} does not match its content (the content's id is {actual}): the record was changed after it was made")]
    Id { claimed: String, actual: String },
    #[error("model {model} refused: {why}")]
    Untrusted { model: String, why: Refusal },
}

/// What `config_json` holds.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ModelMeta {
    pub model: ModelConfig,
    pub train: Option<TrainConfig>,
    /// What it was trained on, in words.
    pub data: String,
    pub val: Option<Metrics>,
    pub best_epoch: Option<usize>,
    /// How the pressures were prepared (absent in older files: debiased only).
    #[serde(default)]
    pub input: InputStage,
    /// The per-pass stage's parameters, calibrated on validation trials (absent: defaults).
    #[serde(default)]
    pub pass: PassConfig,
    /// The release this record is, stamped when it is signed (absent: never released).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub release: Option<Release>,
    /// The per-window step of the normalisation (absent: none).
    #[serde(default, skip_serializing_if = "WindowNorm::is_none")]
    pub window_norm: WindowNorm,
}

/// What a signature binds beside the content (the name is in the header): a version that only
/// grows, so an estimator refuses an older record put again, and an expiry. It lives in the
/// header's configuration JSON, so the content digest, the id and the signature cover it.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct Release {
    /// Grows with every release of a name: the signing time, ms since the Unix epoch.
    pub version: u64,
    /// Refused after this time, ms since the Unix epoch.
    pub not_after_unix_ms: u64,
}

/// How long a release is valid by default.
pub const DEFAULT_RELEASE_DAYS: u64 = 365;

/// Stamps `release` into a record's configuration and gives it its new id (any signature is
/// dropped: what it covered has changed).
pub fn stamp_release(rec: &mut ModelRecord, release: Release) -> Result<(), ModelFileError> {
    let mut v: serde_json::Value = serde_json::from_str(&rec.header.config_json)
        .map_err(|e| ModelFileError::Header(format!("config_json: {e}")))?;
    let obj = v
        .as_object_mut()
        .ok_or_else(|| ModelFileError::Header("config_json is not an object".into()))?;
    obj.insert(
        "release".into(),
        serde_json::to_value(release).map_err(|e| ModelFileError::Header(e.to_string()))?,
    );
    rec.header.config_json =
        serde_json::to_string(&v).map_err(|e| ModelFileError::Header(e.to_string()))?;
    rec.signer_key.clear();
    rec.signature.clear();
    rec.header.model_id = content_id(rec);
    Ok(())
}

/// The release a record carries (none when unreleased or when its configuration does not parse).
pub fn release_of(rec: &ModelRecord) -> Option<Release> {
    serde_json::from_str::<ModelMeta>(&rec.header.config_json)
        .ok()
        .and_then(|m| m.release)
}

impl ModelMeta {
    /// The metadata of a network that was never trained (tests, benches): no recipe, no data,
    /// no validation, the given input stage and the default per-pass stage.
    pub fn untrained(model: ModelConfig, input: InputStage) -> Self {
        Self {
            model,
            train: None,
            data: "untrained".into(),
            val: None,
            best_epoch: None,
            input,
            pass: PassConfig::default(),
            release: None,
            window_norm: WindowNorm::None,
        }
    }
}

/// A model ready to run.
#[derive(Debug)]
pub struct LoadedModel {
    pub net: WakeNet,
    /// The same weights in the fused engine (what runs on the CPU).
    pub engine: FusedNet,
    pub header: ModelHeader,
    pub meta: ModelMeta,
    pub norm: Norm,
}

impl LoadedModel {
    /// Predictions for `[b, channels, sl]` normalised inputs: the fused engine on the CPU,
    /// burn on any other device.
    pub fn predict(&self, inputs: &[f32], device: &Device) -> Vec<Prediction> {
        if *device == Device::flex() {
            self.engine.predict(inputs)
        } else {
            crate::model::predict_burn(&self.net, inputs, self.cfg(), device)
        }
    }

    pub fn cfg(&self) -> &ModelConfig {
        &self.meta.model
    }

    pub fn id(&self) -> &str {
        &self.header.model_id
    }

    /// Why this model cannot run on data with `channels` pressure channels, if it cannot.
    pub fn check_input(&self, channels: usize) -> Result<(), ModelFileError> {
        if self.header.channels as usize != channels {
            return Err(ModelFileError::Incompatible {
                model: self.header.model_id.clone(),
                reason: format!(
                    "it takes {} pressure channels, the data has {channels}",
                    self.header.channels
                ),
            });
        }
        Ok(())
    }
}

/// FNV-1a: the content id of v1 records (checked when one is migrated).
fn fnv(bytes: &[u8]) -> u64 {
    bytes.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| {
        (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
    })
}

fn v1_id(name: &str, weights: &[u8], config_json: &str) -> String {
    let h = fnv(&[
        fnv(weights).to_le_bytes().as_slice(),
        config_json.as_bytes(),
        name.as_bytes(),
    ]
    .concat());
    format!("{name}-{:012x}", h & 0xffff_ffff_ffff)
}

/// SHA-256 of everything a record says but its id and signature: the record encoded with those
/// emptied. What the id names and the trainer signs.
pub fn content_digest(rec: &ModelRecord) -> [u8; 32] {
    let mut bare = ModelRecord {
        header: rec.header.clone(),
        weights: Vec::new(),
        signer_key: Vec::new(),
        signature: Vec::new(),
    };
    bare.header.model_id.clear();
    // The weights' encoding is their u64 length then the bytes: hashed in place, not copied.
    let mut head = codec::encode(&bare);
    // `bare` ends with three empty byte strings (weights, signer, signature): 24 bytes.
    head.truncate(head.len() - 24);
    wakeline_trust::digest(&[
        &head,
        &(rec.weights.len() as u64).to_le_bytes(),
        &rec.weights,
        &[0u8; 16],
    ])
}

/// The id a record's content gives it: `<name>-<12 hex digits of the digest>`.
pub fn content_id(rec: &ModelRecord) -> String {
    id_of(&rec.header.name, &content_digest(rec))
}

fn id_of(name: &str, digest: &[u8; 32]) -> String {
    format!("{name}-{}", hex_prefix(digest))
}

fn hex_prefix(d: &[u8; 32]) -> String {
    d[..6].iter().map(|b| format!("{b:02x}")).collect()
}

/// Refuses a record whose id is not its content's.
pub fn verify_id(rec: &ModelRecord) -> Result<(), ModelFileError> {
    check_id(rec, &content_digest(rec))
}

/// [`verify_id`] with the digest already at hand (it is what a signature covers too).
fn check_id(rec: &ModelRecord, digest: &[u8; 32]) -> Result<(), ModelFileError> {
    let actual = id_of(&rec.header.name, digest);
    if actual != rec.header.model_id {
        return Err(ModelFileError::Id {
            claimed: rec.header.model_id.clone(),
            actual,
        });
    }
    Ok(())
}

/// Signs a record with the trainer's key (its id is checked first: only what it claims to be
/// is signed).
pub fn sign(rec: &mut ModelRecord, signer: &Signer) -> Result<(), ModelFileError> {
    let d = content_digest(rec);
    check_id(rec, &d)?;
    rec.signer_key = signer.public_key().to_vec();
    rec.signature = signer.sign(MODEL_DOMAIN, &d).to_vec();
    Ok(())
}

/// Checks a record's id and that one of `trust`'s keys signed it; returns the signer's name.
pub fn check_signature<'t>(
    rec: &ModelRecord,
    trust: &'t TrustSet,
) -> Result<&'t str, ModelFileError> {
    let d = content_digest(rec);
    check_id(rec, &d)?;
    signed_by(rec, &d, trust)
}

/// Which of `trust`'s keys signed the record whose content digest is `d`.
fn signed_by<'t>(
    rec: &ModelRecord,
    d: &[u8; 32],
    trust: &'t TrustSet,
) -> Result<&'t str, ModelFileError> {
    trust
        .verify(MODEL_DOMAIN, d, &rec.signer_key, &rec.signature)
        .map_err(|why| ModelFileError::Untrusted {
            model: rec.header.model_id.clone(),
            why,
        })
}

/// Migrates a v1 record: its FNV id is checked against what that id covered (weights, JSON
/// configuration, name), then it gets its v2 id, unsigned.
pub fn upgrade(v1: ModelRecordV1) -> Result<ModelRecord, ModelFileError> {
    let h = &v1.header;
    let expected = v1_id(&h.name, &v1.weights, &h.config_json);
    if expected != h.model_id {
        return Err(ModelFileError::Id {
            claimed: h.model_id.clone(),
            actual: expected,
        });
    }
    let mut rec = ModelRecord {
        header: v1.header,
        weights: v1.weights,
        signer_key: Vec::new(),
        signature: Vec::new(),
    };
    rec.header.model_id = content_id(&rec);
    Ok(rec)
}

/// A record at either version as a v2 record (v1 migrated).
pub fn from_any(rec: AnyModelRecord) -> Result<ModelRecord, ModelFileError> {
    match rec {
        AnyModelRecord::V2(r) => Ok(r),
        AnyModelRecord::V1(r) => upgrade(r),
    }
}

/// Packs a network, its normalisation and its description into a record.
pub fn pack(
    net: &WakeNet,
    name: &str,
    labels: &LabelSpec,
    norm: &Norm,
    meta: &ModelMeta,
) -> Result<ModelRecord, ModelFileError> {
    wakeline_schema::keys::validate_name("model name", name)
        .map_err(|e| ModelFileError::Header(e.to_string()))?;
    // Always the inference-mode module: burn 0.22 writes stale BatchNorm statistics otherwise.
    let weights = net
        .valid()
        .into_record()
        .into_bytes()
        .map_err(|e| ModelFileError::Weights(e.to_string()))?
        .to_vec();
    // The window step is the normalisation's: the configuration records the one `norm` has.
    let meta = ModelMeta {
        window_norm: norm.window,
        ..meta.clone()
    };
    let config_json =
        serde_json::to_string(&meta).map_err(|e| ModelFileError::Header(e.to_string()))?;
    let created_unix_ms = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as u64);
    let mut rec = ModelRecord {
        header: ModelHeader {
            name: name.to_owned(),
            model_id: String::new(),
            created_unix_ms,
            sl: meta.model.sl as u32,
            channels: meta.model.channels as u32,
            norm_mean: norm.mean.clone(),
            norm_std: norm.std.clone(),
            labels: labels.clone(),
            config_json,
        },
        weights,
        signer_key: Vec::new(),
        signature: Vec::new(),
    };
    rec.header.model_id = content_id(&rec);
    Ok(rec)
}

/// Checks a record's header and builds the network from its weights.
/// The id is verified first: a record changed after it was made is refused, signed or not.
pub fn load(rec: ModelRecord, device: &Device) -> Result<LoadedModel, ModelFileError> {
    verify_id(&rec)?;
    build(rec, device)
}

/// A model admitted to run, and who signed it.
#[derive(Debug)]
pub struct Admitted {
    pub model: LoadedModel,
    /// The trusted signer's name, when a trust set was asked.
    pub signer: Option<String>,
}

/// The one admission of a record to run, whatever brought it (a file at start-up, a record on
/// zenoh): a v1 record migrated, its id verified against its content, its signature checked
/// against `trust` when one is given, its header and weights checked and the network built.
/// The content is hashed once, for the id and the signature both.
pub fn admit(
    rec: AnyModelRecord,
    trust: Option<&TrustSet>,
    device: &Device,
) -> Result<Admitted, ModelFileError> {
    let rec = from_any(rec)?;
    let d = content_digest(&rec);
    check_id(&rec, &d)?;
    let signer = match trust {
        Some(trust) => Some(signed_by(&rec, &d, trust)?.to_owned()),
        None => None,
    };
    Ok(Admitted {
        model: build(rec, device)?,
        signer,
    })
}

/// [`load`] once the id is verified.
fn build(rec: ModelRecord, device: &Device) -> Result<LoadedModel, ModelFileError> {
    let h = &rec.header;
    let meta: ModelMeta = serde_json::from_str(&h.config_json)
        .map_err(|e| ModelFileError::Header(format!("config_json: {e}")))?;
    let m = &meta.model;
    let mut problems = Vec::new();
    if let Err(e) = m.check() {
        problems.push(e);
    }
    if m.sl != h.sl as usize {
        problems.push(format!("header sl {} but architecture sl {}", h.sl, m.sl));
    }
    if m.channels != h.channels as usize {
        problems.push(format!(
            "header channels {} but architecture {}",
            h.channels, m.channels
        ));
    }
    if h.norm_mean.len() != m.channels || h.norm_std.len() != m.channels {
        problems.push(format!(
            "normalisation has {} / {} entries for {} channels",
            h.norm_mean.len(),
            h.norm_std.len(),
            m.channels
        ));
    }
    if h.norm_std.iter().any(|s| !(s.is_finite() && *s > 0.0))
        || h.norm_mean.iter().any(|m| !m.is_finite())
    {
        problems.push("normalisation has a non-finite or non-positive entry".into());
    }
    if h.labels.speed_classes_mm_min.len() != m.speed_classes {
        problems.push(format!(
            "{} speed classes in the labels, {} outputs in the network",
            h.labels.speed_classes_mm_min.len(),
            m.speed_classes
        ));
    }
    if h.labels.direction_classes.len() != m.direction_classes {
        problems.push(format!(
            "{} direction classes in the labels, {} outputs in the network",
            h.labels.direction_classes.len(),
            m.direction_classes
        ));
    }
    if !(h.labels.x_clip_mm.is_finite() && h.labels.x_clip_mm > 0.0) {
        problems.push(format!("x clip {} mm", h.labels.x_clip_mm));
    }
    if !problems.is_empty() {
        return Err(ModelFileError::Header(problems.join("; ")));
    }
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(rec.weights))
        .map_err(|e| ModelFileError::Weights(e.to_string()))?;
    // Loading over lazily initialised parameters may draw from burn's one generator.
    let net = crate::with_burn_rng(|| WakeNet::new(m, device).try_load_record(record))
        .map_err(|e| ModelFileError::Weights(e.to_string()))?
        .valid();
    let norm = Norm {
        mean: rec.header.norm_mean.clone(),
        std: rec.header.norm_std.clone(),
        window: meta.window_norm,
    };
    let engine = FusedNet::from_net(&net, m);
    Ok(LoadedModel {
        net,
        engine,
        header: rec.header,
        meta,
        norm,
    })
}

/// Decodes a model file's bytes (v2, or v1 migrated).
pub fn decode(bytes: &[u8]) -> Result<ModelRecord, ModelFileError> {
    from_any(AnyModelRecord::decode(None, bytes)?)
}

pub fn read(path: &Path, device: &Device) -> Result<LoadedModel, ModelFileError> {
    load(record_at(Some(path))?, device)
}

/// The record in a model file, or the shipped model's when no path is given.
pub fn record_at(path: Option<&Path>) -> Result<ModelRecord, ModelFileError> {
    match path {
        Some(p) => {
            let bytes =
                std::fs::read(p).map_err(|e| ModelFileError::Io(p.display().to_string(), e))?;
            decode(&bytes)
        }
        None => decode(SHIPPED),
    }
}

pub fn write(path: &Path, rec: &ModelRecord) -> Result<(), ModelFileError> {
    let bytes = codec::encode(rec);
    let tmp = path.with_extension("wlm.tmp");
    std::fs::write(&tmp, bytes).map_err(|e| ModelFileError::Io(tmp.display().to_string(), e))?;
    std::fs::rename(&tmp, path).map_err(|e| ModelFileError::Io(path.display().to_string(), e))
}

/// The shipped model.
pub fn shipped(device: &Device) -> Result<LoadedModel, ModelFileError> {
    load(decode(SHIPPED)?, device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::labels::paper_labels;
    use crate::model::predict;

    fn meta() -> ModelMeta {
        ModelMeta::untrained(ModelConfig::reference(3, 64, 5, 2), Default::default())
    }

    fn norm() -> Norm {
        Norm {
            mean: vec![1.0, 2.0, 3.0],
            std: vec![10.0, 20.0, 30.0],
            window: WindowNorm::None,
        }
    }

    #[test]
    fn a_model_round_trips_through_its_record() {
        let dev = Device::flex();
        let net = crate::seeded::<WakeNet>(&meta().model, &dev, 4);
        let rec = pack(&net, "roundtrip", &paper_labels(), &norm(), &meta()).expect("packs");
        let bytes = codec::encode(&rec);
        let loaded = load(decode(&bytes).expect("decodes"), &dev).expect("loads");
        assert_eq!(loaded.norm, norm());
        assert!(loaded.id().starts_with("roundtrip-"));
        let input: Vec<f32> = (0..3 * 64).map(|i| (i as f32 * 0.37).sin()).collect();
        let cfg = &meta().model;
        assert_eq!(
            predict(&net.valid(), &input, cfg, &dev),
            predict(&loaded.net, &input, cfg, &dev)
        );
        assert!(loaded.check_input(3).is_ok());
        let e = loaded.check_input(4).expect_err("4 channels");
        assert!(
            e.to_string()
                .contains("3 pressure channels, the data has 4"),
            "{e}"
        );
    }

    #[test]
    fn a_changed_record_is_refused_and_only_trusted_signatures_pass() {
        let dev = Device::flex();
        let net = crate::seeded::<WakeNet>(&meta().model, &dev, 20);
        let rec = pack(&net, "signed", &paper_labels(), &norm(), &meta()).expect("packs");
        assert_eq!(rec.header.model_id, content_id(&rec));
        // The digest is that of the record encoded with id, signer and signature emptied.
        let mut bare = rec.clone();
        bare.header.model_id.clear();
        assert_eq!(
            content_digest(&rec),
            wakeline_trust::digest(&[&codec::encode(&bare)])
        );
        // The attack of issue 14: the shipped weights with a shifted normalisation, old id.
        let mut shifted = rec.clone();
        shifted.header.norm_mean[0] += 5000.0;
        let e = load(shifted.clone(), &dev)
            .expect_err("tampered")
            .to_string();
        assert!(e.contains("does not match its content"), "{e}");
        let trainer = Signer::generate("trainer").expect("key");
        let other = Signer::generate("other").expect("key");
        let trust = TrustSet::of(&[&trainer]);
        let untrusted = |r: &ModelRecord| match check_signature(r, &trust) {
            Err(ModelFileError::Untrusted { why, .. }) => why,
            other => panic!("expected a refusal, got {other:?}"),
        };
        assert_eq!(untrusted(&rec), Refusal::Unsigned);
        let mut by_other = rec.clone();
        sign(&mut by_other, &other).expect("signs");
        assert!(matches!(untrusted(&by_other), Refusal::UnknownKey(_)));
        let mut good = rec.clone();
        sign(&mut good, &trainer).expect("signs");
        assert_eq!(check_signature(&good, &trust).expect("trusted"), "trainer");
        assert!(load(good.clone(), &dev).is_ok());
        // Signed, then changed and re-identified: the id matches, the signature does not.
        let mut forged = good.clone();
        forged.header.norm_mean[0] += 5000.0;
        forged.header.model_id = content_id(&forged);
        assert!(matches!(untrusted(&forged), Refusal::BadSignature(_)));
        // A signed record survives its file.
        let back = decode(&codec::encode(&good)).expect("decodes");
        assert_eq!(check_signature(&back, &trust).expect("trusted"), "trainer");
    }

    #[test]
    fn admission_checks_id_then_signature_then_header() {
        let dev = Device::flex();
        let net = crate::seeded::<WakeNet>(&meta().model, &dev, 21);
        let rec = pack(&net, "admitted", &paper_labels(), &norm(), &meta()).expect("packs");
        let trainer = Signer::generate("trainer").expect("key");
        let trust = TrustSet::of(&[&trainer]);
        let admit2 =
            |r: &ModelRecord, t: Option<&TrustSet>| admit(AnyModelRecord::V2(r.clone()), t, &dev);
        // Without a trust set: any record whose id holds, no signer named.
        let a = admit2(&rec, None).expect("admitted");
        assert_eq!(
            (a.model.id(), a.signer),
            (rec.header.model_id.as_str(), None)
        );
        assert!(matches!(
            admit2(&rec, Some(&trust)),
            Err(ModelFileError::Untrusted {
                why: Refusal::Unsigned,
                ..
            })
        ));
        let mut good = rec.clone();
        sign(&mut good, &trainer).expect("signs");
        let a = admit2(&good, Some(&trust)).expect("trusted");
        assert_eq!(a.signer.as_deref(), Some("trainer"));
        // Changed after signing: the id no longer holds, refused before the signature is read.
        let mut changed = good.clone();
        changed.header.norm_mean[0] += 5000.0;
        assert!(matches!(
            admit2(&changed, Some(&trust)),
            Err(ModelFileError::Id { .. })
        ));
        // Signed and identified, but a header that contradicts its architecture: refused.
        let mut wrong = rec.clone();
        wrong.header.sl += 1;
        wrong.header.model_id = content_id(&wrong);
        sign(&mut wrong, &trainer).expect("signs");
        let e = admit2(&wrong, Some(&trust)).expect_err("bad header");
        assert!(e.to_string().contains("header sl"), "{e}");
    }

    #[test]
    fn a_v1_record_is_migrated_when_its_id_holds() {
        let dev = Device::flex();
        let net = crate::seeded::<WakeNet>(&meta().model, &dev, 22);
        let v2 = pack(&net, "old", &paper_labels(), &norm(), &meta()).expect("packs");
        let mut v1 = ModelRecordV1 {
            header: v2.header.clone(),
            weights: v2.weights.clone(),
        };
        v1.header.model_id = v1_id("old", &v1.weights, &v1.header.config_json);
        let bytes = codec::encode(&v1);
        let migrated = decode(&bytes).expect("migrates");
        assert_eq!(migrated.header.model_id, v2.header.model_id);
        assert!(load(migrated, &dev).is_ok());
        let mut bad = v1.clone();
        bad.weights[0] ^= 1;
        let e = decode(&codec::encode(&bad))
            .expect_err("changed")
            .to_string();
        assert!(e.contains("does not match"), "{e}");
    }

    #[test]
    fn mismatches_are_named() {
        let dev = Device::flex();
        let net = crate::seeded::<WakeNet>(&meta().model, &dev, 23);
        let mut rec = pack(&net, "bad", &paper_labels(), &norm(), &meta()).expect("packs");
        rec.header.sl = 48;
        rec.header.labels.speed_classes_mm_min.pop();
        rec.header.model_id = content_id(&rec);
        let e = load(rec.clone(), &dev).expect_err("mismatch").to_string();
        assert!(e.contains("header sl 48 but architecture sl 64"), "{e}");
        assert!(
            e.contains("4 speed classes in the labels, 5 outputs"),
            "{e}"
        );
        // Weights of another architecture.
        let mut other = meta();
        other.model.hidden = 32;
        let small = crate::seeded::<WakeNet>(&other.model, &dev, 11);
        let mut rec2 = pack(&small, "bad", &paper_labels(), &norm(), &other).expect("packs");
        rec2.header.config_json = serde_json::to_string(&meta()).expect("json");
        rec2.header.model_id = content_id(&rec2);
        let e = load(rec2, &dev).expect_err("wrong weights").to_string();
        assert!(e.contains("do not fit"), "{e}");
        let e = decode(b"garbage").expect_err("not a record").to_string();
        assert!(e.contains("not a wakeline model"), "{e}");
    }
}
