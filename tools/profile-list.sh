#!/usr/bin/env bash
# The dependencies that dev and test builds leave unoptimised (Cargo.toml's
# `[profile.dev.package]` list; the test profile inherits it; release builds optimise
# everything). `[profile.dev.package."*"] opt-level = 3` optimises every other dependency,
# and it outranks cargo's own `build-override`, so without the list these would be built at
# opt-level 3 too:
#
# - build-time crates: proc macros, build scripts and what only they use (`cargo tree
#   --workspace` with and without proc-macro and build edges); they generate the same code
#   at any opt-level, and at 3 they were the largest part of a clean test build's first
#   minutes (syn, bindgen, serde_derive, darling, thiserror-impl, zerocopy-derive, ...);
# - the tunnel's Zenoh stack: `cargo tree -p hvacrl-tunnel` less the numeric crates'
#   (`cargo tree -p hvacrl-learner -p hvacrl-llm`); tests move little data through it;
# - the Python package's own stack (pyo3, numpy, ndarray): `cargo tree -p hvacrl-python`
#   less the numeric crates'; its tests step a few days through it.
#
#   tools/profile-list.sh           print the list as Cargo.toml holds it
#   tools/profile-list.sh --check   fail, with the difference, if Cargo.toml's list is not
#                                   the one the dependency tree gives (CI runs this)
#   tools/profile-list.sh --write   rewrite Cargo.toml's list
set -euo pipefail
cd "$(dirname "$0")/.."

# Package names of `cargo tree ARGS...`.
names() {
    cargo tree --locked "$@" --prefix none --format '{p}' | awk '{print $1}' | sort -u
}

# The crates the numeric code links (the learner's, and the language model's candle).
numeric() {
    names -p hvacrl-learner -p hvacrl-llm -e normal,build
}

wanted() {
    {
        comm -23 <(names --workspace -e normal,build,dev) \
            <(names --workspace -e normal,dev,no-proc-macro)
        comm -23 <(names -p hvacrl-tunnel -e normal,build) <(numeric)
        comm -23 <(names -p hvacrl-python -e normal,build) <(numeric)
    } | grep -v '^hvacrl-' | sort -u | sed 's/$/ = { opt-level = 0 }/'
}

# Cargo.toml's list: the lines of the `[profile.dev.package]` table.
current() {
    awk '/^\[profile\.dev\.package\]$/ {on = 1; next} on && (/^$/ || /^\[/) {exit} on {print}' Cargo.toml
}

case "${1:-}" in
    "") wanted ;;
    --check)
        if ! diff <(current) <(wanted) >/tmp/profile-list.diff; then
            echo "Cargo.toml's [profile.dev.package] list is not current (< Cargo.toml, > the tree):" >&2
            cat /tmp/profile-list.diff >&2
            echo "run tools/profile-list.sh --write" >&2
            exit 1
        fi
        echo "profile list: $(current | wc -l) crates, current"
        ;;
    --write)
        list="$(wanted)"
        awk -v list="$list" '
            /^\[profile\.dev\.package\]$/ {print; print list; skip = 1; next}
            skip && (/^$/ || /^\[/) {skip = 0}
            !skip {print}
        ' Cargo.toml >Cargo.toml.new
        mv Cargo.toml.new Cargo.toml
        ;;
    *) echo "usage: $0 [--check | --write]" >&2; exit 2 ;;
esac
