#!/usr/bin/env bash
# Print the path of a Python >= 3.12 interpreter: first on PATH, then in pyenv's versions.
set -euo pipefail
ok() { "$1" -c 'import sys; sys.exit(0 if sys.version_info >= (3, 12) else 1)' 2>/dev/null; }
for name in python3.12 python3.13 python3.14 python3; do
  if path=$(command -v "$name" 2>/dev/null) && ok "$path"; then echo "$path"; exit 0; fi
done
root=$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")
for dir in $(ls -d "$root"/versions/3.1[2-9]* 2>/dev/null | sort -V); do
  for path in "$dir"/bin/python3.1[2-9] "$dir"/bin/python3; do
    if [ -x "$path" ] && ok "$path"; then echo "$path"; exit 0; fi
  done
done
echo "error: no Python >= 3.12 found on PATH or in pyenv ($root/versions)" >&2
exit 1
