//! Python pickles as plain values, without Python and without executing anything.
//!
//! candle's pickle machine (`candle_core::pickle`, extended in `vendor/patches` to
//! protocols 2 to 5 and bounded against hostile input) turns the opcodes into a tree of
//! globals, calls and states; this module gives that tree meaning for an allow-list of
//! globals: numpy arrays and scalars (numpy 1.x's `numpy.core` and 2.x's `numpy._core`),
//! bytes as protocol 2 writes them (`_codecs.encode`), sets, and instances of the classes
//! the caller names. Any other global is an error that names it.

use candle_core::pickle::{Object, Stack};
use std::io::Cursor;

/// A Python value.
#[derive(Debug, Clone, PartialEq)]
pub enum PyValue {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Bytes(Vec<u8>),
    /// A `list`, `set` or `frozenset`.
    List(Vec<PyValue>),
    Tuple(Vec<PyValue>),
    Dict(Vec<(PyValue, PyValue)>),
    Array(NdArray),
    /// An instance of an allowed class: `module.Class` and its `__dict__`.
    Object {
        class: String,
        state: Vec<(String, PyValue)>,
    },
}

/// The element types of the numpy arrays read here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F32,
    F64,
}

impl Dtype {
    /// From numpy's type string without its byte order (`"f8"`, `"u1"`, `"b1"`, ...).
    fn from_code(code: &str) -> Option<Self> {
        Some(match code {
            "b1" | "?" => Self::Bool,
            "u1" => Self::U8,
            "i1" => Self::I8,
            "u2" => Self::U16,
            "i2" => Self::I16,
            "u4" => Self::U32,
            "i4" => Self::I32,
            "u8" => Self::U64,
            "i8" => Self::I64,
            "f4" => Self::F32,
            "f8" => Self::F64,
            _ => return None,
        })
    }

    pub fn size(self) -> usize {
        match self {
            Self::Bool | Self::U8 | Self::I8 => 1,
            Self::U16 | Self::I16 => 2,
            Self::U32 | Self::I32 | Self::F32 => 4,
            Self::U64 | Self::I64 | Self::F64 => 8,
        }
    }

    /// numpy's little-endian type string (`"<f8"`, `"|u1"`), as `__array_interface__` writes it.
    pub fn descr(self) -> &'static str {
        match self {
            Self::Bool => "|b1",
            Self::U8 => "|u1",
            Self::I8 => "|i1",
            Self::U16 => "<u2",
            Self::I16 => "<i2",
            Self::U32 => "<u4",
            Self::I32 => "<i4",
            Self::U64 => "<u8",
            Self::I64 => "<i8",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
        }
    }

    /// numpy's type string without byte order (`"f8"`), as `numpy.dtype` is pickled.
    pub fn code(self) -> &'static str {
        &self.descr()[1..]
    }
}

/// A numpy array: C-order, little-endian element bytes.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
}

impl NdArray {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The elements as `f64` (booleans as 0 and 1).
    pub fn to_f64(&self) -> Vec<f64> {
        let n = self.dtype.size();
        self.data
            .chunks_exact(n)
            .map(|b| {
                let mut w = [0u8; 8];
                w[..n].copy_from_slice(b);
                match self.dtype {
                    Dtype::Bool | Dtype::U8 => b[0] as f64,
                    Dtype::I8 => b[0] as i8 as f64,
                    Dtype::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
                    Dtype::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
                    Dtype::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Dtype::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Dtype::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Dtype::U64 => u64::from_le_bytes(w) as f64,
                    Dtype::I64 => i64::from_le_bytes(w) as f64,
                    Dtype::F64 => f64::from_le_bytes(w),
                }
            })
            .collect()
    }
}

/// Reads a pickle, allowing instances of `classes` (`"module.Class"`) beside the
/// built-in allow-list. The error says what is wrong and where in the tree.
pub fn from_bytes(bytes: &[u8], classes: &[&str]) -> Result<PyValue, String> {
    let mut stack = Stack::empty();
    let mut reader = Cursor::new(bytes);
    stack.read_loop(&mut reader).map_err(|e| {
        let at = reader.position();
        match e.to_string() {
            m if m.contains("failed to fill whole buffer") => {
                format!("the pickle is truncated (ends at byte {at} inside an opcode)")
            }
            m => format!("unreadable pickle at byte {at}: {m}"),
        }
    })?;
    let object = stack
        .finalize()
        .map_err(|e| format!("unreadable pickle: {e}"))?;
    Converter { classes }.value(object)
}

