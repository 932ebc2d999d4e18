#!/usr/bin/env bash
# Build the one TPSP image, tpsp:local, from the local release binaries only (no base image is
# pulled: the image is FROM scratch). It stages a build context with
#   usr/local/bin/{coordinator,learner,actor,perturber}   the release binaries
#   lib/..., lib64/ld-linux-x86-64.so.2                    the shared libraries `ldd` names + the loader
#   etc/{passwd,group,nsswitch.conf}, tmp/                 the few files glibc and iceoryx2 expect
# and runs `docker build -t tpsp:local`.
#
# Usage (from anywhere):
#   cargo build --release --bins        # first, once
#   deploy/build-images.sh [--tag NAME] [--bin-dir DIR] [--no-strip] [--no-check]
#
# The copies in the context are stripped of debug info (the release profile keeps it: ~90 MB
# per binary → ~14 MB; symbols stay, so backtraces still name functions) unless --no-strip.
# Environment: DOCKER (default: docker).
set -euo pipefail

here="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
repo="$(cd "$here/.." && pwd)"
tag="tpsp:local"
bin_dir="$repo/target/release"
check=1
strip_debug=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --tag) tag="$2"; shift 2 ;;
        --bin-dir) bin_dir="$2"; shift 2 ;;
        --no-check) check=0; shift ;;
        --no-strip) strip_debug=0; shift ;;
        -h|--help) sed -n '2,17p' "${BASH_SOURCE[0]}"; exit 0 ;;
        *) echo "build-images.sh: unknown argument $1" >&2; exit 2 ;;
    esac
done
docker="${DOCKER:-docker}"
roles=(coordinator learner actor perturber)

for b in "${roles[@]}"; do
    if [[ ! -x "$bin_dir/$b" ]]; then
        echo "build-images.sh: $bin_dir/$b is missing; run: cargo build --release --bins" >&2
        exit 1
    fi
done

ctx="$repo/target/docker-context"
rm -rf "$ctx"
mkdir -p "$ctx/rootfs/usr/local/bin" "$ctx/rootfs/etc" "$ctx/rootfs/tmp" "$ctx/rootfs/runs" "$ctx/rootfs/configs"
chmod 1777 "$ctx/rootfs/tmp"

# Binaries, and every library they link (ldd prints "name => /path (addr)" and the loader as
# "/lib64/ld-linux-x86-64.so.2 (addr)"). Copied to the same path, symlinks dereferenced.
declare -A libs=()
for b in "${roles[@]}"; do
    install -m 0755 "$bin_dir/$b" "$ctx/rootfs/usr/local/bin/$b"
    if [[ $strip_debug -eq 1 ]] && command -v strip >/dev/null; then
        strip --strip-debug "$ctx/rootfs/usr/local/bin/$b"
    fi
    if ! ldd_out="$(ldd "$bin_dir/$b" 2>&1)"; then
        if grep -q 'not a dynamic executable' <<<"$ldd_out"; then continue; fi
        echo "build-images.sh: ldd $b failed: $ldd_out" >&2; exit 1
    fi
    if grep -q 'not found' <<<"$ldd_out"; then
        echo "build-images.sh: $b needs a library that is not on this machine:" >&2
        grep 'not found' <<<"$ldd_out" >&2; exit 1
    fi
    while read -r lib; do libs["$lib"]=1; done < <(awk '/=> \// {print $3} /^[[:space:]]*\// {print $1}' <<<"$ldd_out")
done
for lib in "${!libs[@]}"; do
    mkdir -p "$ctx/rootfs$(dirname "$lib")"
    # At the path the binary asks for (the loader: its PT_INTERP path, /lib64/...), as a file.
    cp -L "$lib" "$ctx/rootfs$lib"
done

# glibc's getpwuid/getaddrinfo read these (NSS files and dns are built into glibc >= 2.34);
# Docker/Kubernetes bind-mount /etc/hosts, /etc/resolv.conf and /etc/hostname at run time.
cat >"$ctx/rootfs/etc/passwd" <<'EOF'
root:x:0:0:root:/root:/nonexistent
nobody:x:65534:65534:nobody:/nonexistent:/nonexistent
EOF
cat >"$ctx/rootfs/etc/group" <<'EOF'
root:x:0:
nogroup:x:65534:
EOF
cat >"$ctx/rootfs/etc/nsswitch.conf" <<'EOF'
passwd: files
group:  files
hosts:  files dns
EOF
mkdir -p "$ctx/rootfs/root"

cp "$here/docker/Dockerfile" "$ctx/Dockerfile"
echo "build-images.sh: context $ctx ($(du -sh "$ctx" | cut -f1)); libraries: ${!libs[*]}"
"$docker" build -t "$tag" "$ctx"

if [[ $check -eq 1 ]]; then
    for b in "${roles[@]}"; do
        if [[ $b == actor ]]; then args=(run --help); else args=(--help); fi
        if ! "$docker" run --rm "$tag" "$b" "${args[@]}" >/dev/null; then
            echo "build-images.sh: '$b ${args[*]}' does not run inside $tag" >&2
            exit 1
        fi
    done
    echo "build-images.sh: $tag built; coordinator, learner, actor and perturber run inside it"
fi
