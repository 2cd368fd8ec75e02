//! Checkpoint tensors: safetensors files (single or sharded with
//! `model.safetensors.index.json`, f32/bf16/f16) read into f32, names normalised to
//! one layout, shapes checked, trainable tensors turned into candle `Var`s.
//!
//! Names follow files saved by transformers 5.x (`vision_tower.encoder...`); the
//! original `google/paligemma-3b-pt-224` layout (`vision_tower.vision_model.encoder...`)
//! is mapped onto it on load.

use crate::{ModelError, Result};
use bridgevla_geom::WithPath;
use candle_core::{DType, Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// A standard normal sample (Box-Muller), from a seeded generator.
pub(crate) fn standard_normal(rng: &mut ChaCha8Rng) -> f32 {
    let u1: f64 = rng.random_range(f64::EPSILON..1.0);
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// Tensors a PaliGemma checkpoint may hold that BridgeVLA does not use.
const UNUSED_PREFIXES: &[&str] = &["vision_tower.head.", "lm_head.", "language_model.lm_head."];

/// Maps the names of older and in-memory layouts onto the canonical one.
fn canonical_name(name: &str) -> String {
    let name = name
        .strip_prefix("model.")
        .map_or(name.to_string(), |rest| {
            // transformers >= 4.52 in-memory names: model.language_model.layers -> language_model.model.layers
            match rest.strip_prefix("language_model.") {
                Some(lm) => format!("language_model.model.{lm}"),
                None => rest.to_string(),
            }
        });
    name.replacen("vision_tower.vision_model.", "vision_tower.", 1)
}

/// Which tensors become trainable `Var`s, by canonical name.
type TrainablePredicate = Box<dyn Fn(&str) -> bool>;

/// The tensors of a checkpoint, handed out one by one to the layers that use them.
pub struct Weights {
    source: PathBuf,
    tensors: HashMap<String, Tensor>,
    /// Names in the order they were taken, with the tensor the model holds.
    taken: Vec<(String, Tensor)>,
    trainable: Vec<(String, Var)>,
    train: Option<TrainablePredicate>,
    /// Where set, tensors the checkpoint lacks are initialised randomly (a new model).
    random: Option<ChaCha8Rng>,
    device: Device,
    /// The type the backbone's tensors are handed out in (the heads stay f32).
    backbone_dtype: DType,
}

impl std::fmt::Debug for Weights {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Weights")
            .field("source", &self.source)
            .field("remaining", &self.tensors.len())
            .field("taken", &self.taken.len())
            .field("trainable", &self.trainable.len())
            .finish()
    }
}

impl Weights {
    /// All `*.safetensors` of a checkpoint folder (following the shard index if present).
    pub fn from_dir(dir: &Path, device: &Device) -> Result<Self> {
        let err = |message: String| ModelError::Checkpoint {
            path: dir.to_path_buf(),
            message,
        };
        let index = dir.join("model.safetensors.index.json");
        let files: Vec<PathBuf> = if index.exists() {
            let text = std::fs::read_to_string(&index).map_err(|e| err(e.to_string()))?;
            let json: serde_json::Value = serde_json::from_str(&text).map_err(|e| {
                err(format!(
                    "model.safetensors.index.json is not valid JSON: {e}"
                ))
            })?;
            let map = json
                .get("weight_map")
                .and_then(|m| m.as_object())
                .ok_or_else(|| err("model.safetensors.index.json has no weight_map".into()))?;
            let mut shards: Vec<String> = map
                .values()
                .filter_map(|v| v.as_str().map(str::to_string))
                .collect();
            shards.sort();
            shards.dedup();
            shards.into_iter().map(|s| dir.join(s)).collect()
        } else if dir.join("model.safetensors").exists() {
            vec![dir.join("model.safetensors")]
        } else {
            return Err(err(
                "no model.safetensors or model.safetensors.index.json".into()
            ));
        };
        let mut tensors = HashMap::new();
        for file in &files {
            let loaded = candle_core::safetensors::load(file, device).map_err(|e| {
                ModelError::Checkpoint {
                    path: file.clone(),
                    message: format!("cannot read safetensors ({e}); the file may be truncated"),
                }
            })?;
            for (name, t) in loaded {
                // Weights are floating point; an integer tensor is not a weight of ours
                // (converting it would load a silent wrong answer).
                if !matches!(
                    t.dtype(),
                    DType::F32 | DType::F16 | DType::BF16 | DType::F64
                ) {
                    return Err(ModelError::Checkpoint {
                        path: file.clone(),
                        message: format!(
                            "tensor {name} is {:?}; weights must be F32, F16, BF16 or F64",
                            t.dtype()
                        ),
                    });
                }
                // Kept in the file's type until a layer takes it (then the backbone's
                // type or f32): a bf16 checkpoint never sits in memory twice over.
                tensors.insert(canonical_name(&name), t);
            }
        }
        Ok(Self::from_tensors(dir.to_path_buf(), tensors, device))
    }

    /// Tensors already in memory (canonical or original names).
    pub fn from_tensors(
        source: PathBuf,
        tensors: HashMap<String, Tensor>,
        device: &Device,
    ) -> Self {
        Self {
            source,
            tensors: tensors
                .into_iter()
                .map(|(k, v)| (canonical_name(&k), v))
                .collect(),
            taken: Vec::new(),
            trainable: Vec::new(),
            train: None,
            random: None,
            device: device.clone(),
            backbone_dtype: DType::F32,
        }
    }

    /// No checkpoint: every tensor is initialised as transformers initialises a new
    /// model, deterministically from `seed`: normal(0, 0.02) weights, zero biases, unit
    /// LayerNorm gains, zero Gemma RMSNorm weights (Gemma scales by `1 + w`).
    pub fn random(seed: u64, device: &Device) -> Self {
        let mut w = Self::from_tensors("<random init>".into(), HashMap::new(), device);
        w.random = Some(ChaCha8Rng::seed_from_u64(seed));
        w
    }

    fn init(&mut self, name: &str, shape: &[usize]) -> Option<Result<Tensor>> {
        let rng = self.random.as_mut()?;
        let n: usize = shape.iter().product();
        let leaf = name.rsplit('.').nth(1).unwrap_or("");
        let values: Vec<f32> = if name.ends_with(".bias") {
            vec![0.0; n]
        } else if leaf.starts_with("layer_norm") || leaf == "post_layernorm" {
            vec![1.0; n]
        } else if leaf.ends_with("layernorm") || leaf == "norm" {
            vec![0.0; n]
        } else {
            (0..n).map(|_| 0.02 * standard_normal(rng)).collect()
        };
        Some(Tensor::from_vec(values, shape, &self.device).map_err(ModelError::from))
    }

    /// Tensors for which `trainable(name)` holds become `Var`s (see [`Weights::finish`]).
    pub fn with_trainable(mut self, trainable: impl Fn(&str) -> bool + 'static) -> Self {
        self.train = Some(Box::new(trainable));
        self
    }

    /// Hands the backbone's frozen tensors out in `dtype` (bf16 on GPUs); the heads and
    /// every trainable tensor stay f32, so training in bf16 is mixed precision: bf16
    /// weights and activations for the frozen parts, f32 master weights (and optimiser
    /// state) for the trained ones. Without [`Weights::with_trainable`] (inference) the
    /// whole backbone is frozen.
    pub fn with_backbone_dtype(mut self, dtype: DType) -> Self {
        self.backbone_dtype = dtype;
        self
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    /// A tensor of a layer that may be new (BridgeVLA's heads on a plain PaliGemma
    /// checkpoint): taken from the checkpoint if it has it, else initialised with
    /// `init`, deterministically from the name and `seed`.
    pub fn take_new(
        &mut self,
        name: &str,
        shape: &[usize],
        init: Init,
        seed: u64,
    ) -> Result<Tensor> {
        if self.tensors.contains_key(name) {
            return self.take(name, shape);
        }
        let n: usize = shape.iter().product();
        let values = match init {
            Init::Zeros => vec![0.0; n],
            Init::Ones => vec![1.0; n],
            Init::Normal(std) => {
                // One stream per tensor: the same name gets the same values whatever the load order.
                let h = name.bytes().fold(0xcbf29ce484222325u64, |h, b| {
                    (h ^ b as u64).wrapping_mul(0x100000001b3)
                });
                let mut rng = ChaCha8Rng::seed_from_u64(seed ^ h);
                (0..n).map(|_| std * standard_normal(&mut rng)).collect()
            }
        };
        let t = Tensor::from_vec(values, shape, &self.device)?;
        self.register(name, t)
    }

    /// Like [`Weights::take_new`] for state that the model updates itself (running
    /// statistics): always a `Var`, never trainable, saved with the checkpoint.
    pub fn take_state(&mut self, name: &str, shape: &[usize], init: Init) -> Result<Var> {
        let t = match self.tensors.remove(name) {
            Some(t) if t.dims() == shape => t.to_dtype(DType::F32)?,
            Some(t) => {
                return Err(ModelError::Shape {
                    name: name.to_string(),
                    expected: shape.to_vec(),
                    actual: t.dims().to_vec(),
                });
            }
            None => {
                let n: usize = shape.iter().product();
                let value = if init == Init::Ones { 1f32 } else { 0f32 };
                Tensor::from_vec(vec![value; n], shape, &self.device)?
            }
        };
        let var = Var::from_tensor(&t)?;
        self.taken.push((name.to_string(), var.as_tensor().clone()));
        Ok(var)
    }

    /// The tensor `name`, which must have `shape`.
    pub fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let t = match self.tensors.remove(name) {
            Some(t) => t,
            None => match self.init(name, shape) {
                Some(t) => t?,
                None => return Err(ModelError::Missing(name.to_string())),
            },
        };
        if t.dims() != shape {
            return Err(ModelError::Shape {
                name: name.to_string(),
                expected: shape.to_vec(),
                actual: t.dims().to_vec(),
            });
        }
        self.register(name, t)
    }

    fn register(&mut self, name: &str, t: Tensor) -> Result<Tensor> {
        let trains = self.train.as_ref().is_some_and(|f| f(name));
        let dtype = match is_backbone(name) && !trains {
            true => self.backbone_dtype,
            false => DType::F32,
        };
        let t = match t.dtype() == dtype {
            true => t,
            false => t.to_dtype(dtype)?,
        };
        let t = match trains {
            true => {
                let var = Var::from_tensor(&t)?;
                self.trainable.push((name.to_string(), var.clone()));
                var.as_tensor().clone()
            }
            false => t,
        };
        self.taken.push((name.to_string(), t.clone()));
        Ok(t)
    }

    /// Sets aside every tensor whose name starts with `prefix` (a BridgeVLA checkpoint's
    /// action heads, when only its backbone is loaded).
    pub fn without(mut self, prefix: &str) -> Self {
        self.tensors.retain(|name, _| !name.starts_with(prefix));
        self
    }

    /// Ends loading: errors on tensors no layer took (except known unused ones), and
    /// returns every tensor the model holds plus the trainable `Var`s, in load order.
    pub fn finish(self) -> Result<LoadedParams> {
        let mut unknown: Vec<&String> = self
            .tensors
            .keys()
            .filter(|k| !UNUSED_PREFIXES.iter().any(|p| k.starts_with(p)))
            .collect();
        if !unknown.is_empty() {
            unknown.sort();
            let shown: Vec<String> = unknown.iter().take(8).map(|s| s.to_string()).collect();
            let more = unknown.len().saturating_sub(8);
            let suffix = if more > 0 {
                format!(" and {more} more")
            } else {
                String::new()
            };
            return Err(ModelError::Unknown(format!(
                "{}{suffix} (in {})",
                shown.join(", "),
                self.source.display()
            )));
        }
        Ok(LoadedParams {
            all: self.taken,
            trainable: self.trainable,
        })
    }
}

/// How [`Weights::take_new`] initialises a tensor the checkpoint lacks.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Init {
    Zeros,
    Ones,
    /// Normal with this standard deviation.
    Normal(f32),
}

