//! The server's settings: `bridgevla serve --config FILE.toml`, every field optional.
//!
//! ```toml
//! host = "0.0.0.0"          # default 127.0.0.1 (this machine only)
//! port = 8000
//! max_batch = 8             # requests run as one batch at most
//! max_wait_ms = 5           # how long the first request of a batch waits for others
//! queue = 64                # requests waiting at most; beyond it: "busy" at once
//! max_message_bytes = 67108864
//! bounds = [-0.3, -0.5, 0.6, 0.7, 0.5, 1.6]   # workspace override, metres, base frame
//! ```

use serde::{Deserialize, Serialize};
use std::path::Path;

/// Where and how the server listens and batches. [`ServeConfig::default`] holds every
/// default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServeConfig {
    pub host: String,
    pub port: u16,
    pub max_batch: usize,
    pub max_wait_ms: u64,
    pub queue: usize,
    pub max_message_bytes: usize,
    /// The workspace `[x0, y0, z0, x1, y1, z1]` in metres, instead of the checkpoint's.
    pub bounds: Option<[f32; 6]>,
}

impl Default for ServeConfig {
    fn default() -> Self {
        Self {
            host: "127.0.0.1".into(),
            port: 8000,
            max_batch: 8,
            max_wait_ms: 5,
            queue: 64,
            // Four 1280x720 RGB-D cameras in f32 depth are about 26 MB.
            max_message_bytes: 64 << 20,
            bounds: None,
        }
    }
}

impl ServeConfig {
    /// Reads a TOML file; unknown keys and bad values are errors naming them.
    pub fn from_file(path: &Path) -> Result<Self, String> {
        let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let config: Self = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
        config
            .check()
            .map_err(|e| format!("{}: {e}", path.display()))?;
        Ok(config)
    }

    /// Refuses settings no server can run with.
    pub fn check(&self) -> Result<(), String> {
        for (name, value) in [
            ("max_batch", self.max_batch),
            ("queue", self.queue),
            ("max_message_bytes", self.max_message_bytes),
        ] {
            if value == 0 {
                return Err(format!("{name} must be at least 1"));
            }
        }
        if self.max_batch > 256 {
            return Err(format!("max_batch {} is over 256", self.max_batch));
        }
        Ok(())
    }
}
