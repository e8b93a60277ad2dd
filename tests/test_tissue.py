"""The voxel tissue model: grid storage and lookup, sharp-edge cutting, elastic blunt contact and tearing."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from mani_skill.utils.geometry.rotation_conversions import quaternion_multiply

from mani_skill_cataract.agents.keratome.blade import BladeGeometry
from mani_skill_cataract.anatomy import EyeParams, Tissue, build_geometry, tissue_at
from mani_skill_cataract.rotations import rotation_vector_to_quaternion
from mani_skill_cataract.tissue.arrays import BACKENDS, resolve_backend
from mani_skill_cataract.tissue.grid import OPEN_ABOVE, OPEN_BELOW, STATE_BYTES_LIMIT, VoxelGrid, check_voxel_size
from mani_skill_cataract.tissue.model import ELASTIC_LIMIT_M, TissueModel

MM = 1e-3
BLADE = BladeGeometry.from_width_mm(2.75)
IDENTITY = [1.0, 0.0, 0.0, 0.0]


def slab_grid(h: float, label: Tissue = Tissue.CORNEA_STROMA, half_thickness_mm: float = 0.5) -> VoxelGrid:
    """A slab x in [0, 3] mm, |y| <= 2 mm, |z| <= 0.5 mm (or ``half_thickness_mm``) of one tissue, in a box with
    air around it."""
    t = half_thickness_mm * MM
    lo = torch.tensor([-1.0 * MM, -2.5 * MM, -t - 0.1 * MM])
    shape = tuple(int(round(v / h)) for v in (4.0 * MM, 5.0 * MM, 2 * t + 0.2 * MM))

    def labels(p):
        inside = (p[:, 0] >= 0) & (p[:, 0] <= 3 * MM) & (p[:, 1].abs() <= 2 * MM) & (p[:, 2].abs() <= t)
        return torch.where(inside, int(label), int(Tissue.AIR)).to(torch.uint8)

    def candidates(x, y):
        return torch.tensor([[-t - 0.1 * MM, t + 0.1 * MM]], dtype=torch.float64).expand(len(x), 1, 2)

    return VoxelGrid.from_columns(h, lo, shape, labels, candidates)


def layer_centre_z(grid: VoxelGrid, z: float) -> float:
    h, z0 = grid.voxel_size_m, float(grid.origin_m[2])
    return z0 + (math.floor((z - z0) / h) + 0.5) * h


def pose(x, y, z, q=IDENTITY):
    return torch.tensor([[x, y, z, *q]], dtype=torch.float64)


def plunge(model: TissueModel, z: float, x0: float, x1: float, step_m: float) -> None:
    """Drive the flat, level blade tip first along +x from x0 to x1 in steps of step_m."""
    n = int(round((x1 - x0) / step_m))
    for i in range(n):
        model.step(pose(x0 + i * (x1 - x0) / n, 0, z), pose(x0 + (i + 1) * (x1 - x0) / n, 0, z))


# ------------------------------------------------------------------------------------------- the grid
def test_voxel_size_is_validated_with_the_accepted_range():
    for bad in (0.0, -1e-4, float("nan"), 1e-3, "fine"):
        with pytest.raises(ValueError, match=r"voxel_size_m=.* is not accepted; use a size in \[5e-06, 0\.0002\] m"):
            check_voxel_size(bad)
    with pytest.raises(
        ValueError, match=r"too fine: .* MB per environment, over the 64 MB bound; use voxel_size_m >= "
    ):
        VoxelGrid.for_eye(EyeParams(), 0.005e-3)


def test_the_reference_papers_resolution_fits_the_memory_bound():
    """0.01 mm passes the bound check (the full build takes minutes, so this checks the estimate the build uses)."""
    from mani_skill_cataract.tissue.grid import _estimate_voxels

    g = build_geometry(EyeParams(), dtype=torch.float64)
    r_box = float(g.r_l[0] + g.w_l[0]) + 1e-3
    coarse = VoxelGrid.for_eye(EyeParams(), 0.1e-3)
    # The estimate tracks the real count at a coarse size ...
    assert _estimate_voxels(g, r_box, 0.1e-3) == pytest.approx(coarse.num_voxels, rel=0.25)
    # ... and at 0.01 mm one bit per voxel stays under 64 MB per environment.
    assert _estimate_voxels(g, r_box, 0.01e-3) / 8 < STATE_BYTES_LIMIT


@pytest.fixture(scope="module")
def eye_grid():
    return VoxelGrid.for_eye(EyeParams(), 0.1e-3)


def test_eye_grid_labels_match_the_label_function(eye_grid):
    g = build_geometry(EyeParams(), dtype=torch.float64)
    ids = torch.randint(0, eye_grid.num_voxels, (20_000,), generator=torch.Generator().manual_seed(0))
    centres = eye_grid.centers(ids)
    assert torch.equal(eye_grid.lookup(centres), ids)
    assert torch.equal(eye_grid.labels(ids), tissue_at(g, centres))
    stored = set(eye_grid.run_label.unique().tolist())
    for t in (
        Tissue.CORNEA_EPITHELIUM,
        Tissue.CORNEA_STROMA,
        Tissue.CORNEA_ENDOTHELIUM,
        Tissue.LIMBUS,
        Tissue.SCLERA,
        Tissue.IRIS,
        Tissue.LENS,
        Tissue.VEIN,
        Tissue.ARTERY,
    ):
        assert int(t) in stored, t.name
    assert not stored & {int(Tissue.AIR), int(Tissue.AQUEOUS), int(Tissue.VITREOUS)}


def test_eye_grid_holds_every_solid_voxel_of_the_front_of_the_eye(eye_grid):
    g = build_geometry(EyeParams(), dtype=torch.float64)
    # Random points in the reachable region: solid tissue there must be in the grid, nothing else.
    n = 50_000
    gen = torch.Generator().manual_seed(1)
    r = 7.0 * MM * torch.sqrt(torch.rand(n, generator=gen, dtype=torch.float64))
    phi = 2 * math.pi * torch.rand(n, generator=gen, dtype=torch.float64)
    z = 8.7 * MM + 3.9 * MM * torch.rand(n, generator=gen, dtype=torch.float64)
    pts = torch.stack([r * torch.cos(phi), r * torch.sin(phi), z], -1)
    centres_ids = eye_grid.lookup(pts)
    # Compare at voxel centres: the grid is exact there.
    h = eye_grid.voxel_size_m
    centres = eye_grid.origin_m + (torch.floor((pts - eye_grid.origin_m) / h) + 0.5) * h
    labels = tissue_at(g, centres)
    solid = ~torch.isin(
        labels, torch.tensor([int(Tissue.AIR), int(Tissue.AQUEOUS), int(Tissue.VITREOUS)], dtype=torch.uint8)
    )
    assert torch.equal(centres_ids >= 0, solid)


def test_run_open_never_joins_runs_across_columns():
    # nz = 2: column 0 holds k = 0..1, column 1 starts at k = 0 (the next key, but not above it); column 2 holds
    # two tissues, one on the other (touching).
    keys, lengths = torch.tensor([0, 2, 4, 5]), torch.tensor([2, 1, 1, 1], dtype=torch.int32)
    grid = VoxelGrid(
        0.1e-3,
        torch.zeros(3, dtype=torch.float64),
        (1, 3, 2),
        keys,
        lengths,
        torch.tensor([int(Tissue.CORNEA_STROMA)] * 3 + [int(Tissue.CORNEA_EPITHELIUM)], dtype=torch.uint8),
        torch.cumsum(lengths.to(torch.int64), 0) - lengths.to(torch.int64),
    )
    both = OPEN_BELOW | OPEN_ABOVE
    assert grid.run_open.tolist() == [both, both, OPEN_BELOW, OPEN_ABOVE]


def test_run_open_marks_the_runs_whose_ends_are_tissue_surfaces(eye_grid):
    # Against a lookup of the voxel right above each run's top and right below its bottom.
    h = eye_grid.voxel_size_m
    top = eye_grid.run_id0 + eye_grid.run_length.to(torch.int64) - 1
    above = eye_grid.lookup(eye_grid.centers(top) + torch.tensor([0.0, 0.0, h], dtype=torch.float64)) >= 0
    below = eye_grid.lookup(eye_grid.centers(eye_grid.run_id0) - torch.tensor([0.0, 0.0, h], dtype=torch.float64)) >= 0
    assert torch.equal((eye_grid.run_open & OPEN_ABOVE) > 0, ~above)
    assert torch.equal((eye_grid.run_open & OPEN_BELOW) > 0, ~below)
    assert above.any() and below.any() and not above.all()  # touching runs (a tissue boundary in a column) exist


# ------------------------------------------------------------------------------------------- cutting
@pytest.mark.parametrize("h_mm", [0.05, 0.02])
def test_a_straight_plunge_removes_the_blades_footprint(h_mm):
    """Tip first into a slab: the front edges sweep the part of the blade's plane inside the slab, one voxel thick.

    With the tip 2 mm into the slab the footprint is the triangle ahead of the shoulders, |y| <= (2 mm - x)
    tan(28 deg), of area 2 tan(28 deg) mm^2. Voxels along its outline may or may not be counted: the count lies
    within (outline length / voxel size) of area / voxel area.
    """
    h = h_mm * MM
    grid = slab_grid(h)
    model = TissueModel(grid, BLADE, 1)
    plunge(model, layer_centre_z(grid, 0.0), -0.5 * MM, 2.0 * MM, 0.05 * MM)
    half = math.tan(BLADE.tip_half_angle_rad)
    area = 2 * half * 2.0 * 2.0 / 2 * MM**2
    outline = (2 * 2.0 / math.cos(BLADE.tip_half_angle_rad) + 2 * 2.0 * half) * MM
    cut = int(model.cut_count[0, Tissue.CORNEA_STROMA])
    assert abs(cut - area / h**2) <= outline / h, (cut, area / h**2)
    assert int(model.cut_count.sum()) == cut and int(model.torn_count.sum()) == 0
    assert float(model.stress_m3.sum()) == 0.0  # the blade's body follows its edges through the slit


def test_the_same_plunge_at_the_maximum_speed_leaves_no_gap():
    grid = slab_grid(0.02 * MM)
    slow, fast = TissueModel(grid, BLADE, 1), TissueModel(grid, BLADE, 1)
    z = layer_centre_z(grid, 0.0)
    plunge(slow, z, -0.5 * MM, 2.0 * MM, 0.01 * MM)
    plunge(fast, z, -0.5 * MM, 2.0 * MM, 0.2 * MM)  # the keratome's per-step limit: 10 voxels a step
    assert torch.equal(slow.removed, fast.removed)
    # Every voxel on the tip's path inside the slab is gone.
    xs = torch.arange(0.0, 2.0 * MM, 0.01 * MM, dtype=torch.float64)
    path = torch.stack([xs, torch.zeros_like(xs), torch.full_like(xs, z)], -1)
    ids = grid.lookup(path)
    assert bool((ids >= 0).all()) and bool(fast.is_removed(torch.zeros_like(ids), ids).all())


def test_a_blade_pressed_face_first_cuts_nothing_and_tears_past_the_elastic_limit():
    """The level blade lowered face first into a 1 mm slab: its samples indent the slab by their depth (the air
    above is the nearest free space) and it tears where that passes the stroma's elastic limit, not before."""
    grid = slab_grid(0.05 * MM)
    model = TissueModel(grid, BLADE, 1)
    h, limit = grid.voxel_size_m, ELASTIC_LIMIT_M[Tissue.CORNEA_STROMA]
    assert 0.2 * MM < limit < 0.3 * MM  # 0.26 mm: rupture strain 0.3 over 0.55 mm, shared with the globe
    history = []
    z = 0.52 * MM
    for _ in range(45):
        model.step(pose(2.5 * MM, 0, z), pose(2.5 * MM, 0, z - 0.01 * MM))
        z -= 0.01 * MM
        depth = 0.5 * MM - z
        history.append(
            (
                depth,
                model.indentation_m[0, Tissue.CORNEA_STROMA].item(),
                int(model.step_torn.sum()),
                model.stress_m3[0, Tissue.CORNEA_STROMA].item(),
            )
        )
    assert int(model.cut_count.sum()) == 0
    for depth, indentation, torn, stress in history:
        if depth < limit - h:  # elastic: deformed, nothing removed, the load as deep as the blade
            assert torn == 0 and abs(indentation - depth) <= h, (depth, indentation)
            assert depth < h or stress > 0
    # It gives way where its limit is passed (within a voxel), the load capped there; torn voxels are free space
    # for the samples around them after that.
    depth, indentation, _, _ = next(row for row in history if row[2] > 0)
    assert limit - h <= depth <= limit + h and indentation == pytest.approx(limit)
    assert int(model.torn_count[0, Tissue.CORNEA_STROMA]) > 0


