//! The server over real sockets: openpi's framing, errors that keep the connection,
//! several clients at once, HTTP beside the WebSocket, and a clean stop.

use bridgevla_geom::example;
use bridgevla_model::{BridgeVla, PromptTokenizer, preset, tokenizer::instruction_tokenizer};
use bridgevla_policy::Policy;
use bridgevla_serve::{Client, ClientError, Input, ObservationMessage, ServeConfig, Server};
use candle_core::Device;
use std::io::{Read, Write};

fn policy() -> Policy {
    let config = preset::preset("tiny").unwrap();
    let (model, _) = BridgeVla::random(&config, 0, &Device::Cpu, false).unwrap();
    let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
    Policy::new(model, tokenizer, &Device::Cpu).unwrap()
}

fn start(config: ServeConfig) -> Server {
    let config = ServeConfig { port: 0, ..config };
    Server::start(policy(), "tiny (random)", &config, false).unwrap()
}

fn observation(instruction: &str) -> ObservationMessage {
    ObservationMessage {
        instruction: instruction.into(),
        input: Input::Cloud(example::tabletop(0.02)),
        gripper_open: true,
        actions_taken: None,
        return_heatmaps: false,
    }
}

/// A raw HTTP/1.1 request; returns the status line and the body.
fn http(server: &Server, method: &str, path: &str, body: &[u8]) -> (String, Vec<u8>) {
    http_as(server, method, path, "application/msgpack", body)
}

