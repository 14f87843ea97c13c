//! The replay store and the replay service (gRPC and iceoryx2 ingest).
