//! What the replay's integration tests and its transport bench share: a small store config and
//! a gRPC replay server on 127.0.0.1:0 in a runtime of its own. Included by `tests/e2e.rs` and,
//! through `#[path]`, by `benches/transport.rs`.

use std::future::Future;
use std::sync::Arc;

use pedreg_proto::auth::Tokens;
use pedreg_replay::{FrameShape, ReplayConfig, ReplayError, ReplayStore};

/// A store of `capacity` transitions of 3 x `size` x `size` frames from up to `max_actors`
/// actors, which samples as soon as it holds one.
pub fn small_config(capacity: usize, size: u32, max_actors: u32) -> ReplayConfig {
    ReplayConfig {
        capacity,
        min_size_to_sample: 1,
        frame: FrameShape { channels: 3, size },
        max_actors,
        ..ReplayConfig::default()
    }
}

/// `grpc::serve` over a store, without tokens or TLS, until [`GrpcServer::stop`].
pub struct GrpcServer {
    rt: tokio::runtime::Runtime,
    /// Where it listens (`127.0.0.1:<port>`).
    pub addr: String,
    stop: tokio::sync::oneshot::Sender<()>,
    task: tokio::task::JoinHandle<Result<(), ReplayError>>,
}

impl GrpcServer {
    pub fn start(store: Arc<ReplayStore>) -> Self {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .unwrap();
        let addr = listener.local_addr().unwrap().to_string();
        let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
        let task = rt.spawn(pedreg_replay::grpc::serve(
            listener,
            store,
            Tokens::disabled(),
            None,
            async {
                let _ = stopped.await;
            },
        ));
        Self {
            rt,
            addr,
            stop,
            task,
        }
    }

    /// Runs `f` (a client, say) on the server's runtime.
    #[allow(
        dead_code,
        reason = "the e2e tests query the server; the bench does not"
    )]
    pub fn block_on<T>(&self, f: impl Future<Output = T>) -> T {
        self.rt.block_on(f)
    }

    /// Shuts the server down gracefully; what `serve` returned.
    pub fn stop(self) -> Result<(), ReplayError> {
        let _ = self.stop.send(());
        self.rt.block_on(self.task).expect("the server task ran")
    }
}
