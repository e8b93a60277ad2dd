"""The cut model: the keratome's sharp edge cuts voxels; its blunt parts deform tissue elastically, and tear it
only past the tissue's elastic limit.

Per environment the state is one bit per stored voxel (removed or not) plus cumulative counts. Each control step,
:meth:`TissueModel.step` takes the blade-tip poses before and after the step and:

1. **cuts**: the two sharp front edges (tip to shoulders) are swept from the old pose to the new one in substeps
   of at most half a voxel (so a fast move cannot tunnel through a thin layer); a voxel an edge point passes
   through is cut when that edge leads the motion (the point moves outward across its edge, in the blade's
   plane) rather than being pressed face first (motion more normal to the blade's face than along it);
2. **presses**: at the new pose, the blunt parts (the blade's mid-plane behind the edges, the shaft) are sampled;
   samples inside intact tissue are blunt contact. A clean incision leaves none, since the body of the blade
   follows its edges through the slit they cut. A sample in contact **indents** the tissue by its distance to the
   nearest free space (a removed voxel, or no stored tissue), probed across the blade: along its face normal and
   across its width (:data:`PROBE_STEP_M`), measured to the free voxel's middle (so a voxel's own thickness is not
   counted as indentation). The blade's thickness is not sampled: wedging its own slit open is no damage. The
   **stress** of a tissue is the volume it is displaced by (m^3): each sample's share of the blade's plan area
   times its indentation;
3. **tears**: while a sample's indentation stays within its tissue's elastic limit (:data:`ELASTIC_LIMIT_M`) the
   tissue only deforms; past it the sample tears its share of the blade: the voxels of the square patch of the
   blade's mid-plane it stands for (``blunt_spacing_m`` on a side), removed and counted as torn. Each torn voxel is
   ``voxel_size**2`` of torn surface (:attr:`TissueModel.torn_area_m2`): a patch tears about as much area at any
   voxel size, though a trembling blade re-tears thinner sheets at finer voxels.

The load is not carried from step to step: corneal stress relaxes with a time constant of about 10 ms (Kling
2014, PLoS One e104904), a fifth of a control step, so it is what the blade's pose presses now, and it is gone
when the blade moves away.

Removed voxels no longer resist the blade. The state is batched torch on the env's device. On the CPU the step
is compiled (:mod:`~mani_skill_cataract.tissue.kernel`), since array calls' per-call cost would dominate; on CUDA it
runs batched in torch (:mod:`~mani_skill_cataract.tissue.arrays`).
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import torch

from mani_skill_cataract.anatomy.labels import Tissue
from mani_skill_cataract.rotations import quat_matrix_constants, quat_to_matrices
from mani_skill_cataract.tissue import kernel
from mani_skill_cataract.tissue.arrays import NumpyOps, ops_for, resolve_backend, state_rows
from mani_skill_cataract.tissue.grid import VoxelGrid, single_threaded_on_cpu

NUM_LABELS = len(Tissue)
LABEL_BITS = (NUM_LABELS - 1).bit_length()
PROBE_STEP_M = 0.025e-3  # indentation is probed this finely (or at half a voxel, if finer)
# Tool-frame directions an indentation is probed in: the face normal both ways, then across the width both ways.
PROBE_DIRECTIONS = ((0.0, 0.0, 1.0), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), (0.0, -1.0, 0.0))

# Elastic limit of blunt indentation (m): the depth at which the layer the indentation strains reaches its rupture
# strain, 29-33 % (finite-element fit of blunt-probe failure tests, PMID 27863285). The eye's coats (cornea, limbus,
# sclera) share an indentation with the globe, which yields as a whole (1.64 N/mm, indented through the cornea:
# Karimi 2019): in series with the layer's own stiffness E * A / thickness, over the blade's face in a 2 mm tunnel,
# the layer takes the share k_globe / (k_globe + k_layer) of it. Free structures (iris, lens capsule) take
# all of it. A blade pressed to the cornea's limit loads the globe with ~0.15 N, less than entering the anterior
# chamber takes (0.22 N, Singh 2014) and far below a blunt puncture (30 N, 39 MPa).
RUPTURE_STRAIN = 0.30
GLOBE_STIFFNESS_N_PER_M = 1.64e3
CONTACT_AREA_M2 = 2.75e-3 * 2.0e-3
# (thickness m, modulus Pa or None for a free structure)
TISSUE_LAYERS = {
    # The corneal layers deform together, over the cornea's central thickness (0.52-0.55 mm), with the posterior
    # stroma's indentation modulus (90 +- 46 kPa, AFM; the anterior's is 281 kPa): limit 0.26 mm.
    Tissue.CORNEA_EPITHELIUM: (0.55e-3, 90e3),
    Tissue.CORNEA_BOWMAN: (0.55e-3, 90e3),
    Tissue.CORNEA_STROMA: (0.55e-3, 90e3),
    Tissue.CORNEA_ENDOTHELIUM: (0.55e-3, 90e3),
    # The sclera at the limbus, 0.53 mm, radially 100x softer than its 2.9 MPa in tension: limit 0.19 mm.
    Tissue.LIMBUS: (0.53e-3, 29e3),
    Tissue.SCLERA: (0.53e-3, 29e3),
    Tissue.OPTIC_NERVE: (0.53e-3, 29e3),  # its sheath is the sclera's
    # The episcleral vessels lie in the sclera's surface and are pressed with it: a blunt face blanches them. (Cut
    # by the edge, they bleed: wrong tissue.)
    Tissue.VEIN: (0.53e-3, 29e3),
    Tissue.ARTERY: (0.53e-3, 29e3),
    Tissue.IRIS: (0.4e-3, None),  # 0.12 mm
    # The anterior lens capsule is 11-15 um thick (4.5 um), and the lens is reached only through it.
    Tissue.LENS_CAPSULE: (0.015e-3, None),
    Tissue.LENS: (0.015e-3, None),
}


def _elastic_limit_m(thickness_m: float, modulus_pa: float | None) -> float:
    share = (
        1.0
        if modulus_pa is None
        else GLOBE_STIFFNESS_N_PER_M / (GLOBE_STIFFNESS_N_PER_M + modulus_pa * CONTACT_AREA_M2 / thickness_m)
    )
    return RUPTURE_STRAIN * thickness_m / share


ELASTIC_LIMIT_M = {label: _elastic_limit_m(*layer) for label, layer in TISSUE_LAYERS.items()}


class Cutter(Protocol):
    """What the model needs of a blade: its samples for a voxel size (the keratome's
    :class:`~mani_skill_cataract.agents.keratome.blade.BladeGeometry` is one)."""

    def cutter_samples(self, voxel_size_m: float) -> dict:
        """Tool-frame samples (tool frame: the tip at the origin, +x toward it, +z normal to the blade's face), as
        float64 arrays: ``edge`` (K, 3) points along the sharp edges at most half a voxel apart, with
        ``edge_normal`` (K, 3) their outward in-plane normals (z = 0); ``corners`` (3, 3) the tip and the two
        shoulders, whose triangle holds the edges; ``blunt`` (M, 3) samples of the blunt parts' mid-plane with
        ``blunt_area`` (M,) the plan area (m^2) each stands for; and ``blunt_spacing_m``, their spacing."""


def check_elastic_limits(limits: dict | None) -> dict:
    """Per-tissue elastic limits (m) keyed by :class:`Tissue` from labels or names; a bad key or value raises
    ``ValueError`` naming it and what is accepted."""
    out = {}
    for key, value in (limits or {}).items():
        try:
            label = Tissue[key] if isinstance(key, str) else Tissue(key)
        except (KeyError, ValueError):
            raise ValueError(
                f"elastic_limit_m key {key!r} is not a tissue; accepted: {[t.name for t in TISSUE_LAYERS]}"
            ) from None
        if label not in TISSUE_LAYERS:
            raise ValueError(
                f"elastic_limit_m key {key!r} is not a stored tissue; accepted: {[t.name for t in TISSUE_LAYERS]}"
            )
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value >= 0):
            raise ValueError(
                f"elastic_limit_m[{label.name}]={value!r} is not accepted; give an indentation depth in metres >= 0"
            )
        out[label] = float(value)
    return out


def slerp(ops, q, dot, theta, weights, flip):
    """Spherical interpolation of the (B, 2, 4) quaternion pairs ``q`` -> (B, S, 4), given their (B,) dot
    products, their (B,) half-angles ``acos(|dot|)``, the fractions of each, ``stack([1 - t, t])`` as
    (B, 2, S, 1), and ``[[1], [-1]]``; ``ops``: the arrays' backend."""
    q = q * ops.where(dot[:, None, None] < 0, flip, 1.0)  # the shorter way round
    theta = theta[:, None, None, None]  # (B, 1, 1, 1)
    sin = ops.sin(theta)
    small = sin < 1e-9
    w = ops.where(small, weights, ops.sin(weights * theta) / ops.where(small, 1.0, sin))
    q = (w * q[:, :, None]).sum(1)  # w0 q0 + w1 q1
    return q / ops.norm(q)[..., None]


class TissueModel:
    """Cut state of ``num_envs`` environments sharing one voxel grid.

    The state is torch tensors on ``device`` (``removed``, the counts; this step's ``stress_m3`` and
    ``indentation_m``, the deepest indentation per tissue); :meth:`step` runs on
    ``backend`` (:data:`~mani_skill_cataract.tissue.arrays.BACKENDS`): by default compiled on the CPU (``"numba"``),
    batched torch elsewhere; ``"numpy"`` is the batched step on NumPy views on the CPU. All give the same cuts up to
    rounding (see :mod:`~mani_skill_cataract.tissue.kernel`).
    """

    def __init__(
        self,
        grid: VoxelGrid,
        cutter: Cutter,
        num_envs: int,
        device: torch.device | str = "cpu",
        elastic_limit_m: dict | None = None,
        backend: str | None = None,
    ):
        self.grid = grid.to(device)
        self.num_envs = num_envs
        self.device = torch.device(device)
        self.backend = resolve_backend(self.device, backend)
        self.ops = ops_for(self.backend)
        samples = dict(cutter.cutter_samples(grid.voxel_size_m))
        self.blunt_spacing_m = float(
            samples.pop("blunt_spacing_m")
        )  # each blunt sample stands for this squared of blade
        self.samples = {
            k: torch.as_tensor(np.ascontiguousarray(v), dtype=torch.float64, device=self.device)
            for k, v in samples.items()
        }
        h = grid.voxel_size_m
        self.torn_voxel_area_m2 = h * h  # the torn surface each torn voxel is
        # The patch a tearing sample tears: its share of the blade's mid-plane, at the voxel size.
        n = max(1, round(self.blunt_spacing_m / h))
        u = (torch.arange(n, dtype=torch.float64, device=self.device) - (n - 1) / 2) * h
        gx, gy = torch.meshgrid(u, u, indexing="ij")
        self.tear_offsets = torch.stack(
            [gx.reshape(-1), gy.reshape(-1), torch.zeros(n * n, dtype=torch.float64, device=self.device)], 1
        )
        limits = dict(ELASTIC_LIMIT_M)
        limits.update(check_elastic_limits(elastic_limit_m))
        self.elastic_limit_m = torch.zeros(NUM_LABELS, dtype=torch.float64, device=self.device)
        for label, value in limits.items():
            self.elastic_limit_m[int(label)] = float(value)
        # Probes at j * step (j = 1, 2, ...), each direction in turn; a free voxel found at distance d is ~d - step/2
        # + h/2 away (to its middle): a tissue's probes go as far as that stays within its limit.
        self.probe_step_m = min(h / 2, PROBE_STEP_M)
        step = self.probe_step_m
        count = torch.floor((self.elastic_limit_m + step / 2 - h / 2) / step + 1e-9)  # a limit on a probe: included
        self.probe_count = torch.clip(count, min=0).to(torch.int64)
        dist = torch.arange(1, max(1, int(self.probe_count.max())) + 1, dtype=torch.float64, device=self.device) * step
        dirs = torch.tensor(PROBE_DIRECTIONS, dtype=torch.float64, device=self.device)
        self.probe_offsets = (dist[:, None, None] * dirs).reshape(-1, 3)  # (J * 4, 3), nearest first
        self.probe_index = torch.arange(len(dist), device=self.device).repeat_interleave(len(dirs))  # j - 1 of each
        self.removed = torch.zeros(num_envs, grid.state_words, dtype=torch.int32, device=self.device)
        self.cut_count = torch.zeros(num_envs, NUM_LABELS, dtype=torch.int64, device=self.device)
        self.torn_count = torch.zeros_like(self.cut_count)
        self.step_cut = torch.zeros_like(self.cut_count)
        self.step_torn = torch.zeros_like(self.cut_count)
        self.stress_m3 = torch.zeros(num_envs, NUM_LABELS, dtype=torch.float64, device=self.device)
        self.indentation_m = torch.zeros_like(self.stress_m3)
        self._edge_reach = float(self.samples["edge"].norm(dim=-1).max())
        normal = self.samples["edge_normal"]
        assert not normal[:, 2].any(), "edge normals lie in the blade's plane"  # the step drops their z term
        # A voxel is bit ``env * bits_per_env + id`` of removed.view(-1); the (bit, label) pairs removed are
        # handled as one int64, ``bit << LABEL_BITS | label``.
        self._bits_per_env = 32 * grid.state_words
        self._make_step_arrays()
        self._substep_indices: dict[int, object] = {}  # 0..S as float64 arrays, by substep count S
        self._step_removed: list = []  # the bits each removal of the last step removed, in the step's backend
        # Only step() writes the step counts and stress (reset and state restores zero them): they are zeroed at
        # the next step only if the last one wrote them.
        self._step_written = False

    def _make_step_arrays(self) -> None:
        """The step's arrays, made once (a step is bound by its count of small calls), in the step's backend; the
        state's are views of the state tensors, so the step updates those in place."""
        dev, normal = self.device, self.samples["edge_normal"]
        masks = [1 << b for b in range(31)] + [-(1 << 31)]  # int32's bits, the sign bit's as two's complement
        # Blunt samples of all envs, flat (env-major): the first bit and the (env, label 0) slot of their env.
        env = torch.arange(self.num_envs, device=dev).repeat_interleave(len(self.samples["blunt"]))
        lo = self.grid.origin_m
        quat_coef, eye = quat_matrix_constants(dev)
        tensors = dict(
            edge_t=self.samples["edge"].T.contiguous(),
            corners=self.samples["corners"],
            blunt_t=self.samples["blunt"].T.contiguous(),
            lead_x=normal[:, 0].contiguous(),
            lead_y=(-normal[:, 1]).contiguous(),
            box_lo=lo,
            box_hi=lo + torch.tensor(self.grid.shape, dtype=torch.float64, device=dev) * self.grid.voxel_size_m,
            quat_coef=quat_coef,
            eye=eye,
            flip=torch.tensor([[1.0], [-1.0]], dtype=torch.float64, device=dev),
            bit_masks=torch.tensor(masks, dtype=torch.int32, device=dev),
            blunt_bit0=env * self._bits_per_env,
            blunt_slot0=env * NUM_LABELS,
            blunt_area=self.samples["blunt_area"],
            elastic_limit=self.elastic_limit_m,
            probe_count=self.probe_count.to(torch.float64),
            probe_t=self.probe_offsets.T.contiguous(),
            probe_j=self.probe_index.to(torch.float64),
            tear_t=self.tear_offsets.T.contiguous(),
            removed=self.removed.view(-1),
            cut_count=self.cut_count,
            torn_count=self.torn_count,
            step_cut=self.step_cut,
            step_torn=self.step_torn,
            stress=self.stress_m3.view(-1),
            indentation=self.indentation_m.view(-1),
            no_bits=torch.zeros(0, dtype=torch.int64, device=dev),
        )
        self._a = {k: self.ops.view(v) for k, v in tensors.items()}
        grid_arrays = self.grid.arrays(self.ops)
        self._a.update(key_weights=grid_arrays["key_weights"], run_label=grid_arrays["run_label"])
        if self.backend == "numba":
            g, s = self.grid.arrays(NumpyOps), {k: v.numpy() for k, v in self.samples.items()}
            a = self._a
            self._kernel_args = (
                self.grid.voxel_size_m,
                s["edge"],
                a["lead_x"],
                a["lead_y"],
                s["corners"],
                s["blunt"],
                s["blunt_area"],
                self._edge_reach,
                a["box_lo"],
                a["box_hi"],
                g["origin_m"],
                np.array(self.grid.shape, dtype=np.int64),
                g["col_run"],
                g["col_k_lo"],
                g["col_k_hi"],
                g["run_key"],
                g["run_length"],
                g["run_id0"],
                g["run_label"],
                np.array(self.grid._steps, dtype=np.int64),
                self.grid._last_run,
                self._bits_per_env,
                a["bit_masks"],
                a["removed"],
                a["cut_count"],
                a["torn_count"],
                a["step_cut"],
                a["step_torn"],
                self.stress_m3.numpy(),
                self.indentation_m.numpy(),
                a["elastic_limit"],
                self.probe_count.numpy(),
                self.probe_offsets.numpy(),
                self.probe_step_m,
                self.tear_offsets.numpy(),
            )

    def __getstate__(self) -> dict:
        # The step's arrays view the state tensors' memory: a copy or a pickle makes them again from its own
        # tensors (copied arrays would no longer be the tensors).
        state = dict(self.__dict__)
        for name in ("_a", "_substep_indices", "_step_removed", "_kernel_args"):
            state.pop(name, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_step_arrays()
        self._substep_indices, self._step_removed = {}, []

    # ------------------------------------------------------------------------------------------- state
    def reset(self, env_idx: torch.Tensor | None = None) -> None:
        idx = slice(None) if env_idx is None else env_idx
        for t in (
            self.removed,
            self.cut_count,
            self.torn_count,
            self.step_cut,
            self.step_torn,
            self.stress_m3,
            self.indentation_m,
        ):
            t[idx] = 0  # in place: the step's arrays are views of these

    @single_threaded_on_cpu  # a copy of every bit word: on 2 threads beside PhysX's it stalled ~10 ms a step
    def state_dict(self) -> dict[str, torch.Tensor]:
        """The cut state, each value (num_envs, D): the removed bits as int16 halves of their words (exact in the
        float32 of ManiSkill's flat state vector) and the cumulative counts. The step's load is not state: it
        relaxes within a step."""
        return dict(
            removed=self.removed.clone().view(torch.int16), cut=self.cut_count.clone(), torn=self.torn_count.clone()
        )

    @single_threaded_on_cpu
    def load_state_dict(self, state: dict, env_idx: torch.Tensor | None = None) -> None:
        """Restore :meth:`state_dict`'s values into all envs or ``env_idx``'s; values may be unbatched (D,) for one
        env (as replay passes them) and of any dtype that holds them exactly (float32 from a flat state vector)."""
        idx = slice(None) if env_idx is None else env_idx
        rows = lambda x, dtype: state_rows(x, dtype, self.device)  # noqa: E731
        self.removed[idx] = rows(state["removed"], torch.int16).view(torch.int32)  # in place: the step views these
        self.cut_count[idx] = rows(state["cut"], torch.int64)
        self.torn_count[idx] = rows(state["torn"], torch.int64)
        for t in (self.step_cut, self.step_torn, self.stress_m3, self.indentation_m):
            t[idx] = 0

    @property
    def torn_area_m2(self) -> torch.Tensor:
        """(num_envs,) area (m^2) of the tissue torn so far: each torn voxel is ``voxel_size**2`` of torn surface (a
        tear removes the patch of the blade's plane that was overloaded)."""
        return self.torn_area_of(self.torn_count)

    def torn_area_of(self, torn_count: torch.Tensor) -> torch.Tensor:
        """(B,) float64 torn area (m^2) of (B, labels) torn counts."""
        return torn_count.sum(1).to(torch.float64) * self.torn_voxel_area_m2

    def is_removed(self, env: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        words = self.removed[env, ids >> 5]
        return ((words >> (ids & 31).to(torch.int32)) & 1).bool()

    def _masks(self, bit):
        """For 1-D bits of removed.view(-1): their words' indices, their one-bit masks, and whether they are clear."""
        ops, a = self.ops, self._a
        word, mask = bit >> 5, ops.take(a["bit_masks"], bit & 31)
        return word, mask, (ops.take(a["removed"], word) & mask) == 0

    def _remove(self, code, counts) -> None:
        """Remove the intact voxels among ``bit << LABEL_BITS | label`` codes, adding them to ``counts``."""
        if len(code) == 0:
            return
        ops = self.ops
        code = ops.unique(code)  # a bit always has one label: the codes sort, and repeat, as the bits
        bit, label = code >> LABEL_BITS, code & (2**LABEL_BITS - 1)
        word, mask, fresh = self._masks(bit)
        self._step_removed.append(bit[fresh])
        # The fresh bits are distinct and not yet set, so adding them is OR-ing them in (int32 wraps the sign
        # bit); the others add 0.
        ops.index_add(self._a["removed"], word, mask * fresh)
        ops.index_add(counts.reshape(-1), bit // self._bits_per_env * NUM_LABELS + label, ops.astype(fresh, ops.int64))

    # ------------------------------------------------------------------------------------------- stepping
    def step(self, pose_before: torch.Tensor, pose_after: torch.Tensor) -> None:
        """Advance the cut state by one control step; poses are (B, 7) world p + wxyz q of the blade tip."""
        if self.backend != "numba":
            return self._step_batched(pose_before, pose_after)
        # One dtype and layout: each other one would be compiled (~10 s) on its first use.
        view = lambda pose: np.ascontiguousarray(pose.numpy(), dtype=np.float64)  # noqa: E731
        written, bits = kernel.step(view(pose_before), view(pose_after), *self._kernel_args, self._step_written)
        self._step_written, self._step_removed = written == 0, [bits]

    @single_threaded_on_cpu
    def _step_batched(self, pose_before: torch.Tensor, pose_after: torch.Tensor) -> None:
        """The step as batched array operations of ``self.ops`` (see :mod:`~mani_skill_cataract.tissue.arrays`)."""
        # Few ops: a step is bound by its count of array calls (and at fine voxels by the sweep's points). The
        # arithmetic on each point is that of the plain per-point formulas to the bit, so that batching and
        # skipping repeated voxels do not change which voxels are cut or torn.
        ops, a, grid, h = self.ops, self._a, self.grid, self.grid.voxel_size_m
        pose = ops.astype(ops.cat([ops.view(pose_before)[:, None], ops.view(pose_after)[:, None]], 1), ops.float64)
        p, q = pose[..., :3], pose[..., 3:]  # (B, 2, 3), (B, 2, 4)
        if self._step_written:  # the last step's counts and stress (the fast path writes none)
            for name in ("step_cut", "step_torn", "stress", "indentation"):
                a[name][...] = 0
            self._step_written = False
        self._step_removed = []
        # No edge point moves farther than the tip's shift plus the turn times the edge's reach from the tip: the
        # step is a no-op unless the bounds of the edges' triangle (tip, shoulders) at either pose come that near
        # the grid's box.
        shift = (p[:, 1] - p[:, 0])[:, None, :, None]  # (B, 1, 3, 1), as the substeps' positions below
        dot = (q[:, 0] * q[:, 1]).sum(-1)
        half_turn = ops.arccos(ops.clip(abs(dot), hi=1.0))
        env_reach = ops.norm(p[:, 1] - p[:, 0]) + half_turn * (2 * self._edge_reach)  # (B,); 2 x: exact
        reach = env_reach.max()
        corners = p[:, :, None] + a["corners"] @ quat_to_matrices(q, a["quat_coef"], a["eye"])[:, :, 1]  # (B, 2, 3, 3)
        margin = reach + h
        near = (
            ((ops.amax(corners, 2) >= a["box_lo"] - margin) & (ops.amin(corners, 2) <= a["box_hi"] + margin))
            .all(-1)
            .any()
        )
        reach = ops.where(near, reach, -1.0).item()  # the fast path's one host sync; -1: nowhere near
        if reach < 0:
            return
        self._step_written = True
        substeps = max(1, int(math.ceil(reach / (h / 2))))
        # Each env sweeps in its own substeps, s / its count, divided (as the compiled step does; linspace rounds
        # some differently), and holds its last pose for the rest of the batch's: so a cut does not depend on the
        # other envs of the batch. Held poses do not move: they cut nothing.
        if substeps not in self._substep_indices:
            self._substep_indices[substeps] = ops.view(
                torch.arange(substeps + 1, dtype=torch.float64, device=self.device)
            )
        env_substeps = ops.clip(-ops.floor(-env_reach / (h / 2)), lo=1.0)  # (B,) ceil, at least one
        t = ops.clip(self._substep_indices[substeps][None] / env_substeps[:, None], hi=1.0)  # (B, S+1)
        weights = ops.stack([1 - t, t], 1)[..., None]  # (B, 2, S+1, 1)
        t = t[:, :, None, None]
        rot = quat_to_matrices(
            slerp(ops, q, dot, half_turn, weights, a["flip"]), a["quat_coef"], a["eye"]
        )  # (B, S+1, 2, 3, 3)
        # Points as columns (..., 3, K): the arithmetic runs along the edge, not in loops of 3.
        pts = (p[:, :1, :, None] + t * shift) + rot[:, :, 0] @ a["edge_t"]  # (B, S+1, 3, K)
        s1, k = pts.shape[1], pts.shape[3]
        local = rot[:, 1:, 1] @ (pts[:, 1:] - pts[:, :-1])  # (B, S, 3, K): the motion in the blade's frame
        lx, ly, lz = local[:, :, 0], local[:, :, 1], local[:, :, 2]
        # lead = local . normal > 0 (normal z = 0), exactly: a rounded sum is positive iff the exact one is.
        cuts = lx * a["lead_x"] > ly * a["lead_y"]
        # Edge first rather than face first: |lz| <= |(lx, ly)|. That norm is at least the larger of |lx| and
        # |ly|, which decides most points; the squares decide the rest, computed only if some are left.
        lz = abs(lz)
        edge_first = lz <= ops.maximum(abs(lx), abs(ly))
        undecided = cuts & ~edge_first
        if bool(undecided.any()):
            edge_first |= undecided & (lz * lz <= lx * lx + ly * ly)
        cuts &= edge_first  # where an edge leads
        keys = grid.keys(pts[:, 1:], axis=-2)  # (B, S, K); -1 outside the grid's box
        sweep = ops.where(cuts, keys, -2)  # -2: no cut, equal to no key
        # An edge point stays in a voxel for a substep or two and neighbouring points share voxels: look up one
        # point of each run of equal keys along the sweep and along the edge (the first of a voxel's stays).
        keep = cuts  # (cuts is not needed after this)
        keep[:, 1:] &= sweep[:, 1:] != sweep[:, :-1]
        keep[:, :, 1:] &= sweep[:, :, 1:] != sweep[:, :, :-1]
        sel = ops.flatnonzero(keep)
        n_sel = len(sel)
        # The blunt parts at the new pose are looked up with the sweep (the grid is static; only their removal
        # waits for the cuts').
        blunt = p[:, 1, :, None] + rot[:, -1, 0] @ a["blunt_t"]  # (B, 3, M)
        ids, run = grid.find(ops.cat([ops.take(keys.reshape(-1), sel), grid.keys(blunt, axis=-2).reshape(-1)]))
        label = ops.astype(ops.take(a["run_label"], run), ops.int64)
        hit = ids[:n_sel] >= 0
        bit = sel // ((s1 - 1) * k) * self._bits_per_env + ids[:n_sel]
        self._remove(((bit << LABEL_BITS) | label[:n_sel])[hit], a["step_cut"])

        # Blunt contact: samples in intact tissue (after the cuts) indent it; past its elastic limit they tear it.
        bid = ids[n_sel:]
        bbit = a["blunt_bit0"] + ops.clip(bid, lo=0)
        contact = ops.flatnonzero((bid >= 0) & self._masks(bbit)[2])
        if len(contact):
            m = len(self.samples["blunt"])
            env, lab = contact // m, ops.take(label[n_sel:], contact)
            pts = ops.take(blunt.swapaxes(1, 2).reshape(-1, 3), contact)  # (C, 3)
            probes = pts[:, :, None] + rot[:, -1, 0][env] @ a["probe_t"]  # (C, 3, P)
            pid, _ = grid.find(grid.keys(probes, axis=-2).reshape(-1))
            pbit = (env * self._bits_per_env)[:, None] + ops.clip(pid.reshape(probes.shape[0], -1), lo=0)
            free = (pid.reshape(pbit.shape) < 0) | ~self._masks(pbit.reshape(-1))[2].reshape(pbit.shape)
            free &= a["probe_j"] < ops.take(a["probe_count"], lab)[:, None]  # within the tissue's probes
            j = ops.amin(ops.where(free, a["probe_j"], math.inf), 1) + 1.0  # the nearest free probe, or inf
            step = self.probe_step_m
            depth = j * step - step / 2 + h / 2
            limit = ops.take(a["elastic_limit"], lab)
            slot = env * NUM_LABELS + lab
            ops.index_add(a["stress"], slot, ops.take(a["blunt_area"], contact % m) * ops.minimum(depth, limit))
            ops.index_max(a["indentation"], slot, ops.minimum(depth, limit))
            tear = ops.flatnonzero(depth == math.inf)  # no free space within the limit's probes
            if len(tear):  # each tearing sample tears its patch of the blade's plane
                tenv = ops.take(env, tear)
                patch = ops.take(pts, tear)[:, :, None] + rot[:, -1, 0][tenv] @ a["tear_t"]  # (T, 3, Q)
                tid, trun = grid.find(grid.keys(patch, axis=-2).reshape(-1))
                tbit = (tenv * self._bits_per_env)[:, None] + ops.clip(tid.reshape(len(tear), -1), lo=0)
                tlab = ops.astype(ops.take(a["run_label"], trun), ops.int64).reshape(tbit.shape)
                self._remove(((tbit << LABEL_BITS) | tlab)[tid.reshape(tbit.shape) >= 0], a["step_torn"])
        a["cut_count"] += a["step_cut"]
        a["torn_count"] += a["step_torn"]

    def step_removed(self) -> tuple[torch.Tensor, torch.Tensor]:
        """(env, id) int64 of every voxel the last step removed, cut or torn."""
        bit = self.ops.cat(self._step_removed) if self._step_removed else self._a["no_bits"]
        env = bit // self._bits_per_env
        return self.ops.tensor(env), self.ops.tensor(bit - env * self._bits_per_env)

    @single_threaded_on_cpu
    def removed_pairs(self, envs: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """(env, id) int64 of every removed voxel of every environment (or of ``envs``), sorted by env then id."""
        if envs is None:
            return _set_bits(self.removed)
        envs = torch.as_tensor(envs, dtype=torch.int64, device=self.device)
        row, ids = _set_bits(self.removed[envs])
        return envs[row], ids

    @single_threaded_on_cpu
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
