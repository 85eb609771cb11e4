#!/usr/bin/env bash
# Set up (once) and run the project on a fresh Debian/Ubuntu machine.
#   deploy/dev.sh demo [ARGS]   the main job (rollover demo, or any subcommand: deploy/dev.sh sim ...)
#   deploy/dev.sh test          the whole test suite (ruff + lint-imports + pytest)
#   deploy/dev.sh test-fast     the same without the tests marked slow (the loop while developing)
# The virtual environment lives in .venv next to this checkout; it is reused
# when pyproject.toml has not changed since it was made.
set -euo pipefail
top="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$top"
venv="$top/.venv"
py="${PYTHON:-python3}"

ensure_venv() {
    if ! "$py" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
        echo "deploy/dev.sh: needs Python 3.11 or newer as '$py' (set PYTHON=...)" >&2
        exit 2
    fi
    if [ ! -x "$venv/bin/python" ]; then
        if ! "$py" -m venv "$venv" 2>/dev/null; then
            # Debian/Ubuntu ship venv separately.
            if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
                apt-get update -qq && apt-get install -y -qq python3-venv >/dev/null
                rm -rf "$venv"; "$py" -m venv "$venv"
            else
                echo "deploy/dev.sh: '$py -m venv' failed; install python3-venv" >&2
                exit 2
            fi
        fi
    fi
    stamp="$venv/.installed-$(sha1sum pyproject.toml | cut -c1-12)"
    if [ ! -f "$stamp" ]; then
        "$venv/bin/python" -m pip install -q --upgrade pip
        "$venv/bin/python" -m pip install -q -e ".[test]"
        rm -f "$venv"/.installed-*; touch "$stamp"
    fi
}

cmd="${1:-demo}"; shift || true
ensure_venv
case "$cmd" in
    test)
        "$venv/bin/ruff" check service sim tests docs
        "$venv/bin/lint-imports" --no-cache  # the layers of pyproject.toml [tool.importlinter]
        exec "$venv/bin/python" -m pytest -q "$@"
        ;;
    test-fast)
        "$venv/bin/ruff" check service sim tests docs
        "$venv/bin/lint-imports" --no-cache
        exec "$venv/bin/python" -m pytest -q -m "not slow" "$@"
        ;;
    demo)
        exec "$venv/bin/rollover" demo "$@"
        ;;
    *)
        exec "$venv/bin/rollover" "$cmd" "$@"
        ;;
esac
