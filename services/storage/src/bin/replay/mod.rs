//! `replay`'s I/O: publishing the schedule on zenoh, and the keys that pause and step it.

use std::io::{IsTerminal, Read};
use std::process::{Command, Stdio};
use std::time::Duration;

use anyhow::Result;
use tokio::sync::mpsc;
use tokio::time::Instant;
use wakeline_storage::convert;
use wakeline_storage::play::{self, Control, KeyReader, PlayOptions, Player, Slot};
use wakeline_storage::read::StoredMessage;
use zenoh::Wait;

/// The terminal in character mode while the player reads keys; restored on drop.
struct RawTerminal {
    saved: Option<String>,
}

impl RawTerminal {
    fn enter() -> Self {
        let stty = |args: &[&str]| {
            Command::new("stty")
                .args(args)
                .stdin(Stdio::inherit())
                .output()
                .ok()
                .filter(|o| o.status.success())
        };
        let saved = stty(&["-g"]).map(|o| String::from_utf8_lossy(&o.stdout).trim().to_owned());
        if saved.is_some() {
            let _ = stty(&["-icanon", "-echo", "min", "1"]);
        }
        Self { saved }
    }
}

impl Drop for RawTerminal {
    fn drop(&mut self) {
        if let Some(s) = &self.saved {
            let _ = Command::new("stty").arg(s).stdin(Stdio::inherit()).status();
        }
    }
}

/// Whether this process is in the terminal's foreground process group: a background process
/// that reads its terminal, or changes its mode, is stopped by the kernel (SIGTTIN, SIGTTOU).
/// Read off `/proc/self/stat` (pgrp and tpgid, fields 5 and 8); where it cannot be read, the
/// answer is no, and the replay runs without keys.
fn owns_terminal() -> bool {
    let Ok(stat) = std::fs::read_to_string("/proc/self/stat") else {
        return false;
    };
    // The command name (field 2) is in parentheses and may hold spaces: count after its end.
    let Some((_, rest)) = stat.rsplit_once(')') else {
        return false;
    };
    let f: Vec<&str> = rest.split_whitespace().collect();
    match (f.get(2), f.get(5)) {
        (Some(pgrp), Some(tpgid)) => pgrp == tpgid,
        _ => false,
    }
}

/// Reads controls from stdin on a thread of its own (a closed stdin just ends the controls). A
/// terminal is read in character mode, and only when this process is in its foreground.
fn controls() -> (mpsc::UnboundedReceiver<Control>, Option<RawTerminal>) {
    let (tx, rx) = mpsc::unbounded_channel();
    let stdin = std::io::stdin();
    if stdin.is_terminal() && !owns_terminal() {
        return (rx, None);
    }
    let raw = stdin.is_terminal().then(RawTerminal::enter);
    std::thread::spawn(move || {
        let mut keys = KeyReader::default();
        let mut b = [0u8; 1];
        let mut stdin = stdin.lock();
        while let Ok(1) = stdin.read(&mut b) {
            if let Some(c) = keys.feed(b[0]) {
                if tx.send(c).is_err() {
                    break;
                }
            }
        }
    });
    (rx, raw)
}

fn publish(
    session: &zenoh::Session,
    m: &StoredMessage,
    repeat: u32,
    robot: Option<&str>,
) -> Result<()> {
    let (payload, encoding) = match (&m.ty, play::in_repeat(&m.data, repeat)) {
        (Some(ty), Some(json)) => convert::from_json(ty, &json)?,
        _ => m.wire()?,
    };
    session
        .put(play::key_for(&m.topic, robot), payload)
        .encoding(zenoh::bytes::Encoding::from(encoding))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .wait()
        .map_err(|e| anyhow::anyhow!("publishing: {e}"))
}

/// One key: on resuming, the schedule goes on from the next slot (`next_at` into it, wall time).
fn apply(p: &mut Player, c: Control, origin: &mut Instant, next_at: Duration, at_s: f64) {
    let was_paused = p.paused;
    p.control(c);
    if was_paused && !p.paused {
        let now = Instant::now();
        *origin = now.checked_sub(next_at).unwrap_or(now);
        eprintln!("replay: playing");
    } else if !was_paused && p.paused {
        eprintln!("replay: paused at {at_s:.3} s");
    }
}

pub async fn run(
    session: &zenoh::Session,
    msgs: &[StoredMessage],
    slots: &[Slot],
    o: &PlayOptions,
    looping: bool,
    start_paused: bool,
) -> Result<()> {
    let (mut ctl, _raw) = controls();
    let mut controls_open = true;
    let mut p = Player::new(start_paused);
    if start_paused {
        eprintln!("replay: paused; space plays, the right arrow (or n) steps, q stops");
    }
    let scaled = |at: Duration| {
        if o.rate > 0.0 {
            at.div_f64(o.rate)
        } else {
            Duration::ZERO
        }
    };
    let wall0 = std::time::Instant::now();
    let mut origin = Instant::now();
    let mut sent = 0u64;
    // Installed now: an unpaced replay may not wait on anything for a long time.
    let shutdown = wakeline_common::Shutdown::on_signal();
    let rejected = msgs.iter().filter(|m| m.is_rejected()).count();
    'play: loop {
        let slot = slots[p.next];
        // Wait until the slot is due (playing) or a step is granted (paused), taking keys.
        loop {
            let due = origin + scaled(slot.at);
            // Keys that came while publishing flat out (nothing below waits then).
            while let Ok(c) = ctl.try_recv() {
                apply(
                    &mut p,
                    c,
                    &mut origin,
                    scaled(slot.at),
                    slot.at.as_secs_f64() + o.start_s,
                );
            }
            if p.quit || shutdown.is_set() {
                break 'play;
            }
            if p.may_send() && (p.paused || Instant::now() >= due) {
                break;
            }
            let wait_until = if p.may_send() {
                due
            } else {
                Instant::now() + Duration::from_secs(3600)
            };
            tokio::select! {
                _ = shutdown.wait() => break 'play,
                _ = tokio::time::sleep_until(wait_until) => {}
                c = ctl.recv(), if controls_open => match c {
                    Some(c) => apply(&mut p, c, &mut origin, scaled(slot.at), slot.at.as_secs_f64() + o.start_s),
                    None => {
                        controls_open = false;
                        if p.paused {
                            anyhow::bail!("paused, and no keys can come (stdin closed or not this terminal's foreground): nothing resumes the replay");
                        }
                    }
                },
            }
        }
        publish(session, &msgs[slot.index], p.repeat, o.robot.as_deref())?;
        sent += 1;
        if p.paused {
            eprintln!(
                "replay: stepped to {:.3} s ({})",
                slot.at.as_secs_f64() + o.start_s,
                msgs[slot.index].topic
            );
        }
        if !p.sent(slots.len(), looping) {
            break;
        }
        if p.next == 0 {
            origin = Instant::now();
            // Unpaced, a loop takes milliseconds: no line per loop then.
            if o.rate > 0.0 {
                eprintln!("replay: loop {} from {:.1} s", p.repeat + 1, o.start_s);
            }
        }
    }
    println!(
        "replayed {sent} messages in {:.1} s{}",
        wall0.elapsed().as_secs_f64(),
        if rejected > 0 {
            format!(" ({rejected} payloads the recorder had refused were not replayed)")
        } else {
            String::new()
        }
    );
    Ok(())
}
