//! One stop signal for every service: set once (by SIGINT or SIGTERM, a test, or the process
//! that embeds the service), seen by blocking loops and by async code alike. A loop that sleeps
//! on it ([`Shutdown::sleep`]) wakes at once when it is set, instead of polling a flag.

use std::sync::{Arc, Condvar, Mutex};
use std::time::{Duration, Instant};

#[derive(Debug, Default)]
struct Inner {
    set: Mutex<bool>,
    changed: Condvar,
    notify: tokio::sync::Notify,
}

/// A service's stop signal; clones share it.
#[derive(Debug, Clone, Default)]
pub struct Shutdown(Arc<Inner>);

impl Shutdown {
    pub fn new() -> Self {
        Self::default()
    }

    /// A signal set on SIGINT or SIGTERM (call inside a tokio runtime).
    pub fn on_signal() -> Self {
        let s = Self::new();
        let t = s.clone();
        tokio::spawn(async move {
            crate::shutdown_signal().await;
            tracing::info!("shutting down");
            t.set();
        });
        s
    }

    /// Stops the service: every waiter wakes.
    pub fn set(&self) {
        let mut set = self.0.set.lock().unwrap_or_else(|e| e.into_inner());
        *set = true;
        self.0.changed.notify_all();
        self.0.notify.notify_waiters();
    }

    pub fn is_set(&self) -> bool {
        *self.0.set.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Sleeps for `d` or until the signal is set, whichever comes first; true if it is set.
    pub fn sleep(&self, d: Duration) -> bool {
        let until = Instant::now() + d;
        let mut set = self.0.set.lock().unwrap_or_else(|e| e.into_inner());
        while !*set {
            let left = until.saturating_duration_since(Instant::now());
            if left.is_zero() {
                break;
            }
            set = match self.0.changed.wait_timeout(set, left) {
                Ok((g, _)) => g,
                Err(e) => e.into_inner().0,
            };
        }
        *set
    }

    /// Resolves once the signal is set.
    pub async fn wait(&self) {
        loop {
            let notified = self.0.notify.notified();
            if self.is_set() {
                return;
            }
            notified.await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sleeper_wakes_when_the_signal_is_set() {
        let s = Shutdown::new();
        assert!(
            !s.sleep(Duration::from_millis(5)),
            "not set: the full sleep"
        );
        let t = s.clone();
        let waker = std::thread::spawn(move || {
            std::thread::sleep(Duration::from_millis(20));
            t.set();
        });
        // A sleep of a minute ends when the other thread sets the signal.
        assert!(s.sleep(Duration::from_secs(60)));
        waker.join().expect("joins");
        assert!(
            s.is_set() && s.sleep(Duration::from_secs(60)),
            "set stays set"
        );
    }

    #[tokio::test]
    async fn an_async_waiter_wakes_when_the_signal_is_set() {
        let s = Shutdown::new();
        let t = s.clone();
        tokio::spawn(async move {
            tokio::time::sleep(Duration::from_millis(10)).await;
            t.set();
        });
        tokio::time::timeout(Duration::from_secs(60), s.wait())
            .await
            .expect("woken");
        // Already set: at once.
        s.wait().await;
    }
}
