#!/usr/bin/env bash
# The accessibility tests inject axe-core (from the npm registry) into real pages. It is
# installed once into a cache folder the tests read (SEAGRASS_AXE_DIR, default
# ~/.cache/seagrass-axe); without npm the tests skip loudly (and fail under CI=true).
set -u
AXE_VERSION="${SEAGRASS_AXE_VERSION:-4.10.3}"
DIR="${SEAGRASS_AXE_DIR:-$HOME/.cache/seagrass-axe}"
if [ -f "$DIR/node_modules/axe-core/axe.min.js" ]; then exit 0; fi
if ! command -v npm >/dev/null 2>&1; then
  echo "ensure_axe: npm is missing; the accessibility tests will skip (install nodejs/npm)"
  exit 0
fi
mkdir -p "$DIR"
echo "ensure_axe: installing axe-core@$AXE_VERSION into $DIR"
npm install --silent --no-audit --no-fund --prefix "$DIR" "axe-core@$AXE_VERSION" >/tmp/ensure_axe.log 2>&1 \
  || { echo "ensure_axe: npm install failed, see /tmp/ensure_axe.log"; tail -5 /tmp/ensure_axe.log; }
exit 0
