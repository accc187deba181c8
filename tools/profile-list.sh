#!/usr/bin/env bash
# The crates that only the tunnel's Zenoh stack uses: `cargo tree -p hvacrl-tunnel` less
# `cargo tree -p hvacrl-learner` (normal and build dependencies, by name). Cargo.toml's
# `[profile.dev.package]` list leaves them unoptimised in dev and test builds (the test
# profile inherits it); release builds optimise everything.
#
#   tools/profile-list.sh           print the list as Cargo.toml holds it
#   tools/profile-list.sh --check   fail, with the difference, if Cargo.toml's list is not
#                                   the one the dependency tree gives (CI runs this)
#   tools/profile-list.sh --write   rewrite Cargo.toml's list
set -euo pipefail
cd "$(dirname "$0")/.."

names() {
    cargo tree --locked -p "$1" -e normal,build --prefix none --format '{p}' \
        | awk '{print $1}' | sort -u
}

wanted() {
    comm -23 <(names hvacrl-tunnel) <(names hvacrl-learner) \
        | grep -v '^hvacrl-' \
        | sed 's/$/ = { opt-level = 0 }/'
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
