//! tpsp-proto: the wire formats every TPSP role shares (ARCHITECTURE §9).
//!
//! - [`v1`]: the `tpsp.v1` protobuf messages with tonic clients and servers, generated at build time by protox
//!   (no system `protoc`), and [`FILE_DESCRIPTOR_SET`] for gRPC reflection.
//! - [`chunk`]: the versioned trajectory chunk layout with its in-place writer and validating view.
//! - [`shm`]: the iceoryx2 transport that moves chunk bytes from actors to the learner on one host.
//! - [`relay`]: the same chunk bytes over gRPC (`tpsp.v1.TrajectoryRelay`), for actors on other hosts.
//! - [`convert`]: checked conversions from protobuf messages into domain types, whose errors become
//!   `INVALID_ARGUMENT`.
//! - [`session`]: the worker session every role holds: join, heartbeats, re-join, stop.
//! - [`tls`]: optional TLS and mutual TLS for every gRPC link, set from the environment.
//! - [`size_limit`]: RESOURCE_EXHAUSTED (not tonic's OUT_OF_RANGE) for a request over a server's size limit.
#![forbid(unsafe_code)]

pub mod chunk;
pub mod client;
pub mod config;
pub mod convert;
pub mod lifetime;
pub mod relay;
pub mod session;
pub mod shm;
pub mod size_limit;
pub mod telemetry;
pub mod tensorboard;
pub mod tls;

/// The `tpsp.v1` package: messages, `coordinator_client`, `coordinator_server`.
#[allow(missing_docs, missing_debug_implementations, clippy::all, clippy::pedantic)]
pub mod v1 {
    tonic::include_proto!("tpsp.v1");
}

/// The encoded `google.protobuf.FileDescriptorSet` of every `tpsp.v1` file, for
/// `tonic_reflection::server::Builder::register_encoded_file_descriptor_set`.
pub const FILE_DESCRIPTOR_SET: &[u8] = include_bytes!(concat!(env!("OUT_DIR"), "/tpsp_descriptor.bin"));

#[cfg(test)]
mod tests {
    use prost::Message as _;

    #[test]
    fn descriptor_set_holds_the_coordinator_service() {
        let fds = prost_types::FileDescriptorSet::decode(super::FILE_DESCRIPTOR_SET).unwrap();
        let file = fds.file.iter().find(|f| f.package() == "tpsp.v1").unwrap();
        let service = file.service.iter().find(|s| s.name() == "Coordinator").unwrap();
        let methods: Vec<_> = service.method.iter().map(|m| m.name()).collect();
        assert!(methods.contains(&"Join") && methods.contains(&"WatchStats"), "{methods:?}");
    }

    #[test]
    fn generated_types_exist() {
        let req = super::v1::JoinRequest {
            role: super::v1::Role::Actor as i32,
            name: "actor-0".into(),
            obs_layout_hash: 1,
            ..Default::default()
        };
        let bytes = req.encode_to_vec();
        assert_eq!(super::v1::JoinRequest::decode(bytes.as_slice()).unwrap(), req);
        // Client and server modules are generated.
        fn _server_trait_exists<T: super::v1::coordinator_server::Coordinator>(svc: T) {
            let _ = super::v1::coordinator_server::CoordinatorServer::new(svc);
        }
        let _ = std::any::type_name::<super::v1::coordinator_client::CoordinatorClient<tonic::transport::Channel>>();
    }
}