/// What a model holds after loading.
#[derive(Debug, Clone)]
pub struct LoadedParams {
    /// Every tensor by canonical name (trainable ones share storage with their `Var`).
    pub all: Vec<(String, Tensor)>,
    /// The trainable parameters, for the optimiser.
    pub trainable: Vec<(String, Var)>,
}

impl LoadedParams {
    /// Writes all tensors as one safetensors file (canonical names).
    pub fn save(&self, path: &Path) -> Result<()> {
        let map: BTreeMap<String, Tensor> = self.all.iter().cloned().collect();
        let map: HashMap<String, Tensor> = map.into_iter().collect();
        Ok(candle_core::safetensors::save(&map, path)
            .map_err(Box::new)
            .with_path(path)?)
    }
}

/// A canonical name as Google's original `paligemma-3b-pt-224` files spell it.
pub fn original_name(canonical: &str) -> String {
    match canonical.strip_prefix("vision_tower.") {
        Some(rest) => format!("vision_tower.vision_model.{rest}"),
        None => canonical.to_string(),
    }
}

/// The backbone's floating-point type, as `--dtype` names it: `f32`, or `bf16` (for
/// inference the whole backbone; for training its frozen parts, the trained ones keeping
/// f32 master weights: [`Weights::with_backbone_dtype`]). The heads are always f32.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    F32,
    Bf16,
}

