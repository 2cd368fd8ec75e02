//! numpy arrays in msgpack, as openpi's `msgpack_numpy` packs them: a map with the keys
//! `__ndarray__` (true), `data` (bin: the raw C-order bytes), `dtype` (numpy's dtype
//! string, `"<f4"`, `"|u1"`, ...) and `shape` (an array of integers). openpi's client
//! packs map keys as msgpack bin, other clients as str: both are read; replies use bin
//! keys, which openpi's unmodified `unpack_array` looks for.

use rmpv::Value;

/// What was wrong with a message, as the `error.kind` of the reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorKind {
    /// Not a msgpack map.
    NotMsgpack,
    MissingKey,
    WrongType,
    /// A dtype this server does not take for that key.
    BadDtype,
    /// A shape that does not fit the key or the data.
    BadShape,
    /// NaN or infinity where a number must be finite.
    NotFinite,
    /// No point left inside the workspace.
    EmptyCloud,
    /// Over the configured size limit.
    TooLarge,
    /// The policy could not act on a well-formed observation.
    Policy,
    /// The server is at its queue limit; try again.
    Busy,
}

impl ErrorKind {
    /// The name sent in `error.kind`.
    pub fn name(self) -> &'static str {
        match self {
            Self::NotMsgpack => "not_msgpack",
            Self::MissingKey => "missing_key",
            Self::WrongType => "wrong_type",
            Self::BadDtype => "bad_dtype",
            Self::BadShape => "bad_shape",
            Self::NotFinite => "not_finite",
            Self::EmptyCloud => "empty_cloud",
            Self::TooLarge => "too_large",
            Self::Policy => "policy",
            Self::Busy => "busy",
        }
    }
}

/// A message this server refuses, and why.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{message}")]
pub struct WireError {
    pub kind: ErrorKind,
    pub message: String,
}

impl WireError {
    pub fn new(kind: ErrorKind, message: impl Into<String>) -> Self {
        Self {
            kind,
            message: message.into(),
        }
    }
}

/// The element types the wire carries.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    F32,
    F64,
}

impl Dtype {
    /// numpy's dtype string (`np.dtype(...).str`).
    pub fn numpy(self) -> &'static str {
        match self {
            Self::U8 => "|u1",
            Self::F32 => "<f4",
            Self::F64 => "<f8",
        }
    }

    fn parse(text: &str) -> Option<Self> {
        match text {
            "|u1" | "u1" | "uint8" => Some(Self::U8),
            "<f4" | "f4" | "float32" => Some(Self::F32),
            "<f8" | "f8" | "float64" => Some(Self::F64),
            _ => None,
        }
    }

    fn width(self) -> usize {
        match self {
            Self::U8 => 1,
            Self::F32 => 4,
            Self::F64 => 8,
        }
    }
}

/// One array off the wire: its type, shape and raw little-endian bytes (length checked).
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub dtype: Dtype,
    pub shape: Vec<usize>,
    pub data: Vec<u8>,
    /// Read from a nested list of numbers (a JSON body), not from raw bytes.
    pub from_json: bool,
}

impl NdArray {
    /// An `f32` array of `shape`.
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Self {
        Self {
            dtype: Dtype::F32,
            shape,
            data: values.iter().flat_map(|v| v.to_le_bytes()).collect(),
            from_json: false,
        }
    }

    /// A `|u1` array of `shape`.
    pub fn from_u8(shape: Vec<usize>, data: Vec<u8>) -> Self {
        Self {
            dtype: Dtype::U8,
            shape,
            data,
            from_json: false,
        }
    }

