//! Ed25519 signatures for what crosses a shared network and changes what a robot does: model
//! records (the trainer signs, an estimator with `--trust` loads only what a trusted key signed)
//! and trial control (a controller signs, an edge with `--trust` ignores unsigned remote events).
//!
//! Every signature is over a *domain* (what kind of thing is signed) followed by the bytes, so a
//! signature made for one purpose cannot be replayed as another.
//!
//! Key files are one line of text:
//!
//! ```text
//! wakeline-ed25519-secret <64 hex digits: the 32-byte seed>        (mode 0600, never in git)
//! wakeline-ed25519-public <64 hex digits: the public key> <name>
//! ```
//!
//! A trust file holds any number of public-key lines (`#` starts a comment).

use std::fmt;
use std::io::Write;
use std::path::{Path, PathBuf};

use ed25519_dalek::{Signature, Signer as _, SigningKey, Verifier as _, VerifyingKey};
use sha2::{Digest, Sha256};

/// The domain of a model record's signature (over its content digest).
pub const MODEL_DOMAIN: &str = "wakeline model record v2";
/// The domain of a trial event's signature (over its key expression and payload).
pub const TRIAL_DOMAIN: &str = "wakeline trial event v1";

/// Length of a public key and of a signature, bytes.
pub const PUBLIC_KEY_LEN: usize = 32;
pub const SIGNATURE_LEN: usize = 64;

const SECRET_TAG: &str = "wakeline-ed25519-secret";
const PUBLIC_TAG: &str = "wakeline-ed25519-public";

#[derive(Debug, thiserror::Error)]
pub enum KeyError {
    #[error("{0}: {1}")]
    Io(String, std::io::Error),
    #[error("{path}:{line}: {reason}")]
    Parse {
        path: String,
        line: usize,
        reason: String,
    },
    #[error("{0} already exists (refusing to overwrite a key)")]
    Exists(String),
    #[error("no randomness from the operating system: {0}")]
    Random(String),
    #[error("key name {0:?}: letters, digits, '-', '_', '.' and '@' only, 1 to 64 of them")]
    Name(String),
    #[error("no public key in {0}")]
    Empty(String),
}

/// Why a signed thing was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum Refusal {
    #[error("unsigned")]
    Unsigned,
    #[error("malformed signature: {0}")]
    Malformed(String),
    #[error("signed by key {0}, which is not trusted")]
    UnknownKey(String),
    #[error("bad signature by {0} (the content was changed after signing, or it was signed for something else)")]
    BadSignature(String),
}

/// SHA-256 of the concatenation of `parts`.
pub fn digest(parts: &[&[u8]]) -> [u8; 32] {
    let mut h = Sha256::new();
    for p in parts {
        h.update(p);
    }
    h.finalize().into()
}

fn signed_message(domain: &str, msg: &[u8]) -> Vec<u8> {
    let mut m = Vec::with_capacity(domain.len() + 1 + msg.len());
    m.extend_from_slice(domain.as_bytes());
    m.push(0);
    m.extend_from_slice(msg);
    m
}

/// What a trial event's signature covers: the key expression it was put on (so an event signed
/// for one robot cannot be replayed on another's key) and the payload.
pub fn trial_message(key_expr: &str, payload: &[u8]) -> Vec<u8> {
    let mut m = Vec::with_capacity(key_expr.len() + 1 + payload.len());
    m.extend_from_slice(key_expr.as_bytes());
    m.push(0);
    m.extend_from_slice(payload);
    m
}

/// A short printable name of a public key: its first 8 bytes in hex.
pub fn fingerprint(public_key: &[u8]) -> String {
    hex::encode(&public_key[..public_key.len().min(8)])
}

fn valid_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.@".contains(c))
}

/// A secret signing key with the name it was generated under.
pub struct Signer {
    key: SigningKey,
    name: String,
}