struct Converter<'a> {
    classes: &'a [&'a str],
}

/// A call or class reference whose meaning is fixed once its state is known.
enum Pending {
    Array,
    Dtype(Dtype),
    Instance(String),
}

fn qualified(module: &str, name: &str) -> String {
    format!("{module}.{name}")
}

/// numpy moved its internals from `numpy.core` to `numpy._core` in 2.0.
fn numpy_internal(module: &str, sub: &str) -> bool {
    module == format!("numpy.core.{sub}") || module == format!("numpy._core.{sub}")
}

const BUILT_IN: &str = "numpy arrays, dtypes and scalars, _codecs.encode, builtins.set, \
                        builtins.frozenset, builtins.bytearray, collections.OrderedDict";

impl Converter<'_> {
    fn value(&self, object: Object) -> Result<PyValue, String> {
        Ok(match object {
            Object::None => PyValue::None,
            Object::Bool(b) => PyValue::Bool(b),
            Object::Int(i) => PyValue::Int(i as i64),
            Object::Long(i) => PyValue::Int(i),
            Object::Float(f) => PyValue::Float(f),
            Object::Unicode(s) => PyValue::Str(s),
            Object::Bytes(b) => PyValue::Bytes(b),
            Object::List(items) => PyValue::List(self.values(items)?),
            Object::Tuple(items) => PyValue::Tuple(self.values(items)?),
            Object::Dict(pairs) => PyValue::Dict(
                pairs
                    .into_iter()
                    .map(|(k, v)| Ok((self.value(k)?, self.value(v)?)))
                    .collect::<Result<_, String>>()?,
            ),
            Object::Reduce { callable, args } => self.call(*callable, *args)?,
            Object::Build { callable, args } => self.build(*callable, *args)?,
            Object::Class {
                module_name,
                class_name,
            } => {
                return Err(format!(
                    "a bare reference to {} where a value belongs",
                    qualified(&module_name, &class_name)
                ));
            }
            Object::PersistentLoad(_) => {
                return Err("a persistent id (a PyTorch file, not a plain pickle)".into());
            }
            Object::Mark => return Err("a stray MARK in the result".into()),
        })
    }

    fn values(&self, items: Vec<Object>) -> Result<Vec<PyValue>, String> {
        items.into_iter().map(|o| self.value(o)).collect()
    }

    fn unknown(&self, name: &str) -> String {
        let mut allowed = self.classes.join(", ");
        if !allowed.is_empty() {
            allowed.push_str(", ");
        }
        format!("unknown global {name} (allowed: {allowed}{BUILT_IN}); it is not executed")
    }

    /// `callable(*args)` for the calls that complete without a state.
    fn call(&self, callable: Object, args: Object) -> Result<PyValue, String> {
        let Object::Class {
            module_name: module,
            class_name: name,
        } = callable
        else {
            return Err(format!("a call of a non-global {callable:?}"));
        };
        let args = match args {
            Object::Tuple(args) => args,
            other => return Err(format!("{module}.{name} called with {other:?}")),
        };
        let full = qualified(&module, &name);
        match (module.as_str(), name.as_str()) {
            ("_codecs", "encode") => latin1(self.values(args)?),
            ("builtins", "set" | "frozenset") => match self.values(args)?.pop() {
                Some(PyValue::List(items)) | Some(PyValue::Tuple(items)) => {
                    Ok(PyValue::List(items))
                }
                None => Ok(PyValue::List(vec![])),
                Some(other) => Err(format!("{full} of {other:?}")),
            },
            ("builtins", "bytearray") => match self.values(args)?.pop() {
                Some(PyValue::Bytes(b)) => Ok(PyValue::Bytes(b)),
                None => Ok(PyValue::Bytes(vec![])),
                Some(other) => Err(format!("{full} of {other:?}")),
            },
            (m, "scalar") if numpy_internal(m, "multiarray") => {
                scalar(self.values_with_dtypes(args)?)
            }
            (m, "_frombuffer") if numpy_internal(m, "numeric") => {
                frombuffer(self.values_with_dtypes(args)?)
            }
            _ => match self.pending(&module, &name, args)? {
                Pending::Dtype(d) => Err(format!("numpy dtype {} without its state", d.code())),
                Pending::Array => Err("a numpy array without its state".into()),
                Pending::Instance(class) => Ok(PyValue::Object {
                    class,
                    state: vec![],
                }),
            },
        }
    }

    /// The calls whose result a later `BUILD` completes: arrays, dtypes, instances.
    fn pending(&self, module: &str, name: &str, args: Vec<Object>) -> Result<Pending, String> {
        let full = qualified(module, name);
        if name == "_reconstruct" && numpy_internal(module, "multiarray") {
            return Ok(Pending::Array);
        }
        if full == "numpy.dtype" {
            return match args.into_iter().next() {
                Some(Object::Unicode(code)) => dtype_of(&code).map(Pending::Dtype),
                other => Err(format!("numpy.dtype of {other:?}")),
            };
        }
        if self.classes.contains(&full.as_str()) {
            if !args.is_empty() {
                return Err(format!("{full} created with arguments"));
            }
            return Ok(Pending::Instance(full));
        }
        Err(self.unknown(&full))
    }

    /// Arguments in which a dtype may appear (built or not).
    fn values_with_dtypes(&self, args: Vec<Object>) -> Result<Vec<Arg>, String> {
        args.into_iter()
            .map(|a| match self.dtype(&a)? {
                Some(d) => Ok(Arg::Dtype(d)),
                None => self.value(a).map(Arg::Value),
            })
            .collect()
    }

    /// The dtype a (built or memo-copied) `numpy.dtype(...)` object describes, if it is one.
    fn dtype(&self, object: &Object) -> Result<Option<Dtype>, String> {
        let (call, state) = match object {
            Object::Build { callable, args } => (callable.as_ref(), Some(args.as_ref())),
            other => (other, None),
        };
        let Object::Reduce { callable, args } = call else {
            return Ok(None);
        };
        let is_dtype = matches!(callable.as_ref(), Object::Class { module_name, class_name }
            if module_name == "numpy" && class_name == "dtype");
        if !is_dtype {
            return Ok(None);
        }
        let code = match args.as_ref() {
            Object::Tuple(a) => match a.first() {
                Some(Object::Unicode(code)) => code.clone(),
                other => return Err(format!("numpy.dtype of {other:?}")),
            },
            other => return Err(format!("numpy.dtype of {other:?}")),
        };
        let dtype = dtype_of(&code)?;
        if let Some(Object::Tuple(state)) = state
            && let Some(Object::Unicode(order)) = state.get(1)
            && order == ">"
            && dtype.size() > 1
        {
            return Err(format!(
                "big-endian numpy arrays (>{code}) are not read; convert with .astype('<{code}')"
            ));
        }
        Ok(Some(dtype))
    }

    /// `obj.__setstate__(state)` for arrays, dtypes and allowed instances.
    fn build(&self, target: Object, state: Object) -> Result<PyValue, String> {
        if self.dtype(&target)?.is_some() {
            return Err("a numpy dtype where a value belongs".into());
        }
        let Object::Reduce { callable, args } = target else {
            return Err(format!("state for {target:?}"));
        };
        let Object::Class {
            module_name,
            class_name,
        } = *callable
        else {
            return Err(format!("state for a call of {callable:?}"));
        };
        let args = match *args {
            Object::Tuple(args) => args,
            other => return Err(format!("{module_name}.{class_name} called with {other:?}")),
        };
        match self.pending(&module_name, &class_name, args)? {
            Pending::Array => self.array(state),
            Pending::Dtype(_) => Err("a numpy dtype where a value belongs".into()),
            Pending::Instance(class) => {
                let state = match self.value(state)? {
                    PyValue::Dict(pairs) => pairs,
                    // (dict, slots) when the class has __slots__ as well.
                    PyValue::Tuple(mut t) if t.len() == 2 => match t.remove(0) {
                        PyValue::Dict(pairs) => pairs,
                        PyValue::None => vec![],
                        other => return Err(format!("{class} state {other:?}")),
                    },
                    other => return Err(format!("{class} state {other:?}")),
                };
                let state = state
                    .into_iter()
                    .map(|(k, v)| match k {
                        PyValue::Str(k) => Ok((k, v)),
                        other => Err(format!("{class} attribute named {other:?}")),
                    })
                    .collect::<Result<_, String>>()?;
                Ok(PyValue::Object { class, state })
            }
        }
    }

    /// An ndarray's state: `(version, shape, dtype, is_fortran, data)`.
    fn array(&self, state: Object) -> Result<PyValue, String> {
        let Object::Tuple(mut parts) = state else {
            return Err(format!("numpy array state {state:?}"));
        };
        if parts.len() != 5 {
            return Err(format!(
                "numpy array state of {} fields (expected 5)",
                parts.len()
            ));
        }
        let data = parts.pop().map(|d| self.value(d)).transpose()?;
        let fortran = parts.pop().map(|d| self.value(d)).transpose()?;
        let dtype = parts
            .pop()
            .map(|d| self.dtype(&d))
            .transpose()?
            .flatten()
            .ok_or("numpy array state without a dtype")?;
        let shape = parts.pop().map(|d| self.value(d)).transpose()?;
        let shape = shape_of(shape.as_ref())?;
        let data = match data {
            Some(PyValue::Bytes(b)) => b,
            Some(PyValue::Str(s)) => latin1_bytes(&s)?,
            Some(PyValue::List(_)) => {
                return Err("numpy arrays of Python objects are not read".into());
            }
            other => return Err(format!("numpy array data {other:?}")),
        };
        let array = checked_array(dtype, shape, data)?;
        match fortran {
            Some(PyValue::Bool(true)) => Ok(PyValue::Array(to_c_order(array))),
            Some(PyValue::Bool(false)) => Ok(PyValue::Array(array)),
            other => Err(format!("numpy array order flag {other:?}")),
        }
    }
}

