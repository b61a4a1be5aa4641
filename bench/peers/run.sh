#!/usr/bin/env bash
# Peers side by side: one run, the same data sets for every library.
#
#   bench/peers/run.sh [--quick] [--out DIR]
#
# Makes a Python virtual environment (default: $TMPDIR/toolcal-peers-venv,
# or $TOOLCAL_PEERS_VENV), installs the pinned peers, builds toolcal in
# release mode, generates the data sets, runs the peers and toolcal (timed
# in-process: `toolcal fit --repeat N --json`), and prints one Markdown
# table per shape with accuracy as RMS / Cramér-Rao bound and time per fit.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(cd "$here/../.." && pwd)"
venv="${TOOLCAL_PEERS_VENV:-${TMPDIR:-/tmp}/toolcal-peers-venv}"
python="${PYTHON:-python3}"
if [ ! -x "$venv/bin/python" ]; then
    "$python" -m venv "$venv"
fi
"$venv/bin/pip" install --quiet --disable-pip-version-check -r "$here/requirements.txt"
(cd "$root" && cargo build --release --quiet --bin toolcal)
# One BLAS thread: the peers are timed per fit, like toolcal, on one core.
export OPENBLAS_NUM_THREADS=1 OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
exec "$venv/bin/python" "$here/peers.py" --toolcal "$root/target/release/toolcal" "$@"
