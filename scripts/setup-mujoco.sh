#!/usr/bin/env bash
# Installs MuJoCo 3.17.0, the C library that mujoco-rs 7.0.0 binds, for the
# `mujoco` feature of fgrl-sim. Debian's libmujoco (2.2.2) is ABI-incompatible.
#
# What it does (idempotent; a re-run only re-checks and exits quickly):
#   1. `python3 -m pip download` the PyPI wheel mujoco==3.17.0 for this platform
#      (pinned wheel tags, so the library's sha256 below stays valid), unpacks
#      it with Python's zipfile and checks the sha256 of libmujoco.so.3.17.0;
#   2. installs into third_party/mujoco/lib/ (git-ignored):
#        libmujoco.so.3.17.0            (its SONAME is this same file name)
#        libmujoco.so -> libmujoco.so.3.17.0   (what the linker looks for)
#        LICENSE, LICENSES_THIRD_PARTY.md       (from the wheel, beside the library)
#      No headers: mujoco-rs ships pre-generated bindings;
#   3. writes third_party/mujoco/cargo-config.toml, which the committed
#      .cargo/config.toml includes (optional include), with
#        [build] rustflags = ["-C", "link-arg=-Wl,-rpath,<abs>/third_party/mujoco/lib"]
#      and the same for rustdocflags (doctests), so binaries, tests and
#      doctests find the library at run time without LD_LIBRARY_PATH.
#      The path is absolute: re-run the script after moving the checkout.
#
# Linking: mujoco-rs's build script links dynamically against the directory in
# MUJOCO_DYNAMIC_LINK_DIR (must be absolute). .cargo/config.toml sets it for
# every cargo command run inside the workspace ([env], relative = true), so
# after this script `cargo test -p fgrl-sim --features mujoco` just works. The
# last line printed (stdout) is `export MUJOCO_DYNAMIC_LINK_DIR=...`, for
# builds outside the workspace: `eval "$(scripts/setup-mujoco.sh)"`.
# Note: RUSTFLAGS / RUSTDOCFLAGS in the environment replace the config's flags
# (cargo's rule); add the rpath flag to them yourself in that case.
set -euo pipefail

MUJOCO_VERSION=3.17.0
PYTHON=${PYTHON:-python3}

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)
DEST="$ROOT/third_party/mujoco"
LIB_DIR="$DEST/lib"
LIB="libmujoco.so.$MUJOCO_VERSION"
CARGO_INCLUDE="$DEST/cargo-config.toml"

# sha256 of mujoco/libmujoco.so.3.17.0 inside the cp311 wheel of each platform.
case "$(uname -s)-$(uname -m)" in
  Linux-x86_64)
    PLATFORM=manylinux_2_28_x86_64
    LIB_SHA256=23496b023ee80fb61ab71167e94bc649f9941710fde96b18bb8204fb332523ad
    ;;
  Linux-aarch64)
    PLATFORM=manylinux_2_28_aarch64
    LIB_SHA256=e2edd0204fb9229f75f332a4fcd1a32345bb9f90651dc0fddfa20ec0670db789
    ;;
  *)
    echo "setup-mujoco: unsupported platform $(uname -s)-$(uname -m) (Linux x86_64/aarch64 only)" >&2
    exit 1
    ;;
esac

log() { echo "setup-mujoco: $*" >&2; }

sha256_of() {
  if command -v sha256sum >/dev/null 2>&1; then
    sha256sum "$1" | cut -d' ' -f1
  else
    "$PYTHON" -c 'import hashlib,sys; print(hashlib.sha256(open(sys.argv[1],"rb").read()).hexdigest())' "$1"
  fi
}

installed_ok() {
  [[ -f "$LIB_DIR/$LIB" && -f "$LIB_DIR/LICENSE" ]] &&
    [[ "$(sha256_of "$LIB_DIR/$LIB")" == "$LIB_SHA256" ]]
}

if installed_ok; then
  log "MuJoCo $MUJOCO_VERSION already in $LIB_DIR (sha256 ok)"
else
  log "fetching the mujoco==$MUJOCO_VERSION wheel ($PLATFORM) from PyPI"
  TMP=$(mktemp -d)
  trap 'rm -rf "$TMP"' EXIT
  "$PYTHON" -m pip download --quiet --disable-pip-version-check --no-deps \
    --only-binary=:all: --python-version 3.11 --implementation cp --abi cp311 \
    --platform "$PLATFORM" "mujoco==$MUJOCO_VERSION" -d "$TMP/wheel" >&2
  shopt -s nullglob
  wheels=("$TMP"/wheel/mujoco-"$MUJOCO_VERSION"-*.whl)
  shopt -u nullglob
  if [[ ${#wheels[@]} -ne 1 ]]; then
    log "expected one wheel in $TMP/wheel, found ${#wheels[@]}"
    exit 1
  fi
  mkdir -p "$TMP/stage"
  "$PYTHON" - "${wheels[0]}" "$TMP/stage" "$LIB" <<'PY'
import os, shutil, sys, zipfile

wheel, stage, lib = sys.argv[1:4]
wanted = {f"mujoco/{lib}": lib}
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if "/licenses/" in name and ".dist-info/" in name and not name.endswith("/"):
            wanted[name] = os.path.basename(name)
    missing = [n for n in wanted if n not in z.namelist()]
    if missing:
        sys.exit(f"setup-mujoco: wheel lacks {missing}")
    for name, out in wanted.items():
        with z.open(name) as src, open(os.path.join(stage, out), "wb") as dst:
            shutil.copyfileobj(src, dst)
PY
  got=$(sha256_of "$TMP/stage/$LIB")
  if [[ "$got" != "$LIB_SHA256" ]]; then
    log "sha256 mismatch for $LIB: got $got, expected $LIB_SHA256; nothing installed"
    exit 1
  fi
  chmod 0755 "$TMP/stage/$LIB"
  mkdir -p "$LIB_DIR"
  for f in "$TMP"/stage/*; do
    mv -f "$f" "$LIB_DIR/"
  done
  log "installed $LIB and its licence files into $LIB_DIR"
fi

# The linker wants libmujoco.so; the SONAME (and so the run-time name) is $LIB.
if [[ "$(readlink "$LIB_DIR/libmujoco.so" 2>/dev/null || true)" != "$LIB" ]]; then
  ln -sfn "$LIB" "$LIB_DIR/libmujoco.so"
fi

# rpath for everything cargo links in this workspace (see .cargo/config.toml).
if [[ "$LIB_DIR" == *"'"* ]]; then
  log "the checkout path must not contain a single quote: $LIB_DIR"
  exit 1
fi
config="# Written by scripts/setup-mujoco.sh (included by .cargo/config.toml); re-run it after moving the checkout.
[build]
rustflags = ['-C', 'link-arg=-Wl,-rpath,$LIB_DIR']
rustdocflags = ['-C', 'link-arg=-Wl,-rpath,$LIB_DIR']"
if [[ ! -f "$CARGO_INCLUDE" || "$(cat "$CARGO_INCLUDE")" != "$config" ]]; then
  printf '%s\n' "$config" >"$CARGO_INCLUDE"
  log "wrote $CARGO_INCLUDE"
fi

log "MUJOCO_DYNAMIC_LINK_DIR=$LIB_DIR (set for cargo by .cargo/config.toml)"
echo "export MUJOCO_DYNAMIC_LINK_DIR='$LIB_DIR'"
