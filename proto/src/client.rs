//! Client helpers every weights consumer shares (actors, robots, the Python-free tools):
//! connecting with pedreg's message limits, and turning chunk streams into whole blobs.

use crate::auth::with_token;
use crate::v1::learner_client::LearnerClient;
use crate::v1::replay_client::ReplayClient;
use crate::v1::{GetWeightsRequest, SubscribeWeightsRequest, WeightsInfo, WeightsKind};
use crate::{MAX_MESSAGE_BYTES, WeightsAssembler};
use std::pin::Pin;
use std::time::{Duration, Instant};
use tokio_stream::{Stream, StreamExt};
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status};

/// A whole weights blob: its description and the safetensors bytes.
pub type WeightsBlob = (WeightsInfo, Vec<u8>);

/// Connects to a pedreg server (`http://host:port`, or `host:port`) with a connect timeout.
pub async fn connect(endpoint: &str) -> Result<Channel, tonic::transport::Error> {
    connect_with_ca(endpoint, None).await
}

/// Like [`connect`], for a server with TLS: `https://host:port` (or a bare `host:port`, which
/// means https here) verified against the PEM CA certificate(s) in `ca_pem`, the certificate
/// that signed the server's (pedreg builds trust no public roots). The host in the address must
/// be a name or IP in the server certificate. An explicit `http://` stays plain text.
pub async fn connect_with_ca(
    endpoint: &str,
    ca_pem: Option<&[u8]>,
) -> Result<Channel, tonic::transport::Error> {
    self::endpoint(endpoint, ca_pem, Duration::from_secs(3))?
        .connect()
        .await
}

/// The endpoint every pedreg client builds (actors, robots, replay sinks), not yet connected:
/// the scheme rules of [`connect_with_ca`], a connect timeout, `TCP_NODELAY`, and HTTP/2
/// keepalive pings every 10 s (also while idle) so a dead peer is noticed within about 20 s.
pub fn endpoint(
    address: &str,
    ca_pem: Option<&[u8]>,
    connect_timeout: Duration,
) -> Result<Endpoint, tonic::transport::Error> {
    let builder = Endpoint::from_shared(url(address, ca_pem.is_some()))?
        .connect_timeout(connect_timeout)
        .tcp_nodelay(true)
        .http2_keep_alive_interval(Duration::from_secs(10))
        .keep_alive_timeout(Duration::from_secs(10))
        .keep_alive_while_idle(true);
    match ca_pem {
        Some(ca) => {
            builder.tls_config(ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca)))
        }
        None => Ok(builder),
    }
}

/// `address` as a URL: kept when it has a scheme, else `https://` with `tls`, `http://` without.
pub fn url(address: &str, tls: bool) -> String {
    match (address.contains("://"), tls) {
        (true, _) => address.to_string(),
        (false, false) => format!("http://{address}"),
        (false, true) => format!("https://{address}"),
    }
}

/// Reads the PEM CA certificate a client should trust (the `--tls-ca` flags), refusing a file
/// that holds no certificate with a message that names it.
pub fn read_ca_pem(path: &std::path::Path) -> std::io::Result<Vec<u8>> {
    let pem = std::fs::read(path).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("cannot read the TLS CA certificate {}: {e}", path.display()),
        )
    })?;
    if !pem
        .windows(b"-----BEGIN CERTIFICATE-----".len())
        .any(|w| w == b"-----BEGIN CERTIFICATE-----")
    {
        return Err(std::io::Error::new(
            std::io::ErrorKind::InvalidData,
            format!(
                "{} holds no PEM certificate (no `-----BEGIN CERTIFICATE-----` line); pass the CA certificate that signed the server's",
                path.display()
            ),
        ));
    }
    Ok(pem)
}

/// A learner client with pedreg's message limits.
pub fn learner_client(channel: Channel) -> LearnerClient<Channel> {
    LearnerClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// A replay client with pedreg's message limits (on a lazily connected channel it reconnects by
/// itself after the peer went away).
pub fn replay_client(channel: Channel) -> ReplayClient<Channel> {
    ReplayClient::new(channel)
        .max_decoding_message_size(MAX_MESSAGE_BYTES)
        .max_encoding_message_size(MAX_MESSAGE_BYTES)
}

/// A status in one line: code, message and the transport errors under it (e.g. "connection
/// refused"), which tonic keeps as the source and its `Display` leaves out.
pub fn describe_status(status: &Status) -> String {
    let mut out = format!("{:?}: {}", status.code(), status.message());
    let mut source = std::error::Error::source(status);
    while let Some(e) = source {
        // hyper and tonic often repeat the text of the error they wrap.
        let text = e.to_string();
        if !out.ends_with(&text) {
            out.push_str(&format!(": {text}"));
        }
        source = e.source();
    }
    out
}

/// Exponential backoff for a reconnect loop, and the outage it waits out: the first failure
/// waits `min`, each further one twice as long up to `max`, and [`Backoff::succeeded`] starts
/// over from `min`. Sleeping is the caller's (so it can race the wait against a shutdown).
#[derive(Debug, Clone)]
pub struct Backoff {
    min: Duration,
    max: Duration,
    delay: Duration,
    outage: Option<Outage>,
}

/// A run of failed attempts since the last success: when the first failed, and how many have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Outage {
    pub since: Instant,
    pub failures: u64,
}

