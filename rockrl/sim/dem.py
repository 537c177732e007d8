"""Batched DEM soil: state of N envs in flat Warp arrays, per-env neighbour grid, Verlet lists, substep.

Layout: particle ``i`` belongs to env ``i // particles_per_env``; positions are env-local (base frame of
that env). Every kernel of the soil engine lives in this module (one Warp module = one compilation);
the contact law itself is in :mod:`rockrl.sim.contact`.

Substep (semi-implicit Euler, CUDA-graph capturable: preallocated arrays, fixed launches, no host sync):

1. the rebuild (``rebuild_if_scheduled``): a counting sort of the grains into cells, per env, for the envs rebuilt
   only (``grid_count_kernel``, ``grid_offsets_kernel``, ``grid_scatter_kernel``) -> Verlet lists (cut-off
   r_i + r_j + cohesion_gap + skin, at most ``max_neighbors`` slots, sorted by neighbour index, tangential/rolling
   history carried over by neighbour index, in place: each thread owns its column of the slot-major lists, so no
   scratch lists and no copies). The lists are built from each grain's reference position ``pos_at_rebuild`` and
   hold every pair within the cut-off there; every grain stays within skin/2 of its reference, so they hold every
   contact. Every ``sim.neighbor.check_interval`` substeps the envs flagged by ``integrate`` are rebuilt: in each,
   only the grains that moved more than ``reset_distance`` get a new reference, and only the lists within reach of
   a changed reference are rebuilt (cells stamped per rebuild generation); an env restored from the bed bank, and
   every env at ``set_state``, renews every reference and list;
2. ``compute_forces``: gravity + soil-soil (gather: each particle sums its own list, no atomics,
   deterministic) + bed bottom + 4 side walls; OVERWRITES ``force``/``torque``. A history is read and
   written only while its bit in ``nbr_active`` / ``wall_active`` is set (clear = it is zero);
3. ``integrate``: v += F/m dt, w += T/I dt, x += v dt; particles that tunnel out of the bed are put back
   and counted; an env whose grain moved more than ``rebuild_trigger`` since its lists were built is flagged for
   the next check; a force computed at a displacement > skin/2 is counted (the list may have missed a pair).

Sleeping grains (``sim.sleep``, default on): a grain whose |v| and |omega| r stayed below ``sleep.speed`` for
``sleep.after`` substeps is put at rest and skipped by the force kernel and ``integrate`` (its force is 0 and it
does not move) until a list neighbour moves faster than that speed or it enters a wake zone (``set_wake_zones``:
boxes around the world's bucket and rock, so no body ever pushes a sleeping grain). A sleeping grain still pushes its
awake neighbours (they gather its position). A wake reaches the neighbours in the next substep, as a force
change does in an explicit step; what is lost is the sub-speed creep of grains next to slow ones. The sleep check
runs first and the awake grains are listed in index order (``sleep_flag_kernel``, a scan, ``awake_scatter_kernel``),
and the force, integrate and soil-body kernels run over that list, so that GPU warps are full of awake grains (with
sleep off they run over every grain). The wake by a list neighbour is pushed (``wake_neighbours_kernel``: the grains
that moved wake their sleeping neighbours; the lists are symmetric), so a sleeper's check reads no list.

The force and soil-body kernels exist once per damping mode and per sleep setting (``SOIL_FORCES_KERNELS``, fixed at
compile time): the explicit default does not pay for the implicit option's registers. Beds come from the bank in Z order
(:func:`rockrl.sim.bed.spatial_order`), so the grains a GPU warp gathers share cache lines.

Kernel arguments are ``wp.struct`` s that SoilDEM builds once over its arrays (``Grains``, ``ContactLists``,
``BedBox``, ``NeighborGrid``, ``RebuildState``, ``SleepState``, ``WakeZones``, ``ImplicitDashpots``,
``HealthCounters``, ``BodyHistories``); the world's kernels take the same ones.

Memory layout: per-slot arrays are slot-major, shape (max_neighbors, N) and (5, N), so that the threads
of a warp reading slot s of consecutive particles touch consecutive addresses (coalesced on GPU).

Grid: cell edge = 2 r_max + cohesion_gap + skin; z cells are clamped to [0, nz) (and x, y to the bed).
Clamping is monotone and 1-Lipschitz on cell indices, so two particles closer than a cell edge stay in
adjacent (or equal) clamped cells: no neighbour is lost, the top layer just holds more particles.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from rockrl.config import complete
from rockrl.util.errors import require
from rockrl.sim.contact import (
    CONTACT_DAMPING_MODES,
    ContactMaterial,
    implicit_beta,
    implicit_contact,
    scaled_material,
    sphere_contact_wrench,
)
from rockrl.sim.warp_utils import compile_notice, init_warp, make_struct

# no kernel here is differentiated: built without adjoints (less build time and a smaller kernel cache)
wp.set_module_options({"enable_backward": False})

# per-env health bits (``SoilDEM.health()``)
HEALTH_NONFINITE = wp.constant(1)  # a NaN/inf in pos, vel or omega
HEALTH_RUNAWAY = wp.constant(2)  # a particle faster than RUNAWAY_SPEED
HEALTH_OUT_OF_BED = wp.constant(4)  # a particle tunnelled through a wall/bottom (was put back) since the last reset
HEALTH_NEIGHBOR_OVERFLOW = wp.constant(8)  # a Verlet list was full (contacts dropped) since the last reset
HEALTH_SKIN_VIOLATION = wp.constant(16)  # a particle moved > skin/2 between rebuilds (a contact may be missed)

# Soil grains pushed by a bucket move at ~1-3 m/s, free fall over the scene gives < 7 m/s: 50 m/s is
# only reached by a numerical explosion.
RUNAWAY_SPEED = 50.0  # m/s

NUM_WALLS = 5  # 0 bottom (z), 1 x_min, 2 x_max, 3 y_min, 4 y_max


# --------------------------------------------------------------------------------------------------
# kernel arguments (SoilDEM builds one of each; the arrays are its own, so a launch passes them as they are)
# --------------------------------------------------------------------------------------------------
@wp.struct
class Grains:
    """Per-grain state, N = num_envs * particles_per_env grains, grain i in env i // particles_per_env: centre ``pos``
    (m, env frame), ``vel`` (m/s), ``omega`` (rad/s), ``radius`` (m), ``inv_mass`` (1/kg), ``inv_inertia``
    (1/(kg m^2)), and the substep's ``force`` (N) and ``torque`` (N m)."""

    particles_per_env: int
    pos: wp.array(dtype=wp.vec3)
    vel: wp.array(dtype=wp.vec3)
    omega: wp.array(dtype=wp.vec3)
    radius: wp.array(dtype=float)
    inv_mass: wp.array(dtype=float)
    inv_inertia: wp.array(dtype=float)
    force: wp.array(dtype=wp.vec3)
    torque: wp.array(dtype=wp.vec3)


@wp.struct
class ContactLists:
    """The grains' Verlet lists and contact histories, slot-major: neighbour ``index`` (max_neighbors, N), sorted,
    ``count`` (N,); per slot the tangential spring ``tspring`` (m) and rolling spring ``rspring`` (rad) of that pair;
    ``active`` (N,): bit s set = slot s may hold a non-zero history (clear = it is zero). The same for the planes of
    the bed box, ``wall_tspring`` / ``wall_rspring`` (NUM_WALLS, N) and ``wall_active``."""

    max_neighbors: int
    index: wp.array2d(dtype=wp.int32)
    count: wp.array(dtype=wp.int32)
    tspring: wp.array2d(dtype=wp.vec3)
    rspring: wp.array2d(dtype=wp.vec3)
    active: wp.array(dtype=wp.int32)
    wall_tspring: wp.array2d(dtype=wp.vec3)
    wall_rspring: wp.array2d(dtype=wp.vec3)
    wall_active: wp.array(dtype=wp.int32)


@wp.struct
class BedBox:
    """The rigid box of the bed, env frame (m): walls at x = x_min, x = x_max, y = -y_half, y = y_half, the bottom at
    z = z_bottom (open at the top)."""

    x_min: float
    x_max: float
    y_half: float
    z_bottom: float


@wp.struct
class NeighborGrid:
    """The per-env cell grid of the list build: cells of edge ``cell_size`` (m, 1 / ``inv_cell``) from the corner
    ``origin`` (env frame), ``nx`` x ``ny`` x ``nz`` per env (indices clamped), env e's cell keys in
    [e * cell_stride, (e + 1) * cell_stride). A list holds the grains within r_i + r_j + ``cutoff_extra`` (m:
    cohesion gap + skin), r_j at most ``max_radius`` (m). Per grain its cell key and rank in the cell; per cell its
    count (0 between rebuilds), first sorted slot and ``cell_moved`` (the env's last rebuild generation in which a
    reference moved into or out of it); per sorted slot the grain and its reference centre and radius (x, y, z, r)."""

    origin: wp.vec3
    cell_size: float
    inv_cell: float
    nx: int
    ny: int
    nz: int
    cell_stride: int
    cutoff_extra: float
    max_radius: float
    cell_key: wp.array(dtype=wp.int32)
    cell_rank: wp.array(dtype=wp.int32)
    cell_count: wp.array(dtype=wp.int32)
    cell_first: wp.array(dtype=wp.int32)
    cell_moved: wp.array(dtype=wp.int32)
    sorted_index: wp.array(dtype=wp.int32)
    sorted_sphere: wp.array(dtype=wp.vec4)


@wp.struct
class RebuildState:
    """What decides which lists a rebuild renews: per grain ``pos_at_rebuild``, the reference position its list was
    built from (m), and ``list_builds``, the lists built for it (diagnostics); per env ``due`` (REBUILD_DUE: a grain
    moved more than ``trigger`` (m) from its reference, integrate sets it; REBUILD_ALL: restored from the bank) and
    ``generation`` (its rebuild count, the stamp of grid.cell_moved). A due env renews the references of the grains
    that moved more than ``reset_distance`` (m). A force taken more than ``half_skin`` (m) from the reference is a
    skin violation."""

    pos_at_rebuild: wp.array(dtype=wp.vec3)
    list_builds: wp.array(dtype=wp.int32)
    due: wp.array(dtype=wp.int32)
    generation: wp.array(dtype=wp.int32)
    trigger: float
    reset_distance: float
    half_skin: float