impl Precision {
    pub fn dtype(self) -> DType {
        match self {
            Self::F32 => DType::F32,
            Self::Bf16 => DType::BF16,
        }
    }
}

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "bf16" => Ok(Self::Bf16),
            other => Err(format!("{other:?} is not f32 or bf16")),
        }
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::F32 => "f32",
            Self::Bf16 => "bf16",
        })
    }
}

/// The tensors of a PaliGemma checkpoint (not BridgeVLA's heads), by canonical name.
pub fn is_backbone(canonical: &str) -> bool {
    ["vision_tower.", "language_model.", "multi_modal_projector."]
        .iter()
        .any(|p| canonical.starts_with(p))
}

impl LoadedParams {
    /// Writes the backbone's tensors as Google's original checkpoint lays them out:
    /// `model-0000K-of-0000N.safetensors` shards of at most `max_shard_bytes` each (in
    /// `dtype`), names in the original layout, and `model.safetensors.index.json` (its
    /// `weight_map` and `metadata.total_size`), written last. Returns the files.
    pub fn save_sharded(
        &self,
        dir: &Path,
        dtype: DType,
        max_shard_bytes: usize,
    ) -> Result<Vec<PathBuf>> {
        let tensors: Vec<&(String, Tensor)> =
            self.all.iter().filter(|(n, _)| is_backbone(n)).collect();
        let bytes = |t: &Tensor| t.elem_count() * dtype.size_in_bytes();
        let mut shards: Vec<Vec<&(String, Tensor)>> = vec![vec![]];
        let mut size = 0;
        for entry in tensors {
            let b = bytes(&entry.1);
            if size + b > max_shard_bytes && !shards.last().is_some_and(Vec::is_empty) {
                shards.push(vec![]);
                size = 0;
            }
            size += b;
            if let Some(s) = shards.last_mut() {
                s.push(entry);
            }
        }
        let n = shards.len();
        let mut weight_map = serde_json::Map::new();
        let mut written = Vec::with_capacity(n + 1);
        let mut total = 0usize;
        for (k, shard) in shards.iter().enumerate() {
            let name = format!("model-{:05}-of-{n:05}.safetensors", k + 1);
            let mut map = HashMap::with_capacity(shard.len());
            for (canonical, t) in shard {
                total += bytes(t);
                weight_map.insert(
                    original_name(canonical),
                    serde_json::Value::String(name.clone()),
                );
                map.insert(original_name(canonical), t.to_dtype(dtype)?);
            }
            let path = dir.join(&name);
            let partial = dir.join(format!(".{name}.partial"));
            candle_core::safetensors::save(&map, &partial)
                .map_err(Box::new)
                .with_path(&path)?;
            std::fs::rename(&partial, &path).with_path(&path)?;
            written.push(path);
        }
        let index =
            serde_json::json!({"metadata": {"total_size": total}, "weight_map": weight_map});
        let path = dir.join("model.safetensors.index.json");
        let text = serde_json::to_string_pretty(&index).unwrap_or_default();
        bridgevla_geom::atomic::write(&path, text.as_bytes()).with_path(&path)?;
        written.push(path);
        Ok(written)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_of_all_layouts_map_to_one() {
        assert_eq!(
            canonical_name("vision_tower.vision_model.encoder.layers.0.mlp.fc1.weight"),
            "vision_tower.encoder.layers.0.mlp.fc1.weight"
        );
        assert_eq!(
            canonical_name("model.language_model.layers.3.self_attn.q_proj.weight"),
            "language_model.model.layers.3.self_attn.q_proj.weight"
        );
        assert_eq!(
            canonical_name("model.vision_tower.post_layernorm.weight"),
            "vision_tower.post_layernorm.weight"
        );
        assert_eq!(
            canonical_name("language_model.model.norm.weight"),
            "language_model.model.norm.weight"
        );
    }

    #[test]
    fn missing_misshaped_and_unknown_tensors_are_errors() {
        let dev = Device::Cpu;
        let mut map = HashMap::new();
        map.insert(
            "a".to_string(),
            Tensor::zeros((2, 3), DType::F32, &dev).unwrap(),
        );
        map.insert("b".to_string(), Tensor::zeros(4, DType::F32, &dev).unwrap());
        map.insert(
            "vision_tower.head.probe".to_string(),
            Tensor::zeros(1, DType::F32, &dev).unwrap(),
        );
        let mut w = Weights::from_tensors("ckpt".into(), map, &dev);
        let e = w.take("a", &[3, 2]).unwrap_err().to_string();
        assert!(
            e.contains("tensor a") && e.contains("[3, 2]") && e.contains("[2, 3]"),
            "{e}"
        );
        assert!(matches!(w.take("zzz", &[1]), Err(ModelError::Missing(_))));
        let e = w.finish().unwrap_err().to_string();
        assert!(e.contains(": b") && !e.contains("head.probe"), "{e}");
    }

    #[test]
    fn trainable_tensors_become_vars() {
        let dev = Device::Cpu;
        let mut map = HashMap::new();
        map.insert(
            "x.w".to_string(),
            Tensor::ones(3, DType::F32, &dev).unwrap(),
        );
        map.insert(
            "y.w".to_string(),
            Tensor::ones(3, DType::F32, &dev).unwrap(),
        );
        let mut w =
            Weights::from_tensors("ckpt".into(), map, &dev).with_trainable(|n| n.starts_with("x."));
        let x = w.take("x.w", &[3]).unwrap();
        let y = w.take("y.w", &[3]).unwrap();
        assert!(x.is_variable() && !y.is_variable());
        let p = w.finish().unwrap();
        assert_eq!(p.trainable.len(), 1);
        assert_eq!(p.all.len(), 2);
    }

    #[test]
    fn integer_tensors_are_refused_not_converted() {
        let dev = Device::Cpu;
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let map = HashMap::from([
            ("a".to_string(), Tensor::ones(3, DType::F32, &dev).unwrap()),
            ("b".to_string(), Tensor::ones(3, DType::U32, &dev).unwrap()),
        ]);
        candle_core::safetensors::save(&map, dir.join("model.safetensors")).unwrap();
        let e = Weights::from_dir(&dir, &dev).unwrap_err().to_string();
        assert!(
            e.contains("tensor b is U32") && e.contains("model.safetensors"),
            "{e}"
        );
    }
}