enum Arg {
    Dtype(Dtype),
    Value(PyValue),
}

fn dtype_of(code: &str) -> Result<Dtype, String> {
    let bare = code.trim_start_matches(['<', '|', '=']);
    if bare.starts_with('>') {
        return Err(format!("big-endian numpy arrays ({code}) are not read"));
    }
    Dtype::from_code(bare)
        .ok_or_else(|| format!("numpy dtype {code:?} is not read (numbers and booleans only)"))
}

fn shape_of(shape: Option<&PyValue>) -> Result<Vec<usize>, String> {
    match shape {
        Some(PyValue::Tuple(dims)) | Some(PyValue::List(dims)) => dims
            .iter()
            .map(|d| match d {
                PyValue::Int(n) if *n >= 0 => Ok(*n as usize),
                other => Err(format!("numpy array dimension {other:?}")),
            })
            .collect(),
        Some(PyValue::Int(n)) if *n >= 0 => Ok(vec![*n as usize]),
        other => Err(format!("numpy array shape {other:?}")),
    }
}

fn checked_array(dtype: Dtype, shape: Vec<usize>, data: Vec<u8>) -> Result<NdArray, String> {
    let len = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .and_then(|n| n.checked_mul(dtype.size()))
        .ok_or_else(|| format!("numpy array shape {shape:?} overflows"))?;
    if len != data.len() {
        return Err(format!(
            "numpy array of shape {shape:?} and dtype {} needs {len} bytes, has {}",
            dtype.code(),
            data.len()
        ));
    }
    Ok(NdArray { dtype, shape, data })
}