impl Backoff {
    /// Waits from `min` doubling to `max` (a `max` below `min` means `min`).
    pub fn new(min: Duration, max: Duration) -> Self {
        Self {
            min,
            max: max.max(min),
            delay: min,
            outage: None,
        }
    }

    /// Counts a failed attempt and returns how long to wait before the next one.
    pub fn failed(&mut self) -> Duration {
        let outage = self.outage.get_or_insert(Outage {
            since: Instant::now(),
            failures: 0,
        });
        outage.failures += 1;
        let wait = self.delay;
        self.delay = (self.delay * 2).min(self.max);
        wait
    }

    /// The wait the next failure will get.
    pub fn next_wait(&self) -> Duration {
        self.delay
    }

    /// The outage under way: `None` unless the last attempt failed.
    pub fn outage(&self) -> Option<Outage> {
        self.outage
    }

    /// An attempt got through: ends the outage and hands it back (`None` if there was none),
    /// but keeps the grown delay, so a peer that accepts and fails again at once is not
    /// hammered. Call [`Backoff::succeeded`] once the connection has proved itself.
    pub fn reconnected(&mut self) -> Option<Outage> {
        self.outage.take()
    }

    /// The connection has proved itself: ends any outage (handed back) and the next failure
    /// waits `min` again.
    pub fn succeeded(&mut self) -> Option<Outage> {
        self.delay = self.min;
        self.outage.take()
    }
}

/// The newest weights of `kind` (or NOT_FOUND if none reach `min_version` yet).
pub async fn fetch_weights(
    client: &mut LearnerClient<Channel>,
    kind: WeightsKind,
    min_version: u64,
    token: Option<&str>,
) -> Result<WeightsBlob, Status> {
    let request = with_token(
        Request::new(GetWeightsRequest {
            kind: kind as i32,
            min_version,
        }),
        token,
    )?;
    let mut stream = client.get_weights(request).await?.into_inner();
    let mut assembler = WeightsAssembler::default();
    while let Some(chunk) = stream.next().await {
        if let Some(done) = assembler
            .push(chunk?)
            .map_err(|e| Status::data_loss(e.to_string()))?
        {
            return Ok(done);
        }
    }
    Err(Status::unavailable(
        "the weights stream ended before a whole blob arrived",
    ))
}

/// Every new version of `kind` after `after_version`, as whole blobs; ends with the first error.
pub fn subscribe_weights(
    mut client: LearnerClient<Channel>,
    kind: WeightsKind,
    after_version: u64,
    token: Option<String>,
) -> Pin<Box<dyn Stream<Item = Result<WeightsBlob, Status>> + Send>> {
    Box::pin(async_stream(move |tx| async move {
        let request = match with_token(
            Request::new(SubscribeWeightsRequest {
                kind: kind as i32,
                after_version,
            }),
            token.as_deref(),
        ) {
            Ok(request) => request,
            Err(status) => return tx.send(Err(status)).await,
        };
        let mut stream = match client.subscribe_weights(request).await {
            Ok(response) => response.into_inner(),
            Err(status) => return tx.send(Err(status)).await,
        };
        let mut assembler = WeightsAssembler::default();
        while let Some(chunk) = stream.next().await {
            let item = match chunk {
                Ok(chunk) => match assembler.push(chunk) {
                    Ok(Some(done)) => Ok(done),
                    Ok(None) => continue,
                    Err(e) => Err(Status::data_loss(e.to_string())),
                },
                Err(status) => Err(status),
            };
            let failed = item.is_err();
            if tx.send(item).await.is_err() || failed {
                return Ok(());
            }
        }
        tx.send(Err(Status::unavailable("the weights subscription ended")))
            .await
    }))
}

/// A stream fed by a task through a small bounded channel (the consumer's pace is the producer's).
fn async_stream<T, F, Fut>(body: F) -> impl Stream<Item = T>
where
    T: Send + 'static,
    F: FnOnce(tokio::sync::mpsc::Sender<T>) -> Fut,
    Fut: std::future::Future<Output = Result<(), tokio::sync::mpsc::error::SendError<T>>>
        + Send
        + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(2);
    tokio::spawn(body(tx));
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_to_its_cap_and_starts_over_after_a_success() {
        let ms = Duration::from_millis;
        let mut backoff = Backoff::new(ms(200), ms(1000));
        assert_eq!(backoff.outage(), None);
        let waits: Vec<Duration> = (0..5).map(|_| backoff.failed()).collect();
        assert_eq!(waits, [ms(200), ms(400), ms(800), ms(1000), ms(1000)]);
        let outage = backoff.outage().expect("five failures");
        assert_eq!(outage.failures, 5);
        // Through again: the outage ends, the delay stays until the connection proves itself.
        assert_eq!(backoff.reconnected(), Some(outage));
        assert_eq!(backoff.reconnected(), None);
        assert_eq!(backoff.failed(), ms(1000));
        assert_eq!(backoff.outage().map(|o| o.failures), Some(1));
        assert_eq!(backoff.succeeded().map(|o| o.failures), Some(1));
        assert_eq!(backoff.next_wait(), ms(200));
        assert_eq!(backoff.failed(), ms(200));
        assert_eq!(Backoff::new(ms(50), ms(10)).failed(), ms(50));
        let mut capped = Backoff::new(ms(50), ms(10));
        capped.failed();
        assert_eq!(capped.next_wait(), ms(50), "a cap below min is min");
    }
}
