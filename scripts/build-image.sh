#!/usr/bin/env bash
# Builds the container image `pedreg:latest` from `Containerfile` with podman, from scratch (no
# registry is needed: the root filesystem is assembled here from this machine's release build and
# the libraries it links), prints its size, and runs scripts/image-smoke.sh against it.
#   scripts/build-image.sh [--no-smoke]
# Needs root for apt-get when podman or runc is missing (Debian packages).
set -euo pipefail
cd "$(dirname "$0")/.."
smoke=1
[ "${1:-}" = "--no-smoke" ] && smoke=0

need=()
command -v podman >/dev/null || need+=(podman)
command -v runc >/dev/null || need+=(runc)
if [ ${#need[@]} -gt 0 ]; then
  echo "build-image: installing ${need[*]} (Debian packages)"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${need[@]}" >/dev/null
fi

bash scripts/setup.sh
bins=(learner actor deploy replay sim)
cargo build --release -p pedreg-learner -p pedreg-actor -p pedreg-deploy -p pedreg-replay \
  -p pedreg-sim-cli

ctx=target/image
root=$ctx/rootfs
rm -rf "$ctx" && mkdir -p "$root/usr/local/bin" "$root/tmp" "$root/etc" "$root/var/lib/pedreg"
chmod 1777 "$root/tmp"
for b in "${bins[@]}"; do cp "target/release/$b" "$root/usr/local/bin/"; done
# Every shared library the binaries load, at the path the loader finds it (libtorch's through the
# rpath that qnet/torch-link emitted, so it keeps its absolute path in the image).
libs=$(for b in "${bins[@]}"; do ldd "target/release/$b"; done |
  awk '/=> \// {print $3} /^[ \t]*\/.*ld-linux/ {print $1}' | sort -u)
for l in $libs; do cp -L --parents "$l" "$root/"; done
# libtorch keeps the path setup.sh gave it (under /root/.cache/pedreg here): the image's user must
# be able to traverse it, whatever the modes of those folders on this machine.
find "$root" -type d -exec chmod a+rx {} +
# Text in the PNG plots: fontconfig's configuration and one font family.
cp -r --parents /etc/fonts "$root/"
mkdir -p "$root/usr/share/fonts/truetype"
cp -r /usr/share/fonts/truetype/dejavu "$root/usr/share/fonts/truetype/"
printf 'root:x:0:0::/root:/sbin/nologin\npedreg:x:1000:1000::/var/lib/pedreg:/sbin/nologin\n' > "$root/etc/passwd"
printf 'root:x:0:\npedreg:x:1000:\n' > "$root/etc/group"
chown -R 1000:1000 "$root/var/lib/pedreg"
cp Containerfile "$ctx/"

podman build -q -t pedreg:latest -f "$ctx/Containerfile" "$ctx"
size=$(podman image inspect pedreg:latest --format '{{.Size}}')
echo "build-image: pedreg:latest is $((size / 1024 / 1024)) MiB ($(echo "$libs" | wc -l) shared libraries)"
[ "$smoke" = 1 ] && bash scripts/image-smoke.sh
exit 0
