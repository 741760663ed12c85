//! What every service shows of itself, written once: a liveliness token held while it runs, and
//! its `ServiceStatus` on its status key, every `interval` while it runs and once more as it
//! stops. A service keeps its own counters and names its state; this holds the rest.

use std::time::{Duration, Instant};

use anyhow::Result;
use wakeline_schema::ServiceStatus;
use zenoh::Wait;

pub struct Presence {
    service: String,
    node: String,
    started: Instant,
    interval: Duration,
    last: Instant,
    publisher: zenoh::pubsub::Publisher<'static>,
    _token: zenoh::liveliness::LivelinessToken,
    /// Statuses that could not be put.
    pub publish_errors: u64,
}

impl std::fmt::Debug for Presence {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Presence")
            .field("service", &self.service)
            .field("node", &self.node)
            .field("publish_errors", &self.publish_errors)
            .finish_non_exhaustive()
    }
}

impl Presence {
    /// Declares `service`'s status publisher on `status_key` and its liveliness token on
    /// `alive_key` (both from the schema's key builders); `node` names it in its statuses.
    pub async fn declare(
        session: &zenoh::Session,
        service: &str,
        node: &str,
        status_key: String,
        alive_key: String,
        interval: Duration,
    ) -> Result<Self> {
        let publisher = session
            .declare_publisher(status_key)
            .encoding(crate::encoding::<ServiceStatus>())
            .express(true)
            .await
            .map_err(|e| anyhow::anyhow!("declaring the status publisher: {e}"))?;
        let token = session
            .liveliness()
            .declare_token(alive_key)
            .await
            .map_err(|e| anyhow::anyhow!("declaring the liveliness token: {e}"))?;
        let now = Instant::now();
        Ok(Self {
            service: service.to_owned(),
            node: node.to_owned(),
            started: now,
            interval,
            last: now,
            publisher,
            _token: token,
            publish_errors: 0,
        })
    }

    /// When the service started (its statuses' uptime counts from here).
    pub fn started(&self) -> Instant {
        self.started
    }

    /// Whether a periodic status is due: `interval` since the last one.
    pub fn due(&self) -> bool {
        self.last.elapsed() >= self.interval
    }

    /// The status of this service now, in `state` with `counters`.
    pub fn status(&self, state: &str, counters: &[(&str, u64)]) -> ServiceStatus {
        crate::service_status(
            &self.service,
            &self.node,
            self.started,
            state.to_owned(),
            counters,
        )
    }

    /// Puts `status` (from a blocking thread), restarting the interval.
    pub fn publish(&mut self, status: &ServiceStatus) {
        self.last = Instant::now();
        if let Err(e) = self.publisher.put(wakeline_schema::encode(status)).wait() {
            self.publish_errors += 1;
            if self.publish_errors % 100 == 1 {
                tracing::warn!(error = %e, errors = self.publish_errors, "status not published");
            }
        }
    }

    /// Puts `status` from async code, restarting the interval.
    pub async fn publish_async(&mut self, status: &ServiceStatus) {
        self.last = Instant::now();
        if let Err(e) = self.publisher.put(wakeline_schema::encode(status)).await {
            self.publish_errors += 1;
            if self.publish_errors % 100 == 1 {
                tracing::warn!(error = %e, errors = self.publish_errors, "status not published");
            }
        }
    }
}
