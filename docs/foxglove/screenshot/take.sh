#!/bin/sh
# take.sh OUT.png [SECONDS]: Foxglove Studio 1.48 in headless Chromium, connected to
# ws://127.0.0.1:8765 with docs/foxglove/wmr-cosim-layout.json, screenshot after SECONDS (30).
# Start `wmr-cosim run ... --live` meanwhile; the app retries its connection every 3 s.
# Needs node, npm, python3 and Debian's chromium (apt-get install chromium).
set -eu
out=$(realpath "$1")
seconds=${2:-30}
here=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d)
cp "$here/package.json" "$here/index.html" "$here/shot.js" "$work/"
cp "$here/../wmr-cosim-layout.json" "$work/layout.json"
cd "$work"
npm install --no-audit --no-fund --silent
# Studio 1.48 offers the protocol under its old name only; the SDK's server takes its new name,
# foxglove.sdk.v1 (the same protocol). The one change to the app: the name it offers.
bundle=node_modules/@foxglove/studio-base/assets/index.js
sed -i 's/FoxgloveClient.SUPPORTED_SUBPROTOCOL = "foxglove.websocket.v1";/FoxgloveClient.SUPPORTED_SUBPROTOCOL = "foxglove.sdk.v1";/' "$bundle"
grep -q 'SUPPORTED_SUBPROTOCOL = "foxglove.sdk.v1"' "$bundle"
python3 -m http.server 8123 --bind 127.0.0.1 >/dev/null 2>&1 &
server=$!
trap 'kill "$server"; rm -rf "$work"' EXIT
sleep 1
node shot.js "http://127.0.0.1:8123/index.html?ds=foxglove-websocket&ds.url=ws%3A%2F%2F127.0.0.1%3A8765&layoutId=wmr-cosim" \
    "$out" "$((seconds * 1000))"
