# Sourced after _env.sh by scripts/test and scripts/bench_export: the real clients our exported
# files are checked in (test-only, never needed to segment, so scripts/demo does not install them).
set -euo pipefail
# The Khronos glTF validator (npm) checks every exported .glb in the tests; project-local, pinned.
GLTF_VALIDATOR_VERSION="2.0.0-dev.3.10"
NODE_TOOLS="$VENV/node_tools"
if ! command -v node >/dev/null || ! command -v npm >/dev/null; then
  echo "[nearrigid] installing nodejs and npm" >&2
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends nodejs npm >&2
fi
if [ ! -f "$NODE_TOOLS/node_modules/gltf-validator/package.json" ] || \
   ! grep -q "\"version\": \"$GLTF_VALIDATOR_VERSION\"" "$NODE_TOOLS/node_modules/gltf-validator/package.json"; then
  echo "[nearrigid] installing gltf-validator $GLTF_VALIDATOR_VERSION into $NODE_TOOLS" >&2
  npm install --silent --no-audit --no-fund --prefix "$NODE_TOOLS" "gltf-validator@$GLTF_VALIDATOR_VERSION" >&2
fi
export NEARRIGID_NODE_TOOLS="$NODE_TOOLS"
# Blender (bpy) for the export tests, in its own venv: bpy pins numpy < 2. The requirement is the
# `blender` extra of pyproject.toml.
BLENDER_VENV="$VENV/blender"
bpy_req="$("$VENV/bin/python" -c 'import tomllib; print(" ".join(tomllib.load(open("'"$ROOT"'/pyproject.toml", "rb"))["project"]["optional-dependencies"]["blender"]))')"
if [ ! -x "$BLENDER_VENV/bin/python" ] || [ "$(cat "$BLENDER_VENV/.requirement" 2>/dev/null)" != "$bpy_req" ]; then
  echo "[nearrigid] setting up $BLENDER_VENV ($bpy_req)" >&2
  [ -x "$BLENDER_VENV/bin/python" ] || "$PY" -m venv "$BLENDER_VENV"
  # shellcheck disable=SC2086
  "$BLENDER_VENV/bin/python" -m pip install -q $bpy_req >&2
  echo "$bpy_req" > "$BLENDER_VENV/.requirement"
fi
export NEARRIGID_BLENDER_PYTHON="$BLENDER_VENV/bin/python"
