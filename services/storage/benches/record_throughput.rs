//! Sustained recording throughput with zero loss, from 1 robot and from 100 robots (target
//! ≥ 100k msg/s in total), and the file size per trial-hour of real-rate data.
//!
//!     cargo bench -p wakeline-storage --bench record_throughput

use std::time::{Duration, Instant};

use wakeline_common::Shutdown;
use wakeline_common::ZenohArgs;
use wakeline_edge::acquire::{AcqConfig, Acquisition, VecSink};
use wakeline_schema::{
    encode, encoding_string, PressureSample, RangeSample, RobotId, SensorReading, TrialConfig,
    TrialEvent, TrialEventKind, TrialSource,
};
use wakeline_storage::record::Recorder;
use wakeline_storage::service::{self, StorageConfig};
use wakeline_testbed::{emulator, FaultPlan, TestbedParams};
use zenoh::Wait;

fn sample(seq: u64) -> PressureSample {
    PressureSample {
        seq,
        epoch: 0,
        device_time_us: seq * 20_000,
        host_time_ns: 1_765_000_000_000_000_000 + seq * 20_000_000,
        sensors: (0..3u32)
            .map(|i| SensorReading {
                d1: 6_300_000 + (seq as u32 % 5000) + i,
                d2: 8_490_000 + i,
                temp_centi_c: 1815,
                pressure_pa: 104_500 + (seq % 300) as i32,
                debiased_pa: (seq % 300) as f32 * 0.5,
                fault: 0,
            })
            .collect(),
        baseline_ready: true,
    }
}

fn event(robot: &str, kind: TrialEventKind) -> TrialEvent {
    TrialEvent {
        trial_id: format!("{robot}-bench"),
        kind,
        device_time_us: 0,
        host_time_ns: 0,
        config: TrialConfig {
            y_mm: 250.0,
            speed_mm_min: 600.0,
            repetitions: 10,
            x_limit_mm: 175.0,
            source: TrialSource::Operator,
        },
    }
}

