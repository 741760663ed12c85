//! One MCAP file being written: zstd chunks, a channel per key, JSON messages with JSON Schemas,
//! the trial's metadata. It is written as `NAME.mcap.part` and renamed to `NAME.mcap` once
//! finished, so an unfinished file is recognisable after a crash.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions};

use crate::convert;

pub const PART_SUFFIX: &str = ".mcap.part";
/// Chunk size: small enough that a one-second flush closes little, large enough to compress.
const CHUNK_BYTES: u64 = 256 * 1024;
/// Message encoding for payloads storage could not convert (kept as they came).
pub const RAW_ENCODING: &str = "wakeline-raw";
/// Message encoding of the channel that keeps, raw, payloads refused as data: they claimed a
/// wakeline type and did not decode as it. Never mixed with a data channel of the same key.
pub const REJECTED_ENCODING: &str = "wakeline-rejected";

#[derive(Debug, thiserror::Error)]
pub enum FileError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Mcap {
        path: PathBuf,
        source: mcap::McapError,
    },
}

pub struct TrialFile {
    part: PathBuf,
    done: PathBuf,
    writer: mcap::Writer<BufWriter<File>>,
    schemas: HashMap<&'static str, u16>,
    /// (key, message encoding) → channel: a key's JSON, raw and rejected messages never share one.
    channels: HashMap<(String, &'static str), u16>,
    sequence: u32,
    pub messages: u64,
    /// Bytes of messages written (before compression).
    pub bytes: u64,
    pub first_ns: Option<u64>,
    pub last_ns: u64,
}

impl std::fmt::Debug for TrialFile {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TrialFile")
            .field("part", &self.part)
            .field("messages", &self.messages)
            .finish()
    }
}

