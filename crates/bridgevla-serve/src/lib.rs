//! Serving a policy to robots. The wire format is openpi's (`openpi_client.msgpack_numpy`):
//! msgpack maps whose arrays travel as `{"__ndarray__": true, "data": <raw C-order
//! bytes>, "dtype": "<f4", "shape": [...]}`. [`codec`] reads and writes those arrays;
//! [`message`] turns an observation map into what the policy acts on, refusing anything
//! malformed with a [`WireError`] that names the problem, and writes the reply;
//! [`worker`] shares the model between clients through a bounded, batching queue;
//! [`server`] is the WebSocket and HTTP front; [`client`] a blocking Rust client.

pub mod answer;
pub mod client;
pub mod codec;
pub mod config;
pub mod message;
pub mod server;
pub mod worker;

pub use answer::answer;
pub use client::{Answer, Client, ClientError};
pub use codec::{ErrorKind, NdArray, WireError};
pub use config::ServeConfig;
pub use message::{Input, ObservationMessage, decode_observation, encode_error, encode_reply};
pub use server::Server;