    /// The values as `f32` (from `<f4` or `<f8`).
    pub fn to_f32(&self, key: &str) -> Result<Vec<f32>, WireError> {
        match self.dtype {
            Dtype::F32 => Ok(self
                .data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                .collect()),
            Dtype::F64 => Ok(self
                .data
                .chunks_exact(8)
                .map(|b| {
                    f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]) as f32
                })
                .collect()),
            Dtype::U8 => Err(WireError::new(
                ErrorKind::BadDtype,
                format!("{key} is |u1; it must be <f4 or <f8"),
            )),
        }
    }

    /// The bytes of a `|u1` array (or of a JSON list of integers 0 to 255).
    pub fn to_u8(&self, key: &str) -> Result<Vec<u8>, WireError> {
        let not_bytes = |what: &str| {
            WireError::new(
                ErrorKind::BadDtype,
                format!("{key} is {what}; it must be |u1"),
            )
        };
        match (self.dtype, self.from_json) {
            (Dtype::U8, _) => Ok(self.data.clone()),
            (Dtype::F64, true) => self
                .to_f32(key)?
                .into_iter()
                .map(|v| {
                    (v.fract() == 0.0 && (0.0..=255.0).contains(&v))
                        .then_some(v as u8)
                        .ok_or_else(|| not_bytes(&format!("a list holding {v}")))
                })
                .collect(),
            (other, _) => Err(not_bytes(other.numpy())),
        }
    }

    /// The array in openpi's encoding, with bin keys.
    pub fn to_value(&self) -> Value {
        let key = |k: &str| Value::Binary(k.as_bytes().to_vec());
        Value::Map(vec![
            (key("__ndarray__"), Value::Boolean(true)),
            (key("data"), Value::Binary(self.data.clone())),
            (key("dtype"), Value::from(self.dtype.numpy())),
            (
                key("shape"),
                Value::Array(self.shape.iter().map(|&d| Value::from(d as u64)).collect()),
            ),
        ])
    }
}

/// A map key as text, whether msgpack str or bin.
pub fn key_text(key: &Value) -> Option<&str> {
    match key {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

/// The value under `key` in a msgpack map (str or bin keys).
pub fn get<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| key_text(k) == Some(key))
        .map(|(_, v)| v)
}

/// Reads the array under `key` (named in errors); at most `max_bytes` of data.
pub fn decode_array(value: &Value, key: &str, max_bytes: usize) -> Result<NdArray, WireError> {
    if matches!(value, Value::Array(_)) {
        return decode_list(value, key, max_bytes);
    }
    let wrong = |m: String| WireError::new(ErrorKind::WrongType, m);
    let Value::Map(map) = value else {
        return Err(wrong(format!(
            "{key} must be an array map ({{\"__ndarray__\": true, ...}})"
        )));
    };
    if get(map, "__ndarray__") != Some(&Value::Boolean(true)) {
        return Err(wrong(format!(
            "{key} is a map without \"__ndarray__\": true"
        )));
    }
    let field = |name: &str| {
        get(map, name).ok_or_else(|| {
            WireError::new(ErrorKind::MissingKey, format!("{key} has no \"{name}\""))
        })
    };
    let Value::Binary(data) = field("data")? else {
        return Err(wrong(format!("{key}.data must be bin (raw bytes)")));
    };
    let dtype_text = field("dtype")?
        .as_str()
        .ok_or_else(|| wrong(format!("{key}.dtype must be a string")))?;
    let dtype = Dtype::parse(dtype_text).ok_or_else(|| {
        WireError::new(
            ErrorKind::BadDtype,
            format!("{key}.dtype {dtype_text:?} is not one of |u1, <f4, <f8"),
        )
    })?;
    let Value::Array(dims) = field("shape")? else {
        return Err(wrong(format!("{key}.shape must be an array of integers")));
    };
    let shape = dims
        .iter()
        .map(|d| d.as_u64().map(|d| d as usize))
        .collect::<Option<Vec<usize>>>()
        .ok_or_else(|| wrong(format!("{key}.shape must be an array of integers")))?;
    let bytes = shape
        .iter()
        .try_fold(dtype.width(), |n, &d| n.checked_mul(d))
        .filter(|&n| n <= max_bytes)
        .ok_or_else(|| {
            WireError::new(
                ErrorKind::TooLarge,
                format!("{key} of shape {shape:?} is over the {max_bytes}-byte limit"),
            )
        })?;
    if bytes != data.len() {
        return Err(WireError::new(
            ErrorKind::BadShape,
            format!(
                "{key}: shape {shape:?} of {} needs {bytes} bytes, data has {}",
                dtype.numpy(),
                data.len()
            ),
        ));
    }
    Ok(NdArray {
        dtype,
        shape,
        data: data.clone(),
        from_json: false,
    })
}

/// A nested list of numbers (a JSON body's array) as an `<f8` array; every level must be
/// as long as its siblings.
fn decode_list(value: &Value, key: &str, max_bytes: usize) -> Result<NdArray, WireError> {
    let mut shape = Vec::new();
    let mut level = value;
    while let Value::Array(items) = level {
        shape.push(items.len());
        match items.first() {
            Some(first) => level = first,
            None => break,
        }
    }
    let count = shape.iter().try_fold(8usize, |n, &d| n.checked_mul(d));
    if count.is_none_or(|n| n > max_bytes) {
        return Err(WireError::new(
            ErrorKind::TooLarge,
            format!("{key} of shape {shape:?} is over the {max_bytes}-byte limit"),
        ));
    }
    let mut data = Vec::new();
    flatten(value, &shape, key, &mut data)?;
    Ok(NdArray {
        dtype: Dtype::F64,
        shape,
        data,
        from_json: true,
    })
}

