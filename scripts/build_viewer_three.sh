#!/usr/bin/env bash
# Rebuild src/vfa/viewer/three-vfa.min.js: three.js's core with GLTFLoader and OrbitControls, the
# names src/vfa/viewer/three-entry.js exports, as one minified script defining the global VFA_THREE.
# Needs node + npm and the npm registry; works in a temporary folder (nothing is installed into the repo).
#   scripts/build_viewer_three.sh [THREE_VERSION (default 0.187.0)] [ESBUILD_VERSION (default 0.24.2)]
set -euo pipefail
THREE_VERSION="${1:-0.187.0}"
ESBUILD_VERSION="${2:-0.24.2}"
REPO="$(cd "$(dirname "$0")/.." && pwd)"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT
cd "$WORK"
npm pack "three@${THREE_VERSION}" >/dev/null
mkdir -p node_modules && tar xzf "three-${THREE_VERSION}.tgz" && mv package node_modules/three
npm install --no-save --prefix "$WORK/tools" "esbuild@${ESBUILD_VERSION}" >/dev/null
cp "$REPO/src/vfa/viewer/three-entry.js" entry.js
"$WORK/tools/node_modules/.bin/esbuild" entry.js --bundle --minify --format=iife --global-name=VFA_THREE \
  --legal-comments=eof --outfile="$REPO/src/vfa/viewer/three-vfa.min.js"
cp node_modules/three/LICENSE "$REPO/src/vfa/viewer/THREE_LICENSE.txt"
echo "three ${THREE_VERSION} -> src/vfa/viewer/three-vfa.min.js ($(wc -c < "$REPO/src/vfa/viewer/three-vfa.min.js") bytes)"
