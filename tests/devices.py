"""Device parameters for tests that run on the CPU and, where CUDA is present, on the GPU too (the "cuda" ids
carry the ``gpu`` mark and skip without CUDA; the GPU machine has no Warp CPU backend: run ``-m gpu`` there)."""

import pytest

from rockrl.sim.warp_utils import cuda_available

DEVICES = [pytest.param("cpu", id="cpu"),
           pytest.param("cuda:0", id="cuda", marks=[pytest.mark.gpu,
                                                    pytest.mark.skipif(not cuda_available(), reason="needs CUDA")])]
