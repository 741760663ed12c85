//! Edge decode-and-publish throughput, replaying a recorded byte stream at full speed (target
//! ≥ 100k frames/s), and the latency from a frame's last byte to zenoh delivery on loopback.
//!
//!     cargo bench -p wakeline-edge --bench edge_throughput

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use wakeline_common::ZenohArgs;
use wakeline_edge::acquire::{AcqConfig, Acquisition, Sink};
use wakeline_edge::publish::ZenohSink;
use wakeline_schema::{PressureSample, RangeSample, RobotId, TrialEvent};
use wakeline_testbed::{emulator, FaultPlan, TestbedParams};
use zenoh::qos::CongestionControl;

struct Null(u64);
impl Sink for Null {
    fn pressure(&mut self, s: &PressureSample) {
        self.0 += s.seq & 1;
    }
    fn range(&mut self, _: &RangeSample) {}
    fn trial(&mut self, _: &TrialEvent) {}
    fn command(&mut self, _: &[u8]) {}
}

fn acq() -> Acquisition {
    Acquisition::new(AcqConfig {
        robot: RobotId::new("bench").expect("valid"),
        laser_centre_mm: 400.0,
        fallback_baseline_samples: 250,
    })
}

/// A recorded byte stream of the reference trial (and the per-frame boundaries).
fn recording() -> (Vec<u8>, Vec<usize>, u64) {
    let mut emu = emulator(TestbedParams::default(), 7, FaultPlan::default()).expect("valid");
    let (mut bytes, mut ends, mut samples) = (Vec::new(), Vec::new(), 0u64);
    while let Some(c) = emu.next_chunk() {
        bytes.extend_from_slice(&c.bytes);
        ends.push(bytes.len());
        samples += u64::from(c.sample.is_some());
    }
    (bytes, ends, samples)
}

fn pct(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let (bytes, ends, samples) = recording();
    println!(
        "recording: reference trial, {} frames ({samples} samples), {} bytes",
        ends.len(),
        bytes.len()
    );

    // 1. Decode and process only (no network), in 4 KiB reads as from a serial port.
    let mut best = f64::INFINITY;
    for _ in 0..3 {
        let mut a = acq();
        let mut sink = Null(0);
        let t = Instant::now();
        for chunk in bytes.chunks(4096) {
            a.push(chunk, 0, &mut sink);
        }
        best = best.min(t.elapsed().as_secs_f64());
        assert_eq!(a.counters.samples, samples);
    }
    println!(
        "decode + compensate + debias (no publish): {:.0} frames/s",
        ends.len() as f64 / best
    );

    // 2. Decode and publish to a subscriber in another session on loopback.
    let port = 27_000 + (std::process::id() % 1000) as u16;
    let ep = format!("tcp/127.0.0.1:{port}");
    let pub_s = ZenohArgs::loopback(vec![ep.clone()], vec![]).open().await?;
    let sub_s = ZenohArgs::loopback(vec![], vec![ep]).open().await?;
    wakeline_common::wait_for_peers(&sub_s, 1, Duration::from_secs(5)).await?;
    let robot = RobotId::new("bench")?;
    let received = Arc::new(AtomicU64::new(0));
    let arrivals: Arc<Mutex<Vec<(u64, Instant)>>> = Arc::new(Mutex::new(Vec::with_capacity(4096)));
    let (r, arr) = (received.clone(), arrivals.clone());
    let _sub = sub_s
        .declare_subscriber(robot.pressure())
        .callback(move |s| {
            let now = Instant::now();
            r.fetch_add(1, Ordering::Relaxed);
            if let Ok(p) = wakeline_schema::decode::<PressureSample>(&s.payload().to_bytes()) {
                if let Ok(mut a) = arr.try_lock() {
                    if a.len() < a.capacity() {
                        a.push((p.seq, now));
                    }
                }
            }
        })
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    tokio::time::sleep(Duration::from_millis(300)).await;

    let mut sink = ZenohSink::new(&pub_s, &robot, CongestionControl::Block).await?;
    let (bytes_c, samples_c) = (bytes.clone(), samples);
    let (sink_back, elapsed) = tokio::task::spawn_blocking(move || {
        let mut a = acq();
        let t = Instant::now();
        for chunk in bytes_c.chunks(4096) {
            a.push(chunk, 0, &mut sink);
        }
        assert_eq!(a.counters.samples, samples_c);
        (sink, t.elapsed().as_secs_f64())
    })
    .await?;
    let got_all = tokio::time::timeout(Duration::from_secs(20), async {
        while received.load(Ordering::Relaxed) < samples {
            tokio::time::sleep(Duration::from_millis(5)).await;
        }
    })
    .await
    .is_ok();
    let delivered = received.load(Ordering::Relaxed);
    println!(
        "decode + publish (pressure and range per frame, congestion Block): {:.0} frames/s; subscriber received {delivered}/{samples} pressure samples{}",
        ends.len() as f64 / elapsed,
        if got_all { "" } else { " (INCOMPLETE)" }
    );

    // 3. Latency: frames fed one at a time at 500 frames/s; from the frame's last byte to the
    // subscriber's callback.
    arrivals
        .lock()
        .map_err(|_| anyhow::anyhow!("lock"))?
        .clear();
    let n = 3000usize;
    let fed: Arc<Mutex<Vec<(u64, Instant)>>> = Arc::new(Mutex::new(Vec::with_capacity(n)));
    let fed_c = fed.clone();
    let mut sink = sink_back;
    tokio::task::spawn_blocking(move || {
        let mut a = acq();
        let mut start = 0usize;
        let mut next = Instant::now();
        let mut count = 0usize;
        for &end in &ends {
            let frame = &bytes[start..end];
            start = end;
            let before = a.counters.samples;
            a.push(&frame[..frame.len() - 1], 0, &mut sink);
            let t0 = Instant::now();
            a.push(&frame[frame.len() - 1..], 0, &mut sink);
            if a.counters.samples > before {
                if let Ok(mut f) = fed_c.lock() {
                    f.push((a.counters.samples - 1, t0));
                }
                count += 1;
                if count >= n {
                    break;
                }
                next += Duration::from_micros(2000);
                if let Some(w) = next.checked_duration_since(Instant::now()) {
                    std::thread::sleep(w);
                }
            }
        }
    })
    .await?;
    tokio::time::sleep(Duration::from_millis(500)).await;
    let fed = fed.lock().map_err(|_| anyhow::anyhow!("lock"))?.clone();
    let arrivals = arrivals
        .lock()
        .map_err(|_| anyhow::anyhow!("lock"))?
        .clone();
    let t_of: std::collections::HashMap<u64, Instant> = arrivals.into_iter().collect();
    // seq starts at 0 for a fresh acquisition, so sample k has seq k.
    let mut lat: Vec<f64> = fed
        .iter()
        .filter_map(|(k, t0)| {
            t_of.get(k)
                .map(|t| t.duration_since(*t0).as_secs_f64() * 1e6)
        })
        .collect();
    let matched = lat.len();
    if matched > 0 {
        println!(
            "latency last byte -> zenoh delivery (loopback, {matched}/{} frames at 500/s): p50 {:.0} us, p99 {:.0} us, max {:.0} us",
            fed.len(),
            pct(&mut lat, 0.5),
            pct(&mut lat, 0.99),
            pct(&mut lat, 1.0)
        );
    }
    let _ = sub_s.close().await;
    let _ = pub_s.close().await;
    Ok(())
}
