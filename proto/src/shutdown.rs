//! SIGINT and SIGTERM for the servers' graceful shutdown.

use tokio::signal::unix::{Signal, SignalKind, signal};

/// Both signals, with their handlers installed when this is made. tokio installs a handler only
/// when its future is made, and `ctrl_c()` only when first polled: a SIGTERM that arrived before
/// then (a supervisor stopping a process just after its start) killed the process with the
/// default action instead of shutting it down, losing its final snapshot or checkpoint.
pub struct ShutdownSignals {
    interrupt: Signal,
    terminate: Signal,
}

impl ShutdownSignals {
    /// Installs the handlers; call it inside the runtime, before announcing the server.
    pub fn install() -> std::io::Result<Self> {
        Ok(Self {
            interrupt: signal(SignalKind::interrupt())?,
            terminate: signal(SignalKind::terminate())?,
        })
    }

    /// Resolves at the first SIGINT or SIGTERM since [`ShutdownSignals::install`].
    pub async fn recv(mut self) {
        tokio::select! {
            _ = self.interrupt.recv() => {}
            _ = self.terminate.recv() => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::ShutdownSignals;

    #[tokio::test]
    async fn a_signal_before_the_first_poll_is_caught() {
        let signals = ShutdownSignals::install().unwrap();
        let pid = std::process::id().to_string();
        let sent = std::process::Command::new("kill")
            .args(["-TERM", &pid])
            .status();
        assert!(sent.unwrap().success());
        tokio::time::timeout(std::time::Duration::from_secs(5), signals.recv())
            .await
            .expect("the SIGTERM raised before the first poll resolves recv()");
    }
}