@pytest.mark.parametrize("h_mm", [0.1, 0.05, 0.02])
def test_a_blade_off_its_slit_by_a_tremor_deforms_the_tissue_and_tears_it_only_far_past(h_mm):
    """A blade 2 mm into the slab, then moved along its face normal and back: offsets the size of a hand's tremor
    (50 and 150 um) deform the tissue by about as much and tear nothing, and the load relaxes when the blade goes
    back; 0.4 mm, past the elastic limit (in a slab thick enough that the surface is farther), tears. The same at
    every voxel size."""
    grid = slab_grid(h_mm * MM, half_thickness_mm=1.0)
    model = TissueModel(grid, BLADE, 1)
    h, z = grid.voxel_size_m, layer_centre_z(grid, 0.0)
    plunge(model, z, -0.5 * MM, 2.0 * MM, 0.1 * MM)
    assert int(model.torn_count.sum()) == 0
    at = pose(2.0 * MM, 0, z)
    for offset in (50e-6, 150e-6, -150e-6):
        model.step(at, pose(2.0 * MM, 0, z + offset))
        indentation = model.indentation_m[0, Tissue.CORNEA_STROMA].item()
        assert int(model.step_torn.sum()) == 0 and int(model.step_cut.sum()) == 0
        assert abs(indentation - abs(offset)) <= h, (offset, indentation)
        model.step(pose(2.0 * MM, 0, z + offset), at)
        assert model.stress_m3.sum().item() == 0.0  # relaxed: back in its slit
    model.step(at, pose(2.0 * MM, 0, z + 0.4e-3))
    assert int(model.step_torn[0, Tissue.CORNEA_STROMA]) > 0 and int(model.step_cut.sum()) == 0
    # The torn area is counted in blade area, the same at every voxel size: most of the plate's part in the slab.
    assert 1.0e-6 < model.torn_area_m2.item() < 6.0e-6


