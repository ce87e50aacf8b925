#!/usr/bin/env bash
# The Dockerfile's build, performed without a Docker engine into a temporary root, and checks of
# the result. Run by scripts/test.sh.
#
# Steps, as the Dockerfile's stages would do them:
#   lint     hadolint (pinned in deploy/requirements.txt) must pass the Dockerfile clean;
#   ort      scripts/bootstrap.sh ort: the pinned wheel, sha256-checked against scripts/ort.pin.
#            By default the machine's cache is reused (bootstrap verified the wheel when it made
#            it); IMAGE_CHECK_FRESH=1 fetches and verifies into an empty cache, as the stage does;
#   build    cargo build --release --locked --bins, then strip. The dependency stage is only a
#            cache of this same build, so the already-built target/release binaries are reused
#            (cargo rebuilds whatever changed) instead of building twice;
#   runtime  every COPY line of the final stage is replayed into the temporary root: sources
#            from the build context, or from a stage's file tree (--from=ort: /opt, --from=build:
#            /src = this checkout); each source must exist.
# Checks: ldd finds every library of the binaries and of ONNX Runtime; the assembled dap-server
# starts from the root with the image's configuration file and ENV, no ORT_DYLIB_PATH, and maps
# the library beside its binary; the HEALTHCHECK command answers SERVING.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"
say() { echo "image-check: $*"; }
fail() { echo "image-check: FAIL: $*" >&2; exit 1; }

tmp=$(mktemp -d "${TMPDIR:-/tmp}/dap-image.XXXXXX")
server_pid=
cleanup() {
  if [ -n "$server_pid" ]; then kill "$server_pid" 2>/dev/null || true; wait "$server_pid" 2>/dev/null || true; fi
  rm -rf "$tmp"
}
trap cleanup EXIT

# --- lint
tools=$(deploy/tools.sh)
"$tools/hadolint" --failure-threshold info Dockerfile || fail "hadolint reports the Dockerfile"
say "hadolint $("$tools/hadolint" --version | awk '{print $NF}'): Dockerfile clean"

# --- stage ort
# shellcheck source=../scripts/ort.pin
. scripts/ort.pin
grep -q "libonnxruntime.so.$ORT_VERSION /opt/libonnxruntime.so.$ORT_VERSION" Dockerfile \
  || fail "Dockerfile's library name does not match ORT_VERSION=$ORT_VERSION in scripts/ort.pin"
if [ "${IMAGE_CHECK_FRESH:-0}" = 1 ]; then ort_cache="$tmp/ort-cache"; else ort_cache=${DAP_CACHE:-$HOME/.cache/dap}; fi
mkdir -p "$tmp/stage-ort/opt"
DAP_CACHE="$ort_cache" scripts/bootstrap.sh ort >/dev/null
cp "$ort_cache"/ort-"$ORT_VERSION"-"${ORT_SHA256:0:8}"/libonnxruntime.so."$ORT_VERSION" "$tmp/stage-ort/opt/"
say "ort: libonnxruntime.so.$ORT_VERSION from $ORT_WHEEL (sha256 ${ORT_SHA256:0:12}…)"

# --- stage build
cargo build --release --locked --bins --quiet
mkdir -p "$tmp/stage-build/src/target/release"
for b in dap-server dap-cli; do
  strip -o "$tmp/stage-build/src/target/release/$b" "target/release/$b"
done
say "build: dap-server, dap-cli (release, stripped)"

