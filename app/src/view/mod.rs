//! `wakeline view`: the live keyspace over the Foxglove WebSocket protocol, so Foxglove or
//! Lichtblick (or the page served on the same port) plots it. Every live key is a channel with the
//! JSON Schema storage's MCAP files carry; derived channels put what a person wants on one plot:
//!
//! - `wakeline/<robot>/view/x`: the fused and single-window x̂ beside the laser's x at the same
//!   sample;
//! - `wakeline/<robot>/view/pass`: the per-pass speed and direction beside the trial's;
//! - `wakeline/formation/<name>/view/offsets`: each robot's offset from the head.
//!
//! A sample whose encoding is not its key's type, or that does not decode, is refused and
//! counted (`refused` in the closing line); it never reaches a channel.

mod hub;
pub mod ws;

use std::collections::{HashMap, VecDeque};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::{json, Value};
use wakeline_common::ZenohArgs;
use wakeline_schema::json::{json_schema, key_to_json};

use hub::Hub;

#[derive(Args, Debug)]
pub struct ViewArgs {
    /// Port of the WebSocket server (and of the page, http://HOST:PORT/).
    #[arg(long, default_value_t = 8765)]
    port: u16,
    /// Address to bind (0.0.0.0 to serve other hosts).
    #[arg(long, default_value = "127.0.0.1")]
    bind: std::net::IpAddr,
    /// Key expression to serve.
    #[arg(long, default_value = wakeline_schema::keys::EVERYTHING)]
    key: String,
    /// Stop after this many seconds (default: until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    #[command(flatten)]
    zenoh: ZenohArgs,
}

/// Laser samples kept per robot to pair each estimate with the truth at its own sample.
const LASER_HISTORY: usize = 4096;

#[derive(Default)]
struct RobotTruth {
    laser: VecDeque<((u64, u64), f64)>,
    speed_mm_min: Option<f64>,
    direction: Option<String>,
}

#[derive(Default)]
struct Derived {
    robots: HashMap<String, RobotTruth>,
}

fn num(v: &Value) -> Option<f64> {
    v.as_f64()
}

fn argmax(v: &Value) -> Option<usize> {
    let a = v.as_array()?;
    let mut best: Option<(usize, f64)> = None;
    for (i, x) in a.iter().enumerate() {
        let x = x.as_f64()?;
        if best.is_none_or(|(_, b)| x > b) {
            best = Some((i, x));
        }
    }
    best.map(|b| b.0)
}

const X_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"wakeline view x","type":"object","properties":{"robot":{"type":"string"},"host_time_ns":{"type":"integer"},"x_hat_mm":{"type":"number"},"x_single_mm":{"type":"number"},"x_laser_mm":{"type":["number","null"]},"x_reliable":{"type":"boolean"}},"required":["robot","host_time_ns","x_hat_mm","x_single_mm","x_laser_mm","x_reliable"]}"#;
const PASS_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"wakeline view pass","type":"object","properties":{"robot":{"type":"string"},"host_time_ns":{"type":"integer"},"pass_index":{"type":"integer"},"since_start_s":{"type":"number"},"speed_mm_min":{"type":["number","null"]},"speed_true_mm_min":{"type":["number","null"]},"direction":{"type":["string","null"]},"direction_true":{"type":["string","null"]}},"required":["robot","host_time_ns","pass_index","since_start_s","speed_mm_min","speed_true_mm_min","direction","direction_true"]}"#;
const OFFSETS_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"wakeline view offsets","type":"object","properties":{"host_time_ns":{"type":"integer"}},"additionalProperties":{"type":"number"},"required":["host_time_ns"]}"#;

