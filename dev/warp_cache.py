"""Build the GPU machine's Warp kernel cache here, where no GPU is needed: rockrl's Warp modules compiled by the
GPU machine's Warp (1.19.0, not this machine's) for sm_90 (H100 and H200), both as PTX and as CUBIN, since the
runtime picks one by its driver version. The result is a tarball that device_call.sh unpacks into WARP_CACHE_PATH.
Warp keys a module by a hash of its kernels' source and options, not by the file's path, so the GPU machine
finds these entries and skips NVRTC. That compile takes ~4 min on this machine's CPU, and a fresh GPU machine
would spend it on the GPU host.

    .device/py312/bin/python dev/warp_cache.py OUT.tar.xz    # run by dev/device_prepare.sh

The venv holds Python 3.12 (the GPU machine's), warp-lang 1.19.0, numpy, omegaconf and trimesh.
"""
from __future__ import annotations

import importlib
import os
import sys
import tarfile
import tempfile
import time

MODULES = ["rockrl.sim.dem", "rockrl.sim.world", "rockrl.sim.excavator", "rockrl.calibrate"]
WARP_VERSION = "1.19.0"  # ../shared/device/README.md: what the GPU machine has
ARCH = 90  # sm_90: H100 and H200


def main() -> int:
    out = os.path.abspath(sys.argv[1])
    cache = tempfile.mkdtemp(prefix="warp_cache_")
    os.environ["WARP_CACHE_PATH"] = cache  # read by wp.init()
    import warp as wp

    if wp.__version__ != WARP_VERSION:
        sys.exit(f"warp_cache.py: needs warp-lang {WARP_VERSION} (the GPU machine's), this is {wp.__version__}")
    wp.config.quiet = True
    wp.init()
    t0 = time.time()
    for name in MODULES:
        module = importlib.import_module(name)
        for use_ptx in (True, False):
            wp.compile_aot_module(module, arch=ARCH, use_ptx=use_ptx)
        print(f"{name}: {time.time() - t0:.0f} s", flush=True)
    with tarfile.open(out, "w:xz") as tar:
        tar.add(os.path.join(cache, WARP_VERSION), arcname=WARP_VERSION)
    print(f"{out}: {os.path.getsize(out) / 1e6:.1f} MB, Warp {WARP_VERSION}, sm_{ARCH}, {len(MODULES)} modules")
    return 0


if __name__ == "__main__":
    sys.exit(main())
