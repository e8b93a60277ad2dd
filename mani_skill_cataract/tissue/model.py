"""The cut model: the keratome's sharp edge cuts voxels, its blunt parts press on them and, past a threshold, tear.

Per environment the state is one bit per stored voxel (removed or not) plus cumulative counts. Each control step,
:meth:`TissueModel.step` takes the blade-tip poses before and after the step and:

1. **cuts**: the two sharp front edges (tip to shoulders) are swept from the old pose to the new one in substeps
   of at most half a voxel (so a fast move cannot tunnel through a thin layer); a voxel an edge point passes
   through is cut when that edge leads the motion (the point moves outward across its edge, in the blade's
   plane) rather than being pressed face first (motion more normal to the blade's face than along it);
2. **presses**: at the new pose, the blunt parts (the blade's mid-plane behind the edges, the shaft) are sampled;
   samples inside intact tissue are blunt contact. A clean incision leaves none, since the body of the blade
   follows its edges through the slit they cut. The **stress** of a tissue is the volume of blade (m^3) pressing
   into it: each sample stands for its share of the blade's volume;
3. **tears**: where a tissue's stress exceeds its threshold (:data:`TEAR_THRESHOLD_M3`), the voxels under the
   pressing samples are removed and counted as torn.

Removed voxels no longer resist the blade. Everything is batched torch on the env's device.
"""
from __future__ import annotations

import math

import numpy as np
import torch

from mani_skill_cataract.agents.keratome.blade import BladeGeometry
from mani_skill_cataract.anatomy.tissue import Tissue
from mani_skill_cataract.tissue.grid import VoxelGrid

NUM_LABELS = len(Tissue)
BLUNT_SPACING_M = 0.1e-3  # blunt parts are sampled this finely (or at the voxel size, if coarser)
EDGE_CLEARANCE_M = 0.03e-3  # blunt samples keep this far (or a voxel) from the sharp edges

# Volume of blade (m^3) that may press into a tissue before it tears: soft, thin or delicate tissue tears
# first. About 0.02 mm^3 is the blade's 0.12 mm thickness pressed flat over 0.17 mm^2 of corneal stroma.
TEAR_THRESHOLD_M3 = {
    Tissue.CORNEA_EPITHELIUM: 0.005e-9,
    Tissue.CORNEA_BOWMAN: 0.01e-9,
    Tissue.CORNEA_STROMA: 0.02e-9,
    Tissue.CORNEA_ENDOTHELIUM: 0.005e-9,
    Tissue.LIMBUS: 0.03e-9,
    Tissue.SCLERA: 0.04e-9,
    Tissue.VEIN: 0.002e-9,
    Tissue.ARTERY: 0.002e-9,
    Tissue.IRIS: 0.005e-9,
    Tissue.LENS_CAPSULE: 0.003e-9,
    Tissue.LENS: 0.01e-9,
    Tissue.OPTIC_NERVE: 0.04e-9,
}


