#!/usr/bin/env bash
# Screenshot of a local HTML page (an `fgrl report` or `fgrl render` page) in
# headless Chromium, to check that it shows what it should without a network.
#
#   scripts/screenshot.sh PAGE.html OUT.png [WIDTH HEIGHT]
#
# Needs Debian's chromium (`apt-get install chromium`). The page is opened
# from the file system; background networking is off, so a page that needed
# the network would show up broken in the picture.
set -euo pipefail
page=${1:?usage: scripts/screenshot.sh PAGE.html OUT.png [WIDTH HEIGHT]}
out=${2:?usage: scripts/screenshot.sh PAGE.html OUT.png [WIDTH HEIGHT]}
width=${3:-1400}
height=${4:-2000}
browser=$(command -v chromium || command -v chromium-browser || true)
if [ -z "$browser" ]; then
    echo "screenshot: chromium not found; install it with: apt-get install chromium" >&2
    exit 2
fi
[ -f "$page" ] || { echo "screenshot: no such page: $page" >&2; exit 2; }
profile=$(mktemp -d)
trap 'rm -rf "$profile"' EXIT
abs=$(cd "$(dirname "$page")" && pwd -P)/$(basename "$page")
out_abs=$(cd "$(dirname "$out")" && pwd -P)/$(basename "$out")
"$browser" --headless --no-sandbox --disable-gpu --disable-quic --no-first-run \
    --disable-background-networking --disable-component-update --disable-sync \
    --user-data-dir="$profile" --hide-scrollbars --virtual-time-budget=5000 \
    --window-size="$width,$height" --screenshot="$out_abs" "file://$abs" 2>/dev/null
[ -s "$out_abs" ] || { echo "screenshot: chromium wrote no picture" >&2; exit 1; }
echo "screenshot: $out_abs"
