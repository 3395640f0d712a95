#!/usr/bin/env bash
# Redraw the example figures docs/deep.md shows from the committed learning study, with the report's
# current drawing code: docs/figure4_example.png and docs/learning_curve.png.
#   bash scripts/docs_images.sh    (from the repository root, in the project's environment)
set -euo pipefail
cd "$(dirname "$0")/.."
out=$(mktemp -d)
ramu report docs/results/learning --out "$out" > /dev/null
cp "$out/figure4_ramu_vs_safe.png" docs/figure4_example.png
cp "$out/learning_curves.png" docs/learning_curve.png
rm -rf "$out"
echo "redrawn: docs/figure4_example.png docs/learning_curve.png"
