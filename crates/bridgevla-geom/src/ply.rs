//! Reading and writing PLY point clouds (ASCII and binary little-endian, with colours).
//!
//! The reader takes the `vertex` element's `x`, `y`, `z` (any numeric type) and
//! `red`, `green`, `blue` (bytes, or floats in `[0, 1]`); other properties and
//! elements (faces, ...) are read past and ignored. Points without colour are white.

use crate::cloud::{PointCloud, World};
use crate::{GeomError, Result, WithPath};
use std::io::Write;
use std::path::Path;

#[derive(Debug, Clone, Copy, PartialEq)]
enum Scalar {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    F32,
    F64,
}

impl Scalar {
    fn parse(name: &str) -> Option<Self> {
        Some(match name {
            "char" | "int8" => Scalar::I8,
            "uchar" | "uint8" => Scalar::U8,
            "short" | "int16" => Scalar::I16,
            "ushort" | "uint16" => Scalar::U16,
            "int" | "int32" => Scalar::I32,
            "uint" | "uint32" => Scalar::U32,
            "float" | "float32" => Scalar::F32,
            "double" | "float64" => Scalar::F64,
            _ => return None,
        })
    }

    fn width(self) -> usize {
        match self {
            Scalar::I8 | Scalar::U8 => 1,
            Scalar::I16 | Scalar::U16 => 2,
            Scalar::I32 | Scalar::U32 | Scalar::F32 => 4,
            Scalar::F64 => 8,
        }
    }

    fn read_le(self, b: &[u8]) -> f64 {
        match self {
            Scalar::I8 => b[0] as i8 as f64,
            Scalar::U8 => b[0] as f64,
            Scalar::I16 => i16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::U16 => u16::from_le_bytes([b[0], b[1]]) as f64,
            Scalar::I32 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::U32 => u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F32 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
            Scalar::F64 => f64::from_le_bytes([b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]]),
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Scalar::F32 | Scalar::F64)
    }
}

#[derive(Debug, Clone)]
enum Property {
    Scalar(String, Scalar),
    List(String, Scalar, Scalar),
}

impl Property {
    fn name(&self) -> &str {
        match self {
            Property::Scalar(n, _) | Property::List(n, _, _) => n,
        }
    }
}

