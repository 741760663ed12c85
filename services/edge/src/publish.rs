//! Samples onto zenoh: one declared publisher per key, payloads in the frozen codec with the
//! schema in the encoding, put synchronously from the acquisition thread.

use wakeline_schema::{encode, Message, PressureSample, RangeSample, RobotId, TrialEvent};
use zenoh::qos::CongestionControl;
use zenoh::Wait;

use crate::acquire::Sink;

pub struct ZenohSink<'a> {
    pressure: zenoh::pubsub::Publisher<'a>,
    range: zenoh::pubsub::Publisher<'a>,
    trial: zenoh::pubsub::Publisher<'a>,
    /// Bytes for the device, drained by the service after each push.
    pub commands: Vec<Vec<u8>>,
    pub publish_errors: u64,
}

impl std::fmt::Debug for ZenohSink<'_> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ZenohSink")
            .field("publish_errors", &self.publish_errors)
            .finish_non_exhaustive()
    }
}

impl<'a> ZenohSink<'a> {
    pub async fn new(
        session: &zenoh::Session,
        robot: &RobotId,
        congestion: CongestionControl,
    ) -> anyhow::Result<Self> {
        // Each publisher carries its message type's encoding, so a put only moves bytes.
        let decl = |key: String, encoding: zenoh::bytes::Encoding, express: bool| {
            session
                .declare_publisher(key)
                .encoding(encoding)
                .congestion_control(congestion)
                .express(express)
        };
        let err = |e: zenoh::Error| anyhow::anyhow!("declaring publisher: {e}");
        use wakeline_common::encoding;
        Ok(Self {
            pressure: decl(robot.pressure(), encoding::<PressureSample>(), false)
                .await
                .map_err(err)?,
            range: decl(robot.range(), encoding::<RangeSample>(), false)
                .await
                .map_err(err)?,
            trial: decl(robot.trial(), encoding::<TrialEvent>(), true)
                .congestion_control(CongestionControl::Block)
                .await
                .map_err(err)?,
            commands: Vec::new(),
            publish_errors: 0,
        })
    }

    /// Waits until the trial events and the pressure both have a subscriber and the set of
    /// peers this session is linked to has not changed for a while (gossip makes a new peer link
    /// to the others it hears of, and messages put while those links come up were seen lost,
    /// duplicated and reordered), up to `timeout`; whether both happened.
    pub async fn wait_for_subscribers(
        &self,
        session: &zenoh::Session,
        timeout: std::time::Duration,
    ) -> bool {
        const SETTLED: std::time::Duration = std::time::Duration::from_millis(300);
        let deadline = tokio::time::Instant::now() + timeout;
        let mut peers: (Vec<zenoh::session::ZenohId>, tokio::time::Instant) =
            (Vec::new(), tokio::time::Instant::now());
        loop {
            let now = tokio::time::Instant::now();
            let mut ids: Vec<_> = session.info().peers_zid().await.collect();
            ids.extend(session.info().routers_zid().await);
            ids.sort();
            if ids != peers.0 {
                peers = (ids, now);
            }
            let matching = |p: &zenoh::pubsub::Publisher<'_>| {
                p.matching_status().wait().is_ok_and(|m| m.matching())
            };
            if matching(&self.trial)
                && matching(&self.pressure)
                && now.duration_since(peers.1) >= SETTLED
            {
                return true;
            }
            if now >= deadline {
                return false;
            }
            tokio::time::sleep(std::time::Duration::from_millis(10)).await;
        }
    }

    fn put<M: Message>(publisher: &zenoh::pubsub::Publisher<'_>, msg: &M, errors: &mut u64) {
        let r = publisher.put(encode(msg)).wait();
        if let Err(e) = r {
            *errors += 1;
            if *errors % 1000 == 1 {
                tracing::warn!(error = %e, errors = *errors, "publish failed");
            }
        }
    }
}

impl Sink for ZenohSink<'_> {
    fn pressure(&mut self, s: &PressureSample) {
        Self::put(&self.pressure, s, &mut self.publish_errors);
    }
    fn range(&mut self, s: &RangeSample) {
        Self::put(&self.range, s, &mut self.publish_errors);
    }
    fn trial(&mut self, e: &TrialEvent) {
        tracing::info!(trial = %e.trial_id, kind = ?e.kind, "trial event");
        Self::put(&self.trial, e, &mut self.publish_errors);
    }
    fn command(&mut self, bytes: &[u8]) {
        self.commands.push(bytes.to_vec());
    }
}