# --- stage runtime: replay the final stage's COPY lines
root="$tmp/root"
mkdir -p "$root"
final=$(grep -n '^FROM ' Dockerfile | tail -1 | cut -d: -f1)
copies=$(tail -n +"$final" Dockerfile | grep '^COPY ' || true)
[ -n "$copies" ] || fail "no COPY lines in the final stage"
while read -r _ args; do
  from=
  read -ra words <<<"$args"
  srcs=()
  for w in "${words[@]}"; do
    case "$w" in
      --from=*) from=${w#--from=} ;;
      --*) ;;
      *) srcs+=("$w") ;;
    esac
  done
  dest=${srcs[-1]}; unset 'srcs[-1]'
  for s in "${srcs[@]}"; do
    case "$from" in
      "") src="$here/$s" ;;
      build) src="$tmp/stage-build$s" ;;
      ort) src="$tmp/stage-ort$s" ;;
      *) fail "COPY --from=$from: unknown stage" ;;
    esac
    [ -e "$src" ] || fail "COPY source ${from:+$from:}$s does not exist"
    if [ "${dest: -1}" = / ]; then
      mkdir -p "$root$dest"; cp -a "$src" "$root$dest"
    elif [ -d "$src" ]; then
      mkdir -p "$root$dest"; cp -a "$src/." "$root$dest"
    else
      mkdir -p "$(dirname "$root$dest")"; cp -a "$src" "$root$dest"
    fi
  done
done <<<"$copies"
for f in usr/local/bin/dap-server usr/local/bin/dap-cli "usr/local/bin/libonnxruntime.so.$ORT_VERSION" \
         srv/dap/models/dap-small/manifest.json etc/dap/dap.toml; do
  [ -e "$root/$f" ] || fail "/$f missing from the runtime tree"
done
say "runtime tree: $(cd "$root" && find . -type f | wc -l) files, $(du -sh "$root" | cut -f1)"

# --- ldd: nothing missing
for f in usr/local/bin/dap-server usr/local/bin/dap-cli "usr/local/bin/libonnxruntime.so.$ORT_VERSION"; do
  out=$(ldd "$root/$f") || fail "ldd /$f failed"
  if grep -q 'not found' <<<"$out"; then echo "$out" >&2; fail "/$f: missing libraries"; fi
done
say "ldd: no missing libraries"

# --- start the assembled server with the image's ENV and configuration file
free_port() { python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'; }
port=$(free_port); mport=$(free_port)
envs=$(grep '^ENV ' Dockerfile | sed 's/^ENV //')
# The configuration file's paths are image paths: the root prefixes them; the listen addresses
# move to free loopback ports (the environment overrides the file, as documented).
sed "s#\"/srv/dap#\"$root/srv/dap#" "$root/etc/dap/dap.toml" > "$tmp/dap.toml"
(
  cd "$root/srv/dap"
  # shellcheck disable=SC2086
  exec env -u ORT_DYLIB_PATH $envs DAP_CONFIG="$tmp/dap.toml" \
    DAP_ADDR="127.0.0.1:$port" DAP_METRICS_ADDR="127.0.0.1:$mport" \
    "$root/usr/local/bin/dap-server"
) >"$tmp/server.log" 2>&1 &
server_pid=$!

health=$(sed -n '/^HEALTHCHECK/,/CMD/p' Dockerfile | grep -o 'CMD \[.*\]' | sed 's/^CMD //')
[ -n "$health" ] || fail "no HEALTHCHECK CMD in the Dockerfile"
mapfile -t hc < <(python3 -c 'import json,sys; [print(a) for a in json.loads(sys.argv[1])]' "$health")
hc[0]="$root${hc[0]}"
for i in "${!hc[@]}"; do hc[i]=${hc[i]/127.0.0.1:50051/127.0.0.1:$port}; done
ok=
for _ in $(seq 1 100); do
  kill -0 "$server_pid" 2>/dev/null || { cat "$tmp/server.log" >&2; fail "dap-server exited"; }
  if out=$(env -u ORT_DYLIB_PATH "${hc[@]}" 2>/dev/null) && [ "$out" = SERVING ]; then ok=1; break; fi
  sleep 0.2
done
[ -n "$ok" ] || { cat "$tmp/server.log" >&2; fail "HEALTHCHECK never answered SERVING"; }
say "HEALTHCHECK: $out"
lib=$(grep -o '/[^ ]*libonnxruntime[^ ]*' "/proc/$server_pid/maps" | sort -u | head -1)
[ "$lib" = "$root/usr/local/bin/libonnxruntime.so.$ORT_VERSION" ] \
  || fail "dap-server loaded ONNX Runtime from ${lib:-nowhere}, not beside its binary"
say "ONNX Runtime loaded beside the binary: /usr/local/bin/libonnxruntime.so.$ORT_VERSION"
say "OK"