/// Reorders a Fortran-order array's elements to C order.
fn to_c_order(array: NdArray) -> NdArray {
    let size = array.dtype.size();
    let rank = array.shape.len();
    if rank < 2 {
        return array;
    }
    let n = array.len();
    let mut out = vec![0u8; array.data.len()];
    let mut index = vec![0usize; rank];
    for c in 0..n {
        // Fortran offset of the C-order multi-index `index`.
        let mut f = 0;
        for d in (0..rank).rev() {
            f = f * array.shape[d] + index[d];
        }
        out[c * size..(c + 1) * size].copy_from_slice(&array.data[f * size..(f + 1) * size]);
        for d in (0..rank).rev() {
            index[d] += 1;
            if index[d] < array.shape[d] {
                break;
            }
            index[d] = 0;
        }
    }
    NdArray { data: out, ..array }
}

/// `_codecs.encode(text, "latin1")`: how protocol 2 pickles `bytes`.
fn latin1(args: Vec<PyValue>) -> Result<PyValue, String> {
    match args.as_slice() {
        [PyValue::Str(text), PyValue::Str(codec)]
            if matches!(codec.as_str(), "latin1" | "latin-1" | "iso-8859-1") =>
        {
            latin1_bytes(text).map(PyValue::Bytes)
        }
        other => Err(format!(
            "_codecs.encode{other:?} (only latin1 text is read)"
        )),
    }
}

