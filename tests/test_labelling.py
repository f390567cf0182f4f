import numpy as np
import pytest
import scipy.ndimage as ndi
import torch

from torchseg.errors import ConfigError, ShapeError
from torchseg.labelling import LabellingConfig, component_sizes, components_touching, connected_components

RANK = {6: 1, 18: 2, 26: 3, 4: 1, 8: 2}


def scipy_label(mask: np.ndarray, connectivity: int) -> tuple[np.ndarray, int]:
    return ndi.label(mask, ndi.generate_binary_structure(mask.ndim, RANK[connectivity]))


def assert_matches_scipy(mask: torch.Tensor, connectivity: int, config=None) -> int:
    labels, n = connected_components(mask, connectivity, config)
    ref, n_ref = scipy_label(mask.cpu().numpy(), connectivity)
    assert n == n_ref
    assert labels.device == mask.device and labels.dtype == torch.int32 and labels.shape == mask.shape
    np.testing.assert_array_equal(labels.cpu().numpy(), ref)  # exact: same numbering as scipy
    return n


def serpentine(n: int) -> torch.Tensor:
    """A one-voxel tube through an n^3 grid, about n^3 / 4 voxels long, lines across the z (run) axis."""
    plane = torch.zeros(n, n, dtype=torch.bool)  # (y, z): lines along y at even z, joined at alternate ends
    plane[:, 0::2] = True
    lines = list(range(0, n, 2))
    for i, z in enumerate(lines[:-1]):
        plane[n - 1 if i % 2 == 0 else 0, z + 1] = True
    mask = torch.zeros(n, n, n, dtype=torch.bool)
    mask[0::2] = plane
    ends = ((n - 1 if (len(lines) - 1) % 2 == 0 else 0, lines[-1]), (0, 0))
    for x in range(1, n - 1, 2):  # odd slices: one voxel joining the end of a slice to the next one's start
        mask[(x, *ends[(x // 2) % 2])] = True
    return mask


@pytest.mark.parametrize("connectivity", [6, 18, 26])
@pytest.mark.parametrize("density", [0.05, 0.3, 0.5, 0.7])
def test_random_volumes_match_scipy(device, connectivity, density):
    gen = torch.Generator().manual_seed(int(100 * density) + connectivity)
    for shape in [(13, 17, 11), (9, 6, 31), (24, 24, 24)]:
        mask = (torch.rand(shape, generator=gen) < density).to(device)
        assert_matches_scipy(mask, connectivity)


@pytest.mark.parametrize("connectivity", [6, 18, 26])
@pytest.mark.parametrize("shape", [(1, 1, 1), (1, 9, 1), (1, 1, 40), (40, 1, 1), (2, 3, 50), (31, 2, 2)])
def test_thin_shapes_match_scipy(device, connectivity, shape):
    gen = torch.Generator().manual_seed(7)
    for density in (0.3, 0.6, 1.0):
        assert_matches_scipy((torch.rand(shape, generator=gen) < density).to(device), connectivity)


@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_batches_of_edges_give_the_same_labels(connectivity):
    gen = torch.Generator().manual_seed(3)
    mask = torch.rand(20, 20, 20, generator=gen) < 0.55
    full, n = connected_components(mask, connectivity)
    # A budget of a few hundred edges splits the run graph into dozens of batches.
    small, n_small = connected_components(mask, connectivity, LabellingConfig(chunk_bytes=96 * 300))
    assert n_small == n
    assert torch.equal(small, full)
    # One edge per batch.
    assert_matches_scipy(mask[:6, :7, :8], connectivity, LabellingConfig(chunk_bytes=96))


@pytest.mark.parametrize(
    "voxels, expected",
    [
        (((0, 0, 0), (1, 1, 1)), {6: 2, 18: 2, 26: 1}),  # corner neighbours
        (((0, 0, 0), (1, 1, 0)), {6: 2, 18: 1, 26: 1}),  # edge neighbours across rows
        (((0, 0, 0), (0, 1, 1)), {6: 2, 18: 1, 26: 1}),  # edge neighbours along the run axis
        (((0, 0, 0), (0, 1, 0)), {6: 1, 18: 1, 26: 1}),  # face neighbours
        (((0, 0, 0), (0, 0, 2)), {6: 2, 18: 2, 26: 2}),  # a gap in one row
        (((0, 0, 0), (2, 0, 0)), {6: 2, 18: 2, 26: 2}),
    ],
)
def test_hand_made_neighbours(device, voxels, expected):
    mask = torch.zeros(3, 3, 3, dtype=torch.bool, device=device)
    for v in voxels:
        mask[v] = True
    for connectivity, count in expected.items():
        labels, n = connected_components(mask, connectivity)
        assert n == count
        first, second = (int(labels[v]) for v in voxels)
        assert (first, second) == ((1, 1) if count == 1 else (1, 2))
        assert int((labels > 0).sum()) == 2


def test_runs_touch_diagonally_at_their_ends(device):
    mask = torch.zeros(2, 2, 8, dtype=torch.bool, device=device)
    mask[0, 0, 0:3] = True  # run [0, 2]
    mask[1, 0, 3:6] = True  # run [3, 5] one row over in x: touches (0,0,2) through an edge
    mask[1, 1, 6:8] = True  # run [6, 7] diagonal in x and y: touches (1,0,5) through an edge
    mask[0, 1, 0] = True  # touches (0,0,0) through a face
    expected = torch.tensor([[[1, 1, 1, 0, 0, 0, 0, 0], [1, 0, 0, 0, 0, 0, 0, 0]],
                             [[0, 0, 0, 2, 2, 2, 0, 0], [0, 0, 0, 0, 0, 0, 3, 3]]], dtype=torch.int32)
    labels, n = connected_components(mask, 6)
    assert n == 3
    assert torch.equal(labels.cpu(), expected)
    labels, n = connected_components(mask, 18)
    assert n == 1 and bool((labels[mask] == 1).all())
    mask[1, 1, 6:8] = False
    mask[1, 1, 7] = True  # (1,1,7) vs (1,0,5): two apart along z, not touching
    labels, n = connected_components(mask, 26)
    assert n == 2 and int(labels[1, 1, 7]) == 2


def test_empty_and_full(device):
    for shape in [(0, 4, 5), (3, 0, 2), (2, 2, 0)]:
        labels, n = connected_components(torch.zeros(shape, dtype=torch.bool, device=device))
        assert n == 0 and labels.shape == shape and labels.device == device
    labels, n = connected_components(torch.zeros(5, 6, 7, dtype=torch.bool, device=device), 6)
    assert n == 0 and int(labels.abs().sum()) == 0
    for connectivity in (6, 18, 26):
        labels, n = connected_components(torch.ones(6, 7, 8, dtype=torch.bool, device=device), connectivity)
        assert n == 1 and bool((labels == 1).all())
    labels, n = connected_components(torch.ones(1, 1, 1, dtype=torch.bool, device=device))
    assert n == 1 and labels.tolist() == [[[1]]]
    alternating = (torch.arange(9, device=device) % 2 == 0).view(1, 9, 1)
    labels, n = connected_components(alternating, 26)
    assert n == 5 and labels.view(-1).tolist() == [1, 0, 2, 0, 3, 0, 4, 0, 5]


@pytest.mark.parametrize("connectivity", [4, 8])
def test_planar_masks_match_scipy(device, connectivity):
    gen = torch.Generator().manual_seed(connectivity)
    for shape, density in [((30, 41), 0.5), ((1, 17), 0.6), ((17, 1), 0.6), ((64, 64), 0.3)]:
        assert_matches_scipy((torch.rand(shape, generator=gen) < density).to(device), connectivity)


def test_serpentine_is_one_component(device):
    mask = serpentine(64).to(device)
    assert int(mask.sum()) > 60_000
    for connectivity in (6, 18, 26):
        labels, n = connected_components(mask, connectivity)
        assert n == 1 and bool((labels[mask] == 1).all()) and bool((labels[~mask] == 0).all())
    # The same path laid along the run axis: long runs, joined only at their ends.
    along = mask.permute(2, 1, 0)
    assert connected_components(along, 6)[1] == 1
    # Cutting the path in two places leaves three pieces, numbered as scipy numbers them.
    cut = mask.clone()
    cut[10, 30, 20] = False
    cut[40, 5, 50] = False
    assert assert_matches_scipy(cut, 6) == 3
    assert assert_matches_scipy(cut, 26) == 3


@pytest.mark.parametrize("connectivity", [6, 18, 26])
def test_runs_along_another_axis_match_scipy(device, connectivity):
    """Tubes across z are cut into runs along x or y, and renumbered in the original C order."""
    from torchseg.labelling import _run_axis

    gen = torch.Generator().manual_seed(connectivity)
    base = serpentine(32)  # lines along y
    base[3:9, 20:25, 5:11] |= torch.rand(6, 5, 6, generator=gen) < 0.5  # pieces numbered before the tube
    base[28:32, :, 30:32] = False  # cut the tube into several components
    for permutation, axis in (((0, 1, 2), 1), ((1, 0, 2), 0), ((0, 2, 1), 2)):
        mask = base.permute(permutation).contiguous().to(device)
        assert _run_axis(mask) == axis
        assert assert_matches_scipy(mask, connectivity) > 1
        assert_matches_scipy(mask.permute(2, 1, 0), connectivity)  # a strided input


def test_input_is_not_modified_and_layout_does_not_matter(device):
    gen = torch.Generator().manual_seed(11)
    mask = (torch.rand(10, 12, 14, generator=gen) < 0.4).to(device)
    before = mask.clone()
    labels, _ = connected_components(mask, 18)
    assert torch.equal(mask, before)
    strided = mask.permute(1, 2, 0)  # not contiguous
    assert not strided.is_contiguous()
    assert_matches_scipy(strided, 18)
    assert torch.equal(mask, before)


def test_bad_inputs():
    mask = torch.zeros(4, 4, 4, dtype=torch.bool)
    with pytest.raises(ShapeError, match="torch.bool"):
        connected_components(mask.float())
    with pytest.raises(ShapeError, match=r"\(X, Y, Z\) or \(H, W\), got \(2, 4, 4, 4\)"):
        connected_components(torch.zeros(2, 4, 4, 4, dtype=torch.bool))
    with pytest.raises(ShapeError, match="list"):
        connected_components([[True]])
    with pytest.raises(ConfigError, match=r"\(6, 18, 26\).*got 8"):
        connected_components(mask, 8)
    with pytest.raises(ConfigError, match=r"\(4, 8\).*got 6"):
        connected_components(torch.zeros(4, 4, dtype=torch.bool), 6)
    with pytest.raises(ConfigError, match="chunk_bytes"):
        LabellingConfig(chunk_bytes=0)


def test_components_touching_matches_a_reference(device):
    gen = torch.Generator().manual_seed(5)
    mask = (torch.rand(15, 16, 17, generator=gen) < 0.35).to(device)
    labels, n = connected_components(mask, 6)
    points = torch.stack([torch.randint(0, s, (40,), generator=gen) for s in mask.shape], 1)  # (P, 3)
    points = points.to(device)
    ref = labels.cpu().numpy()
    seed_labels = ref[tuple(points.cpu().numpy().T)]
    expected = np.isin(ref, seed_labels[seed_labels > 0])
    assert 0 < expected.sum() < mask.sum().item()  # some components chosen, not all
    touched = components_touching(labels, points)
    assert touched.dtype == torch.bool and touched.device == device
    np.testing.assert_array_equal(touched.cpu().numpy(), expected)
    seeds = torch.zeros_like(mask)
    seeds[tuple(points.unbind(1))] = True
    np.testing.assert_array_equal(components_touching(labels, seeds).cpu().numpy(), expected)
    assert not bool(components_touching(labels, points[:0]).any())  # no seeds, nothing touched
    only_background = points[~mask[tuple(points.unbind(1))]]
    assert only_background.shape[0] > 0
    assert not bool(components_touching(labels, only_background).any())


def test_components_touching_bad_inputs():
    labels = torch.zeros(3, 4, 5, dtype=torch.int32)
    with pytest.raises(ShapeError, match=r"inside \(3, 4, 5\), got \[0, 4, 0\]"):
        components_touching(labels, torch.tensor([[0, 0, 0], [0, 4, 0]]))
    with pytest.raises(ShapeError, match="got \\[-1, 0, 0\\]"):
        components_touching(labels, torch.tensor([[-1, 0, 0]]))
    with pytest.raises(ShapeError, match=r"\(P, 3\)"):
        components_touching(labels, torch.tensor([[0, 0]]))
    with pytest.raises(ShapeError, match="float32"):
        components_touching(labels, torch.zeros(1, 3))
    with pytest.raises(ShapeError, match=r"shape \(3, 4, 5\), got \(3, 4, 4\)"):
        components_touching(labels, torch.zeros(3, 4, 4, dtype=torch.bool))
    with pytest.raises(ShapeError, match="integer"):
        components_touching(labels.float(), torch.zeros(0, 3, dtype=torch.long))


def test_component_sizes(device):
    gen = torch.Generator().manual_seed(9)
    mask = (torch.rand(12, 13, 14, generator=gen) < 0.3).to(device)
    labels, n = connected_components(mask, 26)
    sizes = component_sizes(labels, n)
    assert sizes.shape == (n + 1,) and sizes.device == device
    expected = np.bincount(labels.cpu().numpy().ravel(), minlength=n + 1)
    np.testing.assert_array_equal(sizes.cpu().numpy(), expected)
    assert int(sizes[0]) == int((~mask).sum()) and int(sizes.sum()) == mask.numel()
    assert component_sizes(torch.zeros(0, 2, 2, dtype=torch.int32), 0).tolist() == [0]
    assert component_sizes(torch.zeros(2, 2, 2, dtype=torch.int32), 2).tolist() == [8, 0, 0]
    with pytest.raises(ShapeError, match=r"0\.\.1, got 0\.\.2"):
        component_sizes(torch.tensor([[[0, 2]]]), 1)
    with pytest.raises(ShapeError, match="n: expected"):
        component_sizes(labels, -1)
    with pytest.raises(ShapeError, match="integer"):
        component_sizes(labels.float(), n)


@pytest.fixture(scope="module")
def humanoid():
    from torchseg.grid import VoxelGrid
    from torchseg.synthetic import make_scene

    syn = make_scene("humanoid", size="small", seed=0, frames=2)  # reference frame 0
    bounds = np.concatenate([mesh.bounds for mesh in syn.truth.meshes])
    margin = 2 * syn.voxel_size
    grid = VoxelGrid.from_bounds(bounds.min(0) - margin, bounds.max(0) + margin, syn.voxel_size)
    return syn, grid, syn.truth.labels(grid)


def test_humanoid_body_and_parts(humanoid, device):
    syn, grid, truth = humanoid
    names = syn.truth.segment_names
    body = (truth > 0).to(device)
    assert assert_matches_scipy(body, 26) >= 1
    # Without the torso the head, the arms and the legs fall apart.
    parts = body & (truth != names.index("torso") + 1).to(device)
    assert assert_matches_scipy(parts, 6) >= 3
    labels, n = connected_components(parts, 26)
    head = names.index("head")
    points = syn.truth.points3d[0][syn.truth.point_segment == head]  # (P, 3) on the head's surface
    seeds = grid.world_to_index(points).round().long().clamp_min(0).to(device)
    seeds = torch.minimum(seeds, torch.tensor(truth.shape, device=device) - 1)
    touched = components_touching(labels, seeds)
    ref = labels.cpu().numpy()
    seed_labels = ref[tuple(seeds.cpu().numpy().T)]
    np.testing.assert_array_equal(touched.cpu().numpy(), np.isin(ref, seed_labels[seed_labels > 0]))
    head_voxels = (truth == head + 1).to(device)
    assert bool(touched[head_voxels].all())
    assert not bool(touched[(truth == names.index("left_shin") + 1).to(device)].any())


@pytest.mark.parametrize("connectivity", [6, 26])
def test_views_of_a_larger_volume_label_as_copies_do(connectivity):
    """Slices, strided and transposed views (rows whole 8-byte words or not, at any offset): the rows holding a
    voxel are found over 8-byte words only where the layout allows it; every layout labels as scipy does."""
    g = torch.Generator().manual_seed(7)
    big = torch.rand(9, 10, 40, generator=g) < 0.35
    big[:, :4] = False  # empty rows, so that only some rows are scanned
    views = (big[:, :, 8:24], big[:, :, 3:19], big[1:, 2:, :16], big[:, ::2, :8], big.transpose(0, 1)[:, :, :16],
             big[:, :, ::2], big[2:5], big[:, :, :36][:, :, 4:20])
    odd = torch.rand(9, 10, 36, generator=g) < 0.35  # rows 36 bytes apart: whole words, but not word-aligned
    for view in (*views, odd[:, :, :16], odd[:, :, 8:24]):
        assert_matches_scipy(view, connectivity)
