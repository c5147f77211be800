#!/usr/bin/env bash
# Run HERE (a machine with the package registry), once: the folder bench/gpu_check.sh needs on a bare,
# offline GPU machine that has its own CUDA torch, numpy, OpenCV, pyarrow, typer, rich, h5py and fsspec.
#   bash bench/gpu_prepare.sh [DIR=.gpu] [PYVER=3.12]       then copy the checkout with DIR inside it
# DIR/wheels: dcorr itself + kornia, kornia_rs, webdataset, braceexpand (pip download, no dependencies);
# DIR/torch/hub/checkpoints: the XFeat + LighterGlue weights (dcorr weights install's files). ≤ 64 MiB.
set -euo pipefail
DIR=${1:-.gpu}; PYVER=${2:-3.12}; PY=${PY:-.venv/bin/python}
MARK=.dcorr-gpu-prepare  # in DIR: this script made it, so a later run may replace it
case "$DIR" in ""|/|.|..|~|"$HOME") echo "refusing DIR=$DIR"; exit 2;; esac
if [ -e "$DIR" ]; then
  if [ -L "$DIR" ] || [ ! -f "$DIR/$MARK" ]; then
    echo "$DIR exists and was not made by gpu_prepare.sh (no $MARK): give a new folder"; exit 2
  fi
  rm -rf "$DIR"
fi
mkdir -p "$DIR/wheels" "$DIR/torch/hub/checkpoints"; touch "$DIR/$MARK"
BUILD=$(mktemp -d); trap 'rm -rf "$BUILD"' EXIT  # the wheel's build tree, outside the checkout
$PY -m pip download -q --no-deps --only-binary=:all: --python-version "$PYVER" --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$DIR/wheels" kornia==0.9.2 kornia_rs==0.2.0 webdataset==1.0.2 braceexpand==0.1.7
# pip wheel . builds in ./build (setuptools): build from a copy of the sources, so the checkout stays clean
cp -r pyproject.toml README.md datagen manifests model pipelines "$BUILD/"
$PY -m pip wheel -q --no-deps --no-build-isolation -w "$DIR/wheels" "$BUILD"
HUB=$($PY -c 'import torch; print(torch.hub.get_dir())')/checkpoints
[ -f "$HUB/xfeat.pt" ] || .venv/bin/dcorr weights install
cp "$HUB/xfeat.pt" "$HUB/xfeat-lighterglue.pt" "$DIR/torch/hub/checkpoints/"
du -sh "$DIR"; ls -la "$DIR/wheels"
[ "$(du -sm "$DIR" | cut -f1)" -le 64 ] || { echo "$DIR is over 64 MiB"; exit 1; }
