"""Pytest settings for the whole suite and measurements shared by its files."""

import numpy as np
import pytest
import torch

from rockrl.sim.contact import make_contact_material
from rockrl.sim.dem import SoilDEM

# The suite's tensors are small (a few envs, 128-wide MLPs): one intra-op thread is as fast, and it keeps
# torch's thread pool from spin-waiting against Warp's CPU kernels (or a busy machine) on 2-core CI runners.
torch.set_num_threads(1)

# xdist hands out whole files (--dist loadfile) in collection order (--no-loadscope-reorder, pyproject.toml). The files
# that run longest go first, so that the last ones handed out are short and no worker idles at the end while another
# still runs a long file (xdist's default order, by number of tests, would hand out the files of a few long tests --
# the subprocess runs, the fit -- last). Value: CPU seconds of the file in the suite on a 2-core CPU, fresh kernel and
# bed caches (the first file to launch a Warp module builds it); a file not listed is short and keeps its place after
# these.
LONG_FILES = {
    "test_calibration.py": 150, "test_train_pipeline.py": 115, "test_world.py": 105, "test_distributed.py": 70,
    "test_scripted.py": 65, "test_scratch_recipe.py": 55, "test_concurrent_caches.py": 40, "test_demos.py": 30,
    "test_bench.py": 30, "test_calibrate_fit.py": 27, "test_docs.py": 25, "test_defaults.py": 22,
    "test_cli_contract.py": 20, "test_domain_randomization.py": 19, "test_config.py": 18, "test_contact_law.py": 17,
    "test_policy_memory.py": 16, "test_render.py": 15,
}


def pytest_collection_modifyitems(config, items):
    items.sort(key=lambda item: -LONG_FILES.get(item.path.name, 0))  # stable: each file's own order is kept


@pytest.fixture
def restitution_over_contact_phases():
    """``f(mat, radius, v0=0.5, phases=8)`` -> measured restitution (numpy, one per phase) of a head-on collision of
    two spheres of ``radius`` (m) approaching at ``v0`` (m/s), with ``mat``'s normal law (its restitution, no
    friction, no cohesion) in a SoilDEM at ``mat.stable_dt`` without gravity. The initial gap is spread over one
    step of approach (1e-5 m + v0/2 dt k/phases), so the contact starts at ``phases`` fractions of a step."""

    def measure(mat, radius, v0=0.5, phases=8):
        box = dict(x_min=-5.0, x_max=5.0, y_half_width=5.0, depth=5.0, surface_z=0.0)
        out = []
        for k in range(phases):
            dem = SoilDEM(1, 2, mat, box, gravity=(0.0, 0.0, 0.0))
            dem.soil_soil = make_contact_material(mat.soil_soil.k_normal, mat.restitution,
                                                  mat.soil_soil.k_tangential_ratio, 0.0)
            gap = 1e-5 + 0.5 * v0 * dem.dt * k / phases
            dem.set_state(np.array([[-radius - gap, 0.0, 0.0], [radius + gap, 0.0, 0.0]]),
                          np.array([[0.5 * v0, 0.0, 0.0], [-0.5 * v0, 0.0, 0.0]]), radius=np.array([radius, radius]))
            dem.simulate(int(3 * mat.contact_time / dem.dt) + 20)
            v = dem.vel.numpy()
            out.append((v[1, 0] - v[0, 0]) / v0)
        return np.array(out)

    return measure