def test_bad_elastic_limits_are_refused_with_what_is_accepted():
    grid = slab_grid(0.1 * MM)
    with pytest.raises(
        ValueError, match=r"elastic_limit_m key 'BONE' is not a tissue; accepted: \['CORNEA_EPITHELIUM'"
    ):
        TissueModel(grid, BLADE, 1, elastic_limit_m={"BONE": 1e-4})
    with pytest.raises(ValueError, match=r"elastic_limit_m\[CORNEA_STROMA\]=-1.0 is not accepted; give an indentation"):
        TissueModel(grid, BLADE, 1, elastic_limit_m={"CORNEA_STROMA": -1.0})
    with pytest.raises(ValueError, match=r"elastic_limit_m key 'AQUEOUS' is not a stored tissue"):
        TissueModel(grid, BLADE, 1, elastic_limit_m={"AQUEOUS": 1e-4})
    model = TissueModel(grid, BLADE, 1, elastic_limit_m={Tissue.CORNEA_STROMA: 0.0, "IRIS": 1e-4})
    assert model.elastic_limit_m[Tissue.CORNEA_STROMA] == 0.0 and model.elastic_limit_m[Tissue.IRIS] == 1e-4


def test_reset_clears_only_the_given_environments():
    grid = slab_grid(0.05 * MM)
    model = TissueModel(grid, BLADE, 3)
    z = layer_centre_z(grid, 0.0)
    for i in range(10):
        x0, x1 = (-0.5 + 0.25 * i) * MM, (-0.25 + 0.25 * i) * MM
        before = torch.tensor([[x0, 0, z, *IDENTITY]] * 3, dtype=torch.float64)
        after = torch.tensor([[x1, 0, z, *IDENTITY]] * 3, dtype=torch.float64)
        model.step(before, after)
    assert torch.equal(model.removed[0], model.removed[2]) and int(model.cut_count[1].sum()) > 0
    removed = model.removed_ids(1)
    assert removed.numel() == int(model.cut_count[1].sum())
    assert bool(model.is_removed(torch.ones_like(removed), removed).all())
    model.reset(torch.tensor([1]))
    assert int(model.removed[1].abs().sum()) == 0 and int(model.cut_count[1].sum()) == 0
    assert int(model.cut_count[0].sum()) > 0 and torch.equal(model.removed[0], model.removed[2])


