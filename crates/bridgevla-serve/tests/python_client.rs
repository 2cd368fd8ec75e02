//! `clients/python/bridgevla_client.py` against a running server, when a Python with
//! `msgpack` and `websockets` is installed (`.ci/run` installs them); skipped, saying
//! why, otherwise.

use bridgevla_model::{BridgeVla, PromptTokenizer, preset, tokenizer::instruction_tokenizer};
use bridgevla_policy::Policy;
use bridgevla_serve::{ServeConfig, Server};
use candle_core::Device;
use std::path::Path;
use std::process::Command;

#[test]
fn the_python_client_gets_an_action_and_a_named_error() {
    let python = std::env::var("PYTHON").unwrap_or_else(|_| "python3".into());
    let ready = Command::new(&python)
        .args(["-c", "import msgpack, websockets"])
        .output();
    if !ready.is_ok_and(|o| o.status.success()) {
        eprintln!("skipped: {python} with msgpack and websockets is not installed");
        return;
    }
    let config = preset::preset("tiny").unwrap();
    let (model, _) = BridgeVla::random(&config, 0, &Device::Cpu, false).unwrap();
    let tokenizer = PromptTokenizer::new(instruction_tokenizer().unwrap(), &config);
    let policy = Policy::new(model, tokenizer, &Device::Cpu).unwrap();
    let serve = ServeConfig {
        port: 0,
        ..ServeConfig::default()
    };
    let server = Server::start(policy, "tiny (random)", &serve, false).unwrap();
    let script =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../clients/python/bridgevla_client.py");
    let out = Command::new(&python)
        .arg(&script)
        .arg(format!("ws://{}", server.addr))
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(stdout.contains("'protocol_version': 1"), "{stdout}");
    assert!(stdout.contains("action: ["), "{stdout}");
    assert!(stdout.contains("refused: missing_key"), "{stdout}");
    server.stop().unwrap();
}
