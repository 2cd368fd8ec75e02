//! Mutations of a valid input, the way files go wrong: flipped bits, overwritten and
//! inserted bytes, cut or repeated ranges, and numbers in text replaced by extreme ones
//! (a header's count, a JSON size). Half of them hit the first 4 KiB, where headers are.

use rand::Rng;
use rand::seq::IndexedRandom;

/// Numbers that break readers: zero, negatives, overflows, non-finite values.
const EXTREMES: &[&str] = &[
    "0",
    "-1",
    "1",
    "255",
    "65536",
    "4294967295",
    "4294967296",
    "18446744073709551615",
    "18446744073709551616",
    "10000000000000",
    "1e15",
    "-1e308",
    "1e999",
    "nan",
    "NaN",
    "inf",
    "-0",
    "0.5",
];

/// One to eight mutations of `input`.
pub fn mutate(input: &[u8], rng: &mut impl Rng) -> Vec<u8> {
    let mut out = input.to_vec();
    for _ in 0..rng.random_range(1..=8) {
        mutate_once(&mut out, rng);
    }
    out
}

/// A position in `data`, in the header region half of the time.
fn position(len: usize, rng: &mut impl Rng) -> usize {
    if len == 0 {
        return 0;
    }
    let span = if rng.random_bool(0.5) {
        len.min(4096)
    } else {
        len
    };
    rng.random_range(0..span)
}

fn mutate_once(data: &mut Vec<u8>, rng: &mut impl Rng) {
    let len = data.len();
    match rng.random_range(0..8) {
        0 if len > 0 => {
            let i = position(len, rng);
            data[i] ^= 1 << rng.random_range(0..8);
        }
        1 if len > 0 => {
            let i = position(len, rng);
            data[i] = rng.random();
        }
        2 => {
            let i = position(len, rng).min(len);
            let n = rng.random_range(1..=16);
            let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
            data.splice(i..i, bytes);
        }
        3 if len > 0 => {
            let i = position(len, rng);
            let n = rng.random_range(1..=64).min(len - i);
            data.drain(i..i + n);
        }
        4 if len > 0 => data.truncate(position(len, rng)),
        5 if len > 0 => {
            let i = position(len, rng);
            let n = rng.random_range(1..=256).min(len - i);
            let copy = data[i..i + n].to_vec();
            let at = position(len, rng).min(data.len());
            data.splice(at..at, copy);
        }
        _ => replace_number(data, rng),
    }
}

/// Replaces a run of digits (a count, a size, a coordinate) with an extreme number.
fn replace_number(data: &mut Vec<u8>, rng: &mut impl Rng) {
    let starts: Vec<usize> = (0..data.len().min(1 << 16))
        .filter(|&i| data[i].is_ascii_digit() && (i == 0 || !data[i - 1].is_ascii_digit()))
        .collect();
    let (Some(&start), Some(number)) = (starts.choose(rng), EXTREMES.choose(rng)) else {
        return;
    };
    let end = (start..data.len())
        .find(|&i| !data[i].is_ascii_digit())
        .unwrap_or(data.len());
    data.splice(start..end, number.bytes());
}
