"""Pytest settings for the whole suite and measurements shared by its files."""

import numpy as np
import pytest
import torch

from rockrl.sim.contact import make_contact_material
from rockrl.sim.dem import SoilDEM

# The suite's tensors are small (a few envs, 128-wide MLPs): one intra-op thread is as fast, and it keeps
# torch's thread pool from spin-waiting against Warp's CPU kernels (or a busy machine) on 2-core CI runners.
torch.set_num_threads(1)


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
