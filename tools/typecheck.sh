#!/usr/bin/env bash
# mypy (strict) over the one import root `mapkit`, whose subpackages mapkit.train and
# mapkit.evaluate live in the folders train/ and evaluate/. mypy cannot follow the editable
# install's import hook, so this builds a tree of symlinks laid out as the package installs.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
tree=.build/typecheck
rm -rf "$tree"
mkdir -p "$tree/mapkit"
for f in mapkit/*; do
    case "$f" in *__pycache__*) continue ;; esac
    ln -s "../../../$f" "$tree/mapkit/$(basename "$f")"
done
ln -s ../../../train "$tree/mapkit/train"
ln -s ../../../evaluate "$tree/mapkit/evaluate"
ln -s ../../../maps "$tree/mapkit/maps"
cd "$tree"
exec "../../$VENV/bin/python" -m mypy --config-file ../../pyproject.toml --cache-dir ../mypy_cache -p mapkit
