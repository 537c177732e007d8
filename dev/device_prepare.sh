#!/usr/bin/env bash
# On a machine with network, once per checkout and again after each commit: stage what a GPU host without network
# needs under .device/ (git-ignored): .device/a and .device/b, the GPU stack's packages and its install.sh, from a
# site-specific staging script (STAGE, default ../shared/device/stage.sh: not part of this repository; it must
# leave .device/a/ and .device/b/install.sh), and .device/c: the pytest + xdist wheels, the commit (the copy on
# the host may have no git history) and the host's Warp kernel cache for sm_90 (dev/warp_cache.py).
# Then copy the tree with .device/ (and outputs/cache/beds, to skip building beds) to the GPU host, unpack
# .device/a/* into /root/stage/ there, and run: bash dev/device_call.sh <plan>
set -euo pipefail
cd "$(git rev-parse --show-toplevel)"
[ -f .device/a/warp-gpu.tar.xz.part-a ] && [ -f .device/b/install.sh ] || bash "${STAGE:-../shared/device/stage.sh}"
mkdir -p .device/c/wheels
ls .device/c/wheels/pytest-*.whl > /dev/null 2>&1 || \
  pip download -q --no-deps -d .device/c/wheels pytest iniconfig pluggy packaging pytest-xdist execnet
git rev-parse --short HEAD > .device/c/commit.txt
# the GPU machine's Warp kernel cache, built here (dev/warp_cache.py, ~6 min) when the sources of its modules
# changed (rockrl/sim, rockrl/calibrate.py: dev/warp_cache.py MODULES); KCACHE=0 skips it (the GPU machine then
# compiles, ~2-4 min)
src=$(cat rockrl/sim/*.py rockrl/calibrate.py | sha1sum | cut -c1-12)
# kcache_of TREE HASH: the path of the cache of the tree at TREE, whose sources hash to HASH. Every cache built is kept
# by source hash in .device/kcache_by_src, so a tree that becomes a base (or comes back) is not compiled again.
kcache_of() {
  local cached=.device/kcache_by_src/$2.tar.xz
  if [ ! -f "$cached" ]; then
    [ -x .device/py312/bin/python ] || { python3.12 -m venv .device/py312 && \
      .device/py312/bin/pip install -q warp-lang==1.19.0 numpy omegaconf trimesh; }
    mkdir -p .device/kcache_by_src && PYTHONPATH=$1 .device/py312/bin/python dev/warp_cache.py "$cached" >&2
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