impl fmt::Debug for Signer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // Never the secret.
        f.debug_struct("Signer")
            .field("name", &self.name)
            .field("public", &fingerprint(&self.public_key()))
            .finish()
    }
}

impl Signer {
    /// A new key from the operating system's randomness.
    pub fn generate(name: &str) -> Result<Self, KeyError> {
        if !valid_name(name) {
            return Err(KeyError::Name(name.into()));
        }
        let mut seed = [0u8; 32];
        getrandom::getrandom(&mut seed).map_err(|e| KeyError::Random(e.to_string()))?;
        Ok(Self {
            key: SigningKey::from_bytes(&seed),
            name: name.into(),
        })
    }

    /// Reads a secret key file. The name is the file's stem.
    pub fn read(path: &Path) -> Result<Self, KeyError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| KeyError::Io(path.display().to_string(), e))?;
        let parse = |reason: String| KeyError::Parse {
            path: path.display().to_string(),
            line: 1,
            reason,
        };
        let mut words = text.split_whitespace();
        match words.next() {
            Some(SECRET_TAG) => {}
            Some(PUBLIC_TAG) => {
                return Err(parse(
                    "this is a public key; signing needs the secret key file".into(),
                ))
            }
            _ => return Err(parse(format!("expected `{SECRET_TAG} <hex>`"))),
        }
        let seed: [u8; 32] = words
            .next()
            .and_then(|h| hex::decode(h).ok())
            .and_then(|b| b.try_into().ok())
            .ok_or_else(|| parse("the secret is not 64 hex digits".into()))?;
        let name = path
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .filter(|n| valid_name(n))
            .unwrap_or_else(|| "key".into());
        Ok(Self {
            key: SigningKey::from_bytes(&seed),
            name,
        })
    }

    /// Writes the secret to `path` (mode 0600, never over an existing file) and the public key
    /// beside it as `<path>.pub`; returns the public key's path.
    pub fn write(&self, path: &Path) -> Result<PathBuf, KeyError> {
        let io = |p: &Path, e| KeyError::Io(p.display().to_string(), e);
        let pub_path = PathBuf::from(format!("{}.pub", path.display()));
        for p in [path, pub_path.as_path()] {
            if p.exists() {
                return Err(KeyError::Exists(p.display().to_string()));
            }
        }
        let mut opts = std::fs::OpenOptions::new();
        opts.write(true).create_new(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::OpenOptionsExt;
            opts.mode(0o600);
        }
        let mut f = opts.open(path).map_err(|e| io(path, e))?;
        writeln!(f, "{SECRET_TAG} {}", hex::encode(self.key.to_bytes()))
            .map_err(|e| io(path, e))?;
        f.sync_all().map_err(|e| io(path, e))?;
        std::fs::write(&pub_path, self.public_line()).map_err(|e| io(&pub_path, e))?;
        Ok(pub_path)
    }

    /// The public key file's line.
    pub fn public_line(&self) -> String {
        format!(
            "{PUBLIC_TAG} {} {}\n",
            hex::encode(self.public_key()),
            self.name
        )
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn public_key(&self) -> [u8; PUBLIC_KEY_LEN] {
        self.key.verifying_key().to_bytes()
    }

    /// Signs `msg` for `domain`.
    pub fn sign(&self, domain: &str, msg: &[u8]) -> [u8; SIGNATURE_LEN] {
        self.key.sign(&signed_message(domain, msg)).to_bytes()
    }

    /// Public key then signature: what a zenoh attachment carries.
    pub fn attachment(&self, domain: &str, msg: &[u8]) -> Vec<u8> {
        let mut a = self.public_key().to_vec();
        a.extend_from_slice(&self.sign(domain, msg));
        a
    }
}

/// The public keys a service accepts signatures from.
#[derive(Debug, Clone, Default)]
pub struct TrustSet {
    keys: Vec<(VerifyingKey, String)>,
}