@wp.struct
class SleepState:
    """sim.sleep: a grain with ``quiet_steps`` >= ``after`` (substeps; 0 = sleep off) sleeps; ``speed`` (m/s) is the
    quiet bar of |v| and |omega| r. The partition of a substep: ``awake_flag`` per grain (1 = awake), ``awake_rank``
    its exclusive scan, ``awake_ids[0:awake_count[0]]`` the awake grains in index order, ``awake_count`` = [awake,
    asleep]."""

    after: int
    speed: float
    quiet_steps: wp.array(dtype=wp.int32)
    awake_flag: wp.array(dtype=wp.int32)
    awake_rank: wp.array(dtype=wp.int32)
    awake_ids: wp.array(dtype=wp.int32)
    awake_count: wp.array(dtype=wp.int32)


@wp.struct
class WakeZones:
    """Oriented boxes that no sleeping grain may overlap, ``per_env`` per env (env e's are [e * per_env, (e + 1) *
    per_env)): ``frame`` the box centre and orientation, env frame; ``half`` its half extents (m)."""

    per_env: int
    frame: wp.array(dtype=wp.transform)
    half: wp.array(dtype=wp.vec3)


# SoilDEM's per-env multiplier arrays of the soil-soil material, by attribute name (the fields of SoilScales)
SOIL_SCALES = ("friction_scale", "cohesion_scale", "rolling_scale")


@wp.struct
class SoilScales:
    """Per env (num_envs,), multipliers of the soil-soil material: Coulomb ``friction`` and ``cohesion`` force (domain
    randomisation, rockrl.task.randomization) and ``rolling`` friction mu_r (the calibration fit,
    rockrl.calibration_fit: mu_r also sets the rolling spring, k_r ~ mu_r^2). 1.0 = as configured, bitwise."""

    friction: wp.array(dtype=float)
    cohesion: wp.array(dtype=float)
    rolling: wp.array(dtype=float)


@wp.struct
class ImplicitDashpots:
    """sim.contact_damping: implicit (``enabled`` 1): per grain the diagonal damping of its contacts, ``damp_lin``
    (N s/m) and ``damp_ang`` (N m s), summed by the force kernels and read by the velocity update."""

    enabled: int
    damp_lin: wp.array(dtype=float)
    damp_ang: wp.array(dtype=float)


@wp.struct
class HealthCounters:
    """Per env, since its last reset: grains put back in the bed box (``out_of_bed``), list slots dropped from full
    lists (``overflow``) and forces taken beyond skin/2 of a list's reference (``skin_violation``)."""

    out_of_bed: wp.array(dtype=wp.int32)
    overflow: wp.array(dtype=wp.int32)
    skin_violation: wp.array(dtype=wp.int32)


@wp.struct
class BodyHistories:
    """Per grain, its contact histories with the world's bodies: tangential and rolling springs of the bucket contact
    (``bucket_t`` m, ``bucket_r`` rad) and of the rock contact (``rock_t``, ``rock_r``), and ``active``, their
    BODY_HIST_BUCKET | BODY_HIST_ROCK bits (a set bit: that history may be non-zero). Arrays of one entry: none."""

    active: wp.array(dtype=wp.int32)
    bucket_t: wp.array(dtype=wp.vec3)
    bucket_r: wp.array(dtype=wp.vec3)
    rock_t: wp.array(dtype=wp.vec3)
    rock_r: wp.array(dtype=wp.vec3)


# --------------------------------------------------------------------------------------------------
# neighbour grid
# --------------------------------------------------------------------------------------------------
@wp.func
def grid_cell(grid: NeighborGrid, p: wp.vec3):
    """The (clamped) cell of point ``p`` (env frame, m)."""
    ix = wp.clamp(int(wp.floor((p[0] - grid.origin[0]) * grid.inv_cell)), 0, grid.nx - 1)
    iy = wp.clamp(int(wp.floor((p[1] - grid.origin[1]) * grid.inv_cell)), 0, grid.ny - 1)
    iz = wp.clamp(int(wp.floor((p[2] - grid.origin[2]) * grid.inv_cell)), 0, grid.nz - 1)
    return wp.vec3i(ix, iy, iz)


@wp.func
def env_cell_key(grid: NeighborGrid, env: int, c: wp.vec3i):
    """The grid key of cell ``c`` of ``env``: the env's keys are [env * cell_stride, (env + 1) * cell_stride)."""
    return env * grid.cell_stride + (c[2] * grid.ny + c[1]) * grid.nx + c[0]


# The grid is a counting sort per env, over the envs being rebuilt only (all of them in a full rebuild): each of
# their grains takes a rank in its cell (grid_count_kernel), a per-env scan of the cell counts gives each cell's first
# slot (grid_offsets_kernel, one tile-parallel block per env), and each grain goes to its cell's first slot + rank
# (grid_scatter_kernel). An env's grains fill sorted slots [env * P, (env + 1) * P), its cells the keys
# [env * cell_stride, (env + 1) * cell_stride): cell_stride > cells_per_env, so cell c's slots end where cell c + 1's
# begin, also for the last cell. The work is proportional to the grains of the envs due: a check where 5 %
# of the envs are due does 5 % of a full sort's work (rather than a global radix sort of all keys). The order
# within a cell is the atomics' (any, on GPU); the lists do not depend on it (sorted by neighbour index, and on
# overflow the lowest indices are kept).
GRID_TILE = wp.constant(256)  # cells per step of the per-env scan (a CUDA block of 256 threads, one cell each)


@wp.func
def env_kept(only_due: int, rebuild_due: wp.array(dtype=wp.int32), env: int):
    """Whether a rebuild with ``only_due`` leaves ``env`` as it is (not flagged in ``rebuild_due``): its grid and
    lists stay."""
    return only_due != 0 and rebuild_due[env] == 0


# rebuild_due values: an env due (integrate: a grain moved past rebuild_trigger) / an env whose every list is rebuilt
# (restored from the bank)
REBUILD_DUE = wp.constant(1)
REBUILD_ALL = wp.constant(2)


@wp.func
def rebuild_whole(only_due: int, rebuild_due: wp.array(dtype=wp.int32), env: int):
    """Whether this rebuild renews every grain's reference position and list in ``env`` (a full rebuild, a restored
    env), not only those near the grains that moved."""
    return only_due == 0 or rebuild_due[env] == REBUILD_ALL


@wp.kernel
def rebuild_generation_kernel(rebuild_due: wp.array(dtype=wp.int32), rebuild_gen: wp.array(dtype=wp.int32)):
    """A new stamp value for each env due, so that the cells marked by its earlier rebuilds read as clean without a
    pass that clears them."""
    e = wp.tid()
    if rebuild_due[e] != 0:
        rebuild_gen[e] = rebuild_gen[e] + 1


@wp.kernel
def grid_count_kernel(grains: Grains, grid: NeighborGrid, only_due: int, rebuild: RebuildState):
    """Grain i's reference position (where its lists are built from, ``pos_at_rebuild``), its cell key there and its
    rank among the grains of that cell (cell_count starts at 0 for the envs due). A whole rebuild moves every
    reference to the grain's position; the rebuild of a due env only those of the grains that moved more than
    ``reset_distance`` (m) from theirs, and marks the cell of the old and of the new reference of each with the env's
    generation in ``cell_moved``: the lists whose reach holds neither cell are unchanged."""
    i = wp.tid()
    env = i // grains.particles_per_env
    if env_kept(only_due, rebuild.due, env):
        return
    x = grains.pos[i]
    if rebuild_whole(only_due, rebuild.due, env):
        rebuild.pos_at_rebuild[i] = x
    else:
        p = rebuild.pos_at_rebuild[i]
        if wp.length(x - p) > rebuild.reset_distance:
            g = rebuild.generation[env]
            grid.cell_moved[env_cell_key(grid, env, grid_cell(grid, p))] = g
            grid.cell_moved[env_cell_key(grid, env, grid_cell(grid, x))] = g
            rebuild.pos_at_rebuild[i] = x
        else:
            x = p
    key = env_cell_key(grid, env, grid_cell(grid, x))
    grid.cell_key[i] = key
    grid.cell_rank[i] = wp.atomic_add(grid.cell_count, key, 1)