def blade_samples(blade: BladeGeometry, voxel_size_m: float) -> dict[str, torch.Tensor]:
    """Tool-frame samples of the blade for a voxel size (float64 numpy -> torch).

    ``edge`` (K, 3) points along both sharp edges at most half a voxel apart, with ``edge_normal`` (K, 3) their
    outward in-plane normals; ``blunt`` (M, 3) mid-plane samples of the blunt parts with ``blunt_volume`` (M,)
    the blade volume (m^3) each stands for.
    """
    h = voxel_size_m
    edges = blade.sharp_edges  # (2, [tip, shoulder], 3)
    pts, normals = [], []
    for e, sign in ((edges[0], 1.0), (edges[1], -1.0)):
        d = e[1] - e[0]
        n = int(math.ceil(np.linalg.norm(d) / (h / 2))) + 1
        t = np.linspace(0.0, 1.0, n)[:, None]
        pts.append(e[0] + t * d)
        normal = np.array([abs(d[1]), sign * abs(d[0]), 0.0])  # in-plane, pointing away from the blade
        normals.append(np.broadcast_to(normal / np.linalg.norm(normal), (n, 3)))
    edge = np.concatenate(pts)
    edge_normal = np.concatenate(normals)
    edge_normal[np.all(np.abs(edge) < 1e-12, axis=1)] = [1.0, 0.0, 0.0]  # the tip leads straight ahead

    s = max(h, BLUNT_SPACING_M)
    clear = max(h, EDGE_CLEARANCE_M)
    xs = np.arange(blade.rear_x_m + s / 2, 0.0, s)
    ys = np.arange(-blade.half_width_m + s / 2, blade.half_width_m, s)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    gx, gy = gx.ravel(), gy.ravel()
    tan = math.tan(blade.tip_half_angle_rad)
    # Inside the plate and behind the front edges by the clearance (distance to the edge line y = -x tan).
    edge_dist = (-gx * tan - np.abs(gy)) * math.cos(blade.tip_half_angle_rad)
    keep = (np.abs(gy) <= blade.half_width_m) & (edge_dist >= clear)
    gx, gy = gx[keep], gy[keep]
    plate = np.stack([gx, gy, np.zeros_like(gx)], 1)
    plate_vol = s * s * 2 * np.asarray(blade.blade_half_thickness_at(gx, gy))
    cap = blade.shaft_capsule
    n_shaft = int(math.ceil(np.linalg.norm(cap.p1 - cap.p0) / s))
    ts = (np.arange(n_shaft) + 0.5) / n_shaft
    shaft = cap.p0 + ts[:, None] * (cap.p1 - cap.p0)
    shaft_vol = np.full(n_shaft, math.pi * cap.radius_m**2 * np.linalg.norm(cap.p1 - cap.p0) / n_shaft)
    as_t = lambda a: torch.as_tensor(np.ascontiguousarray(a), dtype=torch.float64)  # noqa: E731
    return dict(
        edge=as_t(edge), edge_normal=as_t(edge_normal),
        blunt=as_t(np.concatenate([plate, shaft])), blunt_volume=as_t(np.concatenate([plate_vol, shaft_vol])),
    )


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) wxyz unit quaternions -> (..., 3, 3)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def slerp(q0: torch.Tensor, q1: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Spherical interpolation of (B, 4) quaternions at fractions t (S,) -> (B, S, 4)."""
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    theta = torch.acos(dot)[:, None]  # (B, 1, 1)
    t = t[None, :, None]
    sin = torch.sin(theta)
    small = sin < 1e-9
    w0 = torch.where(small, 1 - t, torch.sin((1 - t) * theta) / torch.where(small, torch.ones_like(sin), sin))
    w1 = torch.where(small, t, torch.sin(t * theta) / torch.where(small, torch.ones_like(sin), sin))
    q = w0 * q0[:, None] + w1 * q1[:, None]
    return q / q.norm(dim=-1, keepdim=True)


class TissueModel:
    """Cut state of ``num_envs`` environments sharing one voxel grid."""

    def __init__(self, grid: VoxelGrid, blade: BladeGeometry, num_envs: int, device: torch.device | str = "cpu",
                 tear_threshold_m3: dict | None = None):
        self.grid = grid.to(device)
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.samples = {k: v.to(self.device) for k, v in blade_samples(blade, grid.voxel_size_m).items()}
        thresholds = dict(TEAR_THRESHOLD_M3)
        thresholds.update(tear_threshold_m3 or {})
        self.tear_threshold_m3 = torch.full((NUM_LABELS,), math.inf, dtype=torch.float64, device=self.device)
        for label, value in thresholds.items():
            self.tear_threshold_m3[int(label)] = float(value)
        self.removed = torch.zeros(num_envs, grid.state_words, dtype=torch.int32, device=self.device)
        self.cut_count = torch.zeros(num_envs, NUM_LABELS, dtype=torch.int64, device=self.device)
        self.torn_count = torch.zeros_like(self.cut_count)
        self.step_cut = torch.zeros_like(self.cut_count)
        self.step_torn = torch.zeros_like(self.cut_count)
        self.stress_m3 = torch.zeros(num_envs, NUM_LABELS, dtype=torch.float64, device=self.device)
        self._step_removed: list[tuple[torch.Tensor, torch.Tensor]] = []
        self._edge_reach = float(self.samples["edge"].norm(dim=-1).max())
        lo = grid.origin_m.to(self.device)
        self._box = (lo, lo + torch.tensor(grid.shape, dtype=torch.float64, device=self.device) * grid.voxel_size_m)

    # ------------------------------------------------------------------------------------------- state
    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        idx = slice(None) if env_idx is None else env_idx
        for t in (self.removed, self.cut_count, self.torn_count, self.step_cut, self.step_torn, self.stress_m3):
            t[idx] = 0

    def is_removed(self, env: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        words = self.removed[env, ids >> 5]
        return ((words >> (ids & 31).to(torch.int32)) & 1).bool()

    def _remove(self, env: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """Remove the intact voxels among (env, id) pairs; returns the per-env, per-label counts removed."""
        counts = torch.zeros(self.num_envs, NUM_LABELS, dtype=torch.int64, device=self.device)
        if ids.numel() == 0:
            return counts
        n = self.grid.num_voxels
        key = torch.unique(env.to(torch.int64) * n + ids)
        env, ids = key // n, key % n
        fresh = ~self.is_removed(env, ids)
        env, ids = env[fresh], ids[fresh]
        if ids.numel() == 0:
            return counts
        self._step_removed.append((env, ids))
        # Distinct bits of one word add up to their OR (int32 wraps the sign bit as two's complement).
        word_key = env * self.grid.state_words + (ids >> 5)
        words, inverse = torch.unique(word_key, return_inverse=True)
        bits = torch.bitwise_left_shift(torch.ones_like(ids, dtype=torch.int32), (ids & 31).to(torch.int32))
        mask = torch.zeros(len(words), dtype=torch.int32, device=self.device).scatter_add_(0, inverse, bits)
        flat = self.removed.view(-1)
        flat[words] = flat[words] | mask
        labels = self.grid.labels(ids).to(torch.int64)
        counts.view(-1).scatter_add_(0, env * NUM_LABELS + labels, torch.ones_like(labels))
        return counts

    # ------------------------------------------------------------------------------------------- stepping
    def step(self, pose_before: torch.Tensor, pose_after: torch.Tensor) -> None:
        """Advance the cut state by one control step; poses are (B, 7) world p + wxyz q of the blade tip."""
        if self.device.type != "cpu":
            return self._step(pose_before, pose_after)
        # On the CPU the tensors here are small (thousands of elements): torch's thread pool only adds latency,
        # and next to PhysX's worker threads a lot of it (a step took 66 ms instead of 6 on 2 cores).
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        try:
            return self._step(pose_before, pose_after)
        finally:
            torch.set_num_threads(threads)

    def _step(self, pose_before: torch.Tensor, pose_after: torch.Tensor) -> None:
        p0, q0 = pose_before[:, :3].to(torch.float64), pose_before[:, 3:].to(torch.float64)
        p1, q1 = pose_after[:, :3].to(torch.float64), pose_after[:, 3:].to(torch.float64)
        edge, normal = self.samples["edge"], self.samples["edge_normal"]
        self.step_cut.zero_()
        self.step_torn.zero_()
        self.stress_m3.zero_()
        self._step_removed = []
        # No edge point moves farther than the tip's shift plus the turn times the edge's reach from the tip.
        turn = 2 * torch.acos((q0 * q1).sum(-1).abs().clamp(max=1.0))
        reach = float(((p1 - p0).norm(dim=-1) + turn * self._edge_reach).amax())
        ends = torch.stack([p0, p1], 1)[:, :, None] + torch.einsum("bsij,kj->bski", quat_to_matrix(torch.stack([q0, q1], 1)), edge)
        margin = reach + self.grid.voxel_size_m
        near = ((ends >= self._box[0] - margin) & (ends <= self._box[1] + margin)).all(-1).any()
        if not bool(near):
            return
        substeps = max(1, int(math.ceil(reach / (self.grid.voxel_size_m / 2))))
        t = torch.linspace(0.0, 1.0, substeps + 1, dtype=torch.float64, device=self.device)
        rot = quat_to_matrix(slerp(q0, q1, t))  # (B, S+1, 3, 3)
        pos = p0[:, None] + t[None, :, None] * (p1 - p0)[:, None]
        pts = pos[:, :, None] + torch.einsum("bsij,kj->bski", rot, edge)  # (B, S+1, K, 3)
        move = pts[:, 1:] - pts[:, :-1]
        local = torch.einsum("bsji,bskj->bski", rot[:, 1:], move)  # motion in the blade's frame
        lead = (local * normal).sum(-1)
        inplane = local[..., :2].norm(dim=-1)
        cuts = (lead > 0) & (local[..., 2].abs() <= inplane)
        ids = self.grid.lookup(pts[:, 1:][cuts])  # only where an edge leads
        env = torch.arange(self.num_envs, device=self.device)[:, None, None].expand_as(cuts)[cuts]
        hit = ids >= 0
        self.step_cut += self._remove(env[hit], ids[hit])

        # Blunt contact at the new pose.
        blunt = p1[:, None] + torch.einsum("bij,mj->bmi", rot[:, -1], self.samples["blunt"])
        bid = self.grid.lookup(blunt)
        benv = torch.arange(self.num_envs, device=self.device)[:, None].expand_as(bid)
        inside = bid >= 0
        contact = torch.zeros_like(inside)
        contact[inside] = ~self.is_removed(benv[inside], bid[inside])
        if bool(contact.any()):
            labels = torch.zeros_like(bid)
            labels[contact] = self.grid.labels(bid[contact]).to(torch.int64)
            vol = self.samples["blunt_volume"][None].expand_as(blunt[..., 0])
            self.stress_m3.view(-1).scatter_add_(0, (benv * NUM_LABELS + labels)[contact], vol[contact])
            tearing = contact & (self.stress_m3.gather(1, labels) > self.tear_threshold_m3[labels])
            self.step_torn += self._remove(benv[tearing], bid[tearing])
        self.cut_count += self.step_cut
        self.torn_count += self.step_torn

    def step_removed(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(env, id) of every voxel the last step removed, cut or torn."""
        if not self._step_removed:
            empty = torch.zeros(0, dtype=torch.int64, device=self.device)
            return empty, empty
        return torch.cat([e for e, _ in self._step_removed]), torch.cat([i for _, i in self._step_removed])

    def removed_pairs(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(env, id) int64 of every removed voxel of every environment, sorted by env then id."""
        return _set_bits(self.removed)

    def removed_ids(self, env: int) -> torch.Tensor:
        """Ids of the voxels removed in one environment."""
        return _set_bits(self.removed[env : env + 1])[1]


def _set_bits(words: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(row, bit index) int64 of the set bits of (R, W) int32 words, sorted."""
    row, word = torch.nonzero(words, as_tuple=True)
    shifts = torch.arange(32, device=words.device, dtype=torch.int32)
    bits = ((words[row, word][:, None] >> shifts) & 1).bool()
    which, bit = torch.nonzero(bits, as_tuple=True)
    return row[which].to(torch.int64), word[which].to(torch.int64) * 32 + bit
