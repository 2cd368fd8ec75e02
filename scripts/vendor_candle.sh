#!/usr/bin/env bash
# Rebuilds vendor/candle-core from the published candle-core 0.11.1 and the patches in
# vendor/patches/candle-core/ (applied in name order), or, with --check, fails unless the
# vendored copy is exactly what that makes.
#
#   scripts/vendor_candle.sh          # rewrite vendor/candle-core (PATCHED.md is kept)
#   scripts/vendor_candle.sh --check  # CI: compare only
#
# The published sources come through cargo itself (`cargo fetch` of a throw-away
# manifest pinning the version), so cargo checks them against the registry's checksum.
# Kept from the package: src/, LICENSE, README.md and Cargo.toml (the patched manifest).
set -euo pipefail

VERSION=0.11.1
root="$(cd "$(dirname "$0")/.." && pwd)"
vendored="$root/vendor/candle-core"
patches="$root/vendor/patches/candle-core"
mode="${1:-write}"
case "$mode" in
  write|--check) ;;
  *) echo "usage: $0 [--check]" >&2; exit 2 ;;
esac

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT

mkdir -p "$work/fetch/src"
: > "$work/fetch/src/lib.rs"
cat > "$work/fetch/Cargo.toml" <<EOF
[package]
name = "fetch-candle-core"
version = "0.0.0"
edition = "2021"
[dependencies]
candle-core = "=$VERSION"
[workspace]
EOF
cargo fetch --quiet --manifest-path "$work/fetch/Cargo.toml"

cargo_home="${CARGO_HOME:-$HOME/.cargo}"
crate="$(find "$cargo_home/registry/cache" -name "candle-core-$VERSION.crate" | head -n 1)"
if [[ -z "$crate" ]]; then
  echo "candle-core-$VERSION.crate not found under $cargo_home/registry/cache after cargo fetch" >&2
  exit 1
fi

tar -xzf "$crate" -C "$work"
published="$work/candle-core-$VERSION"
built="$work/built"
mkdir -p "$built"
cp -r "$published/src" "$published/LICENSE" "$published/README.md" "$published/Cargo.toml" "$built/"
for p in "$patches"/*.patch; do
  patch --quiet --directory "$built" --strip 1 --no-backup-if-mismatch < "$p" \
    || { echo "patch $p does not apply to candle-core $VERSION" >&2; exit 1; }
done

if [[ "$mode" == "--check" ]]; then
  if diff -r --exclude PATCHED.md "$built" "$vendored"; then
    echo "vendor/candle-core is candle-core $VERSION plus vendor/patches/candle-core/*.patch"
  else
    echo "vendor/candle-core differs from what scripts/vendor_candle.sh makes (diff above)" >&2
    exit 1
  fi
else
  find "$vendored" -mindepth 1 -maxdepth 1 ! -name PATCHED.md -exec rm -rf {} +
  cp -r "$built"/. "$vendored"/
  echo "rewrote $vendored from candle-core $VERSION and $(ls "$patches"/*.patch | wc -l) patches"
fi
