#!/usr/bin/env bash
# Install mf360 and everything it needs into the current Python environment.
#   bash tools/install.sh                 # the toolkit, at the tested versions (tools/constraints.txt)
#   bash tools/install.sh --dev           # plus pytest, ruff, pandas, duckdb, datasets, polars for the tests
#   bash tools/install.sh --dev --latest  # resolve every dependency afresh instead (untested versions)
set -euo pipefail
cd "$(dirname "$0")/.."

extra="" constraints=(-c tools/constraints.txt)
for arg in "$@"; do
  case "$arg" in
    --dev) extra="[dev]" ;;
    --latest) constraints=() ;;
    *) echo "usage: bash tools/install.sh [--dev] [--latest]" >&2; exit 2 ;;
  esac
done

# open3d's native library links against libusb; as root on Debian/Ubuntu we install it.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    apt-get update -qq && apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "note: install the system package libusb-1.0-0 (needed by open3d), e.g. sudo apt-get install libusb-1.0-0" >&2
  fi
fi

# torch first and pinned: a looser requirement resolved later can pull a multi-GB CUDA build.
python -m pip install -q --disable-pip-version-check torch==2.13.0
# editable_mode=compat puts the clone on sys.path (a .pth file) instead of an import hook, so
# `python -m mf360` also works from the folder that holds the clone: with the hook, Python would
# import that clone folder itself as a namespace package and fail ("cannot import name __version__").
# The constraints pin what was tested together: a fresh resolve once brought pyarrow 27, whose new
# defaults broke the tests, on a user's machine and not in CI.
python -m pip install -q --disable-pip-version-check "${constraints[@]}" -e ".${extra}" \
  --config-settings editable_mode=compat
