"""The tissue model's step compiled (numba), for environments on the CPU.

On the CPU the batched step of :meth:`~mani_skill_cataract.tissue.model.TissueModel.step` is bound by its count of
array calls (about eighty, each 1.5-5 us inside an env step), not by its arithmetic. This is the same step, point by
point, in one call: the same sweep in the same substeps, the same cut and face-first tests, the same lookups, the
same blunt contact, indentation probes, stress and tearing (the docstring of :mod:`~mani_skill_cataract.tissue.model` says what they
are). The batched step stays the one for CUDA, where thousands of environments fill the device; tests drive both
through the same cuts and tears.

Compiled once per machine: numba caches the machine code next to this file (or in ``NUMBA_CACHE_DIR``), so only
the first process that steps a model pays the compilation (about 10 s).

The arithmetic is that of the batched step, but not bit for bit: this calls the C library's ``acos`` and ``sin``,
NumPy and torch their own vectorised ones, which differ in the last bit for some inputs. So a point within
rounding of a voxel's face, or a reach within rounding of a substep's length, may fall the other way; the tests'
walks of cuts, turns and tears come out identical.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always")
def _rotation(w, x, y, z, r):
    """The rotation matrix of unit quaternion wxyz into r (3, 3), by the usual formulas."""
    r[0, 0] = -2 * y * y - 2 * z * z + 1
    r[0, 1] = 2 * x * y - 2 * w * z
    r[0, 2] = 2 * x * z + 2 * w * y
    r[1, 0] = 2 * x * y + 2 * w * z
    r[1, 1] = -2 * x * x - 2 * z * z + 1
    r[1, 2] = 2 * y * z - 2 * w * x
    r[2, 0] = 2 * x * z - 2 * w * y
    r[2, 1] = 2 * y * z + 2 * w * x
    r[2, 2] = -2 * x * x - 2 * y * y + 1


@numba.njit(cache=True, inline="always")
def _key(x, y, z, origin, h, shape):
    """The voxel key ``c * nz + k`` of a world point, -1 outside the grid's box (as ``VoxelGrid.keys``)."""
    ci = math.floor((x - origin[0]) / h)
    cj = math.floor((y - origin[1]) / h)
    ck = math.floor((z - origin[2]) / h)
    if ci < 0 or cj < 0 or ck < 0 or ci >= shape[0] or cj >= shape[1] or ck >= shape[2]:
        return -1
    return int(ci) * (shape[1] * shape[2]) + int(cj) * shape[2] + int(ck)


@numba.njit(cache=True, inline="always")
def _key_off(p, r, o, origin, h, shape):
    """The voxel key of world point ``p`` (3,) moved by tool-frame offset ``o`` (3,) under rotation ``r``."""
    return _key(
        p[0] + (r[0, 0] * o[0] + r[0, 1] * o[1] + r[0, 2] * o[2]),
        p[1] + (r[1, 0] * o[0] + r[1, 1] * o[1] + r[1, 2] * o[2]),
        p[2] + (r[2, 0] * o[0] + r[2, 1] * o[1] + r[2, 2] * o[2]),
        origin,
        h,
        shape,
    )


@numba.njit(cache=True, inline="always")
def _remove(ids, runs, n, env_bit0, bit_masks, removed, counts, run_label, out_bits, n_out):
    """Remove the intact voxels among the first ``n`` looked-up ``ids``, counting them by label into ``counts``
    and listing their bits in ``out_bits`` from ``n_out`` on; returns the new ``n_out``."""
    for c in range(n):
        if ids[c] < 0:
            continue
        bit = env_bit0 + ids[c]
        word, mask = bit >> 5, bit_masks[bit & 31]
        if (removed[word] & mask) == 0:
            removed[word] |= mask
            counts[run_label[runs[c]]] += 1
            out_bits[n_out] = bit
            n_out += 1
    return n_out


