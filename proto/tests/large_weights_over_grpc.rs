//! Weights larger than gRPC's default 4 MiB message limit reach a client with default limits:
//! they travel as chunks. A real tonic server and client on 127.0.0.1.

use pedreg_proto::v1::learner_client::LearnerClient;
use pedreg_proto::v1::learner_server::{Learner, LearnerServer};
use pedreg_proto::v1::*;
use pedreg_proto::{WeightsAssembler, chunk_weights};
use std::pin::Pin;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status};

const BLOB_BYTES: usize = 17_343_120; // the paper network at 200 px

struct OneBlob(Vec<u8>);

type ChunkStream = Pin<Box<dyn Stream<Item = Result<WeightsChunk, Status>> + Send>>;

#[tonic::async_trait]
impl Learner for OneBlob {
    type GetWeightsStream = ChunkStream;
    type SubscribeWeightsStream = ChunkStream;

    async fn get_weights(
        &self,
        _: Request<GetWeightsRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        let info = WeightsInfo {
            version: 1,
            network: Some(pedreg_proto::NetConfig::paper(200).into()),
            ..Default::default()
        };
        let chunks = chunk_weights(info, &self.0);
        Ok(Response::new(Box::pin(tokio_stream::iter(
            chunks.into_iter().map(Ok),
        ))))
    }
    async fn subscribe_weights(
        &self,
        _: Request<SubscribeWeightsRequest>,
    ) -> Result<Response<ChunkStream>, Status> {
        Err(Status::unimplemented("not in this test"))
    }
    async fn plan(&self, _: Request<PlanRequest>) -> Result<Response<PlanResponse>, Status> {
        Err(Status::unimplemented("not in this test"))
    }
    async fn status(&self, _: Request<StatusRequest>) -> Result<Response<LearnerStatus>, Status> {
        Err(Status::unimplemented("not in this test"))
    }
}

#[tokio::test]
async fn paper_sized_weights_travel_in_chunks_with_default_limits() {
    let blob: Vec<u8> = (0..BLOB_BYTES).map(|i| (i % 253) as u8).collect();
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let server = tonic::transport::Server::builder()
        .add_service(LearnerServer::new(OneBlob(blob.clone())))
        .serve_with_incoming(tokio_stream::wrappers::TcpListenerStream::new(listener));
    let server = tokio::spawn(server);

    // Default client: 4 MiB decoding limit.
    let mut client = LearnerClient::connect(format!("http://{addr}"))
        .await
        .unwrap();
    let mut stream = client
        .get_weights(GetWeightsRequest {
            kind: WeightsKind::WeightsMain as i32,
            min_version: 0,
        })
        .await
        .unwrap()
        .into_inner();
    let mut assembler = WeightsAssembler::default();
    let mut complete = None;
    while let Some(chunk) = stream.next().await {
        if let Some(done) = assembler.push(chunk.unwrap()).unwrap() {
            complete = Some(done);
        }
    }
    let (info, bytes) = complete.expect("a whole blob arrived");
    assert_eq!(info.total_bytes as usize, BLOB_BYTES);
    assert!(bytes == blob, "the blob arrived bit-exact");
    server.abort();
}
