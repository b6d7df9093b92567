#!/bin/sh
# Print the path of a working Python X.Y interpreter: `python X.Y` on PATH first, then pyenv's
# installs (`pyenv root`, or ~/.pyenv without pyenv on PATH). Exit 1 with instructions when there is none.
# Usage: tools/find_python.sh 3.13        (the Makefile uses it for the Blender 5.2 environment)
want="${1:?usage: find_python.sh X.Y}"

works() {  # $1 runs and is Python $want
    [ -x "$1" ] || command -v "$1" >/dev/null 2>&1 || return 1
    "$1" -c "import sys; sys.exit(0 if '%d.%d' % sys.version_info[:2] == '$want' else 1)" >/dev/null 2>&1
}

if works "python$want"; then command -v "python$want"; exit 0; fi

roots=""
if command -v pyenv >/dev/null 2>&1; then roots="$(pyenv root 2>/dev/null)"; fi
roots="$roots ${PYENV_ROOT:-} $HOME/.pyenv"
for root in $roots; do
    # Newest patch release first (3.13.10 before 3.13.9).
    for dir in $(ls -d "$root/versions/$want".* "$root/versions/$want" 2>/dev/null | sort -t. -k3,3nr); do
        if works "$dir/bin/python$want"; then echo "$dir/bin/python$want"; exit 0; fi
    done
done

cat >&2 <<MSG
error: no Python $want found (looked for python$want on PATH and in pyenv's versions).
The Blender 5.1/5.2 test environment needs Python $want, the Python those Blender versions embed. Either
  - install it with pyenv:        pyenv install $want      (then run make again), or
  - install it from your system:  e.g. apt install python$want python$want-venv, or python.org, or
  - point make at one:            make test PYTHON313=/path/to/python$want
MSG
exit 1