impl Derived {
    /// Updates the truth and returns the derived messages (topic, schema name, schema, JSON).
    fn take(
        &mut self,
        key: &str,
        ty: &str,
        v: &Value,
    ) -> Vec<(String, &'static str, &'static str, Value)> {
        let robot = key.split('/').nth(1).unwrap_or("").to_owned();
        let mut out = Vec::new();
        match ty {
            "RangeSample" => {
                if let (Some(e), Some(s), Some(x)) =
                    (v["epoch"].as_u64(), v["seq"].as_u64(), num(&v["x_mm"]))
                {
                    let r = self.robots.entry(robot).or_default();
                    r.laser.push_back(((e, s), x));
                    while r.laser.len() > LASER_HISTORY {
                        r.laser.pop_front();
                    }
                }
            }
            "TrialEvent" => {
                let r = self.robots.entry(robot).or_default();
                r.speed_mm_min = num(&v["config"]["speed_mm_min"]);
                let kind = &v["kind"];
                if let Some(d) = kind["PassStart"]["direction"].as_str() {
                    r.direction = Some(d.to_owned());
                } else if kind.get("PassEnd").is_some()
                    || kind.get("Stop").is_some()
                    || kind == "Start"
                {
                    r.direction = None;
                }
            }
            "Estimate" => {
                let r = self.robots.entry(robot.clone()).or_default();
                let at = (
                    v["epoch"].as_u64().unwrap_or(0),
                    v["seq"].as_u64().unwrap_or(0),
                );
                let laser = r
                    .laser
                    .iter()
                    .rev()
                    .find(|(k, _)| *k == at)
                    .map(|(_, x)| *x);
                let t = v["host_time_ns"].as_u64().unwrap_or(0);
                out.push((
                    format!("wakeline/{robot}/view/x"),
                    "wakeline.view.X",
                    X_SCHEMA,
                    json!({"robot": robot, "host_time_ns": t, "x_hat_mm": v["fused"]["x_mm"],
                           "x_single_mm": v["single"]["x_mm"], "x_laser_mm": laser,
                           "x_reliable": v["x_reliable"]}),
                ));
                let pass = &v["pass"];
                let known = num(&pass["span_s"]).is_some_and(|s| s > 0.0);
                let speed = argmax(&pass["speed_probs"])
                    .filter(|_| known)
                    .and_then(|i| num(&v["speed_classes_mm_min"][i]));
                let dir = argmax(&pass["direction_probs"]).filter(|_| known).map(|i| {
                    if i == 0 {
                        "P"
                    } else {
                        "N"
                    }
                });
                out.push((
                    format!("wakeline/{robot}/view/pass"),
                    "wakeline.view.Pass",
                    PASS_SCHEMA,
                    json!({"robot": robot, "host_time_ns": t, "pass_index": pass["index"],
                           "since_start_s": pass["since_start_s"], "speed_mm_min": speed,
                           "speed_true_mm_min": r.speed_mm_min, "direction": dir,
                           "direction_true": r.direction}),
                ));
            }
            "FormationState" => {
                let mut o = serde_json::Map::new();
                o.insert("host_time_ns".into(), v["host_time_ns"].clone());
                for p in v["robots"].as_array().into_iter().flatten() {
                    if let (Some(r), Some(x)) =
                        (p["robot"].as_str(), num(&p["offset_from_head_mm"]))
                    {
                        o.insert(r.to_owned(), json!(x));
                    }
                }
                let name = key.split('/').nth(2).unwrap_or("");
                out.push((
                    format!("wakeline/formation/{name}/view/offsets"),
                    "wakeline.view.Offsets",
                    OFFSETS_SCHEMA,
                    Value::Object(o),
                ));
            }
            _ => {}
        }
        out
    }
}

fn on_sample(hub: &Hub, derived: &Mutex<Derived>, key: &str, encoding: &str, payload: &[u8]) {
    let (ty, v) = match key_to_json(key, encoding, payload) {
        Ok(x) => x,
        Err(e) => {
            hub.refused.fetch_add(1, Ordering::Relaxed);
            tracing::debug!(key, error = %e, "refused");
            return;
        }
    };
    let now = wakeline_common::unix_ns();
    let t = v["host_time_ns"].as_u64().filter(|t| *t > 0).unwrap_or(now);
    let id = hub.channel(key, &format!("wakeline.{ty}"), || {
        json_schema(ty).unwrap_or_else(|| "{}".into())
    });
    hub.publish(id, t, v.to_string().into_bytes());
    let extra = derived
        .lock()
        .map(|mut d| d.take(key, ty, &v))
        .unwrap_or_default();
    for (topic, name, schema, value) in extra {
        let id = hub.channel(&topic, name, || schema.to_owned());
        let t = value["host_time_ns"]
            .as_u64()
            .filter(|t| *t > 0)
            .unwrap_or(now);
        hub.publish(id, t, value.to_string().into_bytes());
    }
}

