//! `serve`: a checkpoint behind the robot server; and the remote agent of `eval --remote`.

use anyhow::{Context, Result, anyhow};
use bridgevla_geom::{PointCloud, World};
use bridgevla_serve::{Client, Input, ObservationMessage, ServeConfig, Server};
use bridgevla_train::eval::Actor;
use std::path::PathBuf;
use std::sync::Mutex;

#[derive(Debug, clap::Args)]
pub struct ServeArgs {
    #[command(flatten)]
    precision: crate::device::DtypeArgs,
    #[command(flatten)]
    device: crate::device::DeviceArgs,
    #[command(flatten)]
    decode: crate::device::DecodeArgs,
    /// A run folder (its checkpoint/) or a checkpoint folder.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Address to listen on (default 127.0.0.1: this machine only; 0.0.0.0: every interface).
    #[arg(long)]
    host: Option<String>,
    /// Port (default 8000; 0: any free one, printed).
    #[arg(long)]
    port: Option<u16>,
    /// Settings: batching, queue, size limit, workspace (every key optional; see the README).
    #[arg(long, value_name = "FILE.toml")]
    config: Option<PathBuf>,
}

pub fn run_serve(args: &ServeArgs) -> Result<()> {
    let mut config = match &args.config {
        Some(path) => ServeConfig::from_file(path).map_err(|e| anyhow!(e))?,
        None => ServeConfig::default(),
    };
    if let Some(host) = &args.host {
        config.host = host.clone();
    }
    if let Some(port) = args.port {
        config.port = port;
    }
    let policy = crate::train_cmds::load_policy(
        &args.checkpoint,
        &args.device.open()?,
        args.precision.dtype(),
    )?
    .with_view_fusion(args.decode.view_fusion());
    let name = args.checkpoint.display().to_string();
    let server = Server::start(policy, &name, &config, true)
        .with_context(|| format!("cannot serve on {}:{}", config.host, config.port))?;
    println!(
        "serving {name} on ws://{addr} (metadata: http://{addr}/metadata); Ctrl-C stops",
        addr = server.addr
    );
    server.wait().context("the server failed")?;
    eprintln!("stopped");
    Ok(())
}

/// A policy server as `eval`'s agent: one connection per episode running at once.
pub struct Remote {
    url: String,
    idle: Mutex<Vec<Client>>,
    camera_size: Option<usize>,
}

impl Remote {
    /// Connects once (to fail early, and to read the server's camera size).
    pub fn connect(url: &str) -> Result<Self> {
        let client = Client::connect(url)?;
        let camera_size = client
            .metadata
            .as_map()
            .and_then(|m| bridgevla_serve::codec::get(m, "camera_size"))
            .and_then(|v| v.as_u64())
            .map(|v| v as usize);
        Ok(Self {
            url: url.to_string(),
            idle: Mutex::new(vec![client]),
            camera_size,
        })
    }
}

impl Actor for Remote {
    fn act(
        &self,
        cloud: PointCloud<World>,
        instruction: &str,
        state: bridgevla_policy::RobotState,
    ) -> bridgevla_train::Result<bridgevla_policy::Action> {
        let fail = |e: bridgevla_serve::ClientError| {
            bridgevla_train::TrainError::Invalid(format!("{}: {e}", self.url))
        };
        let taken = self.idle.lock().ok().and_then(|mut idle| idle.pop());
        let mut client = match taken {
            Some(c) => c,
            None => Client::connect(&self.url).map_err(fail)?,
        };
        let observation = ObservationMessage {
            instruction: instruction.to_string(),
            input: Input::Cloud(cloud),
            gripper_open: state.gripper_open,
            actions_taken: state.actions_taken,
            return_heatmaps: false,
        };
        let answer = client.act(&observation).map_err(fail)?;
        if let Ok(mut idle) = self.idle.lock() {
            idle.push(client);
        }
        Ok(answer.action)
    }

    fn camera_size(&self) -> Option<usize> {
        self.camera_size
    }
}
