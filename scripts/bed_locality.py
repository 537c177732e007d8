"""List length, contacts per grain and index locality of the neighbours in a settled production bed (CPU).

    PYTHONPATH=. python scripts/bed_locality.py
"""
import numpy as np
from rockrl.bench import load_sim_cfg, _settled_soil
from rockrl.sim.materials import SoilMaterial, load_material_cfg
cfg = load_sim_cfg("default")
mat = SoilMaterial.for_sim(load_material_cfg("dirt"), cfg)
dem = _settled_soil(mat, cfg, 1, "cpu")
dem.rebuild_neighbors(); dem.compute_forces()
cnt = dem.nbr_count.numpy(); idx = dem.nbr_index.numpy(); ts = dem.nbr_tspring.numpy()
pos = dem.pos.numpy(); r = dem.radius.numpy()
n = len(cnt); contacts = 0; slots = cnt.sum(); spread = []
for i in range(n):
    for s in range(cnt[i]):
        j = idx[s, i]
        if np.linalg.norm(pos[i]-pos[j]) < r[i]+r[j] + mat.cohesion_gap: contacts += 1
        spread.append(abs(int(j) - i))
print("particles", n, "mean list", slots/n, "max", cnt.max(), "contacts/grain", contacts/n, "in-list non-contact frac", 1-contacts/slots)
spread = np.array(spread); print("neighbour |j-i| median", np.median(spread), "p90", np.percentile(spread, 90), "max", spread.max())
ws = dem.wall_tspring.numpy(); print("wall contacts per grain", (np.abs(ws).sum(-1) > 0).sum()/n)