impl TrustSet {
    /// Reads every public-key line of every file. A file with none is an error (a trust set
    /// that trusts nobody is almost certainly a mistake), as is any line that does not parse.
    pub fn read(paths: &[PathBuf]) -> Result<Self, KeyError> {
        let mut set = Self::default();
        for path in paths {
            let text = std::fs::read_to_string(path)
                .map_err(|e| KeyError::Io(path.display().to_string(), e))?;
            let before = set.keys.len();
            for (i, line) in text.lines().enumerate() {
                let line = line.split('#').next().unwrap_or("").trim();
                if line.is_empty() {
                    continue;
                }
                let parse = |reason: String| KeyError::Parse {
                    path: path.display().to_string(),
                    line: i + 1,
                    reason,
                };
                let mut words = line.split_whitespace();
                if words.next() != Some(PUBLIC_TAG) {
                    return Err(parse(format!(
                        "expected `{PUBLIC_TAG} <hex> <name>` (is this a secret key?)"
                    )));
                }
                let bytes: [u8; 32] = words
                    .next()
                    .and_then(|h| hex::decode(h).ok())
                    .and_then(|b| b.try_into().ok())
                    .ok_or_else(|| parse("the key is not 64 hex digits".into()))?;
                let key = VerifyingKey::from_bytes(&bytes)
                    .map_err(|e| parse(format!("not an ed25519 public key: {e}")))?;
                let name = words.next().unwrap_or("unnamed").to_owned();
                set.keys.push((key, name));
            }
            if set.keys.len() == before {
                return Err(KeyError::Empty(path.display().to_string()));
            }
        }
        Ok(set)
    }

