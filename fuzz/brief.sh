#!/usr/bin/env bash
# Runs every fuzz target for a bounded time (default 20 s each), starting from its saved corpus;
# new inputs go to a scratch directory, a crash is saved under fuzz/artifacts/<target>/ and fails
# the script. Usage: fuzz/brief.sh [SECONDS_PER_TARGET]
set -euo pipefail
cd "$(dirname "$0")"
seconds="${1:-20}"
command -v cargo-fuzz >/dev/null || cargo install --locked cargo-fuzz --version 0.13.2
# cargo-fuzz passes flags that need a nightly compiler; the stable one accepts them this way.
export RUSTC_BOOTSTRAP=1
# Its own target directory: fuzz builds use other compiler flags than the workspace's.
export CARGO_TARGET_DIR="${FUZZ_TARGET_DIR:-$HOME/.cache/sslcounter-rs/fuzz-target}"
cargo fuzz build -s none -a
for target in $(cargo fuzz list); do
    scratch=$(mktemp -d)
    log="$scratch/log"
    start=$(date +%s)
    dict=()
    if [ -f "dict/$target.dict" ]; then dict=(-dict="dict/$target.dict"); fi
    if ! cargo fuzz run -s none -a "$target" "$scratch" "corpus/$target" -- "${dict[@]}" \
        -max_total_time="$seconds" -max_len=8192 -timeout=10 -rss_limit_mb=2048 >"$log" 2>&1; then
        tail -n 60 "$log"
        echo "fuzz: $target failed; the input is under fuzz/artifacts/$target/" >&2
        exit 1
    fi
    echo "fuzz: $target: $(grep -o 'Done [0-9]* runs' "$log") in $(( $(date +%s) - start )) s"
    rm -rf "$scratch"
done
