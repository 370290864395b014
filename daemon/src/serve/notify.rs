//! systemd readiness, status and watchdog (sd_notify), behind a trait so
//! tests can see what the daemon would tell systemd.

use std::time::Duration;

/// What the daemon tells its supervisor.
pub trait Notifier: Send {
    fn ready(&self);
    fn status(&self, text: &str);
    fn watchdog(&self);
    fn stopping(&self);
    /// The watchdog period systemd asked for (`WatchdogSec=`), if any.
    fn watchdog_period(&self) -> Option<Duration>;
}

/// Talks to `$NOTIFY_SOCKET` when set; silent otherwise.
#[derive(Debug, Default)]
pub struct SdNotifier;

impl SdNotifier {
    fn send(&self, state: &[sd_notify::NotifyState]) {
        if std::env::var_os("NOTIFY_SOCKET").is_none() {
            return;
        }
        if let Err(e) = sd_notify::notify(state) {
            tracing::warn!("sd_notify failed: {e}");
        }
    }
}

impl Notifier for SdNotifier {
    fn ready(&self) {
        self.send(&[sd_notify::NotifyState::Ready]);
    }
    fn status(&self, text: &str) {
        self.send(&[sd_notify::NotifyState::Status(text)]);
    }
    fn watchdog(&self) {
        self.send(&[sd_notify::NotifyState::Watchdog]);
    }
    fn stopping(&self) {
        self.send(&[sd_notify::NotifyState::Stopping]);
    }
    fn watchdog_period(&self) -> Option<Duration> {
        sd_notify::watchdog_enabled()
    }
}
