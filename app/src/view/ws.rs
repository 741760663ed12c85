//! The Foxglove WebSocket protocol (v1, subprotocol `foxglove.websocket.v1`), server side: what
//! Foxglove and Lichtblick need to list channels, subscribe and plot. JSON text frames for
//! `serverInfo`, `advertise`, `unadvertise` and the client's `subscribe` / `unsubscribe`; binary
//! `messageData` frames (opcode 1, subscription id u32, receive time u64 ns, payload), all
//! little-endian. A plain HTTP GET on the same port gets the page (`page.html`).

use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;

use futures_util::{SinkExt, StreamExt};
use serde::Deserialize;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::broadcast;
use tokio_tungstenite::tungstenite::handshake::server::{Request, Response};
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::Message as WsMessage;

use super::hub::{Channel, Event, Hub};

pub const SUBPROTOCOL: &str = "foxglove.websocket.v1";
const PAGE: &str = include_str!("page.html");

/// The client's JSON operations this server takes.
#[derive(Debug, Deserialize)]
#[serde(tag = "op", rename_all = "camelCase")]
enum ClientOp {
    Subscribe {
        subscriptions: Vec<Subscription>,
    },
    Unsubscribe {
        #[serde(rename = "subscriptionIds")]
        subscription_ids: Vec<u32>,
    },
}

#[derive(Debug, Deserialize)]
struct Subscription {
    id: u32,
    #[serde(rename = "channelId")]
    channel_id: u32,
}

fn advertise(channels: &[Arc<Channel>]) -> String {
    let list: Vec<serde_json::Value> = channels
        .iter()
        .map(|c| {
            serde_json::json!({
                "id": c.id, "topic": c.topic, "encoding": "json",
                "schemaName": c.schema_name, "schema": c.schema, "schemaEncoding": "jsonschema",
            })
        })
        .collect();
    serde_json::json!({"op": "advertise", "channels": list}).to_string()
}

/// `messageData`: opcode 1, subscription id, log time, payload.
pub fn message_data(subscription: u32, time_ns: u64, payload: &[u8]) -> Vec<u8> {
    let mut b = Vec::with_capacity(13 + payload.len());
    b.push(1);
    b.extend_from_slice(&subscription.to_le_bytes());
    b.extend_from_slice(&time_ns.to_le_bytes());
    b.extend_from_slice(payload);
    b
}

fn status(level: u8, message: &str) -> String {
    serde_json::json!({"op": "status", "level": level, "message": message}).to_string()
}