def _random_walk(steps: int, seed: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """Pose pairs of 2 envs wandering into the slab: forward, sideways, up and down, turning up to 3 degrees a
    step; the second env also descends face first, so it presses and tears."""
    g = torch.Generator().manual_seed(seed)
    u = lambda *shape: torch.rand(*shape, generator=g, dtype=torch.float64) * 2 - 1  # noqa: E731
    p = torch.tensor([[-0.4, 0.0, 0.0], [1.0, 0.0, 0.7]], dtype=torch.float64) * MM
    q = torch.tensor([IDENTITY, IDENTITY], dtype=torch.float64)
    out = []
    for _ in range(steps):
        dp = (
            torch.stack(
                [0.1 + 0.1 * u(2), 0.05 * u(2), torch.tensor([0.03, -0.06], dtype=torch.float64) + 0.02 * u(2)], 1
            )
            * MM
        )
        turn = rotation_vector_to_quaternion(math.radians(3.0) / math.sqrt(3) * u(2, 3))
        before = torch.cat([p, q], 1)
        p, q = p + dp, quaternion_multiply(turn, q)
        out.append((before, torch.cat([p, q], 1)))
    return out


def test_the_compiled_numpy_and_torch_steps_cut_and_tear_the_same_voxels():
    """On the CPU the step is compiled, on CUDA batched torch (and batched NumPy on the CPU on request): all give
    the same state."""
    grid = slab_grid(0.05 * MM)
    models = {b: TissueModel(grid, BLADE, 2, backend=b) for b in BACKENDS}
    assert TissueModel(grid, BLADE, 1).backend == "numba"  # the CPU's default
    assert {b: m.ops.name for b, m in models.items()} == dict(numba="numpy", numpy="numpy", torch="torch")
    far = torch.tensor([[0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]] * 2, dtype=torch.float64)
    walk = _random_walk(30, seed=1)
    # A step nowhere near the tissue after a cutting one clears the step counts and writes nothing.
    for before, after in walk[:15] + [(far, far)] + walk[15:]:
        for m in models.values():
            m.step(before, after)
        reference = models["numba"]
        for name, m in models.items():
            assert torch.equal(m.removed, reference.removed), name
            for count in ("cut_count", "torn_count", "step_cut", "step_torn"):
                assert torch.equal(getattr(m, count), getattr(reference, count)), (name, count)
            assert torch.allclose(m.stress_m3, reference.stress_m3, rtol=1e-12, atol=0), name
            assert torch.equal(m.indentation_m, reference.indentation_m), name
            assert all(torch.equal(x, y) for x, y in zip(m.step_removed(), reference.step_removed())), name
        if after is far:
            assert not reference.step_cut.any() and not reference.step_removed()[0].numel()
    assert (
        int(reference.cut_count[0].sum()) > 100 and int(reference.torn_count[1].sum()) > 0
    )  # the walk did cut, and tear


@pytest.mark.parametrize("backend", BACKENDS)
def test_an_envs_cut_does_not_depend_on_the_other_envs_of_its_batch(backend):
    """Each env sweeps in its own substeps: env 0 beside an env that moves and turns fast cuts exactly what it
    cuts alone (with a shared count, the fast env's finer substeps moved some of env 0's cut voxels)."""
    grid = slab_grid(0.05 * MM)
    alone, batched = TissueModel(grid, BLADE, 1, backend=backend), TissueModel(grid, BLADE, 2, backend=backend)
    walk = _random_walk(20, seed=3)
    fast_turn = rotation_vector_to_quaternion(torch.tensor([[0.0, 0.0, math.radians(2.0)]], dtype=torch.float64))
    for before, after in walk:
        fast = after[1:].clone()
        fast[:, :3] = before[1:, :3] + 2.0 * (after[1:, :3] - before[1:, :3])  # twice the step, and a turn
        fast[:, 3:] = quaternion_multiply(fast_turn, after[1:, 3:])
        alone.step(before[:1], after[:1])
        batched.step(before, torch.cat([after[:1], fast]))
        assert torch.equal(batched.removed[:1], alone.removed)
        assert torch.equal(batched.cut_count[:1], alone.cut_count) and torch.equal(
            batched.torn_count[:1], alone.torn_count
        )
    assert int(alone.cut_count.sum()) > 100 and int(batched.cut_count[1].sum()) > 0


def test_a_copied_model_steps_its_own_state():
    """The step works on array views of the state tensors: a copy (or a pickle) must view its own."""
    grid = slab_grid(0.05 * MM)
    model = TissueModel(grid, BLADE, 2)
    walk = _random_walk(20, seed=2)
    for before, after in walk[:10]:
        model.step(before, after)
    twin = copy.deepcopy(model)
    removed = model.removed.clone()
    for before, after in walk[10:]:
        twin.step(before, after)
    assert torch.equal(model.removed, removed)  # the original is untouched by the copy's steps
    for before, after in walk[10:]:
        model.step(before, after)
    assert torch.equal(twin.removed, model.removed) and torch.equal(twin.cut_count, model.cut_count)
    assert not torch.equal(twin.removed, removed)


def test_the_model_saves_and_restores_its_own_state_exactly():
    """state_dict() -> more cuts -> load_state_dict() gives back the removed voxels and counts, also from the float32
    of a flat state vector, unbatched for one env (as replay passes it), or into one env of a batch."""
    grid = slab_grid(0.05 * MM)
    model = TissueModel(grid, BLADE, 2)
    walk = _random_walk(20, seed=4)
    for before, after in walk[:10]:
        model.step(before, after)
    saved = model.state_dict()
    assert all(v.shape[0] == 2 and v.dim() == 2 for v in saved.values())
    for before, after in walk[10:]:
        model.step(before, after)
    assert not torch.equal(model.removed, saved["removed"].view(torch.int32))
    model.load_state_dict({k: v.to(torch.float32) for k, v in saved.items()})
    assert torch.equal(model.removed.view(torch.int16), saved["removed"]) and torch.equal(
        model.torn_count, saved["torn"]
    )
    assert not model.stress_m3.any() and not model.step_cut.any()
    fresh = TissueModel(grid, BLADE, 2)
    fresh.load_state_dict(
        {k: v[1] for k, v in saved.items()}, torch.tensor([0])
    )  # env 1's state, unbatched, into env 0
    assert torch.equal(fresh.removed[0], model.removed[1]) and not fresh.removed[1].any()


def test_a_wrong_backend_is_refused_with_the_accepted_ones():
    with pytest.raises(
        ValueError, match=r"backend='cupy' is not accepted; use one of \('numba', 'numpy', 'torch'\) or None"
    ):
        TissueModel(slab_grid(0.1 * MM), BLADE, 1, backend="cupy")
    for backend in ("numba", "numpy"):  # CPU steps (the check needs no CUDA device)
        with pytest.raises(
            ValueError, match=rf"backend='{backend}' needs tensors on the CPU, not on cuda:0; use backend='torch'"
        ):
            resolve_backend(torch.device("cuda:0"), backend)
    assert resolve_backend(torch.device("cuda:0")) == "torch"