fn latin1_bytes(text: &str) -> Result<Vec<u8>, String> {
    text.chars()
        .map(|c| u8::try_from(c as u32).map_err(|_| format!("character {c:?} is not latin1")))
        .collect()
}

/// `numpy.core.multiarray.scalar(dtype, bytes)`: a numpy number.
fn scalar(args: Vec<Arg>) -> Result<PyValue, String> {
    let mut args = args.into_iter();
    let (Some(Arg::Dtype(dtype)), Some(Arg::Value(data)), None) =
        (args.next(), args.next(), args.next())
    else {
        return Err("numpy scalar with unexpected arguments".into());
    };
    let data = match data {
        PyValue::Bytes(b) => b,
        PyValue::Str(s) => latin1_bytes(&s)?,
        other => return Err(format!("numpy scalar of {other:?}")),
    };
    let array = checked_array(dtype, vec![], data)?;
    let value = array.to_f64()[0];
    let word = |b: &[u8]| {
        let mut w = [0u8; 8];
        w.copy_from_slice(b);
        w
    };
    Ok(match dtype {
        Dtype::Bool => PyValue::Bool(value != 0.0),
        Dtype::F32 | Dtype::F64 => PyValue::Float(value),
        Dtype::I64 => PyValue::Int(i64::from_le_bytes(word(&array.data))),
        Dtype::U64 => PyValue::Int(
            i64::try_from(u64::from_le_bytes(word(&array.data)))
                .map_err(|_| "numpy uint64 scalar above 2^63".to_string())?,
        ),
        // Every other integer type is exact in an f64.
        _ => PyValue::Int(value as i64),
    })
}

/// `numpy.core.numeric._frombuffer(buffer, dtype, shape, order)`: protocol 5's arrays.
fn frombuffer(args: Vec<Arg>) -> Result<PyValue, String> {
    let mut args = args.into_iter();
    let (
        Some(Arg::Value(data)),
        Some(Arg::Dtype(dtype)),
        Some(Arg::Value(shape)),
        Some(Arg::Value(order)),
        None,
    ) = (
        args.next(),
        args.next(),
        args.next(),
        args.next(),
        args.next(),
    )
    else {
        return Err("numpy _frombuffer with unexpected arguments".into());
    };
    let PyValue::Bytes(data) = data else {
        return Err(format!("numpy _frombuffer of {data:?}"));
    };
    let array = checked_array(dtype, shape_of(Some(&shape))?, data)?;
    match order {
        PyValue::Str(o) if o == "C" => Ok(PyValue::Array(array)),
        PyValue::Str(o) if o == "F" => Ok(PyValue::Array(to_c_order(array))),
        other => Err(format!("numpy _frombuffer order {other:?}")),
    }
}

impl PyValue {
    /// Attribute `name` of an instance.
    pub fn attr(&self, name: &str) -> Option<&PyValue> {
        match self {
            Self::Object { state, .. } => state.iter().find(|(k, _)| k == name).map(|(_, v)| v),
            _ => None,
        }
    }

    /// Entry `key` of a dict with string keys.
    pub fn item(&self, key: &str) -> Option<&PyValue> {
        match self {
            Self::Dict(pairs) => pairs
                .iter()
                .find(|(k, _)| matches!(k, Self::Str(s) if s == key))
                .map(|(_, v)| v),
            _ => None,
        }
    }