pub async fn run(a: ViewArgs) -> Result<()> {
    zenoh::key_expr::KeyExpr::try_from(a.key.clone())
        .map_err(|e| anyhow::anyhow!("--key {:?}: {e}", a.key))?;
    let deadline = match a.duration {
        Some(d) if !(d.is_finite() && d > 0.0) => {
            bail!("--duration {d}: a positive number of seconds")
        }
        d => d.map(|d| tokio::time::Instant::now() + Duration::from_secs_f64(d)),
    };
    let addr = std::net::SocketAddr::new(a.bind, a.port);
    let listener = tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("binding {addr}"))?;
    let local = listener.local_addr()?;
    let session = a.zenoh.open().await?;
    let hub = Arc::new(Hub::new());
    let derived = Arc::new(Mutex::new(Derived::default()));
    let (h, d) = (hub.clone(), derived.clone());
    let sub = session
        .declare_subscriber(a.key.clone())
        .callback(move |s| {
            on_sample(
                &h,
                &d,
                s.key_expr().as_str(),
                &s.encoding().to_string(),
                &s.payload().to_bytes(),
            );
        })
        .await
        .map_err(|e| anyhow::anyhow!("subscribing to {}: {e}", a.key))?;
    println!(
        "wakeline view: Foxglove WebSocket ({}) on ws://{local}, page on http://{local}/",
        ws::SUBPROTOCOL
    );
    let server = tokio::spawn(ws::serve(listener, hub.clone()));
    let stop = wakeline_common::shutdown_signal();
    tokio::pin!(stop);
    let until = async {
        match deadline {
            Some(d) => tokio::time::sleep_until(d).await,
            None => std::future::pending().await,
        }
    };
    tokio::select! {
        _ = &mut stop => {}
        _ = until => {}
    }
    server.abort();
    drop(sub);
    println!(
        "wakeline view: {} channels, {} messages, {} refused, {} missed by slow clients",
        hub.channels().len(),
        hub.messages.load(Ordering::Relaxed),
        hub.refused.load(Ordering::Relaxed),
        hub.lagged.load(Ordering::Relaxed)
    );
    wakeline_common::close(session).await
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn estimates_pair_with_the_laser_at_their_own_sample() {
        let mut d = Derived::default();
        for seq in 0..10u64 {
            d.take(
                "wakeline/f1/all/range",
                "RangeSample",
                &json!({"epoch": 2, "seq": seq, "x_mm": seq as f64 * 10.0}),
            );
        }
        d.take(
            "wakeline/f1/trial",
            "TrialEvent",
            &json!({"kind": {"PassStart": {"index": 0, "direction": "N"}},
                                                           "config": {"speed_mm_min": 600.0}}),
        );
        let est = json!({"epoch": 2, "seq": 7, "host_time_ns": 5, "fused": {"x_mm": 71.0},
            "single": {"x_mm": 69.0}, "x_reliable": true, "speed_classes_mm_min": [400.0, 600.0],
            "pass": {"index": 0, "since_start_s": 3.0, "span_s": 2.0, "speed_probs": [0.2, 0.8],
                     "direction_probs": [0.1, 0.9]}});
        let out = d.take("wakeline/f1/estimate", "Estimate", &est);
        assert_eq!(out[0].0, "wakeline/f1/view/x");
        assert_eq!(out[0].3["x_laser_mm"], json!(70.0));
        assert_eq!(out[1].3["speed_mm_min"], json!(600.0));
        assert_eq!(out[1].3["direction"], json!("N"));
        assert_eq!(out[1].3["direction_true"], json!("N"));
        // An estimate at a sample the view never saw has no laser value, rather than a wrong one.
        let mut late = est.clone();
        late["seq"] = json!(99);
        assert_eq!(
            d.take("wakeline/f1/estimate", "Estimate", &late)[0].3["x_laser_mm"],
            Value::Null
        );
        // Before the pass has any span, it says nothing about the speed.
        late["pass"]["span_s"] = json!(0.0);
        assert_eq!(
            d.take("wakeline/f1/estimate", "Estimate", &late)[1].3["speed_mm_min"],
            Value::Null
        );
        for s in [X_SCHEMA, PASS_SCHEMA, OFFSETS_SCHEMA] {
            serde_json::from_str::<Value>(s).expect("the derived schemas are JSON");
        }
    }

    #[test]
    fn message_data_frames_are_opcode_subscription_time_payload() {
        let b = ws::message_data(7, 0x0102_0304_0506_0708, b"{}");
        assert_eq!(b, [1, 7, 0, 0, 0, 8, 7, 6, 5, 4, 3, 2, 1, b'{', b'}']);
    }
}
