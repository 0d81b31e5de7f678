#!/usr/bin/env bash
# Runs every fuzz target for SECONDS (default 30) each, coverage-guided (cargo-fuzz with
# libFuzzer and AddressSanitizer), on the stable toolchain (RUSTC_BOOTSTRAP lets cargo-fuzz
# pass its -Z flags). Seeds: the bundled scene and ../shared/scenes (when present) for the
# glTF loader, the regression inputs for every target. Fails, naming the input, on the first
# crash, hang (10 s per input) or leak; such an input belongs in fuzz/regressions/TARGET/
# once fixed, where `cargo test --workspace` replays it.
set -euo pipefail
cd "$(dirname "$0")"
seconds=${1:-30}
export RUSTC_BOOTSTRAP=1
command -v cargo-fuzz >/dev/null || cargo install cargo-fuzz --locked --version 0.13.2
targets=(gltf_load coordinator_messages worker_messages)
cargo fuzz build -O
for t in "${targets[@]}"; do
    mkdir -p "corpus/$t"
    cp -n regressions/"$t"/* seeds/"$t"/* "corpus/$t/" 2>/dev/null || true
done
cp -n ../scenes/*.gltf corpus/gltf_load/ 2>/dev/null || true
if [ -d ../../shared/scenes ]; then
    find ../../shared/scenes -type f \( -name '*.glb' -o -name '*.gltf' \) -size -1024k \
        -exec sh -c 'f=${1#../../shared/scenes/}; cp -n "$1" "corpus/gltf_load/$(echo "$f" | tr "/ " "__")"' _ {} \;
fi
for t in "${targets[@]}"; do
    echo "== fuzz $t for ${seconds}s ($(ls "corpus/$t" | wc -l) seeds)"
    log="artifacts/$t.log"
    mkdir -p artifacts
    status=0
    cargo fuzz run -O "$t" "corpus/$t" -- -max_total_time="$seconds" -timeout=10 \
        -rss_limit_mb=4096 -print_final_stats=1 >"$log" 2>&1 || status=$?
    grep -E "^stat::(number_of_executed_units|peak_rss_mb)|^#[0-9]+ *DONE|ERROR|SUMMARY|Test unit written|panicked" "$log" | tail -12 || true
    if [ "$status" -ne 0 ]; then
        tail -40 "$log"
        echo "fuzz $t failed: the input is in fuzz/artifacts/$t"
        exit 1
    fi
done
