#!/usr/bin/env bash
# Fuzz smoke run: every target for a few seconds over its committed corpus and the
# committed regressions (inputs that once crashed). Needs `cargo +nightly` and cargo-fuzz;
# skips with a visible message without them. Usage: fuzz/smoke.sh [SECONDS_PER_TARGET]
set -euo pipefail
cd "$(dirname "$0")"
secs="${1:-5}"
if ! cargo +nightly --version >/dev/null 2>&1; then
  echo "fuzz smoke: SKIPPED (no nightly toolchain: rustup toolchain install nightly)"
  exit 0
fi
if ! cargo +nightly fuzz --version >/dev/null 2>&1; then
  echo "fuzz smoke: SKIPPED (cargo-fuzz missing: cargo install cargo-fuzz)"
  exit 0
fi
targets=$(cargo +nightly fuzz list)
cargo +nightly fuzz build -s none >/dev/null
for t in $targets; do
  scratch="$(mktemp -d)"
  dirs=("$scratch" "corpus/$t")
  [ -d "regressions/$t" ] && dirs+=("regressions/$t")
  # New inputs go to the scratch folder, so the committed corpus is left as it is.
  out=$(cargo +nightly fuzz run -s none "$t" "${dirs[@]}" -- -max_total_time="$secs" \
        -rss_limit_mb=2048 -timeout=10 -print_final_stats=1 2>&1) || { echo "$out" | tail -40; echo "fuzz smoke: $t FAILED"; exit 1; }
  runs=$(echo "$out" | sed -n 's/^stat::number_of_executed_units: *//p')
  echo "fuzz smoke: $t ok ($runs executions in ${secs} s)"
  rm -rf "$scratch"
done
