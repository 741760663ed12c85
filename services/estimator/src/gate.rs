//! Which published model an estimator runs: a record on `wakeline/models/<name>` is swapped in
//! only if it is named as the key it follows, fits under the size limit, holds its id (and, with a
//! trust set, a trusted signature), and is a release newer than every one this estimator has run
//! and not expired. The highest version seen per name is kept in a state file, so a restart does
//! not reopen a rollback; beside it, the record of that release, which a restarted estimator
//! runs again rather than its older start-up model.

use std::collections::BTreeMap;
use std::path::PathBuf;

use burn::tensor::Device;
use wakeline_model::modelfile::{self, LoadedModel, Release};
use wakeline_schema::AnyModelRecord;
use wakeline_trust::TrustSet;

/// Larger records are refused before they are decoded, by the estimator's subscriber (the
/// shipped model is 332 kB).
pub const DEFAULT_MAX_MODEL_BYTES: usize = 16 << 20;

#[derive(Debug, thiserror::Error)]
pub enum GateError {
    #[error("model state {0}: {1}")]
    State(String, String),
}

/// The highest release version run, per model name, as the state file holds it.
#[derive(Debug, Default, serde::Serialize, serde::Deserialize)]
struct State {
    highest: BTreeMap<String, u64>,
}

#[derive(Debug)]
pub struct ModelGate {
    follow: String,
    trust: Option<TrustSet>,
    state_path: Option<PathBuf>,
    state: State,
}

impl ModelGate {
    /// A gate for records named `follow`. The state file is read if it exists (one that does not
    /// parse is an error: starting afresh would forget every version it holds).
    pub fn open(
        follow: &str,
        trust: Option<TrustSet>,
        state_path: Option<PathBuf>,
    ) -> Result<Self, GateError> {
        let state = match &state_path {
            Some(p) => wakeline_common::state::read(p)
                .map_err(|e| GateError::State(e.path, e.why))?
                .unwrap_or_default(),
            None => State::default(),
        };
        Ok(Self {
            follow: follow.to_owned(),
            trust,
            state_path,
            state,
        })
    }

    /// The highest release version of `name` this estimator has run.
    pub fn highest(&self, name: &str) -> Option<u64> {
        self.state.highest.get(name).copied()
    }

    /// Where the record of the newest release run is kept (beside the state file).
    fn record_path(&self) -> Option<PathBuf> {
        self.state_path.as_ref().map(|p| p.with_extension("wlm"))
    }

    /// The model to start with: the newest release this estimator ran, when its record is kept
    /// and still passes every check (name, id, signature, expiry, the version the state holds)
    /// and is newer than `startup`; else `startup`. Either way its release counts as run.
    pub fn resume(
        &mut self,
        startup: LoadedModel,
        device: &Device,
        now_ms: u64,
    ) -> Result<LoadedModel, GateError> {
        let kept = self.record_path().filter(|p| p.exists()).and_then(|p| {
            let rec = modelfile::record_at(Some(&p)).ok()?;
            let admitted = modelfile::admit(AnyModelRecord::V2(rec), self.trust.as_ref(), device)
                .map_err(|e| tracing::warn!(file = %p.display(), error = %e, "the kept release does not load"))
                .ok()?;
            let m = admitted.model;
            let r = m.meta.release?;
            let fits = m.header.name == self.follow
                && self.highest(&self.follow) == Some(r.version)
                && now_ms <= r.not_after_unix_ms
                && startup.meta.release.is_none_or(|s| s.version < r.version);
            fits.then_some(m)
        });
        let model = match kept {
            Some(m) => {
                tracing::info!(model = %m.id(), "running the newest release this estimator ran before its restart");
                m
            }
            None => startup,
        };
        self.running(&model)?;
        Ok(model)
    }

    /// The model it starts with: its release counts as run.
    pub fn running(&mut self, model: &LoadedModel) -> Result<(), GateError> {
        if let Some(r) = model.meta.release {
            let name = model.header.name.clone();
            if self.highest(&name).is_none_or(|h| r.version > h) {
                self.state.highest.insert(name, r.version);
                self.save()?;
            }
        }
        Ok(())
    }

    /// Admits a record to run at `now_ms`, or says why not. Its name and release are checked
    /// first (cheap, from the header), then its id, signature and weights; the version it
    /// carries is recorded before it is handed over.
    pub fn admit(
        &mut self,
        rec: AnyModelRecord,
        device: &Device,
        now_ms: u64,
    ) -> Result<LoadedModel, String> {
        let record = modelfile::from_any(rec).map_err(|e| e.to_string())?;
        let name = record.header.name.clone();
        if name != self.follow {
            return Err(format!(
                "a record named {name:?} on the key of {:?}",
                self.follow
            ));
        }
        let id = record.header.model_id.clone();
        let release = modelfile::release_of(&record);
        if release.is_none() && self.trust.is_some() {
            return Err(format!(
                "{id} is signed without a release (version, expiry): re-sign it"
            ));
        }
        if let Some(Release {
            version,
            not_after_unix_ms,
        }) = release
        {
            if now_ms > not_after_unix_ms {
                return Err(format!(
                    "{id} expired at {not_after_unix_ms} ms (now {now_ms} ms)"
                ));
            }
            if let Some(h) = self.highest(&name) {
                if version <= h {
                    return Err(format!(
                        "{id} is release {version}, not newer than {h} already run (a rollback or a replay)"
                    ));
                }
            }
        }
        // The release is the record's own only once its id and signature hold.
        let kept = release.is_some().then(|| record.clone());
        let model = modelfile::admit(AnyModelRecord::V2(record), self.trust.as_ref(), device)
            .map_err(|e| e.to_string())?
            .model;
        if let (Some(r), Some(record)) = (release, kept) {
            // The record first, then the version: a crash between the two leaves the old
            // version with a record it does not match, which a restart ignores.
            if let Some(p) = self.record_path() {
                modelfile::write(&p, &record).map_err(|e| format!("keeping the release: {e}"))?;
            }
            self.state.highest.insert(name, r.version);
            self.save().map_err(|e| e.to_string())?;
        }
        Ok(model)
    }

    fn save(&self) -> Result<(), GateError> {
        match &self.state_path {
            Some(p) => wakeline_common::state::write(p, &self.state)
                .map_err(|e| GateError::State(e.path, e.why)),
            None => Ok(()),
        }
    }
}

/// Where the state is kept when `--model-state` names no file (see
/// [`wakeline_common::state::default_path`]), per node.
pub fn default_state_path(node: &str) -> Option<PathBuf> {
    wakeline_common::state::default_path(&format!("estimator-{node}-models.json"))
}
