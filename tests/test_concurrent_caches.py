"""Two runs started at once on fresh caches (a Hydra multirun on a parallel launcher, two users on one
machine): both build or read the same bed bank (sim.bed_bank.cache_dir) and the same Warp kernel cache
(WARP_CACHE_PATH), and both finish with the same bed. CPU, sim=ci: a world of one env and a few steps each. The
children build the modules without adjoints (wp.config.enable_backward: nothing here differentiates a kernel; its own
cache key, the same build and rename into the cache, the same forward code): ~20 s of compiling per process instead
of ~75 s."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import warp as wp

REPO = Path(__file__).resolve().parents[1]

CHILD = r"""
import hashlib, sys
import warp as wp
wp.config.enable_backward = False
from rockrl.config import compose
from rockrl.sim.world import World

w = World(compose(["sim=ci", f"sim.bed_bank.cache_dir={sys.argv[1]}"]), device="cpu", num_envs=1)
w.q_speed_cmd.assign([[-0.3, 0.3, 0.2]])
for _ in range(3):
    w.step()
print("OK", hashlib.sha256(w.bed_bank.pos.tobytes()).hexdigest(), int(w.episode_flags.numpy()[0]))
"""


def test_two_processes_on_fresh_bed_and_kernel_caches_both_finish(tmp_path):
    beds, cache = tmp_path / "beds", tmp_path / "warp"  # both empty: each process compiles every module, builds the bank
    env = dict(os.environ, WARP_CACHE_PATH=str(cache), PYTHONPATH=os.pathsep.join(
        [str(REPO)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    t0 = time.perf_counter()
    procs = [subprocess.Popen([sys.executable, "-c", CHILD, str(beds)], cwd=REPO, env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for _ in range(2)]
    outs = []
    try:
        for p in procs:
            out, err = p.communicate(timeout=150)
            outs.append((p.returncode, out, err))
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for rc, out, err in outs:
        assert rc == 0, err[-2000:]
    lines = [next(line for line in out.splitlines() if line.startswith("OK")).split() for _, out, _ in outs]
    assert lines[0][1] == lines[1][1], "the two processes stepped different beds"
    assert lines[0][2] == lines[1][2] == "0", "a simulator fault"
    # one bank file, no temporary left by the atomic write; one build dir per module, none left per process
    assert [p.name for p in beds.iterdir()] == [next(beds.glob("bed_*.npz")).name]
    built = sorted(p.name for p in (cache / wp.config.version).iterdir())
    for module in ("wp_rockrl.sim.world_", "wp_rockrl.sim.dem_"):
        assert len([n for n in built if n.startswith(module)]) == 1, built
    assert len(built) == 2, built
    print(f"two runs on fresh caches: {time.perf_counter() - t0:.0f} s")
