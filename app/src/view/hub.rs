//! The channels the view serves and the messages on them, shared by every client.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use tokio::sync::broadcast;

/// One advertised channel.
#[derive(Debug)]
pub struct Channel {
    pub id: u32,
    pub topic: String,
    pub schema_name: String,
    /// JSON Schema text.
    pub schema: String,
}

#[derive(Debug, Clone)]
pub enum Event {
    Advertise(Arc<Channel>),
    Message {
        channel: u32,
        time_ns: u64,
        payload: Arc<[u8]>,
    },
}

#[derive(Debug, Default)]
struct Channels {
    list: Vec<Arc<Channel>>,
    by_topic: HashMap<String, u32>,
}

/// What the clients share.
pub struct Hub {
    channels: Mutex<Channels>,
    tx: broadcast::Sender<Event>,
    session_id: String,
    /// Messages a slow client missed (its queue overflowed).
    pub lagged: AtomicU64,
    /// Samples refused at the zenoh side (wrong encoding for the key, undecodable).
    pub refused: AtomicU64,
    /// Messages put on channels.
    pub messages: AtomicU64,
}

impl Hub {
    pub fn new() -> Self {
        let (tx, _) = broadcast::channel(8192);
        Self {
            channels: Mutex::default(),
            tx,
            session_id: format!("wakeline-{}", wakeline_common::unix_ns()),
            lagged: AtomicU64::new(0),
            refused: AtomicU64::new(0),
            messages: AtomicU64::new(0),
        }
    }

    pub fn session_id(&self) -> &str {
        &self.session_id
    }

    pub fn subscribe(&self) -> broadcast::Receiver<Event> {
        self.tx.subscribe()
    }

    pub fn channels(&self) -> Vec<Arc<Channel>> {
        self.channels
            .lock()
            .map(|c| c.list.clone())
            .unwrap_or_default()
    }

    pub fn has_channel(&self, id: u32) -> bool {
        self.channels
            .lock()
            .map(|c| id >= 1 && (id as usize) <= c.list.len())
            .unwrap_or(false)
    }

    pub fn count_lagged(&self, n: u64) {
        self.lagged.fetch_add(n, Ordering::Relaxed);
    }

    /// The channel of `topic`, advertised to every client the first time it is seen.
    pub fn channel(&self, topic: &str, schema_name: &str, schema: impl FnOnce() -> String) -> u32 {
        let Ok(mut c) = self.channels.lock() else {
            return 0;
        };
        if let Some(&id) = c.by_topic.get(topic) {
            return id;
        }
        let id = c.list.len() as u32 + 1;
        let ch = Arc::new(Channel {
            id,
            topic: topic.to_owned(),
            schema_name: schema_name.to_owned(),
            schema: schema(),
        });
        c.list.push(ch.clone());
        c.by_topic.insert(topic.to_owned(), id);
        drop(c);
        let _ = self.tx.send(Event::Advertise(ch));
        id
    }

    pub fn publish(&self, channel: u32, time_ns: u64, payload: Vec<u8>) {
        self.messages.fetch_add(1, Ordering::Relaxed);
        let _ = self.tx.send(Event::Message {
            channel,
            time_ns,
            payload: payload.into(),
        });
    }
}
