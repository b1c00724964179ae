#!/usr/bin/env bash
# Prepare what a bare GPU host needs beside its image (jax, flax, optax, chex,
# orbax are there; mujoco, mujoco-mjx, trimesh, flashbax (replay_bench.py's comparison) and the
# Fetch assets are not). Run in the repo root of a checkout; the folders are git-ignored
# (.git/info/exclude); copy them to the GPU host with the checkout's files
# (benchmarks/README.md, "Running the GPU measurements on a remote GPU host").
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qx '/.whl/' .git/info/exclude || echo '/.whl/' >> .git/info/exclude
grep -qx '/.devpkgs/' .git/info/exclude || echo '/.devpkgs/' >> .git/info/exclude
grep -qx '/.devcache/' .git/info/exclude || echo '/.devcache/' >> .git/info/exclude
grep -qx '/.devruns/' .git/info/exclude || echo '/.devruns/' >> .git/info/exclude
mkdir -p .devcache
# The GPU grids' finished cells so far (results/gpu_session, results/fig1_500k, committed): copied as
# .devruns, the grid on the GPU host skips them instead of training them again (same spec, same
# config hashes).
rm -rf .devruns && mkdir -p .devruns
for d in results/gpu_session results/fig1_500k; do
  if [ -d "$d" ]; then cp -r "$d" .devruns/; fi
done
python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux2014_x86_64 --platform manylinux1_x86_64 -d .whl \
  mujoco==3.11.0 mujoco-mjx==3.11.0 trimesh==5.2.4 flashbax==0.1.3
# Only the Fetch part of gymnasium-robotics' assets, as a namespace package the loader can find.
src=$(python3 -c "import importlib.util,os;print(os.path.join(list(importlib.util.find_spec('gymnasium_robotics').submodule_search_locations)[0],'envs','assets'))")
dst=.devpkgs/gymnasium_robotics/envs/assets
rm -rf .devpkgs && mkdir -p "$dst/stls"
cp -r "$src/fetch" "$src/textures" "$dst/" && cp -r "$src/stls/fetch" "$dst/stls/"
du -sh .whl .devpkgs .devruns
