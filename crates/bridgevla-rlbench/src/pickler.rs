//! [`PyValue`]s written as a pickle that Python's own `pickle.load` reads (protocol 3,
//! Python 3.0 and later): instances as `NEWOBJ` + `BUILD` of their `__dict__` (no
//! `__init__` runs, as when Python pickles them), numpy arrays as numpy itself pickles
//! them, under the `numpy.core` names that numpy 1.x and 2.x both resolve.

use crate::pickle::{NdArray, PyValue};

const PROTOCOL: u8 = 3;
/// Python batches `APPENDS` and `SETITEMS` by this many items.
const BATCH: usize = 1000;

/// The pickle of `value`.
pub fn to_bytes(value: &PyValue) -> Vec<u8> {
    let mut out = vec![0x80, PROTOCOL];
    write(&mut out, value);
    out.push(b'.');
    out
}

fn global(out: &mut Vec<u8>, module: &str, name: &str) {
    out.push(b'c');
    out.extend_from_slice(module.as_bytes());
    out.push(b'\n');
    out.extend_from_slice(name.as_bytes());
    out.push(b'\n');
}

fn string(out: &mut Vec<u8>, s: &str) {
    out.push(b'X');
    out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    out.extend_from_slice(s.as_bytes());
}

fn bytes(out: &mut Vec<u8>, b: &[u8]) {
    out.push(b'B');
    out.extend_from_slice(&(b.len() as u32).to_le_bytes());
    out.extend_from_slice(b);
}

fn int(out: &mut Vec<u8>, i: i64) {
    match i32::try_from(i) {
        Ok(small) => {
            out.push(b'J');
            out.extend_from_slice(&small.to_le_bytes());
        }
        Err(_) => {
            out.extend_from_slice(&[0x8a, 8]);
            out.extend_from_slice(&i.to_le_bytes());
        }
    }
}

fn tuple(out: &mut Vec<u8>, items: &[PyValue]) {
    if items.is_empty() {
        out.push(b')');
        return;
    }
    out.push(b'(');
    for item in items {
        write(out, item);
    }
    out.push(b't');
}

fn dict<'a>(out: &mut Vec<u8>, pairs: impl ExactSizeIterator<Item = (&'a PyValue, &'a PyValue)>) {
    out.push(b'}');
    let pairs: Vec<_> = pairs.collect();
    for chunk in pairs.chunks(BATCH) {
        out.push(b'(');
        for (k, v) in chunk {
            write(out, k);
            write(out, v);
        }
        out.push(b'u');
    }
}

fn write(out: &mut Vec<u8>, value: &PyValue) {
    match value {
        PyValue::None => out.push(b'N'),
        PyValue::Bool(true) => out.push(0x88),
        PyValue::Bool(false) => out.push(0x89),
        PyValue::Int(i) => int(out, *i),
        PyValue::Float(f) => {
            out.push(b'G');
            out.extend_from_slice(&f.to_be_bytes());
        }
        PyValue::Str(s) => string(out, s),
        PyValue::Bytes(b) => bytes(out, b),
        PyValue::List(items) => {
            out.push(b']');
            for chunk in items.chunks(BATCH) {
                out.push(b'(');
                for item in chunk {
                    write(out, item);
                }
                out.push(b'e');
            }
        }
        PyValue::Tuple(items) => tuple(out, items),
        PyValue::Dict(pairs) => dict(out, pairs.iter().map(|(k, v)| (k, v))),
        PyValue::Array(a) => array(out, a),
        PyValue::Object { class, state } => {
            let (module, name) = class.rsplit_once('.').unwrap_or(("__main__", class));
            global(out, module, name);
            out.push(b')');
            out.push(0x81); // NEWOBJ: cls.__new__(cls)
            let keys: Vec<PyValue> = state.iter().map(|(k, _)| PyValue::Str(k.clone())).collect();
            dict(out, keys.iter().zip(state.iter().map(|(_, v)| v)));
            out.push(b'b');
        }
    }
}

/// `numpy.dtype(code, False, True)` with its state `(3, order, None, None, None, -1, -1, 0)`.
fn dtype(out: &mut Vec<u8>, a: &NdArray) {
    global(out, "numpy", "dtype");
    tuple(
        out,
        &[
            PyValue::Str(a.dtype.code().into()),
            PyValue::Bool(false),
            PyValue::Bool(true),
        ],
    );
    out.push(b'R');
    let order = &a.dtype.descr()[..1];
    tuple(
        out,
        &[
            PyValue::Int(3),
            PyValue::Str(order.into()),
            PyValue::None,
            PyValue::None,
            PyValue::None,
            PyValue::Int(-1),
            PyValue::Int(-1),
            PyValue::Int(0),
        ],
    );
    out.push(b'b');
}

/// `_reconstruct(ndarray, (0,), b"b")` with its state `(1, shape, dtype, False, data)`.
fn array(out: &mut Vec<u8>, a: &NdArray) {
    global(out, "numpy.core.multiarray", "_reconstruct");
    out.push(b'(');
    global(out, "numpy", "ndarray");
    tuple(out, &[PyValue::Int(0)]);
    bytes(out, b"b");
    out.push(b't');
    out.push(b'R');
    out.push(b'(');
    int(out, 1);
    let shape: Vec<PyValue> = a.shape.iter().map(|&d| PyValue::Int(d as i64)).collect();
    tuple(out, &shape);
    dtype(out, a);
    out.push(0x89);
    bytes(out, &a.data);
    out.push(b't');
    out.push(b'b');
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pickle::{Dtype, from_bytes};

    #[test]
    fn what_is_written_reads_back() {
        let array = NdArray {
            dtype: Dtype::F64,
            shape: vec![2, 2],
            data: [1.0f64, -2.0, 3.5, 4.0]
                .iter()
                .flat_map(|x| x.to_le_bytes())
                .collect(),
        };
        let value = PyValue::Object {
            class: "rlbench.demo.Demo".into(),
            state: vec![
                (
                    "_observations".into(),
                    PyValue::List((0..2500).map(PyValue::Int).collect()),
                ),
                ("random_seed".into(), PyValue::None),
                ("big".into(), PyValue::Int(1 << 40)),
                ("m".into(), PyValue::Array(array)),
                (
                    "flags".into(),
                    PyValue::Tuple(vec![PyValue::Bool(true), PyValue::Float(0.25)]),
                ),
                ("raw".into(), PyValue::Bytes(vec![0, 255])),
                (
                    "misc".into(),
                    PyValue::Dict(vec![(PyValue::Str("near".into()), PyValue::Float(0.01))]),
                ),
            ],
        };
        let bytes = to_bytes(&value);
        assert_eq!(from_bytes(&bytes, &["rlbench.demo.Demo"]).unwrap(), value);
    }
}