#[derive(Debug, Clone)]
struct Element {
    name: String,
    count: usize,
    properties: Vec<Property>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
enum Format {
    Ascii,
    BinaryLittleEndian,
}

/// Reads a PLY file into a world-frame cloud.
pub fn read_ply(path: impl AsRef<Path>) -> Result<PointCloud<World>> {
    let path = path.as_ref();
    let bytes = std::fs::read(path).with_path(path)?;
    parse_ply(&bytes, path)
}

/// Parses PLY bytes; `path` only names the source in error messages.
pub fn parse_ply(bytes: &[u8], path: &Path) -> Result<PointCloud<World>> {
    let err = |message: String| GeomError::Ply {
        path: path.to_path_buf(),
        message,
    };
    if !bytes.starts_with(b"ply") {
        return Err(err("not a PLY file: it does not start with 'ply'".into()));
    }
    let marker = b"end_header";
    let header_end = bytes
        .windows(marker.len())
        .position(|w| w == marker)
        .ok_or_else(|| err("the header has no 'end_header' line".into()))?;
    let mut body = header_end + marker.len();
    // The header line ends with "\n" or "\r\n".
    if bytes.get(body) == Some(&b'\r') {
        body += 1;
    }
    if bytes.get(body) == Some(&b'\n') {
        body += 1;
    }
    let header = std::str::from_utf8(&bytes[..header_end])
        .map_err(|_| err("the header is not valid text".into()))?;
    let (format, elements) = parse_header(header).map_err(err)?;
    let data = &bytes[body..];
    match format {
        Format::Ascii => read_ascii(data, &elements).map_err(err),
        Format::BinaryLittleEndian => read_binary(data, &elements).map_err(err),
    }
}

fn parse_header(header: &str) -> std::result::Result<(Format, Vec<Element>), String> {
    let mut format = None;
    let mut elements: Vec<Element> = Vec::new();
    for (n, line) in header.lines().enumerate().skip(1) {
        let words: Vec<&str> = line.split_whitespace().collect();
        let at = |what: &str| format!("header line {}: {what}: '{line}'", n + 1);
        match words.as_slice() {
            [] | ["comment", ..] | ["obj_info", ..] => {}
            ["format", "ascii", _] => format = Some(Format::Ascii),
            ["format", "binary_little_endian", _] => format = Some(Format::BinaryLittleEndian),
            ["format", other, ..] => {
                return Err(at(&format!(
                    "format '{other}' is not supported (use ascii or binary_little_endian)"
                )));
            }
            ["element", name, count] => elements.push(Element {
                name: name.to_string(),
                count: count
                    .parse()
                    .map_err(|_| at("element count is not a number"))?,
                properties: Vec::new(),
            }),
            ["property", "list", count_ty, item_ty, name] => {
                let c = Scalar::parse(count_ty).ok_or_else(|| at("unknown type"))?;
                let i = Scalar::parse(item_ty).ok_or_else(|| at("unknown type"))?;
                let el = elements
                    .last_mut()
                    .ok_or_else(|| at("property before any element"))?;
                el.properties.push(Property::List(name.to_string(), c, i));
            }
            ["property", ty, name] => {
                let t = Scalar::parse(ty).ok_or_else(|| at("unknown type"))?;
                let el = elements
                    .last_mut()
                    .ok_or_else(|| at("property before any element"))?;
                el.properties.push(Property::Scalar(name.to_string(), t));
            }
            _ => return Err(at("unrecognised header line")),
        }
    }
    let format = format.ok_or("the header has no 'format' line")?;
    for el in &elements {
        crate::limits::check(
            &format!("the '{}' element's count", el.name),
            el.count,
            crate::limits::MAX_POINTS,
        )?;
    }
    Ok((format, elements))
}

/// Where the vertex fields sit among an element's properties.
struct VertexLayout {
    xyz: [usize; 3],
    rgb: Option<([usize; 3], bool)>,
}

fn vertex_layout(el: &Element) -> std::result::Result<VertexLayout, String> {
    let find = |names: &[&str]| {
        el.properties
            .iter()
            .position(|p| names.contains(&p.name()) && matches!(p, Property::Scalar(..)))
    };
    let axis =
        |name: &str| find(&[name]).ok_or(format!("the vertex element has no '{name}' property"));
    let xyz = [axis("x")?, axis("y")?, axis("z")?];
    let rgb = match (
        find(&["red", "r", "diffuse_red"]),
        find(&["green", "g", "diffuse_green"]),
        find(&["blue", "b", "diffuse_blue"]),
    ) {
        (Some(r), Some(g), Some(b)) => {
            let float = matches!(el.properties[r], Property::Scalar(_, t) if t.is_float());
            Some(([r, g, b], float))
        }
        _ => None,
    };
    Ok(VertexLayout { xyz, rgb })
}

fn push_vertex(cloud: &mut PointCloud<World>, values: &[f64], layout: &VertexLayout) {
    let p = layout.xyz.map(|i| values[i] as f32);
    let color = match layout.rgb {
        None => [255; 3],
        Some((idx, float)) => idx.map(|i| {
            let v = if float { values[i] * 255.0 } else { values[i] };
            v.round().clamp(0.0, 255.0) as u8
        }),
    };
    cloud.push(glam::Vec3::from_array(p), color);
}

fn vertex_element(elements: &[Element]) -> std::result::Result<usize, String> {
    elements
        .iter()
        .position(|e| e.name == "vertex")
        .ok_or_else(|| "the file has no 'vertex' element".to_string())
}

fn read_ascii(data: &[u8], elements: &[Element]) -> std::result::Result<PointCloud<World>, String> {
    let v = vertex_element(elements)?;
    let layout = vertex_layout(&elements[v])?;
    let text = std::str::from_utf8(data).map_err(|_| "the ASCII body is not valid text")?;
    let mut lines = text.lines().filter(|l| !l.trim().is_empty());
    // One line per entry: counts the body cannot back fail before anything is allocated.
    let needed: usize = elements[..=v].iter().map(|e| e.count).sum();
    let available = text.lines().filter(|l| !l.trim().is_empty()).count();
    if needed > available {
        return Err(format!(
            "truncated: the header declares {needed} lines of data up to the vertices, the body has {available}"
        ));
    }
    for _ in 0..needed - elements[v].count {
        lines.next();
    }
    let el = &elements[v];
    let mut cloud = PointCloud::with_capacity(el.count);
    let mut values = Vec::new();
    for i in 0..el.count {
        let line = lines.next().ok_or(format!(
            "truncated: {} vertices declared, data ends after {i}",
            el.count
        ))?;
        values.clear();
        let mut words = line.split_whitespace();
        for prop in &el.properties {
            let mut next = || -> std::result::Result<f64, String> {
                let w = words
                    .next()
                    .ok_or(format!("vertex {i}: too few values on line '{line}'"))?;
                w.parse::<f64>()
                    .map_err(|_| format!("vertex {i}: '{w}' is not a number"))
            };
            match prop {
                Property::Scalar(..) => values.push(next()?),
                Property::List(..) => {
                    let count = next()? as usize;
                    for _ in 0..count {
                        next()?;
                    }
                    values.push(f64::NAN);
                }
            }
        }
        push_vertex(&mut cloud, &values, &layout);
    }
    Ok(cloud)
}

fn read_binary(
    data: &[u8],
    elements: &[Element],
) -> std::result::Result<PointCloud<World>, String> {
    let v = vertex_element(elements)?;
    let layout = vertex_layout(&elements[v])?;
    let mut pos = 0usize;
    let take = |pos: &mut usize, n: usize, what: &dyn Fn() -> String| {
        let end = pos.checked_add(n).filter(|&e| e <= data.len());
        match end {
            Some(e) => {
                let s = &data[*pos..e];
                *pos = e;
                Ok(s)
            }
            None => Err(format!("truncated: the data ends inside {}", what())),
        }
    };
    let mut cloud = PointCloud::with_capacity(elements[v].count.min(data.len()));
    let mut values = Vec::new();
    for (e, el) in elements.iter().enumerate().take(v + 1) {
        // Each entry takes at least its scalars' widths: a count the data cannot back
        // fails at once rather than after looping over it.
        let width: usize = el
            .properties
            .iter()
            .map(|p| match *p {
                Property::Scalar(_, t) => t.width(),
                Property::List(_, ct, _) => ct.width(),
            })
            .sum();
        if el.count.saturating_mul(width) > data.len() - pos {
            return Err(format!(
                "truncated: {} '{}' entries of at least {width} bytes declared, {} bytes left",
                el.count,
                el.name,
                data.len() - pos
            ));
        }
        for i in 0..el.count {
            let what = || {
                if e == v {
                    format!("vertex {i} of {}", el.count)
                } else {
                    format!("{} {i} of {}", el.name, el.count)
                }
            };
            values.clear();
            for prop in &el.properties {
                match *prop {
                    Property::Scalar(_, t) => {
                        values.push(t.read_le(take(&mut pos, t.width(), &what)?));
                    }
                    Property::List(_, ct, it) => {
                        let count = ct.read_le(take(&mut pos, ct.width(), &what)?);
                        let bytes = (count.max(0.0) as usize).saturating_mul(it.width());
                        take(&mut pos, bytes, &what)?;
                        values.push(f64::NAN);
                    }
                }
            }
            if e == v {
                push_vertex(&mut cloud, &values, &layout);
            }
        }
    }
    Ok(cloud)
}

/// Writes a binary little-endian PLY with float `x y z` and uchar `red green blue`.
pub fn write_ply(path: impl AsRef<Path>, cloud: &PointCloud<World>) -> Result<()> {
    let path = path.as_ref();
    let mut out = Vec::with_capacity(200 + cloud.len() * 15);
    write!(
        out,
        "ply\nformat binary_little_endian 1.0\ncomment written by bridgevla\nelement vertex {}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n",
        cloud.len()
    )
    .with_path(path)?;
    for (p, c) in cloud.points().iter().zip(cloud.colors()) {
        for v in p.to_array() {
            out.extend_from_slice(&v.to_le_bytes());
        }
        out.extend_from_slice(c);
    }
    Ok(crate::atomic::write(path, &out).with_path(path)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn parse(text: &[u8]) -> Result<PointCloud<World>> {
        parse_ply(text, Path::new("test.ply"))
    }

    #[test]
    fn ascii_with_colours_and_faces() {
        let text = b"ply\nformat ascii 1.0\ncomment hi\nelement vertex 2\nproperty float x\n\
property float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\n\
element face 1\nproperty list uchar int vertex_indices\nend_header\n\
0.1 0.2 0.3 255 0 10\n-1 2e-1 5 1 2 3\n3 0 1 1\n";
        let c = parse(text).unwrap();
        assert_eq!(c.len(), 2);
        assert_eq!(c.points()[1], Vec3::new(-1.0, 0.2, 5.0));
        assert_eq!(c.colors(), &[[255, 0, 10], [1, 2, 3]]);
    }

    #[test]
    fn binary_round_trip_and_float_colours() {
        let tmp = tempfile::tempdir().unwrap();
        let dir = tmp.path().to_path_buf();
        let mut c = PointCloud::<World>::default();
        c.push(Vec3::new(0.5, -0.25, 1.0), [1, 2, 3]);
        c.push(Vec3::new(f32::MAX, 0.0, -7.0), [250, 128, 0]);
        let path = dir.join("a.ply");
        write_ply(&path, &c).unwrap();
        assert_eq!(read_ply(&path).unwrap(), c);
        // Float colours, a double coordinate, an element before the vertices.
        let mut bytes = b"ply\r\nformat binary_little_endian 1.0\r\nelement camera 1\r\n\
property list uchar float k\r\nelement vertex 1\r\nproperty double x\r\nproperty float y\r\n\
property float z\r\nproperty float red\r\nproperty float green\r\nproperty float blue\r\nend_header\r\n"
            .to_vec();
        bytes.push(2);
        bytes.extend_from_slice(&1.0f32.to_le_bytes());
        bytes.extend_from_slice(&2.0f32.to_le_bytes());
        bytes.extend_from_slice(&0.25f64.to_le_bytes());
        for v in [0.5f32, 0.75, 1.0, 0.0, 0.5] {
            bytes.extend_from_slice(&v.to_le_bytes());
        }
        let c = parse(&bytes).unwrap();
        assert_eq!(c.points(), &[Vec3::new(0.25, 0.5, 0.75)]);
        assert_eq!(c.colors(), &[[255, 0, 128]]);
    }

    #[test]
    fn errors_name_the_problem() {
        let cases: &[(&[u8], &str)] = &[
            (b"hello", "does not start with 'ply'"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\n", "end_header"),
            (b"ply\nformat binary_big_endian 1.0\nend_header\n", "binary_big_endian"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nend_header\n0 0\n", "no 'z'"),
            (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n", "declares 2 lines of data up to the vertices, the body has 1"),
            (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 abc 0\n", "'abc' is not a number"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n\0\0\0\0", "2 'vertex' entries of at least 12 bytes declared, 4 bytes left"),
            (b"ply\nformat binary_little_endian 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nproperty list uchar float k\nend_header\n\0\0\0\0\0\0\0\0\0\0\0\0\x09", "vertex 0 of 1"),
            (b"ply\nformat ascii 1.0\nelement face 1\nproperty list uchar int i\nend_header\n", "no 'vertex' element"),
            (b"ply\nformat ascii 1.0\nelement vertex x\nend_header\n", "count is not a number"),
            (b"ply\nformat ascii 1.0\nproperty float x\nend_header\n", "before any element"),
        ];
        for (text, expect) in cases {
            let e = parse(text).unwrap_err().to_string();
            assert!(
                e.contains(expect) && e.contains("test.ply"),
                "{e:?} lacks {expect:?}"
            );
        }
        let e = read_ply("/nonexistent/cloud.ply").unwrap_err().to_string();
        assert!(e.contains("/nonexistent/cloud.ply"), "{e}");
    }

    #[test]
    fn header_counts_the_data_cannot_back_fail_at_once() {
        let xyz = "property float x\nproperty float y\nproperty float z\n";
        let headers = [
            format!("format ascii 1.0\nelement vertex 10000000000000\n{xyz}"),
            format!("format ascii 1.0\nelement vertex {}\n{xyz}", u64::MAX),
            format!("format ascii 1.0\nelement junk 1000000000000000\nelement vertex 1\n{xyz}"),
            format!("format binary_little_endian 1.0\nelement vertex 10000000000000\n{xyz}"),
            format!(
                "format binary_little_endian 1.0\nelement junk 1000000000000000\nelement vertex 1\n{xyz}"
            ),
        ];
        for header in headers {
            let text = format!("ply\n{header}end_header\n0 0 0\n");
            let started = std::time::Instant::now();
            let e = parse(text.as_bytes()).unwrap_err().to_string();
            assert!(e.contains("more than the limit"), "{header}: {e}");
            assert!(started.elapsed().as_secs() < 1, "{header}");
        }
        // Within the limit but unbacked: one line (or 12 bytes) per vertex is missing.
        for format in ["ascii", "binary_little_endian"] {
            let text = format!(
                "ply\nformat {format} 1.0\nelement vertex 19999999\n{xyz}end_header\n0 0 0\n"
            );
            let e = parse(text.as_bytes()).unwrap_err().to_string();
            assert!(e.contains("truncated"), "{format}: {e}");
        }
        // An unused element with no properties costs nothing per entry and is read past.
        let text = format!(
            "ply\nformat binary_little_endian 1.0\nelement junk 1000\nelement vertex 1\n{xyz}end_header\n"
        );
        let mut bytes = text.into_bytes();
        bytes.extend([0u8; 12]);
        assert_eq!(parse(&bytes).unwrap().len(), 1);
    }

    #[test]
    fn nan_coordinates_parse_and_are_caught_by_check_finite() {
        let text = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n0 nan 0\n";
        let c = parse(text).unwrap();
        let e = c.check_finite().unwrap_err().to_string();
        assert!(e.contains("point 1"), "{e}");
    }
}
