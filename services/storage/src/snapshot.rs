//! Snapshot mode (`wakeline-storage run --snapshot S`), rosbag2's snapshot recorder: the last S
//! seconds held in memory, nothing written until asked. A query on
//! `wakeline/storage/<node>/snapshot` writes what is held as a storage directory of its own,
//! `DIR/snapshots/<unix ms>/` (one file per robot's trial or session, converted and checked as a
//! live recording is), and replies with its path.

use std::collections::VecDeque;
use std::path::{Path, PathBuf};

use crate::record::{RecordCounters, Recorder};

/// One message as it arrived (what the service's subscribers queue for the recorder).
#[derive(Debug, Clone)]
pub struct Held {
    pub key: String,
    pub encoding: String,
    pub payload: Vec<u8>,
    pub recv_ns: u64,
}

/// The last `keep_ns` of messages, and at most `max_bytes` of payload.
#[derive(Debug)]
pub struct Snapshot {
    keep_ns: u64,
    max_bytes: u64,
    held: VecDeque<Held>,
    bytes: u64,
    /// Messages let go before their time because the byte bound was reached.
    pub evicted_for_bytes: u64,
    pub written: u64,
    /// When the last snapshot was written (ns): each query writes up to the byte bound to disk,
    /// so queries closer together than [`MIN_INTERVAL_NS`] are refused.
    last_write_ns: Option<u64>,
    /// Queries refused for coming too soon after a snapshot.
    pub refused_too_soon: u64,
}

#[derive(Debug, thiserror::Error)]
pub enum SnapshotError {
    #[error("a snapshot was written less than 1 s ago; ask again")]
    TooSoon,
    #[error("writing the snapshot: {0}")]
    Io(#[from] std::io::Error),
}

/// The least time between two snapshots.
pub const MIN_INTERVAL_NS: u64 = 1_000_000_000;

/// What one snapshot wrote.
#[derive(Debug)]
pub struct Written {
    pub dir: PathBuf,
    pub messages: usize,
    pub files: u64,
    pub counters: RecordCounters,
}

impl Snapshot {
    pub fn new(keep_ns: u64, max_bytes: u64) -> Self {
        Self {
            keep_ns,
            max_bytes: max_bytes.max(1),
            held: VecDeque::new(),
            bytes: 0,
            evicted_for_bytes: 0,
            written: 0,
            last_write_ns: None,
            refused_too_soon: 0,
        }
    }

    pub fn len(&self) -> usize {
        self.held.len()
    }

    pub fn is_empty(&self) -> bool {
        self.held.is_empty()
    }

    /// Holds a message; lets go of what is older than the window or over the byte bound.
    pub fn push(&mut self, m: Held) {
        self.bytes += m.payload.len() as u64;
        let now = m.recv_ns;
        self.held.push_back(m);
        while let Some(old) = self.held.front() {
            let expired = now.saturating_sub(old.recv_ns) > self.keep_ns;
            let over = self.bytes > self.max_bytes && self.held.len() > 1;
            if !(expired || over) {
                break;
            }
            if !expired {
                self.evicted_for_bytes += 1;
            }
            if let Some(old) = self.held.pop_front() {
                self.bytes -= old.payload.len() as u64;
            }
        }
    }

    /// Writes what is held (it stays held) under `root/snapshots/<now ms>/`; refused within
    /// [`MIN_INTERVAL_NS`] of the last one.
    pub fn write(&mut self, root: &Path, now_ns: u64) -> Result<Written, SnapshotError> {
        if let Some(last) = self.last_write_ns {
            if now_ns.saturating_sub(last) < MIN_INTERVAL_NS {
                self.refused_too_soon += 1;
                return Err(SnapshotError::TooSoon);
            }
        }
        let mut dir = root
            .join("snapshots")
            .join((now_ns / 1_000_000).to_string());
        let mut n = 1;
        while dir.exists() {
            n += 1;
            dir = root
                .join("snapshots")
                .join(format!("{}-{n}", now_ns / 1_000_000));
        }
        std::fs::create_dir_all(&dir)?;
        let mut rec = Recorder::new(&dir);
        for m in &self.held {
            rec.record(&m.key, &m.encoding, &m.payload, m.recv_ns);
        }
        rec.finish_all();
        self.written += 1;
        self.last_write_ns = Some(now_ns);
        Ok(Written {
            dir,
            messages: self.held.len(),
            files: rec.counters.files_finished,
            counters: rec.counters,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn held(t_ms: u64, n: usize) -> Held {
        Held {
            key: "wakeline/r1/all/range".into(),
            encoding: "text/plain".into(),
            payload: vec![7; n],
            recv_ns: t_ms * 1_000_000,
        }
    }

    #[test]
    fn holds_the_last_seconds_and_no_more_than_the_bytes() {
        let mut s = Snapshot::new(2_000_000_000, 1 << 20);
        for t in 0..500u64 {
            s.push(held(t * 20, 10));
        }
        // 0 … 9.98 s at 50 Hz: what is within 2 s of the newest (7.98 … 9.98 s) stays.
        assert_eq!(s.len(), 101);
        assert_eq!(s.held.front().map(|h| h.recv_ns), Some(7_980_000_000));
        let mut small = Snapshot::new(u64::MAX, 100);
        for t in 0..50u64 {
            small.push(held(t, 10));
        }
        assert_eq!((small.len(), small.evicted_for_bytes), (10, 40));
    }

    #[test]
    fn writes_a_storage_directory_of_its_own() {
        use wakeline_schema::{encode, encoding_string, RangeSample};
        let root = std::env::temp_dir().join(format!("wakeline-snap-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let mut s = Snapshot::new(60_000_000_000, 1 << 20);
        for seq in 0..20u64 {
            let r = RangeSample {
                seq,
                epoch: 1,
                device_time_us: seq * 20_000,
                host_time_ns: seq,
                adc: 10,
                range_mm: 300.0,
                x_mm: 1.0,
            };
            s.push(Held {
                key: "wakeline/r1/all/range".into(),
                encoding: encoding_string::<RangeSample>(),
                payload: encode(&r),
                recv_ns: 1_000_000_000 + seq * 20_000_000,
            });
        }
        let w = s.write(&root, 5_000_000_000).expect("written");
        assert_eq!((w.messages, w.files, w.counters.recorded), (20, 1, 20));
        assert!(w.dir.starts_with(root.join("snapshots")));
        let entries = crate::index::scan(&w.dir);
        assert_eq!(entries.len(), 1);
        assert_eq!(entries[0].messages, 20);
        // The main directory's index does not see snapshots.
        assert!(crate::index::scan(&root).is_empty());
        // A second query within a second is refused; one a second later gets a directory of its own.
        assert!(matches!(
            s.write(&root, 5_500_000_000),
            Err(SnapshotError::TooSoon)
        ));
        assert_eq!(s.refused_too_soon, 1);
        let w2 = s.write(&root, 6_000_000_000).expect("written");
        assert_ne!(w2.dir, w.dir);
        let _ = std::fs::remove_dir_all(&root);
    }
}