    /// A set of the given signers' public keys (tests, tools).
    pub fn of(signers: &[&Signer]) -> Self {
        Self {
            keys: signers
                .iter()
                .map(|s| (s.key.verifying_key(), s.name.clone()))
                .collect(),
        }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The names of the trusted keys.
    pub fn names(&self) -> Vec<&str> {
        self.keys.iter().map(|(_, n)| n.as_str()).collect()
    }

    /// Checks a signature by `public_key` over `msg` for `domain`; returns the signer's name.
    pub fn verify(
        &self,
        domain: &str,
        msg: &[u8],
        public_key: &[u8],
        signature: &[u8],
    ) -> Result<&str, Refusal> {
        if public_key.is_empty() && signature.is_empty() {
            return Err(Refusal::Unsigned);
        }
        if public_key.len() != PUBLIC_KEY_LEN || signature.len() != SIGNATURE_LEN {
            return Err(Refusal::Malformed(format!(
                "{} key bytes and {} signature bytes (expected {PUBLIC_KEY_LEN} and {SIGNATURE_LEN})",
                public_key.len(),
                signature.len()
            )));
        }
        let (key, name) = self
            .keys
            .iter()
            .find(|(k, _)| k.as_bytes().as_slice() == public_key)
            .ok_or_else(|| Refusal::UnknownKey(fingerprint(public_key)))?;
        let sig =
            Signature::from_slice(signature).map_err(|e| Refusal::Malformed(e.to_string()))?;
        key.verify(&signed_message(domain, msg), &sig)
            .map_err(|_| Refusal::BadSignature(name.clone()))?;
        Ok(name)
    }

    /// Checks an attachment made by [`Signer::attachment`].
    pub fn verify_attachment(
        &self,
        domain: &str,
        msg: &[u8],
        attachment: Option<&[u8]>,
    ) -> Result<&str, Refusal> {
        match attachment {
            None => Err(Refusal::Unsigned),
            Some(a) if a.len() != PUBLIC_KEY_LEN + SIGNATURE_LEN => {
                Err(Refusal::Malformed(format!("a {}-byte attachment", a.len())))
            }
            Some(a) => {
                let (k, s) = a.split_at(PUBLIC_KEY_LEN);
                self.verify(domain, msg, k, s)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("wakeline-trust-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).expect("temp dir");
        d
    }

    #[test]
    fn a_signature_verifies_only_for_its_key_domain_and_bytes() {
        let a = Signer::generate("trainer").expect("key");
        let b = Signer::generate("intruder").expect("key");
        let trust = TrustSet::of(&[&a]);
        let sig = a.sign(MODEL_DOMAIN, b"weights");
        let pk = a.public_key();
        assert_eq!(
            trust.verify(MODEL_DOMAIN, b"weights", &pk, &sig),
            Ok("trainer")
        );
        assert!(matches!(
            trust.verify(MODEL_DOMAIN, b"weightz", &pk, &sig),
            Err(Refusal::BadSignature(_))
        ));
        assert!(matches!(
            trust.verify(TRIAL_DOMAIN, b"weights", &pk, &sig),
            Err(Refusal::BadSignature(_))
        ));
        let bsig = b.sign(MODEL_DOMAIN, b"weights");
        assert!(matches!(
            trust.verify(MODEL_DOMAIN, b"weights", &b.public_key(), &bsig),
            Err(Refusal::UnknownKey(_))
        ));
        // b's signature presented under a's key.
        assert!(matches!(
            trust.verify(MODEL_DOMAIN, b"weights", &pk, &bsig),
            Err(Refusal::BadSignature(_))
        ));
        assert_eq!(
            trust.verify(MODEL_DOMAIN, b"weights", &[], &[]),
            Err(Refusal::Unsigned)
        );
        assert!(matches!(
            trust.verify(MODEL_DOMAIN, b"weights", &pk[..31], &sig),
            Err(Refusal::Malformed(_))
        ));
        let att = a.attachment(TRIAL_DOMAIN, b"start");
        assert_eq!(
            trust.verify_attachment(TRIAL_DOMAIN, b"start", Some(&att)),
            Ok("trainer")
        );
        assert_eq!(
            trust.verify_attachment(TRIAL_DOMAIN, b"start", None),
            Err(Refusal::Unsigned)
        );
        assert!(matches!(
            trust.verify_attachment(TRIAL_DOMAIN, b"start", Some(&att[1..])),
            Err(Refusal::Malformed(_))
        ));
    }

    #[test]
    fn key_files_round_trip_and_refuse_mistakes() {
        let d = dir("files");
        let key = d.join("trainer.key");
        let s = Signer::generate("trainer").expect("key");
        let pub_path = s.write(&key).expect("writes");
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&key).expect("meta").permissions().mode();
            assert_eq!(mode & 0o777, 0o600);
        }
        assert!(matches!(s.write(&key), Err(KeyError::Exists(_))));
        let back = Signer::read(&key).expect("reads");
        assert_eq!(back.public_key(), s.public_key());
        let trust = TrustSet::read(&[pub_path.clone()]).expect("trust");
        assert_eq!(trust.names(), vec!["trainer"]);
        // A public key is not a signing key, and a secret is not a trust entry.
        let e = Signer::read(&pub_path).expect_err("public").to_string();
        assert!(e.contains("public key"), "{e}");
        let e = TrustSet::read(&[key.clone()])
            .expect_err("secret")
            .to_string();
        assert!(e.contains("secret"), "{e}");
        let empty = d.join("empty.pub");
        std::fs::write(&empty, "# nobody\n").expect("write");
        assert!(matches!(TrustSet::read(&[empty]), Err(KeyError::Empty(_))));
        let bad = d.join("bad.pub");
        std::fs::write(&bad, format!("{PUBLIC_TAG} abcd x\n")).expect("write");
        let e = TrustSet::read(&[bad]).expect_err("short").to_string();
        assert!(e.contains(":1:") && e.contains("64 hex"), "{e}");
        assert!(Signer::generate("a b").is_err());
        assert!(!format!("{s:?}").contains(&hex::encode(s.key.to_bytes())));
        let _ = std::fs::remove_dir_all(&d);
    }
}
