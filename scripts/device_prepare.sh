#!/usr/bin/env bash
# Here (the CPU machine), once per checkout and again after each commit: stage the GPU machine's packages
# (../shared/device/stage.sh -> .device/a, .device/b) unless present, and .device/c: the pytest + xdist wheels
# (the GPU machine has no pytest) and the commit the GPU copy reports (it has no usable git history). All git-ignored.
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
[ -z "$(git status --porcelain --untracked-files=no)" ] || echo "note: uncommitted changes; the GPU copy will say $(cat .device/c/commit.txt)"
echo "ready: .device/{a,b,c} ($(du -sh .device | cut -f1)), commit $(cat .device/c/commit.txt)"
