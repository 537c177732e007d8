#!/usr/bin/env bash
# Here (the CPU machine), once per checkout and again after each commit: stage the GPU machine's packages
# (../shared/device/stage.sh -> .device/a, .device/b) unless present, and .device/c: the pytest + xdist wheels
# (the GPU machine has no pytest), the commit the GPU copy reports (it has no usable git history) and the GPU
# machine's Warp kernel cache (scripts/warp_cache.py). All git-ignored.
# Then, on the GPU machine (../shared/device/README.md), two calls back to back:
#   A: carry [".device/a"]                                   mkdir -p /root/stage && cp .device/a/* /root/stage/
#   B: carry [".device/b", ".device/c", "outputs/cache/beds"] bash scripts/device_call.sh <plan>
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
[ -f .device/a/warp-gpu.tar.xz.part-a ] && [ -f .device/b/install.sh ] || bash ../shared/device/stage.sh
mkdir -p .device/c/wheels
ls .device/c/wheels/pytest-*.whl > /dev/null 2>&1 || \
  pip download -q --no-deps -d .device/c/wheels pytest iniconfig pluggy packaging pytest-xdist execnet
git rev-parse --short HEAD > .device/c/commit.txt
# the GPU machine's Warp kernel cache, built here (scripts/warp_cache.py, ~6 min) when the sources of its modules
# changed (rockrl/sim, rockrl/calibrate.py: scripts/warp_cache.py MODULES); KCACHE=0 skips it (the GPU machine then
# compiles, ~2-4 min of device time)
src=$(cat rockrl/sim/*.py rockrl/calibrate.py | sha1sum | cut -c1-12)
# kcache_of TREE HASH: the path of the cache of the tree at TREE, whose sources hash to HASH. Every cache built is kept
# by source hash in .device/kcache_by_src, so a tree that becomes a base (or comes back) is not compiled again.
kcache_of() {
  local cached=.device/kcache_by_src/$2.tar.xz
  if [ ! -f "$cached" ]; then
    [ -x .device/py312/bin/python ] || { python3.12 -m venv .device/py312 && \
      .device/py312/bin/pip install -q warp-lang==1.19.0 numpy omegaconf trimesh; }
    mkdir -p .device/kcache_by_src && PYTHONPATH=$1 .device/py312/bin/python scripts/warp_cache.py "$cached" >&2
  fi
  echo "$cached"
}
if [ "${KCACHE:-1}" = 1 ] && [ "$(cat .device/c/kcache.src 2>/dev/null)" != "$src" ]; then
  cp "$(kcache_of "$PWD" "$src")" .device/c/kcache.tar.xz && echo "$src" > .device/c/kcache.src
fi
# BASE="<commit> ...": also stage each commit's tree (.device/c/bases/<commit>/tree.tar.gz) and its kernel cache
# (kcache.tar.xz there, unless its kernels are this tree's), for device_call.sh's compare plan (the base rows and this
# tree's in one call); without BASE any staged base is removed
rm -rf .device/c/bases .device/c/base.tar.gz .device/c/base_commit.txt .device/c/kcache_base.tar.xz .device/c/kcache_base.src
for b in ${BASE:-}; do
  c=$(git rev-parse --short "$b") && dir=.device/c/bases/$c && mkdir -p "$dir"
  git archive "$c" rockrl conf assets scripts pyproject.toml | gzip > "$dir/tree.tar.gz"
  tmp=$(mktemp -d) && tar xzf "$dir/tree.tar.gz" -C "$tmp"
  base_src=$(cd "$tmp" && cat rockrl/sim/*.py rockrl/calibrate.py | sha1sum | cut -c1-12)
  [ "$base_src" = "$src" ] || cp "$(kcache_of "$tmp" "$base_src")" "$dir/kcache.tar.xz"
  rm -rf "$tmp"
done
[ -z "$(git status --porcelain --untracked-files=no)" ] || echo "note: uncommitted changes; the GPU copy will say $(cat .device/c/commit.txt)"
echo "ready: .device/{a,b,c} ($(du -sh .device | cut -f1)), commit $(cat .device/c/commit.txt)"
