# Sourced by scripts/demo, scripts/test and scripts/bench: make sure the system libraries and the
# project's virtualenv (.venv at the repository root) exist, then put the venv first on PATH.
# Idempotent and quiet when everything is already in place.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${PYTHON:-python3}"

# open3d needs libusb at import time; OffscreenRenderer needs software Vulkan; the viewer test Xvfb;
# the fault-injection test strace.
SYSTEM_PACKAGES=(libusb-1.0-0 libgomp1 libvulkan1 mesa-vulkan-drivers xvfb strace)
missing=()
for pkg in "${SYSTEM_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
if [ "${#missing[@]}" -gt 0 ]; then
  echo "[nearrigid] installing system packages: ${missing[*]}" >&2
  SUDO=""
  [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >&2
fi

stamp="$VENV/.nearrigid-installed"
want="$(sha256sum "$ROOT/pyproject.toml" | cut -d' ' -f1)"
if [ ! -x "$VENV/bin/python" ] || [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "[nearrigid] setting up $VENV" >&2
  [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install -q --upgrade pip >&2
  "$VENV/bin/python" -m pip install -q -e "$ROOT[test]" >&2
  echo "$want" > "$stamp"
fi
# Byte-compile our own sources: environments that set PYTHONDONTWRITEBYTECODE (this one does)
# would otherwise recompile them on every start, ~50 ms of a 2 s command. Up to date: ~30 ms.
"$VENV/bin/python" -m compileall -q "$ROOT/nearrigid" "$ROOT/pipeline" >/dev/null || true
export PATH="$VENV/bin:$PATH"
# This checkout's own sources first, whichever checkout the venv was installed from (a git worktree
# that shares the venv would otherwise run the other checkout's code).
export PYTHONPATH="$ROOT${PYTHONPATH:+:$PYTHONPATH}"
export PYTHONNOUSERSITE=1