fn http_as(
    server: &Server,
    method: &str,
    path: &str,
    content_type: &str,
    body: &[u8],
) -> (String, Vec<u8>) {
    let mut s = std::net::TcpStream::connect(server.addr).unwrap();
    let head = format!(
        "{method} {path} HTTP/1.1\r\nHost: x\r\nContent-Type: {content_type}\r\nContent-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    s.write_all(head.as_bytes()).unwrap();
    s.write_all(body).unwrap();
    let mut out = Vec::new();
    s.read_to_end(&mut out).unwrap();
    let split = out.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let status = String::from_utf8_lossy(&out[..out.iter().position(|&b| b == b'\r').unwrap()]);
    (status.into_owned(), out[split + 4..].to_vec())
}

#[test]
fn errors_keep_the_connection_and_clients_share_the_model() {
    let server = start(ServeConfig::default());
    let url = format!("ws://{}", server.addr);
    let mut client = Client::connect(&url).unwrap();
    let meta = client.metadata.as_map().unwrap();
    let version = bridgevla_serve::codec::get(meta, "protocol_version").and_then(|v| v.as_u64());
    assert_eq!(version, Some(1));
    let first = client.act(&observation("push the red button")).unwrap();
    // Not msgpack, then a missing key: each answered, and the socket still works.
    for (frame, kind) in [
        (vec![0x82, 0xa1], "not_msgpack"),
        (vec![0x80], "missing_key"),
    ] {
        let reply = client.request(frame).unwrap();
        match bridgevla_serve::client::parse_answer(&reply) {
            Err(ClientError::Refused { kind: got, .. }) => assert_eq!(got, kind),
            other => panic!("{kind}: {other:?}"),
        }
        assert_eq!(
            client.act(&observation("push the red button")).unwrap(),
            first
        );
    }
    // Two clients at once get the answers one client gets alone.
    let threads: Vec<_> = (0..2)
        .map(|_| {
            let url = url.clone();
            std::thread::spawn(move || {
                let mut c = Client::connect(&url).unwrap();
                (0..3)
                    .map(|_| c.act(&observation("push the red button")).unwrap())
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    for t in threads {
        for answer in t.join().unwrap() {
            let (a, b) = (answer.action.to_vector(), first.action.to_vector());
            assert!(
                a.iter().zip(&b).all(|(x, y)| (x - y).abs() < 1e-3),
                "{a:?} {b:?}"
            );
        }
    }
    // HTTP on the same port.
    let (status, body) = http(&server, "GET", "/healthz", b"");
    assert!(status.contains("200"), "{status}");
    assert_eq!(body, b"ok");
    let (_, body) = http(&server, "GET", "/metadata", b"");
    let meta: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(meta["action_layout"].as_array().map(Vec::len), Some(9));
    let frame = bridgevla_serve::message::encode_observation(&observation("push the red button"));
    let (status, body) = http(&server, "POST", "/act", &frame);
    assert!(status.contains("200"), "{status}");
    let reply = rmpv::decode::read_value(&mut &body[..]).unwrap();
    assert_eq!(
        bridgevla_serve::client::parse_answer(&reply).unwrap(),
        first
    );
    // JSON with nested lists, answered in JSON.
    let cloud = example::tabletop(0.02);
    let points: Vec<[f32; 3]> = cloud.points().iter().map(|p| p.to_array()).collect();
    let body = serde_json::json!({
        "instruction": "push the red button",
        "point_cloud": points,
        "colors": cloud.colors(),
    });
    let (status, reply) = http_as(
        &server,
        "POST",
        "/act",
        "application/json",
        body.to_string().as_bytes(),
    );
    assert!(status.contains("200"), "{status}");
    let reply: serde_json::Value = serde_json::from_slice(&reply).unwrap();
    let action: Vec<f32> = reply["action"]
        .as_array()
        .unwrap_or_else(|| panic!("{reply}"))
        .iter()
        .map(|v| v.as_f64().unwrap() as f32)
        .collect();
    // (The Rust client normalises the quaternion it reads: equal to float precision.)
    let expected = first.action.to_vector();
    assert!(
        action
            .iter()
            .zip(&expected)
            .all(|(a, b)| (a - b).abs() < 1e-6),
        "{action:?}"
    );
    let bad =
        serde_json::json!({"instruction": "x", "point_cloud": [[0.1, 0.2]], "colors": [[1, 2, 3]]});
    let (_, reply) = http_as(
        &server,
        "POST",
        "/act",
        "application/json",
        bad.to_string().as_bytes(),
    );
    let reply: serde_json::Value = serde_json::from_slice(&reply).unwrap();
    assert_eq!(reply["error"]["kind"], "bad_shape", "{reply}");
    // A body over axum's default 2 MB limit (a dense cloud) is read and answered.
    let big = ObservationMessage {
        input: Input::Cloud(example::tabletop(0.002)),
        ..observation("push the red button")
    };
    let frame = bridgevla_serve::message::encode_observation(&big);
    assert!(frame.len() > 3 << 20, "{}", frame.len());
    let (status, body) = http(&server, "POST", "/act", &frame);
    assert!(status.contains("200"), "{status}");
    let reply = rmpv::decode::read_value(&mut &body[..]).unwrap();
    assert!(
        bridgevla_serve::client::parse_answer(&reply).is_ok(),
        "{reply}"
    );
    // Stopping with a client still connected returns.
    server.stop().unwrap();
    assert!(client.act(&observation("push the red button")).is_err());
}

#[test]
fn a_full_queue_answers_busy_and_loses_nothing() {
    let server = start(ServeConfig {
        queue: 1,
        max_batch: 1,
        ..ServeConfig::default()
    });
    let url = format!("ws://{}", server.addr);
    let threads: Vec<_> = (0..6)
        .map(|_| {
            let url = url.clone();
            std::thread::spawn(move || {
                let mut c = Client::connect(&url).unwrap();
                (0..4)
                    .map(|_| match c.act(&observation("push the red button")) {
                        Ok(_) => "action".to_string(),
                        Err(ClientError::Refused { kind, .. }) => kind,
                        Err(e) => panic!("{e}"),
                    })
                    .collect::<Vec<_>>()
            })
        })
        .collect();
    let replies: Vec<String> = threads
        .into_iter()
        .flat_map(|t| t.join().unwrap())
        .collect();
    assert_eq!(replies.len(), 24);
    assert!(
        replies.iter().all(|r| r == "action" || r == "busy"),
        "{replies:?}"
    );
    assert!(replies.iter().any(|r| r == "action"));
    server.stop().unwrap();
}

#[test]
fn a_client_that_leaves_mid_request_costs_the_others_nothing() {
    let server = start(ServeConfig::default());
    let url = format!("ws://{}", server.addr);
    let frame = bridgevla_serve::message::encode_observation(&observation("push the red button"));
    for _ in 0..3 {
        let (mut socket, _) = tungstenite::connect(&url).unwrap();
        socket.read().unwrap(); // the metadata
        socket
            .send(tungstenite::Message::Binary(frame.clone().into()))
            .unwrap();
        drop(socket); // gone before the reply
    }
    let mut client = Client::connect(&url).unwrap();
    assert!(client.act(&observation("push the red button")).is_ok());
    server.stop().unwrap();
}