async fn throughput(robots: usize, total: u64, port: u16) -> anyhow::Result<()> {
    let dir = std::env::temp_dir().join(format!("wakeline-bench-{robots}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let ep = format!("tcp/127.0.0.1:{port}");
    let store_s = ZenohArgs::loopback(vec![ep.clone()], vec![]).open().await?;
    let pub_s = ZenohArgs::loopback(vec![], vec![ep]).open().await?;
    wakeline_common::wait_for_peers(&pub_s, 1, Duration::from_secs(5)).await?;
    let stop = Shutdown::new();
    let cfg = StorageConfig::new(dir.clone());
    let st = {
        let (s, stop) = (store_s.clone(), stop.clone());
        tokio::spawn(async move { service::run(cfg, &s, stop).await })
    };
    tokio::time::sleep(Duration::from_millis(500)).await;
    let ids: Vec<RobotId> = (0..robots)
        .map(|i| RobotId::new(&format!("b{i}")).expect("id"))
        .collect();
    let enc_t = zenoh::bytes::Encoding::from(encoding_string::<TrialEvent>());
    let enc_p = zenoh::bytes::Encoding::from(encoding_string::<PressureSample>());
    let payloads: Vec<Vec<u8>> = (0..1000).map(|k| encode(&sample(k))).collect();
    let t0 = Instant::now();
    let published = tokio::task::spawn_blocking({
        let pub_s = pub_s.clone();
        let ids = ids.clone();
        move || -> anyhow::Result<u64> {
            let block = zenoh::qos::CongestionControl::Block;
            let mut n = 0u64;
            for r in &ids {
                pub_s
                    .put(r.trial(), encode(&event(r.as_str(), TrialEventKind::Start)))
                    .encoding(enc_t.clone())
                    .congestion_control(block)
                    .wait()
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                n += 1;
            }
            let keys: Vec<String> = ids.iter().map(|r| r.pressure()).collect();
            for k in 0..total {
                let key = &keys[(k as usize) % keys.len()];
                pub_s
                    .put(key, payloads[(k % 1000) as usize].clone())
                    .encoding(enc_p.clone())
                    .congestion_control(block)
                    .wait()
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                n += 1;
            }
            for r in &ids {
                let stop = TrialEventKind::Stop {
                    completed: true,
                    reason: "bench".into(),
                };
                pub_s
                    .put(r.trial(), encode(&event(r.as_str(), stop)))
                    .encoding(enc_t.clone())
                    .congestion_control(block)
                    .wait()
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                n += 1;
            }
            Ok(n)
        }
    })
    .await??;
    let publish_s = t0.elapsed().as_secs_f64();
    // Wait until everything is on disk: stop the service, which drains its queue and finishes files.
    tokio::time::sleep(Duration::from_millis(200)).await;
    stop.set();
    let rep = st.await??;
    let all_s = t0.elapsed().as_secs_f64();
    let bytes: u64 = wakeline_storage::index::scan(&dir)
        .iter()
        .map(|e| e.bytes)
        .sum();
    println!(
        "{robots:>3} robot(s): {published} messages published in {publish_s:.2} s, recorded {} ({} lost); {:.0} msg/s sustained to disk (incl. finishing {} files); {:.1} MB",
        rep.counters.recorded,
        published - rep.counters.recorded,
        rep.counters.recorded as f64 / all_s,
        rep.counters.files_finished,
        bytes as f64 / 1e6
    );
    let _ = pub_s.close().await;
    let _ = store_s.close().await;
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

/// The reference trial at its real rate (50 Hz pressure and range, trial events), written by the
/// recorder: bytes per hour of trial.
fn file_size_per_hour() -> anyhow::Result<()> {
    let p = TestbedParams::default();
    let mut emu = emulator(p, 3, FaultPlan::default())?;
    let mut acq = Acquisition::new(AcqConfig {
        robot: RobotId::new("size")?,
        laser_centre_mm: 400.0,
        fallback_baseline_samples: 250,
    });
    let mut sink = VecSink::default();
    let mut t = 1_765_000_000_000_000_000u64;
    while let Some(c) = emu.next_chunk() {
        t += 20_000_000;
        acq.push(&c.bytes, t, &mut sink);
    }
    let dir = std::env::temp_dir().join(format!("wakeline-size-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let mut rec = Recorder::new(&dir);
    let robot = RobotId::new("size")?;
    let (ep, er, et) = (
        encoding_string::<PressureSample>(),
        encoding_string::<RangeSample>(),
        encoding_string::<TrialEvent>(),
    );
    let mut events = sink.trial.iter().peekable();
    for (p, r) in sink.pressure.iter().zip(&sink.range) {
        while let Some(e) = events.next_if(|e| e.host_time_ns <= p.host_time_ns) {
            rec.record(&robot.trial(), &et, &encode(e), e.host_time_ns);
        }
        rec.record(&robot.pressure(), &ep, &encode(p), p.host_time_ns);
        rec.record(&robot.range(), &er, &encode(r), r.host_time_ns);
    }
    for e in events {
        rec.record(&robot.trial(), &et, &encode(e), e.host_time_ns);
    }
    rec.finish_all();
    let entries = wakeline_storage::index::scan(&dir);
    let trial = entries
        .iter()
        .find(|e| e.is_trial)
        .ok_or_else(|| anyhow::anyhow!("no trial file"))?;
    let secs = sink.pressure.len() as f64 * 0.02;
    let wire: usize = sink.pressure.iter().map(|p| encode(p).len()).sum::<usize>()
        + sink.range.iter().map(|r| encode(r).len()).sum::<usize>();
    println!(
        "file size: reference trial ({secs:.0} s, {} messages, {:.1} MB on the wire) -> {:.2} MB MCAP (json, zstd) = {:.1} MB per trial-hour",
        trial.messages,
        wire as f64 / 1e6,
        trial.bytes as f64 / 1e6,
        trial.bytes as f64 / 1e6 / secs * 3600.0
    );
    let _ = std::fs::remove_dir_all(&dir);
    Ok(())
}

#[tokio::main(flavor = "multi_thread", worker_threads = 2)]
async fn main() -> anyhow::Result<()> {
    let base = 28_000 + (std::process::id() % 500) as u16 * 2;
    throughput(1, 300_000, base).await?;
    throughput(100, 300_000, base + 1).await?;
    file_size_per_hour()
}
