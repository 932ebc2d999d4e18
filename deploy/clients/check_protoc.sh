#!/usr/bin/env bash
# Check that the repo's gRPC definitions (proto/proto/tpsp/v1/*.proto) compile with a stock
# `protoc` (e.g. Debian's `apt-get install protobuf-compiler`), not only with protox as in
# proto/build.rs. Writes a descriptor set into a temp dir; exits non-zero on any failure.
# Usage: deploy/clients/check_protoc.sh        (PROTOC=/path/to/protoc to pick another one)
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
root="$here/../../proto/proto"
protoc="${PROTOC:-protoc}"

if ! command -v "$protoc" >/dev/null 2>&1; then
  echo "check_protoc: no '$protoc' on PATH (apt-get install protobuf-compiler)" >&2
  exit 1
fi
echo "check_protoc: using $(command -v "$protoc") ($("$protoc" --version))"

tmp="$(mktemp -d)"
trap 'rm -rf "$tmp"' EXIT

cd "$root"
files=(tpsp/v1/*.proto)
"$protoc" --fatal_warnings --include_imports -I . -o "$tmp/tpsp.pb" "${files[@]}"
echo "check_protoc: OK: ${files[*]} -> $(wc -c <"$tmp/tpsp.pb") byte descriptor set"