fn flatten(value: &Value, shape: &[usize], key: &str, out: &mut Vec<u8>) -> Result<(), WireError> {
    match (value, shape.split_first()) {
        (Value::Array(items), Some((&n, rest))) if items.len() == n => items
            .iter()
            .try_for_each(|item| flatten(item, rest, key, out)),
        (number, None) => {
            let v = number.as_f64().ok_or_else(|| {
                WireError::new(
                    ErrorKind::WrongType,
                    format!("{key} holds {number}, not a number"),
                )
            })?;
            out.extend_from_slice(&v.to_le_bytes());
            Ok(())
        }
        _ => Err(WireError::new(
            ErrorKind::BadShape,
            format!("{key} is a ragged list (every row must have the same length)"),
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn array(keys_as_bin: bool, dtype: &str, shape: &[u64], data: Vec<u8>) -> Value {
        let key = |k: &str| {
            if keys_as_bin {
                Value::Binary(k.as_bytes().to_vec())
            } else {
                Value::from(k)
            }
        };
        Value::Map(vec![
            (key("__ndarray__"), Value::Boolean(true)),
            (key("data"), Value::Binary(data)),
            (key("dtype"), Value::from(dtype)),
            (
                key("shape"),
                Value::Array(shape.iter().map(|&d| Value::from(d)).collect()),
            ),
        ])
    }

    #[test]
    fn arrays_round_trip_with_str_or_bin_keys() {
        let a = NdArray::from_f32(vec![2, 3], &[1.0, 2.0, 3.0, 4.0, 5.0, -6.5]);
        let back = decode_array(&a.to_value(), "x", 1 << 20).unwrap();
        assert_eq!(back, a);
        assert_eq!(back.to_f32("x").unwrap()[5], -6.5);
        let bytes: Vec<u8> = [0.5f64, 2.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        let v = decode_array(&array(false, "<f8", &[2], bytes), "y", 1 << 20).unwrap();
        assert_eq!(v.to_f32("y").unwrap(), [0.5, 2.0]);
        let rgb = decode_array(&array(true, "|u1", &[1, 1, 3], vec![1, 2, 3]), "rgb", 64).unwrap();
        // A JSON body's nested lists.
        let rows = Value::Array(vec![
            Value::Array(vec![Value::from(1), Value::from(2.5)]),
            Value::Array(vec![Value::from(3), Value::from(4)]),
        ]);
        let list = decode_array(&rows, "l", 1024).unwrap();
        assert_eq!(list.shape, [2, 2]);
        assert_eq!(list.to_f32("l").unwrap(), [1.0, 2.5, 3.0, 4.0]);
        assert!(list.to_u8("l").unwrap_err().message.contains("2.5"));
        let ragged = Value::Array(vec![
            Value::Array(vec![Value::from(1)]),
            Value::Array(vec![]),
        ]);
        assert_eq!(
            decode_array(&ragged, "r", 1024).unwrap_err().kind,
            ErrorKind::BadShape
        );
        assert_eq!(rgb.to_u8("rgb").unwrap(), [1, 2, 3]);
    }

    #[test]
    fn malformed_arrays_are_named_errors() {
        let cases: [(Value, ErrorKind, &str); 6] = [
            (Value::from(3), ErrorKind::WrongType, "must be an array map"),
            (
                array(true, "<i4", &[1], vec![0; 4]),
                ErrorKind::BadDtype,
                "\"<i4\"",
            ),
            (
                array(true, "<f4", &[2], vec![0; 4]),
                ErrorKind::BadShape,
                "needs 8 bytes, data has 4",
            ),
            (
                array(true, "<f4", &[u64::MAX, 4], vec![]),
                ErrorKind::TooLarge,
                "limit",
            ),
            (
                array(true, "<f4", &[1 << 40], vec![]),
                ErrorKind::TooLarge,
                "limit",
            ),
            (
                Value::Map(vec![(Value::from("__ndarray__"), Value::Boolean(true))]),
                ErrorKind::MissingKey,
                "no \"data\"",
            ),
        ];
        for (value, kind, text) in cases {
            let e = decode_array(&value, "cloud", 1 << 20).unwrap_err();
            assert_eq!(e.kind, kind, "{e}");
            assert!(
                e.message.contains(text) && e.message.contains("cloud"),
                "{e}"
            );
        }
    }
}
