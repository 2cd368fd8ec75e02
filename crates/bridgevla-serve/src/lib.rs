//! Serving a policy to robots. The wire format is openpi's (`openpi_client.msgpack_numpy`):
//! msgpack maps whose arrays travel as `{"__ndarray__": true, "data": <raw C-order
//! bytes>, "dtype": "<f4", "shape": [...]}`. [`codec`] reads and writes those arrays;
//! [`message`] turns an observation map into what the policy acts on, refusing anything
//! malformed with a [`WireError`] that names the problem, and writes the reply;
//! [`answer`] does both around one policy call.

pub mod answer;
pub mod codec;
pub mod message;

pub use answer::answer;
pub use codec::{ErrorKind, NdArray, WireError};
pub use message::{Input, ObservationMessage, decode_observation, encode_error, encode_reply};
