//! Serving the emulated Arduino on a pseudo-terminal, so the edge opens it exactly like a USB
//! serial port. A stable symlink (like `/dev/serial/by-id/...`) points at the current pty; an
//! "unplug" closes the pty and later re-creates it under the same link.

use std::io::{Read, Write};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serialport::{SerialPort, TTYPort};

use crate::emulator::{Emulator, SentSample};

#[derive(Debug, Clone)]
pub struct ServeOptions {
    /// Symlink the edge opens.
    pub link: PathBuf,
    /// Simulated seconds per wall second (1 = real time); 0 = as fast as the reader takes it.
    pub speed: f64,
    /// Wall-clock wait before the first byte (time for a reader to open the port).
    pub start_delay: Duration,
    /// Unplug the cable at this simulator time for this long (both s).
    pub unplug: Option<(f64, f64)>,
    /// Reset the board at this simulator time (s).
    pub reset_at: Option<f64>,
    /// Keep every sent sample (with its truth) in the report.
    pub record: bool,
    /// After the trial, keep the port open (and silent) this long before it goes away, as a
    /// board stays plugged in after a trial; the one who started the testbed ends it.
    pub linger: Duration,
}

#[derive(Debug, Default)]
pub struct ServeReport {
    pub chunks: u64,
    pub samples_sent: u64,
    /// Samples generated while unplugged or refused by a full pty buffer.
    pub samples_dropped: u64,
    pub bytes: u64,
    pub samples: Vec<SentSample>,
    /// Each sample's fate: true if its bytes went onto the wire.
    pub on_wire: Vec<bool>,
}

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("cannot create a pseudo-terminal: {0}")]
    Pty(#[from] serialport::Error),
    #[error("cannot create the link {path}: {source}")]
    Link {
        path: PathBuf,
        source: std::io::Error,
    },
}

pub(crate) struct Port {
    pub(crate) master: TTYPort,
    // Held open so the line settings (raw mode) persist and the pty never hangs up under a reader.
    _slave: TTYPort,
}

pub(crate) fn plug(link: &Path) -> Result<Port, ServeError> {
    let (mut master, slave) = TTYPort::pair()?;
    master.set_timeout(Duration::from_millis(200))?;
    let name = slave.name().unwrap_or_default();
    let _ = std::fs::remove_file(link);
    std::os::unix::fs::symlink(&name, link).map_err(|source| ServeError::Link {
        path: link.to_owned(),
        source,
    })?;
    tracing::info!(link = %link.display(), pty = %name, "emulated Arduino plugged in");
    Ok(Port {
        master,
        _slave: slave,
    })
}

/// Streams the emulator's bytes onto a pty until the trial ends or `stop` returns true.
pub fn serve(
    mut emu: Emulator,
    opts: &ServeOptions,
    stop: &dyn Fn() -> bool,
) -> Result<ServeReport, ServeError> {
    let mut port = Some(plug(&opts.link)?);
    std::thread::sleep(opts.start_delay);
    let wall0 = Instant::now();
    let mut report = ServeReport::default();
    let mut reset_done = opts.reset_at.is_none();
    let mut unplugged_until: Option<f64> = None;
    let mut unplug_pending = opts.unplug;
    let mut cmd = [0u8; 64];
    while let Some(chunk) = emu.next_chunk() {
        if stop() {
            break;
        }
        if opts.speed > 0.0 {
            let due = Duration::from_secs_f64((chunk.t_s / opts.speed).max(0.0));
            if let Some(wait) = due.checked_sub(wall0.elapsed()) {
                std::thread::sleep(wait);
            }
        }
        if let Some((at, dur)) = unplug_pending {
            if chunk.t_s >= at {
                unplug_pending = None;
                port = None;
                let _ = std::fs::remove_file(&opts.link);
                tracing::info!(t_s = chunk.t_s, "emulated Arduino unplugged");
                unplugged_until = Some(at + dur);
            }
        }
        if let Some(until) = unplugged_until {
            if chunk.t_s >= until {
                unplugged_until = None;
                // Replugging a USB Arduino resets it (DTR), as the real board does.
                emu.reset();
                port = Some(plug(&opts.link)?);
                continue;
            }
        }
        if !reset_done && opts.reset_at.is_some_and(|t| chunk.t_s >= t) {
            reset_done = true;
            emu.reset();
        }
        let mut on_wire = false;
        if let Some(p) = port.as_mut() {
            match p.master.write_all(&chunk.bytes) {
                Ok(()) => on_wire = true,
                Err(e) => tracing::debug!(error = %e, "pty write refused (no reader?)"),
            }
            if let Ok(n) = p.master.bytes_to_read() {
                if n > 0 {
                    let take = (n as usize).min(cmd.len());
                    if let Ok(got) = p.master.read(&mut cmd[..take]) {
                        emu.receive(&cmd[..got]);
                    }
                }
            }
        }
        report.chunks += 1;
        report.bytes += chunk.bytes.len() as u64;
        if let Some(s) = chunk.sample {
            if on_wire {
                report.samples_sent += 1;
            } else {
                report.samples_dropped += 1;
            }
            if opts.record {
                report.samples.push(s);
                report.on_wire.push(on_wire);
            }
        }
    }
    // Give the reader time to drain the pty before it disappears (or linger, when asked).
    let until = Instant::now() + opts.linger.max(Duration::from_millis(300));
    while Instant::now() < until && !stop() {
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = std::fs::remove_file(&opts.link);
    Ok(report)
}
