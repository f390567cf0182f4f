import dataclasses
import warnings

import pytest
import torch

from torchseg import hull
from torchseg.errors import SceneError, ShapeError, TorchsegWarning
from torchseg.framestore import FrameStore, carve_frames


def blobs(seed=0, shape=(13, 9, 11)):
    g = torch.Generator().manual_seed(seed)
    volume = torch.zeros(shape, dtype=torch.bool)
    volume[3:9, 2:7, 4:10] = torch.rand(6, 5, 6, generator=g) < 0.6
    return volume


def test_bool_volumes_round_trip_bit_packed_and_cropped():
    store = FrameStore()
    volumes = {0: blobs(0), 3: blobs(1), 5: torch.zeros(13, 9, 11, dtype=torch.bool),
               7: torch.ones(13, 9, 11, dtype=torch.bool), 8: blobs(2)[:, :, :1].contiguous().expand(13, 9, 11)}
    for k, v in volumes.items():
        store[k] = v
    for k, v in volumes.items():
        got = store[k]
        assert got.dtype == torch.bool and torch.equal(got, v), k
    assert len(store) == 5 and list(store) == [0, 3, 5, 7, 8] and 4 not in store and 3 in store
    assert store.shape == (5, 13, 9, 11)
    # a blob's box is 6 x 5 x 6 voxels: 180 bits, 23 bytes, against 1287 dense
    assert FrameStore({0: blobs(0)}).nbytes == 23
    assert FrameStore({0: volumes[5]}).nbytes == 0
    del store[3]
    assert len(store) == 4
    with pytest.raises(KeyError):
        store[3]


def test_fractions_are_kept_exactly_as_one_byte():
    levels = 4**3
    counts = torch.randint(0, levels + 1, (10, 8, 9), generator=torch.Generator().manual_seed(0))
    counts[:2] = 0
    fractions = counts.to(torch.int32).to(torch.float32) / levels  # as occupancy_fractions computes them
    store = FrameStore({1: fractions}, levels=levels)
    assert torch.equal(store[1], fractions) and store[1].dtype == torch.float32
    assert store.nbytes == 8 * 8 * 9  # cropped to the nonzero box, one byte a voxel
    other = torch.full((4, 4, 4), 0.3)  # not a multiple of 1/64: kept as given
    store[2] = other
    assert torch.equal(store[2], other) and store.nbytes == 8 * 8 * 9 + 64 * 4
    assert torch.equal(FrameStore({0: other})[0], other)  # no levels: floats as given


def test_shared_reads_give_one_tensor_until_the_frame_or_the_tensor_changes():
    """``shared`` decodes a frame once for repeated readers, and afresh once the frame is stored again, the
    tensor it gave was changed in place, or more than ``_SHARED`` other frames were read since."""
    from torchseg.framestore import _SHARED

    g = torch.Generator().manual_seed(5)
    volumes = {k: torch.rand(6, 5, 4, generator=g) > 0.5 for k in range(_SHARED + 2)}
    store = FrameStore(volumes)
    first = store.shared(0)
    assert torch.equal(first, volumes[0]) and store.shared(0) is first
    assert store[0] is not first and torch.equal(store[0], first)  # plain reads still decode a new tensor
    first[0, 0, 0] = ~first[0, 0, 0]  # a reader that did change it: the next shared read decodes afresh
    again = store.shared(0)
    assert again is not first and torch.equal(again, volumes[0])
    store[0] = ~volumes[0]  # stored again
    assert torch.equal(store.shared(0), ~volumes[0])
    kept = store.shared(1)
    for k in range(2, _SHARED + 2):  # _SHARED other frames read since: frame 1 is no longer kept
        assert torch.equal(store.shared(k), volumes[k])
    assert store.shared(1) is not kept
    del store[2]
    with pytest.raises(KeyError):
        store.shared(2)
    assert 1 in store and 2 not in store and "x" not in store and None not in store


def test_crop_keeps_content_and_refuses_to_cut_it():
    store = FrameStore({0: blobs(0), 1: torch.zeros(13, 9, 11, dtype=torch.bool)})
    crop = store.crop((2, 1, 3), (10, 8, 11))
    assert crop.shape == (2, 8, 7, 8)
    assert torch.equal(crop[0], blobs(0)[2:10, 1:8, 3:11]) and not bool(crop[1].any())
    with pytest.raises(ShapeError, match="frame 0 has content outside"):
        store.crop((4, 0, 0), (13, 9, 11))


def test_bad_inputs():
    with pytest.raises(ShapeError, match="levels"):
        FrameStore(levels=300)
    store = FrameStore()
    with pytest.raises(ShapeError, match=r"expected shape \(X, Y, Z\), got \(2, 3\)"):
        store[0] = torch.zeros(2, 3, dtype=torch.bool)
    store[0] = torch.zeros(2, 3, 4, dtype=torch.bool)
    store[1] = torch.zeros(2, 3, 5, dtype=torch.bool)
    with pytest.raises(ShapeError, match="2 shapes"):
        _ = store.shape


@pytest.fixture(scope="module")
def arm_small():
    from torchseg.synthetic import make_scene

    syn = make_scene("arm", "small", frames=4)
    config = hull.HullConfig(voxel_size=syn.voxel_size)
    absent = torch.zeros(4, len(syn.scene.cameras), dtype=torch.bool)
    absent[2, 1] = True  # one view abstains in frame 2
    scene = dataclasses.replace(syn.scene, absent=absent)
    return scene, hull.scene_grid(scene, config), config


@pytest.mark.parametrize("batch", [3, None])  # batches of 3 and 1 frames; all frames at once
def test_carve_frames_equals_the_dense_hulls_and_fractions(batch, arm_small):
    scene, grid, config = arm_small
    cropped, hulls, fractions = carve_frames(scene, grid, config, batch)
    want_grid, want = hull.crop_to_occupied(grid, hull.visual_hulls(scene, grid, config))
    want_fractions = hull.visual_hull_fractions(scene, want_grid, config, want)
    assert cropped == want_grid and hulls.shape == tuple(want.shape)
    for k in range(scene.frames):
        assert torch.equal(hulls[k], want[k]), k
        assert torch.equal(fractions[k], want_fractions[k]), k
    dense = want.numel() * (1 + 4)
    assert hulls.nbytes + fractions.nbytes < 0.25 * dense
    _, _, none = carve_frames(scene, grid, dataclasses.replace(config, fractions=False))
    assert none is None


def test_carve_frames_drops_fractions_over_budget_and_refuses_an_empty_hull(arm_small):
    scene, grid, config = arm_small
    _, hulls, _ = carve_frames(scene, grid, config)
    tight = dataclasses.replace(config, max_grid_bytes=max(2**10, hulls.nbytes + 16))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _, kept, fractions = carve_frames(scene, grid, tight)
    assert fractions is None and len(kept) == scene.frames
    assert any(issubclass(w.category, TorchsegWarning) and "max_grid_bytes" in str(w.message) for w in caught)
    silhouettes = scene.silhouettes.clone()
    silhouettes[1] = False
    with pytest.raises(SceneError, match=r"empty in 1 of 4 frames \(1\)"):
        carve_frames(dataclasses.replace(scene, silhouettes=silhouettes), grid, config)