/// Accepts connections until the listener fails; each client runs on its own task.
pub async fn serve(listener: TcpListener, hub: Arc<Hub>) {
    loop {
        match listener.accept().await {
            Ok((stream, peer)) => {
                let hub = hub.clone();
                tokio::spawn(async move {
                    if let Err(e) = client(stream, hub).await {
                        tracing::debug!(%peer, error = %e, "view client ended");
                    }
                });
            }
            Err(e) => {
                tracing::warn!(error = %e, "accepting a view client");
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

/// Whether the request head (peeked, not consumed) asks for a WebSocket.
async fn wants_websocket(stream: &TcpStream) -> std::io::Result<bool> {
    let mut buf = vec![0u8; 4096];
    for _ in 0..200 {
        let n = stream.peek(&mut buf).await?;
        let head = String::from_utf8_lossy(&buf[..n]).to_ascii_lowercase();
        if head.contains("\r\n\r\n") || n == buf.len() {
            return Ok(head.contains("upgrade: websocket"));
        }
        if n == 0 {
            return Ok(false);
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    Ok(false)
}

async fn page(mut stream: TcpStream) -> anyhow::Result<()> {
    let mut buf = vec![0u8; 8192];
    let n = stream.read(&mut buf).await?;
    let head = String::from_utf8_lossy(&buf[..n]);
    let path = head.split_whitespace().nth(1).unwrap_or("/");
    let (code, ty, body) = if path == "/" || path.starts_with("/?") || path == "/index.html" {
        ("200 OK", "text/html; charset=utf-8", PAGE)
    } else {
        ("404 Not Found", "text/plain", "not found\n")
    };
    let resp = format!(
        "HTTP/1.1 {code}\r\nContent-Type: {ty}\r\nContent-Length: {}\r\nCache-Control: no-store\r\nConnection: close\r\n\r\n{body}",
        body.len()
    );
    stream.write_all(resp.as_bytes()).await?;
    stream.shutdown().await?;
    Ok(())
}

/// How long a connection may take to say what it wants (a page, or the WebSocket handshake): a
/// client that opens a socket and says nothing does not hold a task for ever.
const HANDSHAKE: Duration = Duration::from_secs(10);

async fn client(stream: TcpStream, hub: Arc<Hub>) -> anyhow::Result<()> {
    if !wants_websocket(&stream).await? {
        return tokio::time::timeout(HANDSHAKE, page(stream))
            .await
            .map_err(|_| anyhow::anyhow!("no request in {HANDSHAKE:?}"))?;
    }
    let offered = std::sync::Mutex::new(false);
    let handshake =
        tokio_tungstenite::accept_hdr_async(stream, |req: &Request, mut resp: Response| {
            let ok = req
                .headers()
                .get_all("sec-websocket-protocol")
                .iter()
                .filter_map(|v| v.to_str().ok())
                .any(|v| v.split(',').any(|p| p.trim() == SUBPROTOCOL));
            if ok {
                resp.headers_mut().insert(
                    "sec-websocket-protocol",
                    HeaderValue::from_static(SUBPROTOCOL),
                );
            }
            if let Ok(mut o) = offered.lock() {
                *o = ok;
            }
            Ok(resp)
        });
    let ws = tokio::time::timeout(HANDSHAKE, handshake)
        .await
        .map_err(|_| anyhow::anyhow!("no WebSocket handshake in {HANDSHAKE:?}"))??;
    let (mut tx, mut rx) = ws.split();
    if !offered.lock().map(|o| *o).unwrap_or(false) {
        tx.send(WsMessage::Text(
            status(2, &format!("this server speaks {SUBPROTOCOL} only")).into(),
        ))
        .await?;
        return Ok(());
    }
    // Subscribe to the hub before listing its channels, so no channel falls between the two.
    let mut events = hub.subscribe();
    let info = serde_json::json!({
        "op": "serverInfo", "name": "wakeline view", "capabilities": [],
        "supportedEncodings": [], "metadata": {}, "sessionId": hub.session_id(),
    });
    tx.send(WsMessage::Text(info.to_string().into())).await?;
    tx.send(WsMessage::Text(advertise(&hub.channels()).into()))
        .await?;
    // channel id → subscription id
    let mut subs: HashMap<u32, u32> = HashMap::new();
    loop {
        tokio::select! {
            m = rx.next() => match m {
                None => return Ok(()),
                Some(Err(e)) => return Err(e.into()),
                Some(Ok(WsMessage::Text(t))) => match serde_json::from_str::<ClientOp>(&t) {
                    Ok(ClientOp::Subscribe { subscriptions }) => {
                        for s in subscriptions {
                            if hub.has_channel(s.channel_id) {
                                subs.insert(s.channel_id, s.id);
                            } else {
                                tx.send(WsMessage::Text(status(1, &format!("no channel {}", s.channel_id)).into())).await?;
                            }
                        }
                    }
                    Ok(ClientOp::Unsubscribe { subscription_ids }) => {
                        subs.retain(|_, sub| !subscription_ids.contains(sub));
                    }
                    // Other operations (parameters, services, client publishing) are not offered.
                    Err(_) => {}
                },
                Some(Ok(WsMessage::Close(_))) => return Ok(()),
                Some(Ok(_)) => {}
            },
            e = events.recv() => match e {
                Ok(Event::Advertise(c)) => tx.send(WsMessage::Text(advertise(&[c]).into())).await?,
                Ok(Event::Message { channel, time_ns, payload }) => {
                    if let Some(&sub) = subs.get(&channel) {
                        tx.send(WsMessage::Binary(message_data(sub, time_ns, &payload).into())).await?;
                    }
                }
                Err(broadcast::error::RecvError::Lagged(n)) => hub.count_lagged(n),
                Err(broadcast::error::RecvError::Closed) => return Ok(()),
            },
        }
    }
}