@numba.njit(cache=True)
def _find(keys, n, nz, col_run, col_k_lo, col_k_hi, run_key, run_length, run_id0, search_steps, last_run, ids, runs):
    """Voxel ids (-1 where no stored voxel) and runs of the first ``n`` voxel keys, into ``ids`` and ``runs`` (as
    ``VoxelGrid.find``). One loop over gathered keys: as a function called per point, the same lookup ran ~10x
    slower."""
    for m in range(n):
        key = keys[m]
        ids[m] = -1
        if key < 0:
            continue
        col = key // nz
        k = key - col * nz
        if k < col_k_lo[col] or k >= col_k_hi[col]:
            continue
        run = np.int64(col_run[col])
        for i in range(search_steps.shape[0]):  # to the column's last run that starts at or before the key
            cand = min(run + search_steps[i], last_run)
            # Branch-free: which way a step goes is a coin toss to the CPU; with a branch here, lookups of random
            # keys ran 6-20x slower in a micro-benchmark.
            run += (cand - run) * np.int64(run_key[cand] <= key)
        offset = key - run_key[run]
        if 0 <= offset < run_length[run]:
            ids[m], runs[m] = run_id0[run] + offset, run


@numba.njit(cache=True, nogil=True)
def step(
    pose_before,
    pose_after,
    h,
    edge,
    lead_x,
    lead_y,
    corners,
    blunt,
    blunt_area,
    edge_reach,
    box_lo,
    box_hi,
    origin,
    shape,
    col_run,
    col_k_lo,
    col_k_hi,
    run_key,
    run_length,
    run_id0,
    run_label,
    search_steps,
    last_run,
    bits_per_env,
    bit_masks,
    removed,
    cut_count,
    torn_count,
    step_cut,
    step_torn,
    stress,
    indentation,
    elastic_limit,
    probe_count,
    probe_offsets,
    probe_step,
    tear_offsets,
    clear_step,
):
    """One control step of ``B`` environments, in place on the state arrays.

    Poses are (B, 7) float64 C-contiguous p + wxyz q of the blade tip; ``edge`` (K, 3), ``corners`` (3, 3) and ``blunt`` (M, 3) tool-frame
    samples; ``removed`` the flat bit words of all envs; counts, ``stress`` and ``indentation`` (B,
    labels); ``probe_offsets`` (P, 3) the tool-frame indentation probes, nearest first, four to a distance, of which
    a tissue's first ``4 * probe_count[label]`` count; ``tear_offsets`` (Q, 3) the tool-frame patch a tearing
    sample tears. ``clear_step``: zero the step counts, stress and indentation
    first (the last step wrote them; a step nowhere near writes none).

    Returns (-1, empty) when the blade is nowhere near the grid (nothing is written but that clearing), else (0, bits)
    with the bits
    (``env * bits_per_env + id``) the step removed: the cut ones, then the torn ones, each sorted.
    """
    n_env, n_edge, n_blunt = pose_before.shape[0], edge.shape[0], blunt.shape[0]
    nz = shape[2]
    if clear_step:
        step_cut[:] = 0
        step_torn[:] = 0
        stress[:] = 0.0
        indentation[:] = 0.0
    # Nowhere near: no edge point moves farther than the tip's shift plus the turn times the edge's reach, so the
    # step is a no-op unless the edges' triangle (tip, shoulders) at either pose comes that near the box.
    half_turn, env_reach = np.empty(n_env), np.empty(n_env)
    reach = 0.0
    for b in range(n_env):
        dot = 0.0
        for i in range(4):
            dot += pose_before[b, 3 + i] * pose_after[b, 3 + i]
        half_turn[b] = math.acos(min(abs(dot), 1.0))
        d = 0.0
        for i in range(3):
            s = pose_after[b, i] - pose_before[b, i]
            d += s * s
        env_reach[b] = math.sqrt(d) + half_turn[b] * (2 * edge_reach)
        reach = max(reach, env_reach[b])
    margin = reach + h
    r = np.empty((3, 3))
    near = False
    for b in range(n_env):
        for pose in (pose_before, pose_after):
            _rotation(pose[b, 3], pose[b, 4], pose[b, 5], pose[b, 6], r)
            inside = True
            for i in range(3):
                lo, hi = math.inf, -math.inf
                for c in range(3):
                    v = pose[b, i] + (r[i, 0] * corners[c, 0] + r[i, 1] * corners[c, 1] + r[i, 2] * corners[c, 2])
                    lo, hi = min(lo, v), max(hi, v)
                inside = inside and hi >= box_lo[i] - margin and lo <= box_hi[i] + margin
            near = near or inside
    if not near:
        return -1, np.empty(0, np.int64)

    substeps = max(1, int(math.ceil(reach / (h / 2))))  # the most any env takes
    n_patch = tear_offsets.shape[0]
    cut_bits, torn_bits = np.empty(n_env * substeps * n_edge, np.int64), np.empty(n_env * n_blunt * n_patch, np.int64)
    n_cut = n_torn = 0
    prev, cur = np.empty((n_edge, 3)), np.empty((n_edge, 3))
    # Keys of the edge points that cut at the last substep and at this one (-2 where they did not): an edge point
    # stays in a voxel for a substep or two and neighbours share voxels, so a key equal to the point's at the last
    # substep or to its neighbour's is skipped (that voxel is removed already, or is no tissue).
    last_keys, keys = np.empty(n_edge, np.int64), np.empty(n_edge, np.int64)
    base = np.empty(3)
    q0, q1, q = np.empty(4), np.empty(4), np.empty(4)
    tearing = np.empty(n_blunt, np.int64)
    patch_keys, patch_ids, patch_runs = (
        np.empty(n_patch, np.int64),
        np.empty(n_patch, np.int64),
        np.empty(n_patch, np.int64),
    )
    blunt_pts = np.empty((n_blunt, 3))
    n_probe = probe_offsets.shape[0]
    probe_keys, probe_ids, probe_runs = (
        np.empty(n_probe, np.int64),
        np.empty(n_probe, np.int64),
        np.empty(n_probe, np.int64),
    )
    # An env's keys to look up: its sweep's cutting points, then its blunt samples.
    lookup = np.empty(substeps * n_edge + n_blunt, np.int64)
    ids, runs = np.empty_like(lookup), np.empty_like(lookup)
    for b in range(n_env):
        env_bit0 = b * bits_per_env
        dot = 0.0
        for i in range(4):
            q0[i], q1[i] = pose_before[b, 3 + i], pose_after[b, 3 + i]
            dot += q0[i] * q1[i]
        if dot < 0:  # the shorter way round
            for i in range(4):
                q1[i] = -q1[i]
        theta = half_turn[b]
        sin_theta = math.sin(theta)
        # Cuts: the edges swept in substeps of at most half a voxel, the env's own count of them (as the batched
        # step's fractions, s / that count).
        env_substeps = max(1, int(math.ceil(env_reach[b] / (h / 2))))
        last_keys[:] = -2
        n_lookup = 0
        for s in range(env_substeps + 1):
            t = s / env_substeps
            w0, w1 = 1.0 - t, t
            if sin_theta >= 1e-9:
                w0, w1 = math.sin(w0 * theta) / sin_theta, math.sin(w1 * theta) / sin_theta
            norm = 0.0
            for i in range(4):
                q[i] = w0 * q0[i] + w1 * q1[i]
                norm += q[i] * q[i]
            norm = math.sqrt(norm)
            _rotation(q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm, r)
            for i in range(3):
                base[i] = pose_before[b, i] + t * (pose_after[b, i] - pose_before[b, i])
            for k in range(n_edge):
                for i in range(3):
                    cur[k, i] = base[i] + (r[i, 0] * edge[k, 0] + r[i, 1] * edge[k, 1] + r[i, 2] * edge[k, 2])
            if s > 0:
                left = -2
                for k in range(n_edge):
                    keys[k] = -2
                    dx, dy, dz = cur[k, 0] - prev[k, 0], cur[k, 1] - prev[k, 1], cur[k, 2] - prev[k, 2]
                    # The motion in the blade's frame (r transposed); an edge leads where it moves outward across
                    # its edge, and edge first rather than face first (|lz| <= |(lx, ly)|).
                    lx = r[0, 0] * dx + r[1, 0] * dy + r[2, 0] * dz
                    ly = r[0, 1] * dx + r[1, 1] * dy + r[2, 1] * dz
                    lz = abs(r[0, 2] * dx + r[1, 2] * dy + r[2, 2] * dz)
                    if not lx * lead_x[k] > ly * lead_y[k] or (
                        lz > max(abs(lx), abs(ly)) and lz * lz > lx * lx + ly * ly
                    ):
                        left = -2
                        continue
                    key = _key(cur[k, 0], cur[k, 1], cur[k, 2], origin, h, shape)
                    keys[k] = key
                    repeated = key == left or key == last_keys[k]
                    left = key
                    if not repeated:
                        lookup[n_lookup] = key
                        n_lookup += 1
                last_keys, keys = keys, last_keys
            prev, cur = cur, prev
        n_sweep = n_lookup
        # The blunt parts at the new pose (r is the last substep's rotation).
        for m in range(n_blunt):
            x = pose_after[b, 0] + (r[0, 0] * blunt[m, 0] + r[0, 1] * blunt[m, 1] + r[0, 2] * blunt[m, 2])
            y = pose_after[b, 1] + (r[1, 0] * blunt[m, 0] + r[1, 1] * blunt[m, 1] + r[1, 2] * blunt[m, 2])
            z = pose_after[b, 2] + (r[2, 0] * blunt[m, 0] + r[2, 1] * blunt[m, 1] + r[2, 2] * blunt[m, 2])
            blunt_pts[m, 0], blunt_pts[m, 1], blunt_pts[m, 2] = x, y, z
            lookup[n_lookup] = _key(x, y, z, origin, h, shape)
            n_lookup += 1
        _find(lookup, n_lookup, nz, col_run, col_k_lo, col_k_hi, run_key,
              run_length, run_id0, search_steps, last_run, ids, runs)  # fmt: skip
        n_cut = _remove(ids, runs, n_sweep, env_bit0, bit_masks, removed, step_cut[b], run_label, cut_bits, n_cut)
        # Blunt contact: samples in intact tissue (after the cuts) indent it by their distance to free space.
        n_contact = 0
        for m in range(n_blunt):
            if ids[n_sweep + m] < 0:
                continue
            bit = env_bit0 + ids[n_sweep + m]
            if (removed[bit >> 5] & bit_masks[bit & 31]) != 0:
                continue
            label = run_label[runs[n_sweep + m]]
            n = 4 * probe_count[label]
            for p in range(n):
                probe_keys[p] = _key_off(blunt_pts[m], r, probe_offsets[p], origin, h, shape)
            _find(probe_keys, n, nz, col_run, col_k_lo, col_k_hi, run_key,
                  run_length, run_id0, search_steps, last_run, probe_ids, probe_runs)  # fmt: skip
            depth = math.inf
            for p in range(n):
                free = probe_ids[p] < 0
                if not free:
                    pb = env_bit0 + probe_ids[p]
                    free = (removed[pb >> 5] & bit_masks[pb & 31]) != 0
                if free:
                    depth = (p // 4 + 1.0) * probe_step - probe_step / 2 + h / 2
                    break
            load = min(depth, elastic_limit[label])
            stress[b, label] += blunt_area[m] * load
            indentation[b, label] = max(indentation[b, label], load)
            if depth == math.inf:  # no free space within the limit's probes: past the elastic limit, tears
                tearing[n_contact] = m
                n_contact += 1
        for c in range(n_contact):  # tears, once every sample has probed this step's tissue: each its patch
            m = tearing[c]
            for e in range(n_patch):
                patch_keys[e] = _key_off(blunt_pts[m], r, tear_offsets[e], origin, h, shape)
            _find(patch_keys, n_patch, nz, col_run, col_k_lo, col_k_hi, run_key,
                  run_length, run_id0, search_steps, last_run, patch_ids, patch_runs)  # fmt: skip
            n_torn = _remove(
                patch_ids, patch_runs, n_patch, env_bit0, bit_masks, removed, step_torn[b], run_label, torn_bits, n_torn
            )
    for b in range(n_env):
        for label in range(cut_count.shape[1]):
            cut_count[b, label] += step_cut[b, label]
            torn_count[b, label] += step_torn[b, label]
    return 0, np.concatenate((np.sort(cut_bits[:n_cut]), np.sort(torn_bits[:n_torn])))
