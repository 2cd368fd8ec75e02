//! A blocking client of the server, in Rust (the tests' and `eval --remote`'s; Python
//! robots use `clients/python/bridgevla_client.py` or openpi's own client).

use crate::codec::{self, NdArray};
use crate::message::{ObservationMessage, encode_observation};
use bridgevla_policy::Action;
use rmpv::Value;
use std::net::TcpStream;
use tungstenite::stream::MaybeTlsStream;
use tungstenite::{Message, WebSocket};

/// Errors of the client: the connection, or a reply it cannot read.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    #[error("{url}: {source}")]
    Connect {
        url: String,
        #[source]
        source: Box<tungstenite::Error>,
    },
    #[error("the connection failed: {0}")]
    Socket(#[from] Box<tungstenite::Error>),
    /// The server refused the request (its `error.kind` and `error.message`).
    #[error("the server answered {kind}: {message}")]
    Refused { kind: String, message: String },
    #[error("unreadable reply: {0}")]
    Reply(String),
}

/// What the server answered: the action and both passes' points, base frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Answer {
    pub action: Action,
    pub coarse_point: [f32; 3],
    pub fine_point: [f32; 3],
}

/// One connection to a server.
pub struct Client {
    socket: WebSocket<MaybeTlsStream<TcpStream>>,
    /// The map the server sent on connecting.
    pub metadata: Value,
}

impl Client {
    /// Connects to `ws://HOST:PORT` and reads the server's metadata.
    pub fn connect(url: &str) -> Result<Self, ClientError> {
        let (socket, _) = tungstenite::connect(url).map_err(|e| ClientError::Connect {
            url: url.to_string(),
            source: Box::new(e),
        })?;
        let mut client = Self {
            socket,
            metadata: Value::Nil,
        };
        client.metadata = client.receive()?;
        Ok(client)
    }

    fn receive(&mut self) -> Result<Value, ClientError> {
        loop {
            match self.socket.read().map_err(Box::new)? {
                Message::Binary(bytes) => {
                    return rmpv::decode::read_value(&mut &bytes[..])
                        .map_err(|e| ClientError::Reply(e.to_string()));
                }
                Message::Close(_) => {
                    return Err(ClientError::Reply(
                        "the server closed the connection".into(),
                    ));
                }
                _ => {}
            }
        }
    }

    /// Sends one raw frame and returns the reply map as it came.
    pub fn request(&mut self, frame: Vec<u8>) -> Result<Value, ClientError> {
        self.socket
            .send(Message::Binary(frame.into()))
            .map_err(Box::new)?;
        self.receive()
    }

    /// The server's answer to `observation`; an error reply is [`ClientError::Refused`].
    pub fn act(&mut self, observation: &ObservationMessage) -> Result<Answer, ClientError> {
        let reply = self.request(encode_observation(observation))?;
        parse_answer(&reply)
    }
}

/// An answer, or the error it carries.
pub fn parse_answer(reply: &Value) -> Result<Answer, ClientError> {
    let bad = |m: &str| ClientError::Reply(m.to_string());
    let map = reply.as_map().ok_or_else(|| bad("not a map"))?;
    if let Some(error) = codec::get(map, "error").and_then(Value::as_map) {
        let text = |k| {
            codec::get(error, k)
                .and_then(Value::as_str)
                .unwrap_or_default()
                .to_string()
        };
        return Err(ClientError::Refused {
            kind: text("kind"),
            message: text("message"),
        });
    }
    let floats = |key: &str, n: usize| -> Result<Vec<f32>, ClientError> {
        let value = codec::get(map, key).ok_or_else(|| bad(&format!("no {key}")))?;
        let array: NdArray =
            codec::decode_array(value, key, 4 * n).map_err(|e| ClientError::Reply(e.message))?;
        let values = array
            .to_f32(key)
            .map_err(|e| ClientError::Reply(e.message))?;
        if values.len() == n {
            Ok(values)
        } else {
            Err(bad(&format!("{key} has {} values, not {n}", values.len())))
        }
    };
    let a = floats("action", 9)?;
    let point = |key| -> Result<[f32; 3], ClientError> {
        let p = floats(key, 3)?;
        Ok([p[0], p[1], p[2]])
    };
    let mut action = [0.0; 9];
    action.copy_from_slice(&a);
    Ok(Answer {
        action: Action::from_vector(action).map_err(|e| ClientError::Reply(e.to_string()))?,
        coarse_point: point("coarse_point")?,
        fine_point: point("fine_point")?,
    })
}
