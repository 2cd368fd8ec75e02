#!/usr/bin/env bash
# Rebuilds the vendored crates, vendor/<crate>, from the published package and the
# patches in vendor/patches/<crate>/ (applied in name order), or, with --check, fails
# unless each vendored copy is exactly what that makes. The crates and their versions:
#
#   candle-core 0.11.1   the backward pass, the matmul's thread pool, pickles
#   gemm-common 0.19.0   the k-blocking of products, the same on every CPU
#
#   scripts/vendor.sh          # rewrite vendor/<crate> (its PATCHED.md is kept)
#   scripts/vendor.sh --check  # CI: compare only
#
# The published sources come through cargo itself (`cargo fetch` of a throw-away
# manifest pinning the version), so cargo checks them against the registry's checksum.
# Kept from each package: src/, LICENSE, README.md and Cargo.toml (the patched manifest).
set -euo pipefail

CRATES=("candle-core 0.11.1" "gemm-common 0.19.0")
root="$(cd "$(dirname "$0")/.." && pwd)"
mode="${1:-write}"
case "$mode" in
  write|--check) ;;
  *) echo "usage: $0 [--check]" >&2; exit 2 ;;
esac

work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cargo_home="${CARGO_HOME:-$HOME/.cargo}"

# vendor_one NAME VERSION: build NAME's patched copy in $work/NAME, then check or write it.
vendor_one() {
  local name="$1" version="$2"
  local vendored="$root/vendor/$name" patches="$root/vendor/patches/$name"
  local fetch="$work/fetch-$name" built="$work/$name"
  mkdir -p "$fetch/src" "$built"
  : > "$fetch/src/lib.rs"
  cat > "$fetch/Cargo.toml" <<TOML
[package]
name = "fetch-$name"
version = "0.0.0"
edition = "2021"
[dependencies]
$name = "=$version"
[workspace]
TOML
  cargo fetch --quiet --manifest-path "$fetch/Cargo.toml"
  local crate
  crate="$(find "$cargo_home/registry/cache" -name "$name-$version.crate" | head -n 1)"
  if [[ -z "$crate" ]]; then
    echo "$name-$version.crate not found under $cargo_home/registry/cache after cargo fetch" >&2
    exit 1
  fi
  tar -xzf "$crate" -C "$work"
  local published="$work/$name-$version"
  cp -r "$published/src" "$published/LICENSE" "$published/README.md" "$published/Cargo.toml" "$built/"
  for p in "$patches"/*.patch; do
    patch --quiet --directory "$built" --strip 1 --no-backup-if-mismatch < "$p" \
      || { echo "patch $p does not apply to $name $version" >&2; exit 1; }
  done
  if [[ "$mode" == "--check" ]]; then
    if diff -r --exclude PATCHED.md "$built" "$vendored"; then
      echo "vendor/$name is $name $version plus vendor/patches/$name/*.patch"
    else
      echo "vendor/$name differs from what scripts/vendor.sh makes (diff above)" >&2
      exit 1
    fi
  else
    mkdir -p "$vendored"
    find "$vendored" -mindepth 1 -maxdepth 1 ! -name PATCHED.md -exec rm -rf {} +
    cp -r "$built"/. "$vendored"/
    echo "rewrote $vendored from $name $version and $(ls "$patches"/*.patch | wc -l) patches"
  fi
}

for entry in "${CRATES[@]}"; do
  vendor_one $entry
done