    /// A number: a float, an int, a bool or a one-element array.
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Self::Float(f) => Some(*f),
            Self::Int(i) => Some(*i as f64),
            Self::Bool(b) => Some(*b as u8 as f64),
            Self::Array(a) if a.len() == 1 => a.to_f64().first().copied(),
            _ => None,
        }
    }

    /// Numbers: an array (flattened) or a list or tuple of numbers.
    pub fn as_f64s(&self) -> Option<Vec<f64>> {
        match self {
            Self::Array(a) => Some(a.to_f64()),
            Self::List(items) | Self::Tuple(items) => items.iter().map(Self::as_f64).collect(),
            _ => None,
        }
    }

    /// What kind of value this is, for error messages.
    pub fn kind(&self) -> String {
        match self {
            Self::None => "None".into(),
            Self::Bool(_) => "a bool".into(),
            Self::Int(_) => "an int".into(),
            Self::Float(_) => "a float".into(),
            Self::Str(_) => "a str".into(),
            Self::Bytes(_) => "bytes".into(),
            Self::List(v) => format!("a list of {}", v.len()),
            Self::Tuple(v) => format!("a tuple of {}", v.len()),
            Self::Dict(v) => format!("a dict of {}", v.len()),
            Self::Array(a) => format!("a {} array of shape {:?}", a.dtype.code(), a.shape),
            Self::Object { class, .. } => format!("a {class}"),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(path: &str) -> Vec<u8> {
        let root = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/rlbench/");
        std::fs::read(format!("{root}{path}")).unwrap()
    }

    const PERACT_P4: &str = "peract/open_drawer/all_variations/episodes/episode0/low_dim_obs.pkl";
    const PERACT_P2: &str = "peract/open_drawer/all_variations/episodes/episode1/low_dim_obs.pkl";
    const UPSTREAM_P5: &str = "upstream/push_buttons/variation2/episodes/episode0/low_dim_obs.pkl";
    const UPSTREAM_P3: &str = "upstream/push_buttons/variation2/episodes/episode1/low_dim_obs.pkl";
    const CLASSES: &[&str] = crate::demo::CLASSES;

    #[test]
    fn python_pickles_of_protocols_2_to_5_read_alike() {
        for (path, protocol) in [
            (PERACT_P2, 2),
            (UPSTREAM_P3, 3),
            (PERACT_P4, 4),
            (UPSTREAM_P5, 5),
        ] {
            let bytes = fixture(path);
            assert_eq!(bytes[1], protocol, "{path}");
            let demo = from_bytes(&bytes, CLASSES).unwrap();
            let PyValue::List(obs) = demo.attr("_observations").unwrap() else {
                panic!("{path}: no observation list")
            };
            assert_eq!(obs.len(), 8, "{path}");
            let pose = obs[3].attr("gripper_pose").unwrap();
            let PyValue::Array(a) = pose else {
                panic!("{path}: {pose:?}")
            };
            assert_eq!((a.dtype, a.shape.as_slice()), (Dtype::F64, &[7][..]));
            assert!((a.to_f64()[0] - 0.33).abs() < 1e-12, "{path}");
            // The random state: ('MT19937', uint32[624], pos, has_gauss, cached).
            let PyValue::Tuple(seed) = demo.attr("random_seed").unwrap() else {
                panic!()
            };
            assert_eq!(seed[0], PyValue::Str("MT19937".into()));
            assert!(
                matches!(&seed[1], PyValue::Array(k) if k.dtype == Dtype::U32 && k.shape == [624])
            );
        }
    }

    #[test]
    fn numpy_1_module_names_read_too() {
        // Protocol 2 names globals in text lines, so the module can be renamed in place.
        let bytes = fixture(PERACT_P2);
        let text = String::from_utf8_lossy(&bytes);
        assert!(text.contains("numpy._core.multiarray\n_reconstruct"));
        let old = replace(
            &bytes,
            b"numpy._core.multiarray\n",
            b"numpy.core.multiarray\n",
        );
        assert_eq!(
            from_bytes(&old, CLASSES).unwrap(),
            from_bytes(&bytes, CLASSES).unwrap()
        );
    }

    fn replace(bytes: &[u8], from: &[u8], to: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        let mut i = 0;
        while i < bytes.len() {
            if bytes[i..].starts_with(from) {
                out.extend_from_slice(to);
                i += from.len();
            } else {
                out.push(bytes[i]);
                i += 1;
            }
        }
        out
    }

    #[test]
    fn unknown_globals_are_named_and_not_run() {
        let bytes = replace(&fixture(PERACT_P4), b"rlbench.demo", b"rlbench.evil");
        let err = from_bytes(&bytes, CLASSES).unwrap_err();
        assert!(err.contains("unknown global rlbench.evil.Demo"), "{err}");
        // The classic: os.system("...") through REDUCE.
        let evil = b"\x80\x02cos\nsystem\nX\x04\x00\x00\x00echo\x85R.";
        let err = from_bytes(evil, CLASSES).unwrap_err();
        assert!(err.contains("unknown global os.system"), "{err}");
    }

    #[test]
    fn truncated_pickles_are_errors_at_every_length() {
        let bytes = fixture(UPSTREAM_P5);
        for cut in (0..bytes.len()).step_by(97) {
            let err = from_bytes(&bytes[..cut], CLASSES).unwrap_err();
            assert!(
                err.contains("truncated") || err.contains("unreadable"),
                "{cut}: {err}"
            );
        }
    }

    #[test]
    fn hostile_shapes_are_refused_without_crashing() {
        // 100 000 nested tuples: refused by depth, not a stack overflow.
        let mut deep = b"\x80\x02N".to_vec();
        deep.extend(std::iter::repeat_n(0x85u8, 100_000));
        deep.push(b'.');
        let err = from_bytes(&deep, &[]).unwrap_err();
        assert!(err.contains("deeper than"), "{err}");
        // A list that doubles 40 times through the memo: refused, not 2^40 objects.
        let mut laughs = b"\x80\x02]q\x00".to_vec();
        for i in 0..40u8 {
            laughs.extend([b'(', b'h', i, b'h', i, b'l', b'q', i + 1]);
        }
        laughs.push(b'.');
        let err = from_bytes(&laughs, &[]).unwrap_err();
        assert!(err.contains("expands past"), "{err}");
        // A length field of 4 GiB over a few bytes: an error, not a 4 GiB allocation.
        let err = from_bytes(b"\x80\x04X\xff\xff\xff\xffabc", &[]).unwrap_err();
        assert!(err.contains("truncated"), "{err}");
    }

    #[test]
    fn the_memo_sees_objects_filled_after_they_were_memoized() {
        // x = [1]; (x, x): the list is memoized empty, then appended to, then referenced.
        let v = from_bytes(b"\x80\x02]q\x00K\x01ah\x00\x86q\x01.", &[]).unwrap();
        let one = PyValue::List(vec![PyValue::Int(1)]);
        assert_eq!(v, PyValue::Tuple(vec![one.clone(), one]));
    }

    #[test]
    fn integers_bytes_and_sets_of_each_protocol() {
        // LONG1 of -2**40, sign-extended.
        let v = from_bytes(b"\x80\x02\x8a\x06\x00\x00\x00\x00\x00\xff.", &[]).unwrap();
        assert_eq!(v, PyValue::Int(-(1i64 << 40)));
        let err = from_bytes(
            b"\x80\x02\x8a\x09\x00\x00\x00\x00\x00\x00\x00\x00\x01.",
            &[],
        )
        .unwrap_err();
        assert!(err.contains("64 bits"), "{err}");
        // bytes as protocol 2 writes them, and as 3 does.
        let p2 =
            b"\x80\x02c_codecs\nencode\nX\x02\x00\x00\x00\xc3\xbfX\x06\x00\x00\x00latin1\x86R.";
        assert_eq!(from_bytes(p2, &[]).unwrap(), PyValue::Bytes(vec![0xff]));
        assert_eq!(
            from_bytes(b"\x80\x03C\x01\xff.", &[]).unwrap(),
            PyValue::Bytes(vec![0xff])
        );
        // {1, 2} in protocol 4.
        let set = from_bytes(b"\x80\x04\x8f(K\x01K\x02\x90.", &[]).unwrap();
        assert_eq!(set, PyValue::List(vec![PyValue::Int(1), PyValue::Int(2)]));
        // A dict built with MARK ... DICT keeps its order.
        let d = from_bytes(
            b"\x80\x02(X\x01\x00\x00\x00aK\x01X\x01\x00\x00\x00bK\x02d.",
            &[],
        )
        .unwrap();
        assert_eq!(d.item("b"), Some(&PyValue::Int(2)));
        assert_eq!(
            d,
            PyValue::Dict(vec![
                (PyValue::Str("a".into()), PyValue::Int(1)),
                (PyValue::Str("b".into()), PyValue::Int(2)),
            ])
        );
    }

    #[test]
    fn fortran_order_arrays_come_out_in_c_order() {
        let a = NdArray {
            dtype: Dtype::U8,
            shape: vec![2, 3],
            // Column-major [[0, 1, 2], [3, 4, 5]].
            data: vec![0, 3, 1, 4, 2, 5],
        };
        assert_eq!(to_c_order(a).data, vec![0, 1, 2, 3, 4, 5]);
    }
}