impl TrialFile {
    /// Creates `dir/NAME.mcap.part` with the given metadata records. A name already taken (a
    /// finished file, or one being written: two trials with one id) gets a suffix, `NAME-2`,
    /// `NAME-3`, …: nothing recorded is ever overwritten.
    pub fn create(
        dir: &Path,
        name: &str,
        metadata: &[(String, BTreeMap<String, String>)],
    ) -> Result<Self, FileError> {
        std::fs::create_dir_all(dir).map_err(|source| FileError::Io {
            path: dir.to_owned(),
            source,
        })?;
        let (part, done, f) = {
            let mut k = 1u32;
            loop {
                let n = if k == 1 {
                    name.to_owned()
                } else {
                    format!("{name}-{k}")
                };
                let part = dir.join(format!("{n}{PART_SUFFIX}"));
                let done = dir.join(format!("{n}.mcap"));
                if done.exists() {
                    k += 1;
                    continue;
                }
                match std::fs::OpenOptions::new()
                    .write(true)
                    .create_new(true)
                    .open(&part)
                {
                    Ok(f) => break (part, done, f),
                    Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => k += 1,
                    Err(source) => {
                        return Err(FileError::Io {
                            path: part.clone(),
                            source,
                        })
                    }
                }
            }
        };
        if part.file_name() != Some(std::ffi::OsStr::new(&format!("{name}{PART_SUFFIX}"))) {
            tracing::warn!(name, file = %part.display(), "a file of this name exists; recording under a new name");
        }
        let mcap_err = |source| FileError::Mcap {
            path: part.clone(),
            source,
        };
        let mut writer = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            .profile("wakeline")
            .library(concat!("wakeline-storage ", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(f))
            .map_err(mcap_err)?;
        for (name, map) in metadata {
            writer
                .write_metadata(&Metadata {
                    name: name.clone(),
                    metadata: map.clone(),
                })
                .map_err(mcap_err)?;
        }
        Ok(Self {
            part,
            done,
            writer,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            sequence: 0,
            messages: 0,
            bytes: 0,
            first_ns: None,
            last_ns: 0,
        })
    }

    pub fn part_path(&self) -> &Path {
        &self.part
    }

    fn err(&self, source: mcap::McapError) -> FileError {
        FileError::Mcap {
            path: self.part.clone(),
            source,
        }
    }

    fn channel(
        &mut self,
        key: &str,
        ty: Option<&'static str>,
        zenoh_encoding: &str,
        rejected: bool,
    ) -> Result<u16, FileError> {
        let kind = match (rejected, ty) {
            (true, _) => REJECTED_ENCODING,
            (false, Some(_)) => "json",
            (false, None) => RAW_ENCODING,
        };
        if let Some(&id) = self.channels.get(&(key.to_owned(), kind)) {
            return Ok(id);
        }
        let (schema_id, msg_enc) = match ty.filter(|_| !rejected) {
            Some(t) => {
                let id = match self.schemas.get(t) {
                    Some(&id) => id,
                    None => {
                        let schema = convert::json_schema(t).unwrap_or_else(|| "{}".into());
                        let id = self
                            .writer
                            .add_schema(&convert::schema_name(t), "jsonschema", schema.as_bytes())
                            .map_err(|e| self.err(e))?;
                        self.schemas.insert(t, id);
                        id
                    }
                };
                (id, "json")
            }
            None => (0, kind),
        };
        let mut meta = BTreeMap::new();
        meta.insert("zenoh_encoding".to_owned(), zenoh_encoding.to_owned());
        let id = self
            .writer
            .add_channel(schema_id, key, msg_enc, &meta)
            .map_err(|e| self.err(e))?;
        self.channels.insert((key.to_owned(), kind), id);
        Ok(id)
    }

    /// Writes one message; `ty` None keeps the payload raw.
    pub fn write(
        &mut self,
        key: &str,
        ty: Option<&'static str>,
        zenoh_encoding: &str,
        data: &[u8],
        log_ns: u64,
        publish_ns: u64,
    ) -> Result<(), FileError> {
        let channel_id = self.channel(key, ty, zenoh_encoding, false)?;
        self.put(channel_id, data, log_ns, publish_ns)
    }

    /// Keeps a refused payload, raw, on the key's rejected channel (never a data channel).
    pub fn write_rejected(
        &mut self,
        key: &str,
        zenoh_encoding: &str,
        data: &[u8],
        log_ns: u64,
    ) -> Result<(), FileError> {
        let channel_id = self.channel(key, None, zenoh_encoding, true)?;
        self.put(channel_id, data, log_ns, log_ns)
    }

    fn put(
        &mut self,
        channel_id: u16,
        data: &[u8],
        log_ns: u64,
        publish_ns: u64,
    ) -> Result<(), FileError> {
        self.sequence = self.sequence.wrapping_add(1);
        let header = MessageHeader {
            channel_id,
            sequence: self.sequence,
            log_time: log_ns,
            publish_time: publish_ns,
        };
        self.writer
            .write_to_known_channel(&header, data)
            .map_err(|e| self.err(e))?;
        self.messages += 1;
        self.bytes += data.len() as u64;
        self.first_ns.get_or_insert(log_ns);
        self.last_ns = log_ns;
        Ok(())
    }

    /// Closes the current chunk and pushes it to the OS, so a crash loses nothing before this.
    pub fn flush(&mut self) -> Result<(), FileError> {
        self.writer.flush().map_err(|e| self.err(e))
    }

    /// Writes an extra metadata record (e.g. how the trial ended).
    pub fn metadata(&mut self, name: &str, map: BTreeMap<String, String>) -> Result<(), FileError> {
        self.writer
            .write_metadata(&Metadata {
                name: name.into(),
                metadata: map,
            })
            .map_err(|e| self.err(e))
    }

    /// Writes the summary and footer and renames the file to its final name.
    pub fn finish(mut self) -> Result<PathBuf, FileError> {
        self.writer.finish().map_err(|e| self.err(e))?;
        drop(self.writer);
        std::fs::rename(&self.part, &self.done).map_err(|source| FileError::Io {
            path: self.part.clone(),
            source,
        })?;
        Ok(self.done)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_trial_with_the_same_name_is_kept_beside_the_first() {
        let dir = std::env::temp_dir().join(format!("wakeline-file-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        let a = TrialFile::create(&dir, "t-0001", &[]).expect("first");
        // Same name while the first is still being written, and again once it is finished.
        let b = TrialFile::create(&dir, "t-0001", &[]).expect("second");
        let first = a.finish().expect("finish a");
        let c = TrialFile::create(&dir, "t-0001", &[]).expect("third");
        let second = b.finish().expect("finish b");
        let third = c.finish().expect("finish c");
        assert_eq!(first, dir.join("t-0001.mcap"));
        assert_eq!(second, dir.join("t-0001-2.mcap"));
        assert_eq!(third, dir.join("t-0001-3.mcap"));
        assert!(first.exists() && second.exists() && third.exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