@wp.kernel
def grid_offsets_kernel(cell_count: wp.array(dtype=wp.int32), particles_per_env: int, cell_stride: int,
                        only_due: int, rebuild_due: wp.array(dtype=wp.int32), cell_first: wp.array(dtype=wp.int32)):
    """Env e's cell_first = env * P + the exclusive scan of its cell counts, then its counts back to 0 (tiled launch,
    one block per env; cell_stride a multiple of GRID_TILE)."""
    env = wp.tid()
    if env_kept(only_due, rebuild_due, env):
        return
    carry = env * particles_per_env
    for chunk in range(cell_stride // GRID_TILE):
        off = env * cell_stride + chunk * GRID_TILE
        count = wp.tile_load(cell_count, shape=GRID_TILE, offset=off)
        upto = wp.tile_scan_inclusive(count)
        wp.tile_store(cell_first, upto - count + wp.tile_full(GRID_TILE, carry, dtype=wp.int32), offset=off)
        carry = carry + upto[GRID_TILE - 1]
        wp.tile_store(cell_count, wp.tile_zeros(GRID_TILE, dtype=wp.int32), offset=off)


@wp.kernel
def grid_scatter_kernel(grains: Grains, grid: NeighborGrid, only_due: int, rebuild: RebuildState):
    """Grain i to its sorted slot, with a copy of its reference centre and radius (x, y, z, r) there: the list build
    reads each cell's candidates from consecutive addresses instead of gathering them by index."""
    i = wp.tid()
    if env_kept(only_due, rebuild.due, i // grains.particles_per_env):
        return
    slot = grid.cell_first[grid.cell_key[i]] + grid.cell_rank[i]
    grid.sorted_index[slot] = i
    x = rebuild.pos_at_rebuild[i]
    grid.sorted_sphere[slot] = wp.vec4(x[0], x[1], x[2], grains.radius[i])


# Verlet lists are collected per thread in a local fixed-size vector (written to the slot-major global
# arrays once per slot); ``sim.neighbor.max_neighbors`` must not exceed it.
MAX_NEIGHBORS_LIMIT = 32
nbr_vec = wp.types.vector(length=MAX_NEIGHBORS_LIMIT, dtype=wp.int32)
INT32_MAX = wp.constant(2147483647)
# m: added to the list build's reach, so that the rounding of cell edges (float32, ~1e-6 m at 10 m) never cuts off
# a cell holding a grain within the cut-off; it only adds candidates, which the distance test then rejects
GRID_MARGIN = wp.constant(1.0e-4)


@wp.func
def band_gap(p: float, origin: float, cell_size: float, k: int, k_of_p: int):
    """Distance along one axis (m) from coordinate p, in (clamped) cell k_of_p, to the grains of cell k: 0 in its own
    cell, else to the near edge of cell k. A clamped end cell extends outward, and its near edge is still this one."""
    if k < k_of_p:
        return wp.max(p - (origin + float(k + 1) * cell_size), 0.0)
    if k > k_of_p:
        return wp.max((origin + float(k) * cell_size) - p, 0.0)
    return 0.0


@wp.kernel
def build_neighbors_kernel(grains: Grains, grid: NeighborGrid, lists: ContactLists, only_due: int,
                           rebuild: RebuildState, counters: HealthCounters):
    """Grain i's list from the reference positions (``pos_at_rebuild``, set by grid_count_kernel): every grain j with
    |p_i - p_j| < r_i + r_j + cutoff_extra. Every grain is within skin/2 of its reference (the trigger), so no pair
    within r_i + r_j + cohesion_gap is missing. In the rebuild of a due env a grain whose reach holds no cell marked by
    a moved reference keeps its list: no reference within reach of its own changed, so it would build the same one."""
    i = wp.tid()
    env = i // grains.particles_per_env
    if env_kept(only_due, rebuild.due, env):
        return  # this env's lists are still exact (not due): keep them, and their history
    xi = rebuild.pos_at_rebuild[i]
    ri = grains.radius[i]
    c = grid_cell(grid, xi)
    lst = nbr_vec()  # the list, sorted by neighbour index (max_neighbors <= MAX_NEIGHBORS_LIMIT)
    count = int(0)
    dropped = int(0)
    # The cells that can hold a grain within the cut-off: rows (z, y) of x-adjacent cells, whose keys are
    # consecutive, so each row is one contiguous run of the sorted array. Every j with |xi - xj| < ri + rj +
    # cutoff_extra is within `reach` (radius[j] <= max_radius, set_state checks it); a row whose (y, z) band lies
    # farther than reach is skipped, and a row's x run is cut to the chord |dx| < sqrt(reach^2 - gap^2). Grid cells
    # clamp monotonically, so those bounds keep every such j (GRID_MARGIN absorbs the rounding of the cell edges), and
    # the distance test still decides: the same lists. On a settled dirt bed: 39 candidates per grain instead of the
    # 3 x 3 x 3 cells' 49 (9.2 in the list).
    reach = ri + grid.max_radius + grid.cutoff_extra + GRID_MARGIN
    lo = grid_cell(grid, xi - wp.vec3(reach))
    hi = grid_cell(grid, xi + wp.vec3(reach))
    if not rebuild_whole(only_due, rebuild.due, env):
        # a due env: any reference that moved into or out of reach marked its cell (old and new) with this rebuild's
        # generation; the cells of the box about the reach hold every point within it (they clamp
        # monotonically), so none marked = the same list as before
        g = rebuild.generation[env]
        touched = int(0)
        for z in range(lo[2], hi[2] + 1):
            for y in range(lo[1], hi[1] + 1):
                base = env * grid.cell_stride + (z * grid.ny + y) * grid.nx
                for x in range(lo[0], hi[0] + 1):
                    if grid.cell_moved[base + x] == g:
                        touched = 1
        if touched == 0:
            return
    for z in range(lo[2], hi[2] + 1):
        gz = band_gap(xi[2], grid.origin[2], grid.cell_size, z, c[2])
        for y in range(lo[1], hi[1] + 1):
            gy = band_gap(xi[1], grid.origin[1], grid.cell_size, y, c[1])
            g2 = gy * gy + gz * gz
            if g2 >= reach * reach:
                continue
            w = wp.sqrt(reach * reach - g2)
            x_lo = wp.clamp(int(wp.floor((xi[0] - w - grid.origin[0]) * grid.inv_cell)), 0, grid.nx - 1)
            x_hi = wp.clamp(int(wp.floor((xi[0] + w - grid.origin[0]) * grid.inv_cell)), 0, grid.nx - 1)
            base = env * grid.cell_stride + (z * grid.ny + y) * grid.nx
            for s in range(grid.cell_first[base + x_lo], grid.cell_first[base + x_hi + 1]):
                q = grid.sorted_sphere[s]  # pos[j], radius[j] of j = sorted_index[s], from consecutive addresses
                if wp.length(xi - wp.vec3(q[0], q[1], q[2])) < ri + q[3] + grid.cutoff_extra:
                    j = grid.sorted_index[s]
                    if j == i:
                        continue
                    # insertion by neighbour index; when full, the max_neighbors lowest indices stay: the list does
                    # not depend on the order in which the cells' grains are visited
                    k = count
                    if count == lists.max_neighbors:
                        dropped += 1
                        k = count - 1
                        if lst[k] < j:
                            k = -1  # j is the highest: it is the one dropped
                    if k >= 0:
                        while k > 0:
                            prev = lst[k - 1]
                            if prev < j:
                                break
                            lst[k] = prev
                            k -= 1
                        lst[k] = j
                        if count < lists.max_neighbors:
                            count += 1
    if dropped > 0:
        wp.atomic_add(counters.overflow, env, dropped)
    # history carried over by neighbour index, IN PLACE (thread i owns column i of the list arrays):
    # (1) both lists are sorted, so a two-pointer merge finds the old slot src[s] of each new slot s
    # (-1: a new contact); s -> src[s] is strictly increasing on the matched slots.
    src = nbr_vec()
    n_old = lists.count[i]
    k_old = int(0)
    j_old = INT32_MAX
    if n_old > 0:
        j_old = lists.index[0, i]
    for s in range(count):
        j = lst[s]
        while j_old < j:
            k_old += 1
            j_old = INT32_MAX
            if k_old < n_old:
                j_old = lists.index[k_old, i]
        src[s] = -1
        if j_old == j:
            src[s] = k_old
    # (2) moves to a lower slot, ascending, then (3) moves to a higher slot, descending: by monotonicity
    # no move overwrites a slot that a later move still reads (as memmove); (4) new contacts start at zero.
    for s in range(count):
        k = src[s]
        if k > s:
            lists.tspring[s, i] = lists.tspring[k, i]
            lists.rspring[s, i] = lists.rspring[k, i]
    for q in range(count):
        s = count - 1 - q
        k = src[s]
        if k >= 0 and k < s:
            lists.tspring[s, i] = lists.tspring[k, i]
            lists.rspring[s, i] = lists.rspring[k, i]
    # a carried slot may hold history (its bit is set, the force kernel clears it again once the pair is apart);
    # a new one is zero
    active = int(0)
    for s in range(count):
        if src[s] < 0:
            lists.tspring[s, i] = wp.vec3(0.0)
            lists.rspring[s, i] = wp.vec3(0.0)
        else:
            active = active | (1 << s)
        lists.index[s, i] = lst[s]
    lists.count[i] = count
    lists.active[i] = active
    rebuild.list_builds[i] = rebuild.list_builds[i] + 1


# --------------------------------------------------------------------------------------------------
# forces
# --------------------------------------------------------------------------------------------------
@wp.func
def bed_plane(box: BedBox, x: wp.vec3, k: int):
    """Plane k of the bed box (0 bottom, 1 x_min, 2 x_max, 3 -y side, 4 +y side): its inward unit normal and
    the signed distance of point ``x`` from it (m, positive inside the bed)."""
    if k == 0:
        return wp.vec3(0.0, 0.0, 1.0), x[2] - box.z_bottom
    if k == 1:
        return wp.vec3(1.0, 0.0, 0.0), x[0] - box.x_min
    if k == 2:
        return wp.vec3(-1.0, 0.0, 0.0), box.x_max - x[0]
    if k == 3:
        return wp.vec3(0.0, 1.0, 0.0), x[1] + box.y_half
    return wp.vec3(0.0, -1.0, 0.0), box.y_half - x[1]


@wp.func
def plane_contact_wrench(mat: ContactMaterial, normal: wp.vec3, centre_distance: float, r: float,
                         v: wp.vec3, w: wp.vec3, m: float, t_spring: wp.vec3, r_spring: wp.vec3, dt: float):
    """Sphere (radius r, centre at ``centre_distance`` from a fixed plane of inward ``normal``)."""
    overlap = r - centre_distance
    arm = centre_distance
    v_contact = v + wp.cross(w, -arm * normal)
    return sphere_contact_wrench(mat, normal, overlap, arm, v_contact, w, r, m, t_spring, r_spring, dt)


@wp.func
def active_history(active: int, t_spring: wp.array2d(dtype=wp.vec3), r_spring: wp.array2d(dtype=wp.vec3), s: int,
                   i: int):
    """(tangential, rolling) history of slot ``s`` of particle ``i`` under its active bit: stored while ``active``,
    zero otherwise (and then zero in memory too, so not read: the bit masks' invariant)."""
    if active != 0:
        return t_spring[s, i], r_spring[s, i]
    return wp.vec3(0.0), wp.vec3(0.0)


@wp.func  # an overload of active_history (Warp dispatches on the argument types)
def active_history(active: int, t_spring: wp.array(dtype=wp.vec3), r_spring: wp.array(dtype=wp.vec3), i: int):
    """The same for a single history slot per particle (the world's soil-bucket and soil-rock contacts)."""
    if active != 0:
        return t_spring[i], r_spring[i]
    return wp.vec3(0.0), wp.vec3(0.0)


@wp.func
def retire_history(active: int, t_spring: wp.array2d(dtype=wp.vec3), r_spring: wp.array2d(dtype=wp.vec3), s: int,
                   i: int):
    """A pair is apart: its history becomes zero, written only if its ``active`` bit says it may hold one (the
    caller then leaves the bit clear)."""
    if active != 0:
        t_spring[s, i] = wp.vec3(0.0)
        r_spring[s, i] = wp.vec3(0.0)


@wp.func  # an overload of retire_history, one history slot per particle
def retire_history(active: int, t_spring: wp.array(dtype=wp.vec3), r_spring: wp.array(dtype=wp.vec3), i: int):
    """The same for a single history slot per particle (the world's soil-bucket and soil-rock contacts)."""
    if active != 0:
        t_spring[i] = wp.vec3(0.0)
        r_spring[i] = wp.vec3(0.0)


@wp.kernel
def wake_neighbours_kernel(lists: ContactLists, sleep: SleepState):
    """sim.sleep, first of a substep's sleep kernels, one thread per grain: a grain that moved in the last substep
    (quiet_steps == 0: faster than sim.sleep.speed) wakes its sleeping list neighbours (quiet_steps = 1: awake again
    for sleep.after substeps at least). The lists are symmetric (built together, cut-off symmetric in i and j), so
    that is each sleeper's "a list neighbour moved", asked by the few grains that move instead of by every sleeper.
    The writes cannot race: each writes 1 where it found a sleeper, and no thread reads a sleeper's quiet_steps but
    to compare it with 0 (its own) or with sleep.after (a sleeper's, which ends as 1 whoever writes it)."""
    j = wp.tid()
    if sleep.quiet_steps[j] != 0:
        return
    for s in range(lists.count[j]):
        k = lists.index[s, j]
        if sleep.quiet_steps[k] >= sleep.after:
            sleep.quiet_steps[k] = 1


@wp.func
def sleep_check(sleep: SleepState, zones: WakeZones, i: int, x: wp.vec3, r: float, env: int):
    """The sleep check of grain i (centre ``x``, radius ``r``) for this substep (``sleep_flag_kernel``), after
    :func:`wake_neighbours_kernel`; True = it sleeps on (its force and torque stay the zeros that ``integrate_kernel``
    wrote when it fell asleep, so a sleeper costs no write). A sleeper that overlaps one of its env's wake zones (boxes
    around the bodies, which must never touch a sleeping grain) is awake again for sleep.after substeps at least
    (quiet_steps = 1)."""
    if sleep.quiet_steps[i] < sleep.after:
        return False
    for k in range(zones.per_env):
        z = env * zones.per_env + k
        local = wp.transform_point(wp.transform_inverse(zones.frame[z]), x)
        h = zones.half[z]
        if wp.abs(local[0]) <= h[0] + r and wp.abs(local[1]) <= h[1] + r and wp.abs(local[2]) <= h[2] + r:
            sleep.quiet_steps[i] = 1
            return False
    return True


def _soil_forces_kernel(implicit: bool, awake_list: bool):
    """The soil force kernel for one damping mode (sim.contact_damping), fixed at compile time: the implicit
    dashpots' per-contact work costs registers, and the explicit (default) kernel must not pay for them.

    ``awake_list`` (sim.sleep on): thread k computes the k-th awake grain of ``awake_ids`` (built by
    ``sleep_flag_kernel``, which also did the sleep check, and ``awake_scatter_kernel``), so a GPU warp holds 32
    awake grains instead of a mix with sleeping lanes that idle while the others gather; else thread i computes
    grain i."""

    @wp.kernel
    def soil_forces_kernel(
        grains: Grains,
        lists: ContactLists,
        soil_soil: ContactMaterial,
        soil_ground: ContactMaterial,
        soil_wall: ContactMaterial,
        scales: SoilScales,
        box: BedBox,
        gravity: wp.vec3,
        drag: float,
        dt: float,
        dashpots: ImplicitDashpots,
        sleep: SleepState,
    ):
        """Gravity, drag (1/s) and every contact of grain i (its list, the bed box) into its force and torque, over
        the time step ``dt`` (s); ``scales``: per-env multipliers of soil_soil's friction, cohesion and mu_r."""
        i = wp.tid()
        if wp.static(awake_list):
            if i >= sleep.awake_count[0]:
                return
            i = sleep.awake_ids[i]
        xi = grains.pos[i]
        ri = grains.radius[i]
        env = i // grains.particles_per_env
        vi = grains.vel[i]
        wi = grains.omega[i]
        inv_mi = grains.inv_mass[i]
        mi = 1.0 / inv_mi
        # per-env soil-soil friction, cohesion (domain randomisation) and mu_r (the calibration fit); 1.0 = the
        # material as configured
        soil_soil_env = scaled_material(soil_soil, scales.friction[env], scales.cohesion[env])
        soil_soil_env.rolling_friction = soil_soil.rolling_friction * scales.rolling[env]
        f = mi * gravity - (drag * mi) * vi  # drag: optional settling aid, 0 in normal use
        t = wp.vec3(0.0)
        d_lin = float(0.0)
        d_ang = float(0.0)
        # bit s of lists.active: slot s may hold non-zero history; clear = its history IS zero, so a slot out of
        # contact costs no history traffic (no reads, no zero writes: most list slots are skin, not contacts)
        active = lists.active[i]
        now_active = int(0)

        for s in range(lists.count[i]):
            j = lists.index[s, i]
            d = xi - grains.pos[j]
            dist = wp.length(d)
            rj = grains.radius[j]
            overlap = ri + rj - dist
            was_active = (active >> s) & 1
            if dist <= 0.0 or overlap <= -soil_soil.cohesion_gap:
                retire_history(was_active, lists.tspring, lists.rspring, s, i)
                continue
            t_spring, r_spring = active_history(was_active, lists.tspring, lists.rspring, s, i)
            n = d / dist  # pushes i away from j
            arm_i = ri - 0.5 * overlap
            arm_j = rj - 0.5 * overlap
            wj = grains.omega[j]
            v_rel = (vi + wp.cross(wi, -arm_i * n)) - (grains.vel[j] + wp.cross(wj, arm_j * n))
            inv_mj = grains.inv_mass[j]
            m_eff = 1.0 / (inv_mi + inv_mj)
            r_eff = ri * rj / (ri + rj)
            mat_c = soil_soil_env
            if wp.static(implicit):
                mat_c, rates = implicit_contact(soil_soil_env, m_eff, implicit_beta(inv_mi, inv_mj), dt, overlap,
                                                arm_i, r_eff)
                d_lin += rates[0]
                d_ang += rates[1]
            cw = sphere_contact_wrench(mat_c, n, overlap, arm_i, v_rel, wi - wj, r_eff, m_eff, t_spring, r_spring, dt)
            f += cw.force
            t += cw.torque
            lists.tspring[s, i] = cw.tangential_spring
            lists.rspring[s, i] = cw.rolling_spring
            now_active = now_active | (1 << s)
        lists.active[i] = now_active

        # bottom and side walls (fixed planes, infinitely heavy: m_eff = m_i); wall_active as active
        walls_was = lists.wall_active[i]
        walls_now = int(0)
        for k in range(NUM_WALLS):
            n, dist = bed_plane(box, xi, k)
            mat = soil_ground
            if k > 0:
                mat = soil_wall
            was_active = (walls_was >> k) & 1
            if ri - dist <= -mat.cohesion_gap:
                retire_history(was_active, lists.wall_tspring, lists.wall_rspring, k, i)
                continue
            t_spring, r_spring = active_history(was_active, lists.wall_tspring, lists.wall_rspring, k, i)
            if wp.static(implicit):
                mat, rates = implicit_contact(mat, mi, 2.0, dt, ri - dist, dist, ri)
                d_lin += rates[0]
                d_ang += rates[1]
            cw = plane_contact_wrench(mat, n, dist, ri, vi, wi, mi, t_spring, r_spring, dt)
            f += cw.force
            t += cw.torque
            lists.wall_tspring[k, i] = cw.tangential_spring
            lists.wall_rspring[k, i] = cw.rolling_spring
            walls_now = walls_now | (1 << k)
        lists.wall_active[i] = walls_now

        grains.force[i] = f
        grains.torque[i] = t
        if wp.static(implicit):
            dashpots.damp_lin[i] = d_lin
            dashpots.damp_ang[i] = d_ang

    return soil_forces_kernel


# the specialisations, keyed by (SoilDEM.implicit_damping, SoilDEM.awake_list) (all built at import: one module, one
# compile)
SOIL_FORCES_KERNELS = {(m, a): _soil_forces_kernel(bool(m), bool(a)) for m in (0, 1) for a in (0, 1)}


# bits of a grain's body-contact history flags (BodyHistories.active; the world's bodies: bucket, rock). A set bit:
# that history may be non-zero (clear = it is zero). sleep_flag_kernel retires them for a grain that sleeps on.
BODY_HIST_BUCKET = wp.constant(1)
BODY_HIST_ROCK = wp.constant(2)


@wp.func
def retire_body_histories(hist: BodyHistories, i: int):
    """Grain i is out of both bodies' reach: zero the bucket and rock contact histories its BODY_HIST_* bits still
    flag, and clear the bits (no traffic when none is set)."""
    bits = hist.active[i]
    if bits != 0:
        retire_history(bits & BODY_HIST_BUCKET, hist.bucket_t, hist.bucket_r, i)
        retire_history(bits & BODY_HIST_ROCK, hist.rock_t, hist.rock_r, i)
        hist.active[i] = 0


@wp.kernel
def sleep_flag_kernel(grains: Grains, sleep: SleepState, zones: WakeZones, body_hist: BodyHistories):
    """sim.sleep, first of the partition's three steps (flag, scan, scatter; SoilDEM.compute_forces), one
    thread per grain, after wake_neighbours_kernel: each sleeping grain makes its :func:`sleep_check`;
    ``awake_flag[i]`` = 1 if grain i is awake for this substep, else 0. A grain that sleeps on has its body-contact
    histories retired (it is out of every wake zone, so out of both bodies' reach: it wakes with none;
    ``body_hist`` as set_body_histories gave it, arrays of one entry = none registered)."""
    i = wp.tid()
    awake = int(1)
    if sleep.quiet_steps[i] >= sleep.after:
        if sleep_check(sleep, zones, i, grains.pos[i], grains.radius[i], i // grains.particles_per_env):
            awake = 0
            if body_hist.active.shape[0] == sleep.awake_flag.shape[0]:
                retire_body_histories(body_hist, i)
    sleep.awake_flag[i] = awake


@wp.kernel
def awake_scatter_kernel(sleep: SleepState):
    """Last step of the partition, one thread per grain: ``awake_rank`` is the exclusive scan of ``awake_flag``
    (wp.utils.array_scan), so awake grain i goes to ``awake_ids[awake_rank[i]]``: the list of the awake grains in
    index order (Z order: a warp of the force kernel gathers from one or two runs of neighbours), whichever thread
    writes it. ``awake_count`` = [awake, asleep]."""
    i = wp.tid()
    if sleep.awake_flag[i] != 0:
        sleep.awake_ids[sleep.awake_rank[i]] = i
    n = sleep.awake_flag.shape[0]
    if i == n - 1:
        total = sleep.awake_rank[i] + sleep.awake_flag[i]
        sleep.awake_count[0] = total
        sleep.awake_count[1] = n - total


@wp.func
def velocity_update(grains: Grains, dashpots: ImplicitDashpots, i: int, dt: float):
    """Particle i's new (v, omega) from its force and torque over ``dt`` (s): semi-implicit Euler, v += h F / m; with
    ``dashpots.enabled`` (sim.contact_damping: implicit) the linearly implicit dashpots v += h F / (m + h D), D the
    diagonal damping Jacobian of its contacts (rockrl.sim.contact.dashpot_rates; ``damp_*`` are only read then), same
    for omega."""
    v = grains.vel[i] + grains.force[i] * (grains.inv_mass[i] * dt)
    w = grains.omega[i] + grains.torque[i] * (grains.inv_inertia[i] * dt)  # spheres: isotropic, no gyroscopic term
    if dashpots.enabled != 0:
        v = grains.vel[i] + grains.force[i] * (dt / (1.0 / grains.inv_mass[i] + dt * dashpots.damp_lin[i]))
        w = grains.omega[i] + grains.torque[i] * (dt / (1.0 / grains.inv_inertia[i] + dt * dashpots.damp_ang[i]))
    return v, w


def _integrate_kernel(awake_list: bool):
    """The integrator; ``awake_list`` (sim.sleep on): thread k integrates the k-th grain of the awake list that the
    force kernel ran over (the soil-body kernel between them wakes no grain), so sleeping grains cost no lane; else
    thread i integrates grain i."""

    @wp.kernel
    def integrate_kernel(grains: Grains, box: BedBox, dashpots: ImplicitDashpots, rebuild: RebuildState,
                         sleep: SleepState, counters: HealthCounters, dt: float):
        """One step ``dt`` (s) of grain i; a grain put back in the bed box is counted, a force taken beyond
        rebuild.half_skin of its list's reference too, and an env where a grain moved more than rebuild.trigger from
        its reference is due for a rebuild."""
        i = wp.tid()
        if wp.static(awake_list):
            if i >= sleep.awake_count[0]:
                return
            i = sleep.awake_ids[i]
        env = i // grains.particles_per_env
        if sleep.after > 0:
            if sleep.quiet_steps[i] >= sleep.after:
                return  # asleep (and not woken by the force kernel): at rest, v = omega = 0, nothing to integrate
        v, w = velocity_update(grains, dashpots, i, dt)
        x_used = grains.pos[i]  # where the forces of this substep saw grain i
        if wp.length(x_used - rebuild.pos_at_rebuild[i]) > rebuild.half_skin:
            wp.atomic_add(counters.skin_violation, env, 1)  # those forces used a list that may have missed a pair
        x = x_used + v * dt
        # keep the particle in the bed: a centre beyond a wall/bottom means it tunnelled; put it back
        r = grains.radius[i]
        out = int(0)
        if x[0] < box.x_min:
            x = wp.vec3(box.x_min + r, x[1], x[2])
            v = wp.vec3(wp.max(v[0], 0.0), v[1], v[2])
            out = 1
        if x[0] > box.x_max:
            x = wp.vec3(box.x_max - r, x[1], x[2])
            v = wp.vec3(wp.min(v[0], 0.0), v[1], v[2])
            out = 1
        if x[1] < -box.y_half:
            x = wp.vec3(x[0], -box.y_half + r, x[2])
            v = wp.vec3(v[0], wp.max(v[1], 0.0), v[2])
            out = 1
        if x[1] > box.y_half:
            x = wp.vec3(x[0], box.y_half - r, x[2])
            v = wp.vec3(v[0], wp.min(v[1], 0.0), v[2])
            out = 1
        if x[2] < box.z_bottom:
            x = wp.vec3(x[0], x[1], box.z_bottom + r)
            v = wp.vec3(v[0], v[1], wp.max(v[2], 0.0))
            out = 1
        if out != 0:
            wp.atomic_add(counters.out_of_bed, env, 1)
        if wp.length(x - rebuild.pos_at_rebuild[i]) > rebuild.trigger:
            rebuild.due[env] = REBUILD_DUE  # this env's lists are rebuilt at the next check
        if sleep.after > 0:
            # quiet_steps: consecutive substeps below sleep.speed (0 = moving, which wakes sleeping neighbours);
            # at sleep.after the grain falls asleep at rest (its residual < sleep.speed is dropped) and its force is
            # zeroed once, here, after its last use: no kernel reads a sleeper's force, which stays 0 until it wakes
            q = int(0)
            if wp.max(wp.length(v), wp.length(w) * r) < sleep.speed:
                q = wp.min(sleep.quiet_steps[i] + 1, sleep.after)
            if q >= sleep.after:
                v = wp.vec3(0.0)
                w = wp.vec3(0.0)
                grains.force[i] = wp.vec3(0.0)
                grains.torque[i] = wp.vec3(0.0)
            sleep.quiet_steps[i] = q
        grains.vel[i] = v
        grains.omega[i] = w
        grains.pos[i] = x

    return integrate_kernel


INTEGRATE_KERNELS = {a: _integrate_kernel(bool(a)) for a in (0, 1)}  # keyed by SoilDEM.awake_list


# --------------------------------------------------------------------------------------------------
# guards, resets
# --------------------------------------------------------------------------------------------------
@wp.kernel
def particle_health_kernel(grains: Grains, runaway_speed: float, flags: wp.array(dtype=wp.int32)):
    """Per grain: HEALTH_NONFINITE for a NaN/inf in its state, else HEALTH_RUNAWAY above ``runaway_speed`` (m/s),
    OR-ed into its env's ``flags``."""
    i = wp.tid()
    env = i // grains.particles_per_env
    p = grains.pos[i]
    v = grains.vel[i]
    w = grains.omega[i]
    if not (wp.isfinite(p) and wp.isfinite(v) and wp.isfinite(w)):
        wp.atomic_or(flags, env, HEALTH_NONFINITE)
    elif wp.length(v) > runaway_speed:
        wp.atomic_or(flags, env, HEALTH_RUNAWAY)


@wp.kernel
def env_health_kernel(counters: HealthCounters, flags: wp.array(dtype=wp.int32)):
    """Per env: the bits of its non-zero counters, OR-ed into ``flags``."""
    e = wp.tid()
    f = flags[e]
    if counters.out_of_bed[e] > 0:
        f = f | HEALTH_OUT_OF_BED
    if counters.overflow[e] > 0:
        f = f | HEALTH_NEIGHBOR_OVERFLOW
    if counters.skin_violation[e] > 0:
        f = f | HEALTH_SKIN_VIOLATION
    flags[e] = f


@wp.kernel
def bool_to_int_kernel(src: wp.array(dtype=wp.bool), dst: wp.array(dtype=wp.int32)):
    e = wp.tid()
    dst[e] = wp.where(src[e], 1, 0)


@wp.kernel
def restore_particles_kernel(
    env_mask: wp.array(dtype=wp.int32),
    bank_index: wp.array(dtype=wp.int32),
    bank_size: int,
    bank_pos: wp.array(dtype=wp.vec3),
    bank_vel: wp.array(dtype=wp.vec3),
    bank_omega: wp.array(dtype=wp.vec3),
    bank_radius: wp.array(dtype=float),
    particle_density: float,
    grains: Grains,
    lists: ContactLists,
    sleep: SleepState,
):
    """Every grain of an env with ``env_mask`` set from bed ``bank_index[env]`` of the bank (``bank_size`` beds of
    the same grain count), its mass properties from ``particle_density`` (kg/m^3); its histories cleared."""
    i = wp.tid()
    P = grains.particles_per_env
    env = i // P
    if env_mask[env] == 0:
        return
    b = wp.clamp(bank_index[env], 0, bank_size - 1)
    src = b * P + i % P
    r = bank_radius[src]
    grains.pos[i] = bank_pos[src]
    grains.vel[i] = bank_vel[src]
    grains.omega[i] = bank_omega[src]
    grains.radius[i] = r
    m = particle_density * 4.0 / 3.0 * wp.pi * r * r * r
    grains.inv_mass[i] = 1.0 / m
    grains.inv_inertia[i] = 1.0 / (0.4 * m * r * r)
    lists.count[i] = 0  # no history survives a reset
    lists.active[i] = 0
    for k in range(NUM_WALLS):
        lists.wall_tspring[k, i] = wp.vec3(0.0)
        lists.wall_rspring[k, i] = wp.vec3(0.0)
    lists.wall_active[i] = 0
    sleep.quiet_steps[i] = 0  # awake: a new bed sleeps again only once it has been quiet for sleep.after substeps


@wp.kernel
def clear_env_counters_kernel(env_mask: wp.array(dtype=wp.int32), counters: HealthCounters, rebuild: RebuildState):
    """A restored env: its health counters to 0, and its grid and lists due."""
    e = wp.tid()
    if env_mask[e] != 0:
        counters.out_of_bed[e] = 0
        counters.overflow[e] = 0
        counters.skin_violation[e] = 0
        rebuild.due[e] = REBUILD_ALL


# --------------------------------------------------------------------------------------------------
# host class
# --------------------------------------------------------------------------------------------------
class SoilDEM:
    """Soil particles of ``num_envs`` envs, ``particles_per_env`` each (see module docstring).

    Args:
        num_envs, particles_per_env: batch layout.
        material: :class:`rockrl.sim.materials.SoilMaterial` (radius, density, contact materials, dt).
        bed_cfg: ``x_min, x_max, y_half_width, depth, surface_z`` (m); bottom at surface_z - depth.
        sim_cfg: the ``sim`` group, whole or in part (a dict such as ``{"neighbor": {"skin": 1.0}}``): merged
            onto the composed default (rockrl.config.complete), so what it leaves out is what ships. Reads
            ``neighbor.*`` (skin, max_neighbors, max_speed, check_interval, reset_share, grid_height), ``sleep.*``
            (enabled, speed, after), ``blocks_per_sm`` and ``gravity`` (m/s^2, the default of ``gravity``).
        device: Warp device string.
        dt: substep (s); default ``material.stable_dt``.
        gravity: (m/s^2) vector, default (0, 0, -``sim.gravity``); a tilted vector realises an incline.
        allow_sleep: False keeps ``sim.sleep`` off whatever the config says (bed generation: a bed settles in full).

    Arrays (Warp, on ``device``; N = num_envs * particles_per_env): ``pos, vel, omega, force, torque``
    vec3 (N,) [m, m/s, rad/s, N, N m]; ``radius, inv_mass, inv_inertia`` float32 (N,) [m, 1/kg, 1/(kg m^2)];
    Verlet lists ``nbr_index`` int32 (max_neighbors, N), ``nbr_count`` (N,), histories ``nbr_tspring``
    [m], ``nbr_rspring`` [rad] vec3 (max_neighbors, N), ``wall_tspring/wall_rspring`` (5, N), their int32 bit
    masks ``nbr_active`` / ``wall_active`` (N,) (bit set = that history may be non-zero; anything that writes a
    non-zero history from outside must set it, or rebuild, which marks every carried slot);
    per-env int32 counters ``out_of_bed_count, overflow_count, skin_violation_count`` and the rebuild's
    ``rebuild_due`` flags (num_envs,).
    Per-env float32 (num_envs,) ``friction_scale``, ``cohesion_scale``, ``rolling_scale`` (-): multipliers of the
    soil-soil Coulomb friction, cohesion force and rolling friction, 1.0 by default (domain randomisation writes the
    first two on reset, the calibration fit all three); the kernels read them as the struct ``scales``.

    Kernel arguments (the structs above, built at construction over these arrays; their scalars are fixed then):
    ``grains``, ``lists``, ``box``, ``grid``, ``rebuild_state``, ``sleep``, ``dashpots``, ``counters``, and
    ``wake_zones`` / ``body_hist`` (set_wake_zones, set_body_histories). The contact materials, ``gravity``, ``drag``
    and ``dt`` are read at each launch.
    """

    def __init__(self, num_envs: int, particles_per_env: int, material, bed_cfg, sim_cfg=None,
                 device: str = "cpu", dt: float | None = None, gravity=None, allow_sleep: bool = True):
        init_warp()
        compile_notice(device)
        require(int(num_envs) >= 1, "sim.num_envs", "must be >= 1", num_envs)
        require(int(particles_per_env) >= 1, "particles_per_env", "must be >= 1", particles_per_env)
        self.device = device
        self.num_envs = int(num_envs)
        self.particles_per_env = int(particles_per_env)
        self.num_particles = self.num_envs * self.particles_per_env
        self.material = material
        self.dt = float(dt) if dt is not None else float(material.stable_dt)
        require(self.dt > 0, "sim.dt", "must be > 0", self.dt)
        self.drag = 0.0  # 1/s, extra viscous drag (settling only)

        # bed geometry
        self.x_min = float(bed_cfg["x_min"])
        self.x_max = float(bed_cfg["x_max"])
        self.y_half = float(bed_cfg["y_half_width"])
        self.depth = float(bed_cfg["depth"])
        self.surface_z = float(bed_cfg["surface_z"])
        require(self.x_max > self.x_min, "sim.bed.x_max", "must be > x_min", self.x_max)
        require(self.y_half > 0, "sim.bed.y_half_width", "must be > 0", self.y_half)
        require(self.depth > 0, "sim.bed.depth", "must be > 0", self.depth)
        self.z_bottom = self.surface_z - self.depth

        # contact materials (attributes so tests/calibration may replace them)
        self.soil_soil = material.soil_soil
        self.soil_ground = material.soil_ground
        self.soil_wall = material.soil_wall

        # neighbour search parameters
        sim = complete(sim_cfg, "sim")
        self.gravity = wp.vec3(*[float(g) for g in ((0.0, 0.0, -float(sim.gravity)) if gravity is None else gravity)])
        nb = sim.neighbor
        self.skin = float(nb.skin) * material.particle_radius
        self.max_neighbors = int(nb.max_neighbors)
        require(self.skin > 0, "sim.neighbor.skin", "must be > 0", self.skin)
        require(self.max_neighbors >= 1, "sim.neighbor.max_neighbors", "must be >= 1", self.max_neighbors)
        require(self.max_neighbors <= MAX_NEIGHBORS_LIMIT, "sim.neighbor.max_neighbors",
                f"must be <= {MAX_NEIGHBORS_LIMIT} (rockrl.sim.dem.MAX_NEIGHBORS_LIMIT, the per-thread list "
                "of the rebuild kernel)", self.max_neighbors)
        # every check_interval substeps, the envs where a grain moved more than rebuild_trigger from its reference
        # get new lists (rebuild_neighbors). A grain flagged by the integration of substep k is rebuilt by the check
        # at k + c at the latest (c = check_interval), so the forces of k + 1 .. k + c - 1 still use its old list,
        # after at most c - 1 more moves at max_speed: rebuild_trigger leaves room for those, so no force sees a
        # grain beyond skin/2 of where its list was built. At c = 1 that is skin/2 itself: the next forces have the
        # new list. In a due env only the grains that moved past reset_distance get a new reference, and only the
        # lists within reach of those are rebuilt: a resting part of the env keeps its lists
        max_speed = float(nb.max_speed)
        self.check_interval = int(nb.check_interval)
        require(self.check_interval >= 1, "sim.neighbor.check_interval", "must be >= 1", self.check_interval)
        self.rebuild_trigger = 0.5 * self.skin - max_speed * self.dt * (self.check_interval - 1)
        require(self.rebuild_trigger > 0.0, "sim.neighbor.check_interval", "too long: a grain at neighbor.max_speed "
                f"would pass skin/2 within it (at most {math.ceil(0.5 * self.skin / (max_speed * self.dt))})",
                self.check_interval)
        # a due env renews the reference of each grain that moved more than this share of the trigger from it
        # (1: only the grains past it; lower also takes the slower ones, which would be due soon)
        reset_share = float(nb.reset_share)
        require(0.0 < reset_share <= 1.0, "sim.neighbor.reset_share", "must be in (0, 1]", reset_share)
        self.reset_distance = reset_share * self.rebuild_trigger
        self.cell_size = 2.0 * material.max_radius + material.cohesion_gap + self.skin
        self.cutoff_extra = material.cohesion_gap + self.skin
        grid_height = float(self.depth + 1.0 if nb.grid_height is None else nb.grid_height)
        self.grid_origin = wp.vec3(self.x_min, -self.y_half, self.z_bottom)
        self.nx = max(1, int(math.ceil((self.x_max - self.x_min) / self.cell_size)))
        self.ny = max(1, int(math.ceil(2.0 * self.y_half / self.cell_size)))
        self.nz = max(1, int(math.ceil(grid_height / self.cell_size)))
        self.cells_per_env = self.nx * self.ny * self.nz
        # per-env key range: the cells, the end slot of the last one, padded to whole scan tiles
        self.cell_stride = (self.cells_per_env // GRID_TILE + 1) * GRID_TILE
        require(self.num_envs * self.cell_stride < 2**31 - 1, "sim.num_envs", "grid too large for int32 keys",
                self.num_envs)

        n, s, d = self.num_particles, self.max_neighbors, device
        z3 = lambda: wp.zeros(n, dtype=wp.vec3, device=d)  # noqa: E731
        self.pos, self.vel, self.omega = z3(), z3(), z3()
        self.force, self.torque = z3(), z3()
        self.pos_at_rebuild = z3()
        self.radius = wp.full(n, material.particle_radius, dtype=float, device=d)
        m0 = material.mass_of(material.particle_radius)
        self.inv_mass = wp.full(n, 1.0 / m0, dtype=float, device=d)
        self.inv_inertia = wp.full(n, 1.0 / (0.4 * m0 * material.particle_radius**2), dtype=float, device=d)
        self.nbr_index = wp.zeros((s, n), dtype=wp.int32, device=d)
        self.nbr_count = wp.zeros(n, dtype=wp.int32, device=d)
        self.nbr_tspring = wp.zeros((s, n), dtype=wp.vec3, device=d)
        self.nbr_rspring = wp.zeros((s, n), dtype=wp.vec3, device=d)
        self.wall_tspring = wp.zeros((NUM_WALLS, n), dtype=wp.vec3, device=d)
        self.wall_rspring = wp.zeros((NUM_WALLS, n), dtype=wp.vec3, device=d)
        # per-particle bit masks: bit s (list slot) / k (wall) set = that history may be non-zero; clear = it is
        # zero (kept so by every writer), which lets the force kernel skip the history of pairs out of contact
        self.nbr_active = wp.zeros(n, dtype=wp.int32, device=d)
        self.wall_active = wp.zeros(n, dtype=wp.int32, device=d)
        # the grid (rebuild_neighbors): per grain its cell key and rank in the cell, per cell its count (0 between
        # rebuilds) and first sorted slot, the grains in cell order
        self._cell_key = wp.zeros(n, dtype=wp.int32, device=d)
        self._cell_rank = wp.zeros(n, dtype=wp.int32, device=d)
        self._cell_count = wp.zeros(self.num_envs * self.cell_stride, dtype=wp.int32, device=d)
        self._cell_first = wp.zeros(self.num_envs * self.cell_stride, dtype=wp.int32, device=d)
        self._sorted_index = wp.zeros(n, dtype=wp.int32, device=d)
        self._sorted_sphere = wp.zeros(n, dtype=wp.vec4, device=d)  # (x, y, z, r) of the grain in each sorted slot
        # per cell, the generation of the env's last rebuild in which a reference moved into or out of it; per env,
        # its rebuild generation (a stamp of an earlier one reads as clean)
        self._cell_moved = wp.zeros(self.num_envs * self.cell_stride, dtype=wp.int32, device=d)
        self._rebuild_gen = wp.zeros(self.num_envs, dtype=wp.int32, device=d)
        self.list_builds = wp.zeros(n, dtype=wp.int32, device=d)  # per grain, the lists built for it (diagnostics)
        e = self.num_envs
        self.out_of_bed_count = wp.zeros(e, dtype=wp.int32, device=d)
        self.overflow_count = wp.zeros(e, dtype=wp.int32, device=d)
        self.skin_violation_count = wp.zeros(e, dtype=wp.int32, device=d)
        self._health = wp.zeros(e, dtype=wp.int32, device=d)
        self._mask_int = wp.zeros(e, dtype=wp.int32, device=d)
        self.rebuild_due = wp.zeros(e, dtype=wp.int32, device=d)  # env flagged by integrate (REBUILD_DUE, REBUILD_ALL)
        # per-env multipliers of the soil-soil Coulomb friction, cohesion force (domain randomisation,
        # rockrl.task.randomization) and rolling friction (the calibration fit); 1.0 = the material as configured,
        # bitwise. Write them with assign(): the kernels read them through self.scales
        self.friction_scale = wp.ones(e, dtype=float, device=d)
        self.cohesion_scale = wp.ones(e, dtype=float, device=d)
        self.rolling_scale = wp.ones(e, dtype=float, device=d)
        self.scales = make_struct(SoilScales, friction=self.friction_scale, cohesion=self.cohesion_scale,
                                  rolling=self.rolling_scale)
        # sim.contact_damping (the material carries it, so every SoilDEM of it agrees): explicit (default) |
        # implicit (linearly implicit dashpots, rockrl.sim.contact); D_i accumulated by the force kernel
        mode = str(getattr(material, "contact_damping", "explicit"))
        require(mode in CONTACT_DAMPING_MODES, "sim.contact_damping", f"must be one of {CONTACT_DAMPING_MODES}", mode)
        self.implicit_damping = 1 if mode == "implicit" else 0
        nd = n if self.implicit_damping else 1
        self.damp_lin = wp.zeros(nd, dtype=float, device=d)
        self.damp_ang = wp.zeros(nd, dtype=float, device=d)
        # sim.sleep: grains quiet (|v| and |omega| r below sleep.speed) for sleep.after consecutive substeps sleep:
        # the force kernel skips them (4 B per neighbour read to check for a moving one) and integrate leaves them
        # at rest, until a list neighbour moves or a wake zone (set_wake_zones: the bodies) reaches them.
        sl = sim.sleep
        enabled = bool(sl.enabled) and allow_sleep
        self.sleep_speed = float(sl.speed)
        self.sleep_after = int(sl.after) if enabled else 0  # 0 = off, what the kernels test
        if enabled:
            require(self.sleep_speed > 0.0, "sim.sleep.speed", "must be > 0 (m/s)", self.sleep_speed)
            require(self.sleep_after >= 2, "sim.sleep.after", "must be >= 2 substeps", self.sleep_after)
        self.quiet_steps = wp.zeros(n, dtype=wp.int32, device=d)
        # with sleep on, the force kernel, the integrator and the world's soil-body kernels run over the awake grains
        # only (awake_ids[0:awake_count[0]]); with sleep off over every grain
        self.awake_list = 1 if enabled else 0
        # sim.blocks_per_sm: on a GPU the per-grain launches that most threads leave at once (over the awake list:
        # forces, integrate, the world's soil-body contacts; the rebuild of the due envs) as a grid of this many blocks
        # per SM, each thread looping over grains (Warp's grid-stride loop), so a grain skipped costs a loop test, not
        # a share of a block; 0 = one thread per grain. Which thread takes a grain changes, not what it computes
        per_sm = sim.blocks_per_sm
        require(isinstance(per_sm, int) and not isinstance(per_sm, bool) and per_sm >= 0, "sim.blocks_per_sm",
                "must be an integer >= 0", per_sm)
        dev = wp.get_device(d)
        self.sparse_max_blocks = per_sm * dev.sm_count if dev.is_cuda else 0
        self.awake_max_blocks = self.sparse_max_blocks if self.awake_list else 0  # the awake list's launches
        n_list = n if self.awake_list else 1
        self.awake_ids = wp.zeros(n_list, dtype=wp.int32, device=d)  # [0, awake_count[0]): the awake grains
        self.awake_count = wp.zeros(2, dtype=wp.int32, device=d)  # [awake, asleep]: see awake_scatter_kernel
        self.awake_flag = wp.zeros(n_list, dtype=wp.int32, device=d)  # per grain, 1 = awake this substep
        self.awake_rank = wp.zeros(n_list, dtype=wp.int32, device=d)  # its exclusive scan
        v0 = wp.zeros(1, dtype=wp.vec3, device=d)
        self.body_hist = make_struct(BodyHistories, active=wp.zeros(1, dtype=wp.int32, device=d), bucket_t=v0,
                                     bucket_r=v0, rock_t=v0, rock_r=v0)  # none registered: set_body_histories
        self._use_wake_zones(wp.zeros(1, dtype=wp.transform, device=d), wp.zeros(1, dtype=wp.vec3, device=d), 0)
        self._substep_count = 0
        self._build_kernel_args()

    def _build_kernel_args(self) -> None:
        """The kernels' argument structs, over the arrays above (which stay in place: set_state and the resets write
        into them) and the parameters fixed at construction."""
        self.grains = make_struct(Grains, particles_per_env=self.particles_per_env, pos=self.pos, vel=self.vel,
                                  omega=self.omega, radius=self.radius, inv_mass=self.inv_mass,
                                  inv_inertia=self.inv_inertia, force=self.force, torque=self.torque)
        self.lists = make_struct(ContactLists, max_neighbors=self.max_neighbors, index=self.nbr_index,
                                 count=self.nbr_count, tspring=self.nbr_tspring, rspring=self.nbr_rspring,
                                 active=self.nbr_active, wall_tspring=self.wall_tspring,
                                 wall_rspring=self.wall_rspring, wall_active=self.wall_active)
        self.box = make_struct(BedBox, x_min=self.x_min, x_max=self.x_max, y_half=self.y_half, z_bottom=self.z_bottom)
        self.grid = make_struct(NeighborGrid, origin=self.grid_origin, cell_size=self.cell_size,
                                inv_cell=1.0 / self.cell_size, nx=self.nx, ny=self.ny, nz=self.nz,
                                cell_stride=self.cell_stride, cutoff_extra=self.cutoff_extra,
                                max_radius=self.material.max_radius, cell_key=self._cell_key,
                                cell_rank=self._cell_rank, cell_count=self._cell_count, cell_first=self._cell_first,
                                cell_moved=self._cell_moved, sorted_index=self._sorted_index,
                                sorted_sphere=self._sorted_sphere)
        self.rebuild_state = make_struct(RebuildState, pos_at_rebuild=self.pos_at_rebuild,
                                         list_builds=self.list_builds, due=self.rebuild_due,
                                         generation=self._rebuild_gen, trigger=self.rebuild_trigger,
                                         reset_distance=self.reset_distance, half_skin=0.5 * self.skin)
        self.sleep = make_struct(SleepState, after=self.sleep_after, speed=self.sleep_speed,
                                 quiet_steps=self.quiet_steps, awake_flag=self.awake_flag, awake_rank=self.awake_rank,
                                 awake_ids=self.awake_ids, awake_count=self.awake_count)
        self.dashpots = make_struct(ImplicitDashpots, enabled=self.implicit_damping, damp_lin=self.damp_lin,
                                    damp_ang=self.damp_ang)
        self.counters = make_struct(HealthCounters, out_of_bed=self.out_of_bed_count, overflow=self.overflow_count,
                                    skin_violation=self.skin_violation_count)

    def set_wake_zones(self, frame: wp.array, half_extents: wp.array, zones_per_env: int) -> None:
        """Oriented boxes, ``zones_per_env`` per env (``frame``: wp.transform of the box centre, env-local;
        ``half_extents``: vec3, m), which no sleeping grain may overlap: a body that may touch soil must keep its
        reach inside one (the world: bucket and rock). The arrays are read at every substep, so their owner updates
        them in place."""
        n = self.num_envs * int(zones_per_env)
        require(frame.shape[0] == n and half_extents.shape[0] == n, "wake zones",
                "need num_envs * zones_per_env entries", (frame.shape, half_extents.shape))
        self._use_wake_zones(frame, half_extents, int(zones_per_env))

    def _use_wake_zones(self, frame: wp.array, half_extents: wp.array, zones_per_env: int) -> None:
        self.wake_frame, self.wake_half, self.zones_per_env = frame, half_extents, zones_per_env
        self.wake_zones = make_struct(WakeZones, per_env=zones_per_env, frame=frame, half=half_extents)

    def set_body_histories(self, active: wp.array, bucket_t: wp.array, bucket_r: wp.array, rock_t: wp.array,
                           rock_r: wp.array) -> None:
        """The world's per-grain soil-body contact histories (one slot per grain: tangential and rolling springs of
        the bucket and of the rock contact, and ``active``, their BODY_HIST_BUCKET | BODY_HIST_ROCK bits). A grain
        that sleeps on has them retired in the partition (a sleeper is out of every wake zone, so out of the bodies'
        reach), so the soil-body kernel can run over the awake grains only."""
        n = self.num_particles
        arrays = (active, bucket_t, bucket_r, rock_t, rock_r)
        require(all(a.shape[0] == n for a in arrays), "body histories", "need one entry per grain",
                [a.shape for a in arrays])
        self.body_hist = make_struct(BodyHistories, active=active, bucket_t=bucket_t, bucket_r=bucket_r,
                                     rock_t=rock_t, rock_r=rock_r)

    @property
    def sleep_enabled(self) -> bool:
        return self.sleep_after > 0

    def asleep_mask(self) -> np.ndarray:
        """Per grain, whether it is asleep now (host copy, shape (num_envs * P,); all False with sleep off)."""
        if not self.sleep_enabled:
            return np.zeros(self.num_particles, dtype=bool)
        return self.quiet_steps.numpy() >= self.sleep_after

    def due_rebuilds(self) -> int:
        """The due-env rebuilds so far, summed over envs (each advances its env's rebuild generation; host copy;
        diagnostics: with ``list_builds``, how a rebuild's work is spread)."""
        return int(self._rebuild_gen.numpy().astype(np.int64).sum())

    def sleeping_share(self) -> np.ndarray:
        """Per-env share of the grains asleep now (host copy; diagnostics)."""
        return self.asleep_mask().reshape(self.num_envs, -1).mean(axis=1)

    def sleeping_warp_share(self, lanes: int = 32) -> float:
        """Share of the groups of ``lanes`` consecutive grains (a CUDA warp of the force kernel) that are all asleep
        now (host copy; diagnostics). A warp with one awake lane runs the whole force path, so this, not
        :meth:`sleeping_share`, bounds what sleeping saves on a GPU. The last, partial group is dropped."""
        asleep = self.asleep_mask()
        n = asleep.size // lanes * lanes
        return float(asleep[:n].reshape(-1, lanes).all(axis=1).mean()) if n else 0.0

    # ---------------------------------------------------------------------------------------------
    def rebuild_neighbors(self, only_due: bool = False) -> None:
        """Rebuild the per-env grid and Verlet lists (history carried over by neighbour index); with ``only_due``
        the grid and lists of the envs flagged in ``rebuild_due`` only (then cleared), the others keep theirs."""
        n, d, due = self.num_particles, self.device, int(only_due)
        blocks = self.sparse_max_blocks if only_due else 0  # the threads of the envs not due leave at once
        grains, grid, rebuild = self.grains, self.grid, self.rebuild_state
        if only_due:
            wp.launch(rebuild_generation_kernel, self.num_envs, inputs=[self.rebuild_due, self._rebuild_gen], device=d)
        wp.launch(grid_count_kernel, n, inputs=[grains, grid, due, rebuild], max_blocks=blocks, device=d)
        wp.launch_tiled(grid_offsets_kernel, dim=[self.num_envs], inputs=[
            self._cell_count, self.particles_per_env, self.cell_stride, due, self.rebuild_due, self._cell_first],
            block_dim=int(GRID_TILE), device=d)
        wp.launch(grid_scatter_kernel, n, inputs=[grains, grid, due, rebuild], max_blocks=blocks, device=d)
        wp.launch(build_neighbors_kernel, n, inputs=[grains, grid, self.lists, due, rebuild, self.counters],
                  max_blocks=blocks, device=d)  # in place: no scratch lists, no copies
        if only_due:
            self.rebuild_due.zero_()

    def rebuild_scheduled(self, substep: int) -> bool:
        """Whether ``substep`` (a host count, so a captured sequence replays it) rebuilds the grid and lists of the
        envs that are due: every ``check_interval``."""
        return substep % self.check_interval == 0

    def rebuild_if_scheduled(self, substep: int) -> None:
        """The rebuild of ``substep``, if :meth:`rebuild_scheduled`."""
        if self.rebuild_scheduled(substep):
            self.rebuild_neighbors(only_due=True)

    def compute_forces(self) -> None:
        """Gravity + soil-soil + bottom/walls into ``force``/``torque`` (overwritten, no clear needed). With sleep on,
        the pushed wake and the sleep check first, then the list of awake grains, then the forces of those only."""
        n, d = self.num_particles, self.device
        if self.awake_list:
            # the grains that moved wake their sleeping list neighbours
            wp.launch(wake_neighbours_kernel, n, inputs=[self.lists, self.sleep], device=d)
            # the partition: flag (with the sleep check), exclusive scan, scatter
            wp.launch(sleep_flag_kernel, n, inputs=[self.grains, self.sleep, self.wake_zones, self.body_hist],
                      device=d)
            # CUB's device scan; under CUDA-graph capture its scratch becomes a graph allocation
            wp.utils.array_scan(self.awake_flag, self.awake_rank, inclusive=False)
            wp.launch(awake_scatter_kernel, n, inputs=[self.sleep], device=d)
        wp.launch(SOIL_FORCES_KERNELS[self.implicit_damping, self.awake_list], n, inputs=[
            self.grains, self.lists, self.soil_soil, self.soil_ground, self.soil_wall, self.scales, self.box,
            self.gravity, float(self.drag), self.dt, self.dashpots, self.sleep],
            max_blocks=self.awake_max_blocks, device=d)

    def integrate(self) -> None:
        """Semi-implicit Euler for v, omega, x from ``force``/``torque``; bed containment; skin check. With sleep on,
        over the awake list of the last ``compute_forces``."""
        wp.launch(INTEGRATE_KERNELS[self.awake_list], self.num_particles, inputs=[
            self.grains, self.box, self.dashpots, self.rebuild_state, self.sleep, self.counters, self.dt],
            max_blocks=self.awake_max_blocks, device=self.device)

    def substep(self) -> None:
        """Soil-only substep: the scheduled rebuild (``rebuild_if_scheduled``), forces, integrate.

        The rebuild schedule is a host counter, so a captured sequence of k * check_interval substeps
        replays exactly; a world that captures a control step schedules by its own substep index.
        """
        self.rebuild_if_scheduled(self._substep_count)
        self.compute_forces()
        self.integrate()
        self._substep_count += 1

    def simulate(self, num_substeps: int) -> None:
        for _ in range(int(num_substeps)):
            self.substep()

    # ---------------------------------------------------------------------------------------------
    def set_state(self, pos, vel=None, omega=None, radius=None) -> None:
        """Set every particle from numpy, shape (num_envs*P, 3) or (num_envs, P, 3); clears history."""
        n = self.num_particles
        pos = np.asarray(pos, dtype=np.float32).reshape(n, 3)
        vel = np.zeros((n, 3), np.float32) if vel is None else np.asarray(vel, np.float32).reshape(n, 3)
        omega = np.zeros((n, 3), np.float32) if omega is None else np.asarray(omega, np.float32).reshape(n, 3)
        if radius is None:
            radius = np.full(n, self.material.particle_radius, np.float32)
        radius = np.asarray(radius, dtype=np.float64).reshape(n)
        require(bool(np.all(radius > 0)), "soil.radius", "must be > 0")
        self._require_radii_fit(float(radius.max()), "soil.radius", "a radius")
        mass = self.material.particle_density * 4.0 / 3.0 * np.pi * radius**3
        self.pos.assign(pos)
        self.vel.assign(vel)
        self.omega.assign(omega)
        self.radius.assign(radius.astype(np.float32))
        self.inv_mass.assign((1.0 / mass).astype(np.float32))
        self.inv_inertia.assign((1.0 / (0.4 * mass * radius**2)).astype(np.float32))
        self.clear_history()
        self.rebuild_neighbors()
        self._substep_count = 1  # the list is fresh

    def _require_radii_fit(self, largest: float, key: str, what: str) -> None:
        """The grid's cell edge (2 r_max + gap + skin) and the list build's reach hold for radii up to the material's
        largest, r (1 + polydispersity): ``largest`` (m) above it is a ConfigError naming ``key``."""
        require(largest <= self.material.max_radius * (1.0 + 1e-6), key, f"{what} exceeds the material's largest, "
                f"{self.material.max_radius:.6g} m (radius x (1 + polydispersity))", largest)

    def clear_history(self) -> None:
        """Forget all contact history and health counters."""
        for a in (self.nbr_count, self.nbr_tspring, self.nbr_rspring, self.nbr_active, self.wall_tspring,
                  self.wall_rspring, self.wall_active, self.out_of_bed_count, self.overflow_count, self.skin_violation_count,
                  self.quiet_steps, self.list_builds):
            a.zero_()

    def state_numpy(self) -> dict:
        """Copy of pos, vel, omega (num_envs, P, 3) and radius (num_envs, P) on the host."""
        e, p = self.num_envs, self.particles_per_env
        return {
            "pos": self.pos.numpy().reshape(e, p, 3),
            "vel": self.vel.numpy().reshape(e, p, 3),
            "omega": self.omega.numpy().reshape(e, p, 3),
            "radius": self.radius.numpy().reshape(e, p),
        }

    def _as_int_mask(self, env_mask) -> wp.array:
        if env_mask.dtype == wp.bool:
            wp.launch(bool_to_int_kernel, self.num_envs, inputs=[env_mask, self._mask_int], device=self.device)
            return self._mask_int
        require(env_mask.dtype == wp.int32, "env_mask", "must be a wp.array of int32 or bool", env_mask.dtype)
        return env_mask

    def restore_envs(self, env_mask: wp.array, bank, bank_index: wp.array) -> None:
        """Copy bed ``bank_index[e]`` of ``bank`` into every env ``e`` with ``env_mask[e]`` set.

        History and health counters of those envs are cleared, then their grid and lists are rebuilt (with those of
        the envs already due; the others keep theirs). Device-side only: capturable.
        """
        require(bank.particles_per_env == self.particles_per_env, "bed_bank", "particles_per_env differs "
                f"from the soil's ({self.particles_per_env})", bank.particles_per_env)
        self._require_radii_fit(float(bank.radius.max()), "bed_bank", "a bed's radius (made for another material?)")
        mask = self._as_int_mask(env_mask)
        wp.launch(restore_particles_kernel, self.num_particles, inputs=[
            mask, bank_index, bank.size, bank.pos_wp, bank.vel_wp, bank.omega_wp, bank.radius_wp,
            float(self.material.particle_density), self.grains, self.lists, self.sleep], device=self.device)
        wp.launch(clear_env_counters_kernel, self.num_envs, inputs=[mask, self.counters, self.rebuild_state],
                  device=self.device)
        self.rebuild_neighbors(only_due=True)

    def health(self) -> wp.array:
        """Per-env int32 bit flags (HEALTH_*), evaluated now; counters accumulate since the last reset."""
        self._health.zero_()
        wp.launch(particle_health_kernel, self.num_particles, inputs=[self.grains, RUNAWAY_SPEED, self._health],
                  device=self.device)
        wp.launch(env_health_kernel, self.num_envs, inputs=[self.counters, self._health], device=self.device)
        return self._health

    # diagnostics (host side, not for the hot path) ------------------------------------------------
    def max_overlap(self) -> np.ndarray:
        """Per-env largest soil-soil or soil-bottom/wall overlap (m), from the current lists."""
        st = self.state_numpy()
        idx = self.nbr_index.numpy()
        cnt = self.nbr_count.numpy()
        pos = st["pos"].reshape(-1, 3)
        rad = st["radius"].reshape(-1)
        out = np.zeros(self.num_envs)
        for i in range(self.num_particles):
            e = i // self.particles_per_env
            js = idx[: cnt[i], i]
            if len(js):
                ov = rad[i] + rad[js] - np.linalg.norm(pos[i] - pos[js], axis=1)
                out[e] = max(out[e], ov.max())
        walls = np.stack([pos[:, 2] - self.z_bottom, pos[:, 0] - self.x_min, self.x_max - pos[:, 0],
                          pos[:, 1] + self.y_half, self.y_half - pos[:, 1]], axis=1)
        wall_ov = (rad[:, None] - walls).max(axis=1).reshape(self.num_envs, -1).max(axis=1)
        return np.maximum(out, wall_ov)
